/*
 * body_filter: which points of a cloud are the robot's own, one C unit of clearance.server.native._native.
 *
 * The robot is a set of convex pieces (server/scan/selffilter.py builds them from the server's link geometry):
 * spheres, cylinders (along their z), boxes, and polytopes (a mesh's convex hull as planes n . y <= d). A point is
 *   1  contained: inside or within pad_contain of a piece (spheres, cylinders and boxes exactly; a polytope by its
 *      planes moved out by the padding, a superset of the exact padded hull), or
 *   2  shadowed: the segment from the sensor's origin to it meets a piece padded by pad_shadow, i.e. the sensor
 *      could only have seen it through the robot (robot_body_filter's shadow test; cylinders and polytopes by the
 *      superset of their planes or rim moved out, boxes and spheres exactly);
 *   0  otherwise (kept).
 * Pieces whose shadow shape holds the origin itself (a sensor on or in a link) are left out of the shadow test
 * (every ray would start inside) and reported in origin_inside.
 *
 * Each point's group g (a time block of a spinning LiDAR, say) selects the pieces' poses of one joint state.
 * Culling, a block of points at a time in float32 vector lanes: a point is a candidate of a piece when it lies in the
 * piece's bounding sphere (no origin) or in the cone from the origin through that sphere beyond its near side (with
 * an origin: the shadow test's candidates and the containment's alike); the exact tests run on candidates only.
 */
#include "bodyfilter.h"

typedef struct {
    double R[9], t[3]; /* piece -> F: y_F = R y + t */
    double c[3], r2;   /* bounding sphere, frame F */
    double oc[3], oc2; /* c - origin, |c - origin|^2 */
    double o[3];       /* the origin in the piece frame */
    int skip_shadow;
} Placed;

static int inside_piece(const double *sh, const double *planes, const double *y, double p) {
    int kind = (int)sh[0];
    double a = sh[1], b = sh[2], c = sh[3];
    if (kind == BF_SPHERE) {
        double R = a + p;
        return y[0] * y[0] + y[1] * y[1] + y[2] * y[2] <= R * R;
    }
    if (kind == BF_CYLINDER) {
        double rho2 = y[0] * y[0] + y[1] * y[1], dz = fabs(y[2]) - b;
        if (rho2 <= a * a) return dz <= p;
        double dr = sqrt(rho2) - a;
        if (dz <= 0.0) return dr <= p;
        return dr * dr + dz * dz <= p * p;
    }
    if (kind == BF_BOX) {
        double qx = fmax(fabs(y[0]) - a, 0.0), qy = fmax(fabs(y[1]) - b, 0.0), qz = fmax(fabs(y[2]) - c, 0.0);
        return qx * qx + qy * qy + qz * qz <= p * p;
    }
    const double *pl = planes + 4 * (Py_ssize_t)sh[6];
    int m = (int)sh[7];
    for (int j = 0; j < m; j++, pl += 4)
        if (pl[0] * y[0] + pl[1] * y[1] + pl[2] * y[2] - pl[3] > p) return 0;
    return 1;
}

/* Clip [*lo, *hi] by s0 + t ds <= lim (one half-space along the segment); 0 when it empties. */
static int clip(double s0, double ds, double lim, double *lo, double *hi) {
    double num = lim - s0;
    if (ds == 0.0) return num >= 0.0;
    double t = num / ds;
    if (ds > 0.0) {
        if (t < *hi) *hi = t;
    } else if (t > *lo) {
        *lo = t;
    }
    return *lo <= *hi;
}

/* Does the segment a + t (b - a), t in [0, 1], meet the piece padded by p (piece frame)? */
static int segment_meets(const double *sh, const double *planes, const double *a, const double *b, double p) {
    int kind = (int)sh[0];
    double d[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    double lo = 0.0, hi = 1.0;
    if (kind == BF_SPHERE) {
        double R = sh[1] + p, dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        double t = dd > 0.0 ? -(a[0] * d[0] + a[1] * d[1] + a[2] * d[2]) / dd : 0.0;
        t = t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
        double x = a[0] + t * d[0], y = a[1] + t * d[1], z = a[2] + t * d[2];
        return x * x + y * y + z * z <= R * R;
    }
    if (kind == BF_BOX) {
        for (int k = 0; k < 3; k++) {
            double e = sh[1 + k] + p;
            if (!clip(a[k], d[k], e, &lo, &hi) || !clip(-a[k], -d[k], e, &lo, &hi)) return 0;
        }
        return 1;
    }
    if (kind == BF_CYLINDER) {
        double R = sh[1] + p, H = sh[2] + p;
        if (!clip(a[2], d[2], H, &lo, &hi) || !clip(-a[2], -d[2], H, &lo, &hi)) return 0;
        double A = d[0] * d[0] + d[1] * d[1], B = a[0] * d[0] + a[1] * d[1], C = a[0] * a[0] + a[1] * a[1] - R * R;
        if (A <= 1e-300) return C <= 0.0; /* along the axis: inside the radius all along or nowhere */
        double disc = B * B - A * C;
        if (disc < 0.0) return 0;
        double s = sqrt(disc), t0 = (-B - s) / A, t1 = (-B + s) / A;
        return fmax(lo, t0) <= fmin(hi, t1);
    }
    const double *pl = planes + 4 * (Py_ssize_t)sh[6];
    int m = (int)sh[7];
    for (int j = 0; j < m; j++, pl += 4) {
        double s0 = pl[0] * a[0] + pl[1] * a[1] + pl[2] * a[2], ds = pl[0] * d[0] + pl[1] * d[1] + pl[2] * d[2];
        if (!clip(s0, ds, pl[3] + p, &lo, &hi)) return 0;
    }
    return 1;
}

static void to_piece(const Placed *q, const double *x, double *y) {
    double v0 = x[0] - q->t[0], v1 = x[1] - q->t[1], v2 = x[2] - q->t[2];
    y[0] = q->R[0] * v0 + q->R[3] * v1 + q->R[6] * v2; /* R^T v */
    y[1] = q->R[1] * v0 + q->R[4] * v1 + q->R[7] * v2;
    y[2] = q->R[2] * v0 + q->R[5] * v1 + q->R[8] * v2;
}

/* Points are culled a block at a time against every piece of the block's group, in float32 lanes (the compiler's
 * vector code: AVX2 where the CPU has it), with margins that keep the cull conservative; the exact tests then run in
 * float64 on the candidates only. */
#define BLOCK 512

typedef struct {
    float c[3], r2;               /* the bounding sphere relative to the group's anchor (no origin) */
    float w[3], cos_a, range_min; /* the cone from the origin through the sphere, and its near range (origin) */
} Cull;

typedef struct {
    const double *pts, *shape, *planes, *origin;
    const int64_t *order, *bounds; /* points in group order: order[bounds[g] .. bounds[g + 1]) are group g's */
    int G, P;
    Placed *placed; /* G x P */
    Cull *cull;     /* G x P */
    double *anchor; /* G x 3 */
    unsigned char *out;
    Py_ssize_t counts[2];
} Job;

static void place_piece(Job *J, Py_ssize_t gk, int k, const double *T, const double *S, const double *A) {
    Placed *q = J->placed + gk;
    Cull *u = J->cull + gk;
    memcpy(q->R, T, 9 * sizeof(double));
    memcpy(q->t, T + 9, 3 * sizeof(double));
    memcpy(q->c, S, 3 * sizeof(double));
    double r = S[3] * (1.0 + 1e-6) + 1e-6; /* the float32 lanes' rounding stays inside this margin */
    q->r2 = S[3] * S[3];
    for (int e = 0; e < 3; e++) u->c[e] = (float)(S[e] - A[e]);
    u->r2 = (float)(r * r);
    q->skip_shadow = 0;
    if (!J->origin) return;
    for (int e = 0; e < 3; e++) q->oc[e] = q->c[e] - J->origin[e];
    q->oc2 = q->oc[0] * q->oc[0] + q->oc[1] * q->oc[1] + q->oc[2] * q->oc[2];
    double L = sqrt(q->oc2);
    to_piece(q, J->origin, q->o);
    const double *sh = J->shape + 8 * k;
    q->skip_shadow = inside_piece(sh, J->planes, q->o, sh[5]);
    if (L > r * 1.001) {
        double sin_a = r / L, cos_a = sqrt(1.0 - sin_a * sin_a);
        for (int e = 0; e < 3; e++) u->w[e] = (float)(q->oc[e] / L);
        u->cos_a = (float)(cos_a - 1e-5); /* a little wider than the cone */
        u->range_min = (float)((L - r) * (1.0 - 1e-5) - 1e-6);
    } else { /* the origin in or at the sphere: every direction */
        u->w[0] = u->w[1] = u->w[2] = 0.0f;
        u->cos_a = -2.0f;
        u->range_min = 0.0f;
    }
}

static void place(Job *J, const double *pose, const double *sphere, unsigned char *origin_inside) {
    for (int g = 0; g < J->G; g++) {
        double *A = J->anchor + 3 * g; /* the lanes' coordinates are relative to it: the origin, or the pieces' mean */
        A[0] = A[1] = A[2] = 0.0;
        for (int k = 0; k < J->P; k++)
            for (int e = 0; e < 3; e++)
                A[e] += J->origin ? J->origin[e] / J->P : sphere[4 * ((Py_ssize_t)g * J->P + k) + e] / J->P;
        for (int k = 0; k < J->P; k++) {
            Py_ssize_t gk = (Py_ssize_t)g * J->P + k;
            place_piece(J, gk, k, pose + 12 * gk, sphere + 4 * gk, A);
            if (origin_inside) origin_inside[gk] = (unsigned char)J->placed[gk].skip_shadow;
        }
    }
}

/* mask[i] bit k (k < np): the point may be in piece k's sphere (no origin) or in its cone beyond its near range. */
__attribute__((target_clones("avx2", "default")))
static void cull_block(const float *x, const float *y, const float *z, const float *L, int m, const Cull *cu, int np,
                       int with_origin, uint32_t *mask) {
    for (int i = 0; i < m; i++) mask[i] = 0;
    for (int k = 0; k < np; k++) {
        const Cull c = cu[k];
        const uint32_t bit = 1u << k;
        if (with_origin) {
            for (int i = 0; i < m; i++) {
                float d = x[i] * c.w[0] + y[i] * c.w[1] + z[i] * c.w[2];
                mask[i] |= (d >= c.cos_a * L[i]) & (L[i] >= c.range_min) ? bit : 0u;
            }
        } else {
            for (int i = 0; i < m; i++) {
                float dx = x[i] - c.c[0], dy = y[i] - c.c[1], dz = z[i] - c.c[2];
                mask[i] |= dx * dx + dy * dy + dz * dz <= c.r2 ? bit : 0u;
            }
        }
    }
}

/* The exact tests of point x against the pieces k0 + (set bits of mask), the code so far in *code; 1: contained. */
static int exact(const Job *J, int g, int k0, uint32_t mask, const double *x, unsigned char *code) {
    while (mask) {
        int k = k0 + __builtin_ctz(mask);
        mask &= mask - 1;
        const Placed *q = J->placed + (Py_ssize_t)g * J->P + k;
        const double *sh = J->shape + 8 * k;
        double ex = x[0] - q->c[0], ey = x[1] - q->c[1], ez = x[2] - q->c[2];
        int in_sphere = ex * ex + ey * ey + ez * ez <= q->r2;
        if (!in_sphere && (!J->origin || *code || q->skip_shadow)) continue;
        double y[3];
        to_piece(q, x, y);
        if (in_sphere && inside_piece(sh, J->planes, y, sh[4])) return 1;
        if (J->origin && !*code && !q->skip_shadow && segment_meets(sh, J->planes, q->o, y, sh[5])) *code = 2;
    }
    return 0;
}

static void run_group(Job *J, int g) {
    float x[BLOCK], y[BLOCK], z[BLOCK], L[BLOCK];
    uint32_t mask[BLOCK];
    unsigned char code[BLOCK];
    const double *A = J->anchor + 3 * g;
    for (int64_t b = J->bounds[g]; b < J->bounds[g + 1]; b += BLOCK) {
        int m = (int)(J->bounds[g + 1] - b < BLOCK ? J->bounds[g + 1] - b : BLOCK);
        for (int i = 0; i < m; i++) {
            const double *p = J->pts + 3 * (J->order ? J->order[b + i] : b + i);
            double vx = p[0] - A[0], vy = p[1] - A[1], vz = p[2] - A[2];
            x[i] = (float)vx, y[i] = (float)vy, z[i] = (float)vz;
            L[i] = (float)sqrt(vx * vx + vy * vy + vz * vz);
            code[i] = 0;
        }
        for (int k0 = 0; k0 < J->P; k0 += 32) {
            int np = J->P - k0 < 32 ? J->P - k0 : 32;
            cull_block(x, y, z, L, m, J->cull + (Py_ssize_t)g * J->P + k0, np, J->origin != NULL, mask);
            for (int i = 0; i < m; i++) {
                if (!mask[i] || code[i] == 1) continue;
                const double *p = J->pts + 3 * (J->order ? J->order[b + i] : b + i);
                if (exact(J, g, k0, mask[i], p, &code[i])) code[i] = 1;
            }
        }
        for (int i = 0; i < m; i++) {
            J->out[J->order ? J->order[b + i] : b + i] = code[i];
            if (code[i]) J->counts[code[i] - 1]++;
        }
    }
}

const char body_filter_doc[] =
    "body_filter(n, G, P, M, points, pose, sphere, shape, planes, origin, order, bounds, out, origin_inside)\n"
    "    -> (contained, shadowed)\n\n"
    "Classify each point: out[i] = 1 inside a padded robot piece, 2 seen through one from origin, 0 kept.\n\n"
    "points : (n, 3) float64, frame F. pose : (G, P, 12) float64, per group and piece R (row-major, piece -> F) and t.\n"
    "sphere : (G, P, 4) float64, each placed piece's bounding sphere in F (centre, radius; both paddings in it).\n"
    "shape : (P, 8) float64 rows kind (0 sphere r; 1 cylinder r, half length; 2 box half extents; 3 polytope),\n"
    "a, b, c, pad_contain, pad_shadow, first plane, plane count. planes : (M, 4) float64 unit n, d (n . y <= d).\n"
    "origin : (3,) float64 in F, or None (no shadow test). order : (n,) int64 a permutation of the points, or None\n"
    "(their own order); bounds : (G + 1,) int64 from 0 to n: order[bounds[g]:bounds[g + 1]] are group g's points.\n"
    "out : (n,) uint8, written. origin_inside : (G, P) uint8 written (pieces left out of the shadow test), or None.\n"
    "The GIL is released while it runs.";

static int buf(PyObject *o, Py_buffer *v, int *have, const char *name, char fmt, Py_ssize_t count, int writable) {
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0) return -1;
    *have = 1;
    int ok = fmt == 'd' ? format_is(v->format, 'd', 0) && v->itemsize == 8
                        : (fmt == 'q' ? format_is(v->format, 'l', 'q') && v->itemsize == 8 : v->itemsize == 1);
    if (!ok || v->len != count * v->itemsize) {
        char desc[256];
        describe_buffer(v, desc, sizeof desc);
        PyErr_Format(PyExc_ValueError, "body_filter: %s: expected %zd C-contiguous %s, got %s", name, count,
                     fmt == 'd' ? "float64" : (fmt == 'q' ? "int64" : "uint8"), desc);
        return -1;
    }
    return 0;
}

/* The tables the caller built: piece kinds and plane ranges, group bounds, the order a permutation. */
static int check_tables(const Job *J, Py_ssize_t n, Py_ssize_t M) {
    for (int k = 0; k < J->P; k++) {
        const double *sh = J->shape + 8 * k;
        if (!(sh[0] >= BF_SPHERE && sh[0] <= BF_POLYTOPE) ||
            (sh[0] == BF_POLYTOPE && !(sh[6] >= 0 && sh[7] >= 0 && sh[6] + sh[7] <= (double)M))) {
            PyErr_Format(PyExc_ValueError, "body_filter: piece %d: kind %g, planes %g + %g of %zd: not a piece", k, sh[0],
                         sh[6], sh[7], M);
            return -1;
        }
    }
    if (J->bounds[0] != 0 || J->bounds[J->G] != n) {
        PyErr_SetString(PyExc_ValueError, "body_filter: bounds: expected 0 first and n last");
        return -1;
    }
    for (int g = 0; g < J->G; g++)
        if (J->bounds[g + 1] < J->bounds[g]) {
            PyErr_Format(PyExc_ValueError, "body_filter: bounds: expected a non-decreasing sequence, got a step down at %d", g);
            return -1;
        }
    if (!J->order) return 0;
    unsigned char *seen = PyMem_RawCalloc((size_t)n + 1, 1);
    if (!seen) {
        PyErr_NoMemory();
        return -1;
    }
    int ok = 1;
    for (Py_ssize_t i = 0; i < n && ok; i++) {
        int64_t j = J->order[i];
        ok = j >= 0 && j < n && !seen[j];
        if (ok) seen[j] = 1;
    }
    PyMem_RawFree(seen);
    if (!ok) PyErr_SetString(PyExc_ValueError, "body_filter: order: expected a permutation of 0 .. n - 1");
    return ok ? 0 : -1;
}

PyObject *body_filter(PyObject *mod, PyObject *args) {
    PyObject *o[10];
    Py_ssize_t n, G, P, M;
    if (!PyArg_ParseTuple(args, "nnnnOOOOOOOOOO:body_filter", &n, &G, &P, &M, &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9]))
        return NULL;
    if (n < 0 || G < 1 || G > 1 << 24 || P < 0 || P > 1 << 16 || M < 0) {
        PyErr_SetString(PyExc_ValueError, "body_filter: expected n >= 0, 1 <= G <= 2^24, 0 <= P <= 2^16, M >= 0");
        return NULL;
    }
    Py_buffer v[10];
    int have[10] = {0};
    const char *names[10] = {"points", "pose", "sphere", "shape", "planes", "origin", "order", "bounds", "out",
                             "origin_inside"};
    const char fmts[10] = {'d', 'd', 'd', 'd', 'd', 'd', 'q', 'q', 'B', 'B'};
    const Py_ssize_t counts[10] = {3 * n, 12 * G * P, 4 * G * P, 8 * P, 4 * M, 3, n, G + 1, n, G * P};
    PyObject *result = NULL;
    Job J = {0};
    for (int k = 0; k < 10; k++) {
        if ((k == 5 || k == 6 || k == 9) && o[k] == Py_None) continue;
        if (buf(o[k], &v[k], &have[k], names[k], fmts[k], counts[k], k >= 8) < 0) goto done;
    }
    J.pts = v[0].buf;
    J.shape = v[3].buf;
    J.planes = v[4].buf;
    J.origin = have[5] ? v[5].buf : NULL;
    J.order = have[6] ? v[6].buf : NULL;
    J.bounds = v[7].buf;
    J.G = (int)G;
    J.P = (int)P;
    J.out = v[8].buf;
    if (check_tables(&J, n, M) < 0) goto done;
    J.placed = PyMem_RawMalloc(sizeof(Placed) * (size_t)(G * P + 1));
    J.cull = PyMem_RawMalloc(sizeof(Cull) * (size_t)(G * P + 1));
    J.anchor = PyMem_RawMalloc(sizeof(double) * 3 * (size_t)G);
    if (!J.placed || !J.cull || !J.anchor) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    if (P) {
        place(&J, v[1].buf, v[2].buf, have[9] ? v[9].buf : NULL);
        for (int g = 0; g < J.G; g++) run_group(&J, g);
    } else {
        memset(J.out, 0, (size_t)n);
    }
    Py_END_ALLOW_THREADS
    result = Py_BuildValue("(nn)", J.counts[0], J.counts[1]);
done:
    for (int k = 0; k < 10; k++)
        if (have[k]) PyBuffer_Release(&v[k]);
    PyMem_RawFree(J.placed);
    PyMem_RawFree(J.cull);
    PyMem_RawFree(J.anchor);
    return result;
}
