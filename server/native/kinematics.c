/*
 * Forward kinematics in C, one C unit of clearance.server.native._native: two robot forms, each with one
 * implementation that serves every path -- the controller, the simulator, the scene's joint-to-pose mapping,
 * the server's Python path and its hot path (WirePlan) -- so a joint request gets bit-identical poses on
 * every path.
 *
 * DHChain -- the standard-DH chain of server/model/kinematics.py (the crane).
 *
 *   DHChain(T_world_base, joint_consts)
 *       T_world_base: 16 floats, row-major. joint_consts: dof rows (revolute 1 / 0,
 *       theta, d, a, cos alpha, sin alpha); A_i = Rz(theta) Tz(d) Tx(a) Rx(alpha),
 *       theta = q + theta (revolute) or d = q + d (prismatic).
 *   DHChain.frames(q) -> bytearray
 *       T_world_<frame i>, i = 0..dof, as (dof + 1) x 16 float64 (row-major).
 *
 * KinTree -- a tree of fixed transforms and joint axes (URDF robots, server/model/tree_kinematics.py; the
 * arrays and the recursion are in kinematics.h):
 *
 *   KinTree(parent, T_parent_origin, joint_type, axis, q_index, multiplier, offset, lower, upper)
 *       flat sequences: n parents (-1 for link 0, else an earlier link), n x 16 origins (row-major), n type
 *       codes, n x 3 unit axes, n q indices (-1: no value), n multipliers and offsets, dof lower and upper
 *       limits (dof = len(lower)).
 *   KinTree.frames(q) -> bytearray          T_world_<link i>, n x 16 float64, for dof joint values
 *   KinTree.frames_batch(Q) -> bytearray    the same for B configurations: Q a C-contiguous float64
 *                                           buffer (B, dof); B x n x 16 float64 (GIL released)
 */
#include "kinematics.h"

/* F: (dof + 1) x 16 doubles; frame 0 is T_base, frame i = frame i-1 @ A_i */
void dh_frames(const double *T_base, const double *jc, Py_ssize_t dof, const double *q, double *F) {
    memcpy(F, T_base, 16 * sizeof(double));
    for (Py_ssize_t j = 0; j < dof; j++) {
        const double *c = jc + 6 * j;
        double th = c[1], d = c[2], a = c[3], ca = c[4], sa = c[5];
        if (c[0] != 0.0)
            th = th + q[j];
        else
            d = d + q[j];
        double ct = cos(th), st = sin(th);
        const double A[16] = {ct, -st * ca, st * sa, a * ct, st, ct * ca, -ct * sa, a * st, 0.0, sa, ca, d, 0, 0, 0, 1};
        const double *P = F + 16 * j;
        double *N = F + 16 * (j + 1);
        for (int r = 0; r < 4; r++)
            for (int k = 0; k < 4; k++)
                N[4 * r + k] = P[4 * r] * A[k] + P[4 * r + 1] * A[4 + k] + P[4 * r + 2] * A[8 + k] + P[4 * r + 3] * A[12 + k];
    }
}

/* n floats of a sequence into out; -1 with an error set */
static int dh_floats(PyObject *o, Py_ssize_t n, double *out, const char *what) {
    PyObject *t = PySequence_Tuple(o);
    if (!t) return -1;
    if (PyTuple_GET_SIZE(t) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd numbers, got %zd", what, n, PyTuple_GET_SIZE(t));
        Py_DECREF(t);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(t, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(t);
            return -1;
        }
    }
    Py_DECREF(t);
    return 0;
}

typedef struct {
    PyObject_HEAD
    Py_ssize_t dof; /* 0: not initialised */
    double T_base[16];
    double jc[6 * DH_MAX_DOF];
} DHChainObject;

static int DHChain_init(DHChainObject *self, PyObject *args, PyObject *kw) {
    PyObject *o_base, *o_jc;
    if (kw && PyDict_GET_SIZE(kw)) {
        PyErr_SetString(PyExc_TypeError, "DHChain: expected positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OO:DHChain", &o_base, &o_jc)) return -1;
    self->dof = 0;
    if (dh_floats(o_base, 16, self->T_base, "DHChain: T_world_base") < 0) return -1;
    PyObject *rows = PySequence_Tuple(o_jc);
    if (!rows) return -1;
    Py_ssize_t dof = PyTuple_GET_SIZE(rows);
    if (dof < 1 || dof > DH_MAX_DOF) {
        PyErr_Format(PyExc_ValueError, "DHChain: joint_consts: expected 1..%d joints, got %zd", DH_MAX_DOF, dof);
        Py_DECREF(rows);
        return -1;
    }
    for (Py_ssize_t j = 0; j < dof; j++)
        if (dh_floats(PyTuple_GET_ITEM(rows, j), 6, self->jc + 6 * j, "DHChain: joint_consts row") < 0) {
            Py_DECREF(rows);
            return -1;
        }
    Py_DECREF(rows);
    self->dof = dof;
    return 0;
}

PyDoc_STRVAR(DHChain_frames_doc,
             "frames(q) -> bytearray\n\n"
             "T_world_<frame i> for i = 0..dof: (dof + 1) x 16 float64, row-major. q: dof joint\n"
             "values (rad / m); their finiteness is the caller's check.");

static PyObject *DHChain_frames(DHChainObject *self, PyObject *o_q) {
    if (self->dof == 0) {
        PyErr_SetString(PyExc_RuntimeError, "DHChain.frames: not initialised");
        return NULL;
    }
    double q[DH_MAX_DOF];
    if (dh_floats(o_q, self->dof, q, "DHChain.frames: q") < 0) return NULL;
    PyObject *out = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)(16 * (self->dof + 1) * sizeof(double)));
    if (!out) return NULL;
    dh_frames(self->T_base, self->jc, self->dof, q, (double *)PyByteArray_AS_STRING(out));
    return out;
}

static PyObject *DHChain_get_dof(DHChainObject *self, void *c) { return PyLong_FromSsize_t(self->dof); }

static PyGetSetDef DHChain_getset[] = {
    {"dof", (getter)DHChain_get_dof, NULL, "number of joints", NULL},
    {NULL},
};

static PyMethodDef DHChain_methods[] = {
    {"frames", (PyCFunction)DHChain_frames, METH_O, DHChain_frames_doc},
    {NULL, NULL, 0, NULL},
};

PyTypeObject DHChainType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "clearance.server.native._native.DHChain",
    .tp_basicsize = sizeof(DHChainObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "DHChain(T_world_base, joint_consts): a standard-DH serial chain (see frames).",
    .tp_methods = DHChain_methods,
    .tp_getset = DHChain_getset,
    .tp_init = (initproc)DHChain_init,
    .tp_new = PyType_GenericNew,
};


/* ------------------------------------------------------------------ KinTree */
void tree_frames(const KTree *t, const double *q, double *F) {
    for (Py_ssize_t i = 0; i < t->n; i++) {
        const double *O = t->T + 16 * i;
        double L[12]; /* T_parent_origin @ M(v), rows 0..2 */
        Py_ssize_t k = t->qidx[i];
        double v = k >= 0 ? t->mult[i] * q[k] + t->off[i] : 0.0;
        if (t->type[i] == KT_REVOLUTE) {
            const double *a = t->axis + 3 * i;
            double x = a[0], y = a[1], z = a[2], c = cos(v), s = sin(v), C = 1.0 - c;
            /* Rodrigues: R = c I + s [a]x + (1 - c) a a^T */
            const double R[9] = {c + x * x * C, x * y * C - z * s, x * z * C + y * s,
                                 y * x * C + z * s, c + y * y * C, y * z * C - x * s,
                                 z * x * C - y * s, z * y * C + x * s, c + z * z * C};
            for (int r = 0; r < 3; r++) {
                for (int col = 0; col < 3; col++)
                    L[4 * r + col] = O[4 * r] * R[col] + O[4 * r + 1] * R[3 + col] + O[4 * r + 2] * R[6 + col];
                L[4 * r + 3] = O[4 * r + 3];
            }
        } else if (t->type[i] == KT_PRISMATIC) {
            const double *a = t->axis + 3 * i;
            for (int r = 0; r < 3; r++) {
                for (int col = 0; col < 3; col++) L[4 * r + col] = O[4 * r + col];
                L[4 * r + 3] = O[4 * r] * (a[0] * v) + O[4 * r + 1] * (a[1] * v) + O[4 * r + 2] * (a[2] * v) + O[4 * r + 3];
            }
        } else
            memcpy(L, O, sizeof L);
        double *N = F + 16 * i;
        Py_ssize_t p = t->parent[i];
        if (p < 0)
            memcpy(N, L, sizeof L);
        else {
            const double *P = F + 16 * p;
            for (int r = 0; r < 3; r++)
                for (int col = 0; col < 4; col++)
                    N[4 * r + col] = P[4 * r] * L[col] + P[4 * r + 1] * L[4 + col] + P[4 * r + 2] * L[8 + col] +
                                     (col == 3 ? P[4 * r + 3] : 0.0);
        }
        N[12] = 0.0;
        N[13] = 0.0;
        N[14] = 0.0;
        N[15] = 1.0;
    }
}

int tree_q_within(const KTree *t, const double *q, double tol) {
    for (Py_ssize_t k = 0; k < t->dof; k++)
        if (!(q[k] >= t->lower[k] - tol && q[k] <= t->upper[k] + tol)) return 0;
    return 1;
}

static void kt_free(KTree *t) {
    PyMem_Free(t->parent);
    PyMem_Free(t->T);
    PyMem_Free(t->type);
    PyMem_Free(t->axis);
    PyMem_Free(t->qidx);
    PyMem_Free(t->mult);
    PyMem_Free(t->off);
    PyMem_Free(t->lower);
    PyMem_Free(t->upper);
    memset(t, 0, sizeof *t);
}

/* the length of a sequence (-1 with an error set) */
static Py_ssize_t kt_len(PyObject *o, const char *what) {
    Py_ssize_t n = PySequence_Size(o);
    if (n < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: expected a sequence of numbers, got %.100s", what, Py_TYPE(o)->tp_name);
    }
    return n;
}

/* n integers of a sequence into out (each in [lo, hi)); -1 with an error set */
static int kt_ints(PyObject *o, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi, Py_ssize_t *out, const char *what) {
    PyObject *t = PySequence_Tuple(o);
    if (!t) return -1;
    int rc = -1;
    if (PyTuple_GET_SIZE(t) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd integers, got %zd", what, n, PyTuple_GET_SIZE(t));
        goto out;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyNumber_AsSsize_t(PyTuple_GET_ITEM(t, i), PyExc_OverflowError);
        if (out[i] == -1 && PyErr_Occurred()) goto out;
        if (out[i] < lo || out[i] >= hi) {
            PyErr_Format(PyExc_ValueError, "%s[%zd]: expected an integer in [%zd, %zd), got %zd", what, i, lo,
                         hi, out[i]);
            goto out;
        }
    }
    rc = 0;
out:
    Py_DECREF(t);
    return rc;
}

static int KinTree_init(KinTreeObject *self, PyObject *args, PyObject *kw) {
    PyObject *o[9];
    static const char *what[9] = {"KinTree: parent", "KinTree: T_parent_origin", "KinTree: joint_type", "KinTree: axis",
                                  "KinTree: q_index", "KinTree: multiplier", "KinTree: offset", "KinTree: lower",
                                  "KinTree: upper"};
    if (kw && PyDict_GET_SIZE(kw)) {
        PyErr_SetString(PyExc_TypeError, "KinTree: expected positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOOOOOO:KinTree", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7], &o[8]))
        return -1;
    kt_free(&self->t);
    KTree t = {0};
    Py_ssize_t n = kt_len(o[0], what[0]), dof = kt_len(o[7], what[7]);
    if (n < 0 || dof < 0) return -1;
    if (n < 1) {
        PyErr_SetString(PyExc_ValueError, "KinTree: parent: expected at least one link");
        return -1;
    }
    Py_ssize_t *ity = NULL;
    t.n = n;
    t.dof = dof;
    t.parent = PyMem_Calloc((size_t)n, sizeof(Py_ssize_t));
    t.T = PyMem_Calloc(16 * (size_t)n, sizeof(double));
    t.type = PyMem_Calloc((size_t)n, sizeof(int));
    t.axis = PyMem_Calloc(3 * (size_t)n, sizeof(double));
    t.qidx = PyMem_Calloc((size_t)n, sizeof(Py_ssize_t));
    t.mult = PyMem_Calloc((size_t)n, sizeof(double));
    t.off = PyMem_Calloc((size_t)n, sizeof(double));
    t.lower = PyMem_Calloc((size_t)dof + 1, sizeof(double));
    t.upper = PyMem_Calloc((size_t)dof + 1, sizeof(double));
    ity = PyMem_Calloc((size_t)n, sizeof(Py_ssize_t));
    if (!t.parent || !t.T || !t.type || !t.axis || !t.qidx || !t.mult || !t.off || !t.lower || !t.upper || !ity) {
        PyErr_NoMemory();
        goto fail;
    }
    if (kt_ints(o[0], n, -1, n, t.parent, what[0]) < 0 || dh_floats(o[1], 16 * n, t.T, what[1]) < 0 ||
        kt_ints(o[2], n, KT_FIXED, KT_PRISMATIC + 1, ity, what[2]) < 0 || dh_floats(o[3], 3 * n, t.axis, what[3]) < 0 ||
        kt_ints(o[4], n, -1, dof, t.qidx, what[4]) < 0 || dh_floats(o[5], n, t.mult, what[5]) < 0 ||
        dh_floats(o[6], n, t.off, what[6]) < 0 || dh_floats(o[7], dof, t.lower, what[7]) < 0 ||
        dh_floats(o[8], dof, t.upper, what[8]) < 0)
        goto fail;
    for (Py_ssize_t i = 0; i < n; i++) {
        t.type[i] = (int)ity[i];
        if (i == 0 ? t.parent[0] != -1 : !(t.parent[i] >= 0 && t.parent[i] < i)) {
            PyErr_Format(PyExc_ValueError, "KinTree: parent[%zd]: expected %s, got %zd", i,
                         i == 0 ? "-1 (link 0 is the base)" : "an earlier link (topological order)", t.parent[i]);
            goto fail;
        }
        if ((t.type[i] == KT_FIXED) != (t.qidx[i] < 0)) {
            PyErr_Format(PyExc_ValueError, "KinTree: q_index[%zd]: expected -1 exactly for fixed joints, got %zd", i,
                         t.qidx[i]);
            goto fail;
        }
        for (int e = 0; e < 16; e++)
            if (!isfinite(t.T[16 * i + e]) || (e >= 12 && t.T[16 * i + e] != (e == 15 ? 1.0 : 0.0))) {
                PyErr_Format(PyExc_ValueError, "KinTree: T_parent_origin[%zd]: expected a finite 4x4 transform with "
                             "the last row 0 0 0 1", i);
                goto fail;
            }
        const double *a = t.axis + 3 * i;
        if (!(isfinite(t.mult[i]) && isfinite(t.off[i]) && fabs(a[0] * a[0] + a[1] * a[1] + a[2] * a[2] - 1.0) < 1e-9)) {
            PyErr_Format(PyExc_ValueError, "KinTree: link %zd: expected a unit axis and a finite multiplier and offset",
                         i);
            goto fail;
        }
    }
    for (Py_ssize_t k = 0; k < dof; k++)
        if (isnan(t.lower[k]) || isnan(t.upper[k]) || !(t.lower[k] <= t.upper[k])) {
            PyErr_Format(PyExc_ValueError, "KinTree: joint %zd: expected lower <= upper, got %g, %g", k, t.lower[k],
                         t.upper[k]);
            goto fail;
        }
    PyMem_Free(ity);
    self->t = t;
    return 0;
fail:
    PyMem_Free(ity);
    kt_free(&t);
    return -1;
}

static void KinTree_dealloc(KinTreeObject *self) {
    kt_free(&self->t);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int kt_ready(KinTreeObject *self, const char *where) {
    if (self->t.n == 0) {
        PyErr_Format(PyExc_RuntimeError, "KinTree.%s: not initialised", where);
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(KinTree_frames_doc,
             "frames(q) -> bytearray\n\n"
             "T_world_<link i> for every link: n x 16 float64, row-major. q: dof joint values\n"
             "(rad / m); their finiteness and limits are the caller's check.");

static PyObject *KinTree_frames(KinTreeObject *self, PyObject *o_q) {
    if (!kt_ready(self, "frames")) return NULL;
    double small[64], *q = small;
    if (self->t.dof > 64 && !(q = PyMem_Malloc(sizeof(double) * (size_t)self->t.dof))) return PyErr_NoMemory();
    PyObject *out = NULL;
    if (dh_floats(o_q, self->t.dof, q, "KinTree.frames: q") == 0 &&
        (out = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)(16 * self->t.n * sizeof(double)))))
        tree_frames(&self->t, q, (double *)PyByteArray_AS_STRING(out));
    if (q != small) PyMem_Free(q);
    return out;
}

PyDoc_STRVAR(KinTree_frames_batch_doc,
             "frames_batch(Q) -> bytearray\n\n"
             "frames(q) for each row of Q, a C-contiguous float64 buffer of shape (B, dof):\n"
             "B x n x 16 float64. The GIL is released while it runs.");

static PyObject *KinTree_frames_batch(KinTreeObject *self, PyObject *o_Q) {
    if (!kt_ready(self, "frames_batch")) return NULL;
    Py_buffer v;
    if (PyObject_GetBuffer(o_Q, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    PyObject *out = NULL;
    if (!format_is(v.format, 'd', 0) || v.itemsize != 8 || v.ndim != 2 || v.shape[1] != self->t.dof) {
        char desc[256];
        describe_buffer(&v, desc, sizeof desc);
        PyErr_Format(PyExc_ValueError, "KinTree.frames_batch: Q: expected float64 of shape (B, %zd), got %s",
                     self->t.dof, desc);
        goto done;
    }
    Py_ssize_t B = v.shape[0], n = self->t.n, dof = self->t.dof;
    if (!(out = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)(16 * n * B * sizeof(double))))) goto done;
    double *F = (double *)PyByteArray_AS_STRING(out);
    const double *Q = v.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t b = 0; b < B; b++) tree_frames(&self->t, Q + dof * b, F + 16 * n * b);
    Py_END_ALLOW_THREADS
done:
    PyBuffer_Release(&v);
    return out;
}

static PyObject *KinTree_get_n(KinTreeObject *self, void *c) { return PyLong_FromSsize_t(self->t.n); }
static PyObject *KinTree_get_dof(KinTreeObject *self, void *c) { return PyLong_FromSsize_t(self->t.dof); }

static PyGetSetDef KinTree_getset[] = {
    {"n_links", (getter)KinTree_get_n, NULL, "number of links", NULL},
    {"dof", (getter)KinTree_get_dof, NULL, "number of joint values (the actuated joints)", NULL},
    {NULL},
};

static PyMethodDef KinTree_methods[] = {
    {"frames", (PyCFunction)KinTree_frames, METH_O, KinTree_frames_doc},
    {"frames_batch", (PyCFunction)KinTree_frames_batch, METH_O, KinTree_frames_batch_doc},
    {NULL, NULL, 0, NULL},
};

PyTypeObject KinTreeType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "clearance.server.native._native.KinTree",
    .tp_basicsize = sizeof(KinTreeObject),
    .tp_dealloc = (destructor)KinTree_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "KinTree(parent, T_parent_origin, joint_type, axis, q_index, multiplier, offset, lower, upper):\n"
              "a kinematic tree of fixed transforms and joint axes (see frames).",
    .tp_methods = KinTree_methods,
    .tp_getset = KinTree_getset,
    .tp_init = (initproc)KinTree_init,
    .tp_new = PyType_GenericNew,
};
