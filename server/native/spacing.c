/*
 * spacing_select: a minimum-spacing subset of a cloud that covers it, one C unit of clearance.server.native._native.
 *
 * The sequential greedy in input order: a point is kept when no point kept before it (nor a prior point, an earlier
 * batch's) is closer than s. So no two kept points are closer than s (spacing), and every point left out has a kept
 * one closer than s (coverage): a maximal independent set of the "closer than s" graph, the one the input order picks.
 *
 * The kept points sit in a grid of cubic cells of side s (a hair more, for rounding: the points within s of a point
 * are in its cell and the 26 around it), chained per cell. The grid is a dense array of the cells' heads over the
 * points' bounding box when that box holds few enough cells (a cropped frame: neighbours are next to each other in
 * memory), else a hash table of the occupied cells (a survey kilometres across), doubled as it fills. The kept point
 * that covered the last point is tried first: in scan order (a depth image's rows, a scan line) the next point is most
 * often near it.
 */
#include "spacing.h"

/* Cell indices within +-2^32: the rounding of p / side (|p / side| 2^-53 at most) then stays far below the cells'
 * margin (CELL_MARGIN), so two points closer than s are never more than one cell apart on an axis. */
#define MAX_CELL 4294967296.0
#define CELL_MARGIN 1e-6
/* The dense grid at most this many cells, and at most DENSE_PER_POINT a point (its memory and its clearing). */
#define DENSE_MAX_CELLS (1 << 23)
#define DENSE_PER_POINT 32

typedef struct {
    int64_t c[3];
    int64_t head; /* the cell's newest kept point; -1: an empty slot */
} Slot;

typedef struct {
    /* dense: heads over the box lo .. lo + dims - 1 (cells); else the hash table */
    int32_t *dense;
    int64_t lo[3], dims[3];
    Slot *slots;
    size_t mask, used;
    double *kept;  /* (cap, 3) the kept points (the prior ones first) */
    int64_t *next; /* the chain of each kept point's cell */
    size_t n_kept, cap;
    double s2, inv_side; /* the spacing squared, 1 / the cells' side */
} Grid;

/* The three indices combined, then murmur3's finaliser: neighbouring cells land far apart (linear probing). */
static size_t hash_cell(const int64_t *c) {
    uint64_t h = ((uint64_t)c[0] * 0x9E3779B97F4A7C15ull + (uint64_t)c[1]) * 0x9E3779B97F4A7C15ull + (uint64_t)c[2];
    h ^= h >> 33;
    h *= 0xff51afd7ed558ccdull;
    h ^= h >> 33;
    h *= 0xc4ceb9fe1a85ec53ull;
    h ^= h >> 33;
    return (size_t)h;
}

/* The slot of cell c: its own, or the empty one where it would go. */
static Slot *find(const Grid *G, const int64_t *c) {
    size_t i = hash_cell(c) & G->mask;
    for (;;) {
        Slot *q = G->slots + i;
        if (q->head < 0 || (q->c[0] == c[0] && q->c[1] == c[1] && q->c[2] == c[2])) return q;
        i = (i + 1) & G->mask;
    }
}

static int grow_table(Grid *G) {
    size_t n = 2 * (G->mask + 1), old_n = G->mask + 1;
    Slot *old = G->slots, *fresh = PyMem_RawMalloc(n * sizeof(Slot));
    if (!fresh) return -1;
    memset(fresh, 0xff, n * sizeof(Slot)); /* head -1 everywhere */
    G->slots = fresh;
    G->mask = n - 1;
    for (size_t i = 0; i < old_n; i++)
        if (old[i].head >= 0) *find(G, old[i].c) = old[i];
    PyMem_RawFree(old);
    return 0;
}

static void cell_of(const Grid *G, const double *p, int64_t *c) {
    for (int e = 0; e < 3; e++) c[e] = (int64_t)floor(p[e] * G->inv_side);
}

/* The head of cell c (-1: no kept point there, or outside the dense box). */
static inline int64_t head_of(const Grid *G, const int64_t *c) {
    if (!G->dense) return find(G, c)->head;
    int64_t i = c[0] - G->lo[0], j = c[1] - G->lo[1], k = c[2] - G->lo[2];
    if (i < 0 || j < 0 || k < 0 || i >= G->dims[0] || j >= G->dims[1] || k >= G->dims[2]) return -1;
    return G->dense[(i * G->dims[1] + j) * G->dims[2] + k];
}

/* Keep p (its cell c); -1 when memory ran out. */
static int keep(Grid *G, const double *p, const int64_t *c) {
    if (G->n_kept == G->cap) {
        size_t cap = 2 * G->cap;
        double *k = PyMem_RawRealloc(G->kept, cap * 3 * sizeof(double));
        if (!k) return -1;
        G->kept = k;
        int64_t *nx = PyMem_RawRealloc(G->next, cap * sizeof(int64_t));
        if (!nx) return -1;
        G->next = nx;
        G->cap = cap;
    }
    int64_t j = (int64_t)G->n_kept++;
    memcpy(G->kept + 3 * j, p, 3 * sizeof(double));
    if (G->dense) {
        int32_t *h = G->dense + ((c[0] - G->lo[0]) * G->dims[1] + (c[1] - G->lo[1])) * G->dims[2] + (c[2] - G->lo[2]);
        G->next[j] = *h;
        *h = (int32_t)j;
        return 0;
    }
    if (2 * (G->used + 1) > G->mask + 1 && grow_table(G) < 0) return -1;
    Slot *q = find(G, c);
    if (q->head < 0) {
        memcpy(q->c, c, sizeof q->c);
        G->used++;
    }
    G->next[j] = q->head;
    q->head = j;
    return 0;
}

static inline int closer(const Grid *G, const double *p, int64_t j) {
    const double *k = G->kept + 3 * j;
    double dx = p[0] - k[0], dy = p[1] - k[1], dz = p[2] - k[2];
    return dx * dx + dy * dy + dz * dz < G->s2;
}

static inline int64_t in_cell(const Grid *G, const double *p, const int64_t *c) {
    for (int64_t j = head_of(G, c); j >= 0; j = G->next[j])
        if (closer(G, p, j)) return j;
    return -1;
}

/* A kept point closer than s to p (in cell c), or -1: its own cell first, then the 7 cells on the side of its
 * nearest corner (where a covering point most likely is), then the other 19. */
static int64_t covering(const Grid *G, const double *p, const int64_t *c) {
    int64_t j = in_cell(G, p, c);
    if (j >= 0) return j;
    int side[3];
    for (int e = 0; e < 3; e++) side[e] = p[e] * G->inv_side - (double)c[e] < 0.5 ? -1 : 1;
    for (int pass = 0; pass < 2; pass++)
        for (int di = -1; di <= 1; di++)
            for (int dj = -1; dj <= 1; dj++)
                for (int dk = -1; dk <= 1; dk++) {
                    if (!di && !dj && !dk) continue;
                    int near = (!di || di == side[0]) && (!dj || dj == side[1]) && (!dk || dk == side[2]);
                    if (near != !pass) continue;
                    int64_t cc[3] = {c[0] + di, c[1] + dj, c[2] + dk};
                    if ((j = in_cell(G, p, cc)) >= 0) return j;
                }
    return -1;
}

/* The bounding box of the points in cell units; -1 (an error set) for a coordinate not finite or too far. */
static int bounds_of(const double *p, Py_ssize_t n, double inv_side, const char *name, double *lo, double *hi) {
    const double lim = MAX_CELL / inv_side;
    int bad = 0;
    for (Py_ssize_t i = 0; i < n; i++)
        for (int e = 0; e < 3; e++) {
            double x = p[3 * i + e];
            bad |= !(x > -lim && x < lim); /* NaN too */
            lo[e] = x < lo[e] ? x : lo[e];
            hi[e] = x > hi[e] ? x : hi[e];
        }
    if (bad) {
        Py_ssize_t i = 0;
        while (i < 3 * n && p[i] > -lim && p[i] < lim) i++;
        char msg[256]; /* PyErr_Format has no %g */
        snprintf(msg, sizeof msg, "spacing_select: %s: expected finite coordinates within %.6g m of the origin at this "
                 "spacing (2^32 spacings), got %g at point %zu", name, lim, p[i], (size_t)(i / 3));
        PyErr_SetString(PyExc_ValueError, msg);
        return -1;
    }
    return 0;
}

/* The dense grid over the box [lo, hi] (metres) when it is small enough, else the hash table; -1 out of memory. */
static int grid_init(Grid *G, const double *lo, const double *hi, Py_ssize_t n_points) {
    double cells = 1.0;
    for (int e = 0; e < 3; e++) {
        G->lo[e] = (int64_t)floor(lo[e] * G->inv_side);
        G->dims[e] = (int64_t)floor(hi[e] * G->inv_side) - G->lo[e] + 1;
        cells *= (double)G->dims[e];
    }
    G->cap = 1024;
    G->kept = PyMem_RawMalloc(G->cap * 3 * sizeof(double));
    G->next = PyMem_RawMalloc(G->cap * sizeof(int64_t));
    if (!G->kept || !G->next) return -1;
    if (n_points > 0 && n_points < INT32_MAX && cells <= DENSE_MAX_CELLS && cells <= (double)DENSE_PER_POINT * n_points) {
        G->dense = PyMem_RawMalloc((size_t)cells * sizeof(int32_t));
        if (!G->dense) return -1;
        memset(G->dense, 0xff, (size_t)cells * sizeof(int32_t));
        return 0;
    }
    G->mask = 2047;
    G->slots = PyMem_RawMalloc((G->mask + 1) * sizeof(Slot));
    if (!G->slots) return -1;
    memset(G->slots, 0xff, (G->mask + 1) * sizeof(Slot));
    return 0;
}

static int run(Grid *G, const double *prior, Py_ssize_t m, const double *pts, Py_ssize_t n, unsigned char *out,
               Py_ssize_t *n_out) {
    int64_t c[3], last = -1;
    for (Py_ssize_t i = 0; i < m; i++) {
        cell_of(G, prior + 3 * i, c);
        if (keep(G, prior + 3 * i, c) < 0) return -1;
    }
    Py_ssize_t kept = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *p = pts + 3 * i;
        out[i] = 0;
        if (last >= 0 && closer(G, p, last)) continue;
        cell_of(G, p, c);
        int64_t j = covering(G, p, c);
        if (j >= 0) {
            last = j;
            continue;
        }
        if (keep(G, p, c) < 0) return -1;
        last = (int64_t)G->n_kept - 1;
        out[i] = 1;
        kept++;
    }
    *n_out = kept;
    return 0;
}

const char spacing_select_doc[] =
    "spacing_select(points, spacing_m, prior, out) -> kept\n\n"
    "The sequential greedy subset with minimum spacing: out[i] = 1 when points[i] is kept (no point kept before it, nor\n"
    "any prior point, closer than spacing_m), else 0. points : (n, 3) float64; prior : (m, 3) float64, points kept\n"
    "before (another batch's); out : (n,) uint8, written. Returns the count kept. ValueError for a coordinate that is\n"
    "not finite or too far for the cells. The GIL is released while it runs.";

static int buffer_of(PyObject *o, Py_buffer *v, int *have, const char *name, int writable) {
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0) return -1;
    *have = 1;
    int ok = writable ? v->itemsize == 1 : (format_is(v->format, 'd', 0) && v->itemsize == 8 && v->len % 24 == 0);
    if (!ok) {
        char desc[256];
        describe_buffer(v, desc, sizeof desc);
        PyErr_Format(PyExc_ValueError, "spacing_select: %s: expected %s, got %s", name,
                     writable ? "a C-contiguous uint8 buffer" : "C-contiguous float64 (k, 3)", desc);
        return -1;
    }
    return 0;
}

PyObject *spacing_select(PyObject *mod, PyObject *args) {
    PyObject *o_pts, *o_prior, *o_out;
    double s;
    if (!PyArg_ParseTuple(args, "OdOO:spacing_select", &o_pts, &s, &o_prior, &o_out)) return NULL;
    if (!(s > 0.0 && isfinite(s))) {
        char msg[128]; /* PyErr_Format has no %g */
        snprintf(msg, sizeof msg, "spacing_select: spacing_m: expected a finite number > 0, got %g", s);
        PyErr_SetString(PyExc_ValueError, msg);
        return NULL;
    }
    Py_buffer v[3];
    int have[3] = {0}, err = 0;
    PyObject *result = NULL;
    Grid G = {0};
    if (buffer_of(o_pts, &v[0], &have[0], "points", 0) < 0 || buffer_of(o_prior, &v[1], &have[1], "prior", 0) < 0 ||
        buffer_of(o_out, &v[2], &have[2], "out", 1) < 0)
        goto done;
    Py_ssize_t n = v[0].len / 24, m = v[1].len / 24, kept = 0;
    if (v[2].len != n) {
        PyErr_Format(PyExc_ValueError, "spacing_select: out: expected %zd bytes (one per point), got %zd", n, v[2].len);
        goto done;
    }
    G.s2 = s * s, G.inv_side = 1.0 / (s * (1.0 + CELL_MARGIN)); /* cells a little wider than s */
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    if (bounds_of(v[0].buf, n, G.inv_side, "points", lo, hi) < 0 || bounds_of(v[1].buf, m, G.inv_side, "prior", lo, hi) < 0)
        goto done;
    if (n == 0) {
        result = PyLong_FromLong(0);
        goto done;
    }
    if (grid_init(&G, lo, hi, n + m) < 0) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    err = run(&G, v[1].buf, m, v[0].buf, n, v[2].buf, &kept);
    Py_END_ALLOW_THREADS
    if (err < 0) PyErr_NoMemory();
    else result = PyLong_FromSsize_t(kept);
done:
    for (int k = 0; k < 3; k++)
        if (have[k]) PyBuffer_Release(&v[k]);
    PyMem_RawFree(G.dense);
    PyMem_RawFree(G.slots);
    PyMem_RawFree(G.kept);
    PyMem_RawFree(G.next);
    return result;
}
