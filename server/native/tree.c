/*
 * Tree(points, leaf_size=8) -- the kernel's index over one point cloud.
 *
 *     A bounding-volume tree over an (n, 3) float64 C-contiguous point set in
 *     its local frame. Every node has an axis-aligned box (centre c, half
 *     extents h) and a bounding sphere about the same centre (radius r).
 *     Sliding-midpoint split on the box's longest axis (split_index). Nodes are stored in preorder:
 *     the left child of node i is i + 1, the right child is node.right
 *     (-1 for a leaf). Plain C99 + the CPython C API; arrays come in through
 *     the buffer protocol (no numpy headers needed).
 */
#include "tree.h"
#include "solid.h"

typedef struct {
    double p[3];
    int64_t idx;
} BPt;

static void insertion_sort_axis(BPt *a, Py_ssize_t lo, Py_ssize_t hi, int ax) {
    for (Py_ssize_t i = lo + 1; i <= hi; i++) {
        BPt v = a[i];
        double key = v.p[ax];
        Py_ssize_t j = i - 1;
        while (j >= lo && a[j].p[ax] > key) {
            a[j + 1] = a[j];
            j--;
        }
        a[j + 1] = v;
    }
}

static inline double med3(double x, double y, double z) {
    if (x < y) return (y < z) ? y : ((x < z) ? z : x);
    return (x < z) ? x : ((y < z) ? z : y);
}

/* Reorder a[0..n) so that a[k] has the k-th smallest coordinate on ax,
 * everything before it <= and everything after it >=. */
static void nth_element_axis(BPt *a, Py_ssize_t n, Py_ssize_t k, int ax) {
    Py_ssize_t lo = 0, hi = n - 1;
    while (hi > lo) {
        if (hi - lo < 16) {
            insertion_sort_axis(a, lo, hi, ax);
            return;
        }
        Py_ssize_t mid = lo + (hi - lo) / 2;
        double piv;
        if (hi - lo > 512) { /* Tukey's ninther */
            Py_ssize_t s = (hi - lo) / 8;
            double m1 = med3(a[lo].p[ax], a[lo + s].p[ax], a[lo + 2 * s].p[ax]);
            double m2 = med3(a[mid - s].p[ax], a[mid].p[ax], a[mid + s].p[ax]);
            double m3 = med3(a[hi - 2 * s].p[ax], a[hi - s].p[ax], a[hi].p[ax]);
            piv = med3(m1, m2, m3);
        } else {
            piv = med3(a[lo].p[ax], a[mid].p[ax], a[hi].p[ax]);
        }
        Py_ssize_t i = lo, j = hi;
        while (i <= j) {
            while (a[i].p[ax] < piv) i++;
            while (a[j].p[ax] > piv) j--;
            if (i <= j) {
                BPt t = a[i];
                a[i] = a[j];
                a[j] = t;
                i++;
                j--;
            }
        }
        if (k <= j) hi = j;
        else if (k >= i) lo = i;
        else return;
    }
}

/* Sliding midpoint: split at the box's midpoint on its longest axis (the children's boxes
 * then keep apart what lies apart: a post and a table edge in one node, split at the count's
 * median, give children that each hold a few points of both, boxes as large as the parent's,
 * which prune nothing), but never fewer than a quarter of the points on a side (the split
 * index then slides to that quantile), so the depth stays <= log_{4/3} n. Reorders p[0..count)
 * so that the first `half` points lie on the low side; returns half. */
static Py_ssize_t split_index(BPt *p, Py_ssize_t count, int ax, double mid) {
#ifdef MEDIAN_SPLIT
    (void)mid;
    Py_ssize_t half = count / 2;
    nth_element_axis(p, count, half, ax);
    return half;
#else
    Py_ssize_t i = 0, j = count - 1;
    while (i <= j) {
        if (p[i].p[ax] < mid) {
            i++;
        } else {
            BPt t = p[i];
            p[i] = p[j];
            p[j] = t;
            j--;
        }
    }
    Py_ssize_t q = (count + 3) / 4, half = i;
    if (half < q || half > count - q) {
        half = half < q ? q : count - q;
        nth_element_axis(p, count, half, ax);
    }
    return half;
#endif
}

/* An upper bound on the node count: every child of a split holds >= ceil(c / 4) >=
 * ceil((leaf + 1) / 4) points, so a tree has at most n / that leaves (2 L - 1 nodes). */
static int32_t max_nodes(Py_ssize_t n, int leaf) {
    if (n <= leaf) return 1;
    Py_ssize_t least = (leaf + 1 + 3) / 4, leaves = n / least;
    return (int32_t)(2 * leaves - 1);
}

typedef struct {
    BPt *bp;
    Node *nodes;
    int32_t nn;
    int leaf;
    int32_t maxdepth;
    double maxr;
} Builder;

static int32_t build_node(Builder *B, Py_ssize_t start, Py_ssize_t count, int32_t depth) {
    int32_t id = B->nn++;
    Node *nd = &B->nodes[id];
    BPt *p = B->bp + start;
    double lo[3], hi[3];
    for (int k = 0; k < 3; k++) lo[k] = hi[k] = p[0].p[k];
    for (Py_ssize_t i = 1; i < count; i++) {
        for (int k = 0; k < 3; k++) {
            double v = p[i].p[k];
            if (v < lo[k]) lo[k] = v;
            if (v > hi[k]) hi[k] = v;
        }
    }
    double r2 = 0.0;
    for (int k = 0; k < 3; k++) {
        nd->c[k] = 0.5 * (lo[k] + hi[k]);
        /* half extent covering both ends despite rounding of the centre */
        double h1 = hi[k] - nd->c[k], h2 = nd->c[k] - lo[k];
        nd->h[k] = h1 > h2 ? h1 : h2;
    }
    for (Py_ssize_t i = 0; i < count; i++) {
        double dx = p[i].p[0] - nd->c[0], dy = p[i].p[1] - nd->c[1], dz = p[i].p[2] - nd->c[2];
        double d2 = dx * dx + dy * dy + dz * dz;
        if (d2 > r2) r2 = d2;
    }
    nd->r = sqrt(r2);
    if (nd->r > B->maxr) B->maxr = nd->r;
    nd->start = (int32_t)start;
    nd->count = (int32_t)count;
    nd->depth = depth;
    if (depth + 1 > B->maxdepth) B->maxdepth = depth + 1;
    if (count <= B->leaf) {
        nd->right = -1;
        return id;
    }
    int ax = 0;
    double e0 = hi[0] - lo[0], e1 = hi[1] - lo[1], e2 = hi[2] - lo[2];
    if (e1 > e0 && e1 >= e2) ax = 1;
    else if (e2 > e0 && e2 > e1) ax = 2;
    Py_ssize_t half = split_index(p, count, ax, nd->c[ax]);
    build_node(B, start, half, depth + 1);
    int32_t right = build_node(B, start + half, count - half, depth + 1);
    B->nodes[id].right = right;
    return id;
}

static void Tree_dealloc(TreeObject *self) {
    PyMem_RawFree(self->nodes);
    PyMem_RawFree(self->pts);
    PyMem_RawFree(self->soa);
    PyMem_RawFree(self->perm);
    PyMem_RawFree(self->iperm);
    PyMem_RawFree(self->parts);
    PyMem_RawFree(self->planes);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Tree_init(TreeObject *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"points", "leaf_size", NULL};
    PyObject *obj;
    int leaf = 8;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O|i:Tree", kwlist, &obj, &leaf)) return -1;
    if (self->nodes || self->building) {
        PyErr_SetString(PyExc_TypeError, "Tree: already initialised");
        return -1;
    }
    if (leaf < 1 || leaf > 4096) {
        PyErr_Format(PyExc_ValueError, "Tree: leaf_size: expected 1..4096, got %d", leaf);
        return -1;
    }
    Py_buffer v;
    if (PyObject_GetBuffer(obj, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError,
                     "Tree: points: expected a C-contiguous float64 buffer of shape (n, 3), got %.100s",
                     Py_TYPE(obj)->tp_name);
        return -1;
    }
    char desc[256];
    describe_buffer(&v, desc, sizeof desc);
    if (!format_is(v.format, 'd', 0) || v.itemsize != 8) {
        PyErr_Format(PyExc_TypeError, "Tree: points: expected float64 (format 'd'), got %s", desc);
        PyBuffer_Release(&v);
        return -1;
    }
    if (v.ndim != 2 || v.shape[1] != 3) {
        PyErr_Format(PyExc_ValueError, "Tree: points: expected shape (n, 3), got %s", desc);
        PyBuffer_Release(&v);
        return -1;
    }
    Py_ssize_t n = v.shape[0];
    if (n < 1) {
        PyErr_SetString(PyExc_ValueError, "Tree: points: expected at least one point, got an empty (0, 3) array");
        PyBuffer_Release(&v);
        return -1;
    }
    if (n > INT32_MAX / 2) {
        PyErr_Format(PyExc_ValueError, "Tree: points: expected at most %d points, got %zd", INT32_MAX / 2, n);
        PyBuffer_Release(&v);
        return -1;
    }
    const double *src = (const double *)v.buf;
    for (Py_ssize_t i = 0; i < 3 * n; i++) {
        if (!isfinite(src[i])) {
            PyErr_Format(PyExc_ValueError, "Tree: points: expected finite coordinates, got a non-finite value at row %zd",
                         i / 3);
            PyBuffer_Release(&v);
            return -1;
        }
    }
    int32_t nn = max_nodes(n, leaf);
    BPt *bp = PyMem_RawMalloc(sizeof(BPt) * (size_t)n);
    Node *nodes = PyMem_RawMalloc(sizeof(Node) * (size_t)nn);
    double *pts = PyMem_RawMalloc(sizeof(double) * 3 * (size_t)n);
    double *soa = PyMem_RawMalloc(sizeof(double) * 3 * (size_t)n);
    int64_t *perm = PyMem_RawMalloc(sizeof(int64_t) * (size_t)n);
    int32_t *iperm = PyMem_RawMalloc(sizeof(int32_t) * (size_t)n);
    if (!bp || !nodes || !pts || !soa || !perm || !iperm) {
        PyMem_RawFree(bp);
        PyMem_RawFree(nodes);
        PyMem_RawFree(pts);
        PyMem_RawFree(soa);
        PyMem_RawFree(perm);
        PyMem_RawFree(iperm);
        PyBuffer_Release(&v);
        PyErr_NoMemory();
        return -1;
    }
    Builder B;
    double maxabs = 0.0;
    self->building = 1;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        for (int k = 0; k < 3; k++) {
            double x = src[3 * i + k];
            bp[i].p[k] = x;
            if (fabs(x) > maxabs) maxabs = fabs(x);
        }
        bp[i].idx = i;
    }
    B.bp = bp;
    B.nodes = nodes;
    B.nn = 0;
    B.leaf = leaf;
    B.maxdepth = 0;
    B.maxr = 0.0;
    build_node(&B, 0, n, 0);
    for (Py_ssize_t i = 0; i < n; i++) {
        pts[3 * i] = bp[i].p[0];
        pts[3 * i + 1] = bp[i].p[1];
        pts[3 * i + 2] = bp[i].p[2];
        soa[i] = bp[i].p[0];
        soa[n + i] = bp[i].p[1];
        soa[2 * n + i] = bp[i].p[2];
        perm[i] = bp[i].idx;
        iperm[bp[i].idx] = (int32_t)i;
    }
    Py_END_ALLOW_THREADS
    self->building = 0;
    PyMem_RawFree(bp);
    PyBuffer_Release(&v);
    self->n = n;
    self->leaf_size = leaf;
    self->node_count = B.nn;
    if (B.nn < nn) { /* give back what the bound over-allocated */
        Node *shrunk = PyMem_RawRealloc(nodes, sizeof(Node) * (size_t)B.nn);
        if (shrunk) nodes = shrunk;
    }
    self->depth = B.maxdepth;
    self->scale = maxabs + B.maxr;
    self->bound_r = nodes[0].r;
    self->nodes = nodes;
    self->pts = pts;
    self->soa = soa;
    self->perm = perm;
    self->iperm = iperm;
    return 0;
}

static PyObject *Tree_get_size(TreeObject *self, void *c) { return PyLong_FromSsize_t(self->n); }
static PyObject *Tree_get_node_count(TreeObject *self, void *c) { return PyLong_FromLong(self->node_count); }
static PyObject *Tree_get_depth(TreeObject *self, void *c) { return PyLong_FromLong(self->depth); }
static PyObject *Tree_get_leaf_size(TreeObject *self, void *c) { return PyLong_FromLong(self->leaf_size); }
static PyObject *Tree_get_nbytes(TreeObject *self, void *c) {
    size_t b = sizeof(Node) * (size_t)self->node_count + (6 * sizeof(double) + sizeof(int64_t) + sizeof(int32_t)) * (size_t)self->n;
    return PyLong_FromSize_t(b);
}

/* The nodes as Python values, for tests and inspection: a list of
 * (centre (3,), half extents (3,), radius, start, count, right, depth), preorder. */
static PyObject *Tree_get_nodes(TreeObject *self, void *c) {
    if (!self->nodes) return PyList_New(0);
    PyObject *out = PyList_New(self->node_count);
    if (!out) return NULL;
    for (int32_t i = 0; i < self->node_count; i++) {
        const Node *nd = self->nodes + i;
        PyObject *t = Py_BuildValue("((ddd)(ddd)diiii)", nd->c[0], nd->c[1], nd->c[2], nd->h[0], nd->h[1], nd->h[2],
                                    nd->r, (int)nd->start, (int)nd->count, (int)nd->right, (int)nd->depth);
        if (!t) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, t);
    }
    return out;
}

/* Reordered position -> original point index, (n,) as a list. */
static PyObject *Tree_get_order(TreeObject *self, void *c) {
    if (!self->perm) return PyList_New(0);
    PyObject *out = PyList_New(self->n);
    if (!out) return NULL;
    for (Py_ssize_t i = 0; i < self->n; i++) {
        PyObject *v = PyLong_FromLongLong(self->perm[i]);
        if (!v) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, v);
    }
    return out;
}

static PyObject *Tree_get_solid_parts(TreeObject *self, void *c) { return PyLong_FromLong(self->nparts); }

static PyMethodDef Tree_methods[] = {
    {"set_solid", (PyCFunction)Tree_set_solid, METH_VARARGS, Tree_set_solid_doc},
    {NULL},
};

static PyGetSetDef Tree_getset[] = {
    {"solid_parts", (getter)Tree_get_solid_parts, NULL, "convex parts of the closed solid the points sample (0: none)", NULL},
    {"nodes", (getter)Tree_get_nodes, NULL,
     "the nodes, preorder: (centre, half extents, radius, start, count, right (-1: leaf), depth); for inspection", NULL},
    {"order", (getter)Tree_get_order, NULL, "reordered position -> original point index (a node holds order[start:start + count])",
     NULL},
    {"size", (getter)Tree_get_size, NULL, "number of points", NULL},
    {"node_count", (getter)Tree_get_node_count, NULL, "number of tree nodes", NULL},
    {"depth", (getter)Tree_get_depth, NULL, "number of levels (a single leaf: 1)", NULL},
    {"leaf_size", (getter)Tree_get_leaf_size, NULL, "maximum points per leaf", NULL},
    {"nbytes", (getter)Tree_get_nbytes, NULL, "memory held by the tree, bytes", NULL},
    {NULL},
};

static PyObject *Tree_repr(TreeObject *self) {
    return PyUnicode_FromFormat("<clearance.server.native._native.Tree size=%zd nodes=%d depth=%d leaf_size=%d>", self->n,
                                (int)self->node_count, (int)self->depth, self->leaf_size);
}

PyDoc_STRVAR(Tree_doc,
             "Tree(points, leaf_size=8)\n\n"
             "Bounding-volume tree (box + sphere per node, sliding-midpoint split on the\n"
             "longest axis: at the box's midpoint, but never fewer than a quarter of the\n"
             "points on a side) over a C-contiguous float64 (n, 3) point buffer, n >= 1,\n"
             "finite. The points are copied. Attributes: size, node_count, depth,\n"
             "leaf_size, nbytes, nodes, order.");

PyTypeObject TreeType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "clearance.server.native._native.Tree",
    .tp_basicsize = sizeof(TreeObject),
    .tp_itemsize = 0,
    .tp_dealloc = (destructor)Tree_dealloc,
    .tp_repr = (reprfunc)Tree_repr,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = Tree_doc,
    .tp_getset = Tree_getset,
    .tp_methods = Tree_methods,
    .tp_init = (initproc)Tree_init,
    .tp_new = PyType_GenericNew,
};
