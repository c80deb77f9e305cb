/*
 * Closed solids of clouds: how deep the points of one cloud lie inside another cloud's solid.
 * One C unit of clearance.server.native._native (it uses Tree).
 *
 * A cloud sampled from a closed surface (a URDF link's sphere, box, cylinder or closed convex
 * mesh; a scene's box or cylinder) carries that solid as convex parts (solid.h). A point inside
 * a part lies at depth = its distance to the part's surface; the solid's depth of a point is the
 * largest over the parts holding it (a lower bound of its depth in their union, exact for one part).
 * Interior points' nearest surface points are exact for every kind: a sphere's radial projection,
 * a box's or a convex polytope's nearest face plane (for a point inside a convex polytope the
 * projection onto the nearest face plane lies on that face), a cylinder's side or cap.
 *
 * solid_depth walks the points' tree: a node is skipped when its box lies farther from a part's
 * enclosing sphere centre than the sphere's radius less the best depth so far (no point of it can
 * lie deeper), so a pair whose solids do not overlap costs one box test per part.
 */
#include "solid.h"

#define DEPTH_STACK 256

/* The signed distance of x (cloud frame) to part P, negative inside; when inside, *s is the nearest
 * point of the part's surface (cloud frame). planes: the tree's plane rows. */
static double part_sd(const double *P, const double *planes, const double *x, double *s) {
    const int kind = (int)P[0];
    if (kind == SOLID_CONVEX) {
        /* outside the hull's box: outside (its distance is not needed, only its sign) */
        for (int j = 0; j < 3; j++)
            if (fabs(x[j] - P[16 + j]) >= P[13 + j]) return 1.0;
        const int32_t p0 = (int32_t)P[20], np = (int32_t)P[21];
        double best = -INFINITY;
        int32_t k = p0;
        for (int32_t i = p0; i < p0 + np; i++) {
            const double *pl = planes + 4 * (size_t)i;
            const double v = pl[0] * x[0] + pl[1] * x[1] + pl[2] * x[2] - pl[3];
            if (v > best) {
                best = v;
                k = i;
            }
            if (best >= 0.0) return best; /* outside: no need for the rest */
        }
        const double *pl = planes + 4 * (size_t)k;
        for (int j = 0; j < 3; j++) s[j] = x[j] - best * pl[j];
        return best;
    }
    const double *R = P + 1, *t = P + 10, *q = P + 13;
    double d[3] = {x[0] - t[0], x[1] - t[1], x[2] - t[2]}, y[3];
    for (int j = 0; j < 3; j++) y[j] = R[j] * d[0] + R[3 + j] * d[1] + R[6 + j] * d[2]; /* R^T (x - t) */
    double sd, z[3] = {y[0], y[1], y[2]};
    if (kind == SOLID_SPHERE) {
        const double r = sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]);
        sd = r - q[0];
        if (sd >= 0.0) return sd;
        if (r > 0.0)
            for (int j = 0; j < 3; j++) z[j] = y[j] * (q[0] / r);
        else
            z[0] = z[1] = 0.0, z[2] = q[0];
    } else if (kind == SOLID_BOX) {
        int k = 0;
        sd = -INFINITY;
        for (int j = 0; j < 3; j++) {
            const double v = fabs(y[j]) - q[j];
            if (v > sd) sd = v, k = j;
        }
        if (sd >= 0.0) return sd;
        z[k] = y[k] < 0.0 ? -q[k] : q[k];
    } else { /* SOLID_CYLINDER along z */
        const double rho = sqrt(y[0] * y[0] + y[1] * y[1]);
        const double vr = rho - q[0], vz = fabs(y[2]) - q[1];
        sd = vr > vz ? vr : vz;
        if (sd >= 0.0) return sd;
        if (vr >= vz) {
            if (rho > 0.0)
                z[0] = y[0] * (q[0] / rho), z[1] = y[1] * (q[0] / rho);
            else
                z[0] = q[0], z[1] = 0.0;
        } else {
            z[2] = y[2] < 0.0 ? -q[1] : q[1];
        }
    }
    for (int j = 0; j < 3; j++) s[j] = R[3 * j] * z[0] + R[3 * j + 1] * z[1] + R[3 * j + 2] * z[2] + t[j];
    return sd;
}

double solid_depth(const TreeObject *TP, const TreeObject *TS, const double *M, const double *m, int32_t *point,
                   double *surface) {
    double best = 0.0;
    const Node *N = TP->nodes;
    for (int32_t k = 0; k < TS->nparts; k++) {
        const double *P = TS->parts + SOLID_PART_STRIDE * (size_t)k;
        /* the part's enclosing sphere in TP's frame: c = M^T (centre - m) */
        const double e[3] = {P[16] - m[0], P[17] - m[1], P[18] - m[2]}, br = P[19];
        double c[3];
        for (int j = 0; j < 3; j++) c[j] = M[j] * e[0] + M[3 + j] * e[1] + M[6 + j] * e[2];
        int32_t stack[DEPTH_STACK];
        int sp = 0;
        stack[sp++] = 0;
        while (sp > 0) {
            const Node *nd = N + stack[--sp];
            const double reach = br - best; /* a deeper point lies within this of the centre */
            if (reach <= 0.0) break;
            double g2 = 0.0;
            for (int j = 0; j < 3; j++) {
                const double g = fabs(c[j] - nd->c[j]) - nd->h[j];
                if (g > 0.0) g2 += g * g;
            }
            if (g2 >= reach * reach) continue;
            if ((int)P[0] == SOLID_CONVEX) { /* the node's box posed into the solid's frame against the hull's box */
                int apart = 0;
                for (int j = 0; j < 3 && !apart; j++) {
                    const double cj = M[3 * j] * nd->c[0] + M[3 * j + 1] * nd->c[1] + M[3 * j + 2] * nd->c[2] + m[j];
                    const double hj = fabs(M[3 * j]) * nd->h[0] + fabs(M[3 * j + 1]) * nd->h[1] + fabs(M[3 * j + 2]) * nd->h[2];
                    apart = fabs(cj - P[16 + j]) >= P[13 + j] + hj;
                }
                if (apart) continue;
            }
            if (nd->right >= 0 && sp + 2 <= DEPTH_STACK) {
                stack[sp++] = nd->right;
                stack[sp++] = (int32_t)(nd - N) + 1;
                continue;
            }
            for (int32_t i = nd->start; i < nd->start + nd->count; i++) { /* a leaf (or a full stack: all of it) */
                const double *p = TP->pts + 3 * (size_t)i;
                double x[3], s[3];
                for (int j = 0; j < 3; j++) x[j] = M[3 * j] * p[0] + M[3 * j + 1] * p[1] + M[3 * j + 2] * p[2] + m[j];
                const double sd = part_sd(P, TS->planes, x, s);
                if (-sd > best) {
                    best = -sd;
                    *point = i;
                    surface[0] = s[0], surface[1] = s[1], surface[2] = s[2];
                }
            }
        }
    }
    return best;
}

const char Tree_set_solid_doc[] =
    "set_solid(parts, planes) -> None\n\n"
    "The closed solid the tree's points sample, as convex parts in the points' frame: parts a\n"
    "C-contiguous float64 (k, 24) array of records (server/native/solid.h), planes (p, 4) the\n"
    "face planes [n (unit, outward), d] of the convex parts (inside: n . x < d). Once per tree,\n"
    "before it is queried: queries then answer points of another cloud inside it as penetrating.";

static int bad(const char *what, Py_ssize_t i) {
    PyErr_Format(PyExc_ValueError, "Tree.set_solid: %s (row %zd)", what, i);
    return -1;
}

/* Every record well formed: finite, a known kind, positive sizes, planes in range with unit normals. */
static int check_parts(const double *parts, Py_ssize_t k, const double *planes, Py_ssize_t np) {
    for (Py_ssize_t i = 0; i < SOLID_PART_STRIDE * k; i++)
        if (!isfinite(parts[i])) return bad("parts: expected finite numbers", i / SOLID_PART_STRIDE);
    for (Py_ssize_t i = 0; i < 4 * np; i++)
        if (!isfinite(planes[i])) return bad("planes: expected finite numbers", i / 4);
    for (Py_ssize_t i = 0; i < k; i++) {
        const double *P = parts + SOLID_PART_STRIDE * i;
        const int kind = (int)P[0];
        if (P[0] != (double)kind || kind < SOLID_SPHERE || kind > SOLID_CONVEX) return bad("parts: unknown kind", i);
        if (!(P[19] > 0.0)) return bad("parts: expected an enclosing radius > 0", i);
        const int nsize = kind == SOLID_SPHERE ? 1 : kind == SOLID_CYLINDER ? 2 : 3;
        for (int j = 0; j < nsize; j++)
            if (!(P[13 + j] > 0.0)) return bad("parts: expected sizes > 0", i);
        if (kind == SOLID_CONVEX) {
            const double p0 = P[20], n = P[21];
            if (p0 != floor(p0) || n != floor(n) || p0 < 0 || n < 4 || p0 + n > (double)np)
                return bad("parts: expected a convex part's planes within the plane rows (at least 4)", i);
            for (Py_ssize_t r = (Py_ssize_t)p0; r < (Py_ssize_t)(p0 + n); r++) {
                const double *pl = planes + 4 * r;
                if (fabs(pl[0] * pl[0] + pl[1] * pl[1] + pl[2] * pl[2] - 1.0) > 1e-9)
                    return bad("planes: expected unit normals", r);
            }
        }
    }
    return 0;
}

PyObject *Tree_set_solid(TreeObject *self, PyObject *args) {
    PyObject *op, *opl;
    if (!PyArg_ParseTuple(args, "OO:set_solid", &op, &opl)) return NULL;
    if (!self->nodes || self->parts) {
        PyErr_SetString(PyExc_TypeError, "Tree.set_solid: expected an initialised tree without a solid");
        return NULL;
    }
    Py_buffer bp, bpl;
    int have_p = 0, have_pl = 0;
    static const Py_ssize_t tail_p[1] = {SOLID_PART_STRIDE}, tail_pl[1] = {4};
    PyObject *result = NULL;
    if (PyObject_GetBuffer(op, &bp, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    have_p = 1;
    if (!format_is(bp.format, 'd', 0) || bp.ndim != 2 || bp.shape[1] != tail_p[0] || bp.shape[0] < 1) {
        PyErr_Format(PyExc_ValueError, "Tree.set_solid: parts: expected float64 (k >= 1, %d)", SOLID_PART_STRIDE);
        goto done;
    }
    if (PyObject_GetBuffer(opl, &bpl, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) goto done;
    have_pl = 1;
    if (!format_is(bpl.format, 'd', 0) || bpl.ndim != 2 || bpl.shape[1] != tail_pl[0]) {
        PyErr_SetString(PyExc_ValueError, "Tree.set_solid: planes: expected float64 (p, 4)");
        goto done;
    }
    if (check_parts(bp.buf, bp.shape[0], bpl.buf, bpl.shape[0]) < 0) goto done;
    double *parts = PyMem_RawMalloc(bp.len), *planes = PyMem_RawMalloc(bpl.len > 0 ? bpl.len : 1);
    if (!parts || !planes) {
        PyMem_RawFree(parts);
        PyMem_RawFree(planes);
        PyErr_NoMemory();
        goto done;
    }
    memcpy(parts, bp.buf, bp.len);
    if (bpl.len > 0) memcpy(planes, bpl.buf, bpl.len);
    self->planes = planes;
    self->nplanes = (int32_t)bpl.shape[0];
    self->nparts = (int32_t)bp.shape[0];
    /* the broad phase's sphere about the root's centre now encloses every part too */
    const double *c = self->nodes[0].c;
    for (int32_t k = 0; k < self->nparts; k++) {
        const double *P = parts + SOLID_PART_STRIDE * (size_t)k;
        const double e = sqrt((P[16] - c[0]) * (P[16] - c[0]) + (P[17] - c[1]) * (P[17] - c[1]) +
                              (P[18] - c[2]) * (P[18] - c[2])) + P[19];
        if (e > self->bound_r) self->bound_r = e * (1.0 + 1e-12);
    }
    self->parts = parts; /* last: a reader seeing parts sees the rest */
    result = Py_None;
    Py_INCREF(result);
done:
    if (have_p) PyBuffer_Release(&bp);
    if (have_pl) PyBuffer_Release(&bpl);
    return result;
}
