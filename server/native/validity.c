/*
 * Validity at planner rates, one C unit of clearance.server.native._native: "is every pair beyond its margin?"
 * for k configurations, and certified segments, of one robot's fixed pair list.
 *
 *   Checker(trees_a, trees_b, idx_a, idx_b, slots, margins, caps)
 *       m pairs of Trees; pose slots as query_batch's (posed clouds 0..slots-2, the identity last);
 *       margins (m,) metres; caps (m,) the distance up to which a motion check evaluates a pair (its range).
 *   set_dh(T_world_base, joint_consts, sources, yaw_joint, base_yaw_rad) / set_tree(tree, sources)
 *       the robot whose joints pose the slots: a standard-DH chain (sources: its frame 0..dof per posed slot,
 *       -1 the crane's grabber) or a KinTree (sources: its link per posed slot). The same forward kinematics
 *       as every other path (kinematics.c).
 *   set_radii(radii)                  (slots - 1, dof) the sweep radii r_j of each posed slot (motion_bounds.py)
 *   valid_q(Q, out) / valid_poses(stack, out)
 *                                     out[c] = -1 when configuration c keeps every pair beyond its margin,
 *                                     else the index of a pair proven within its margin (not necessarily the
 *                                     first in order: the pair found within last is tried first)
 *   motion(q0, q1, resolution, max_evaluations, first) -> (status, t_unsafe, pair, distance, t_undecided, evals)
 *                                     conservative advancement over q0 + t (q1 - q0) (engine/motion.py)
 *
 * A pair's validity (search.c solve_within) stops at the first point pair found within the margin and proves the
 * rest with node bounds only; points of one cloud inside the other's solid make it within (a penetration). The
 * motion check evaluates each pair only up to the distance that would finish the segment in one step
 * (margin + mu (1 - t), at most the pair's cap): nothing farther is computed. Configurations of a batch are shared by
 * the kernel's threads (pool.c); every thread starts from the checker's hints and keeps its own.
 */
#include "validity.h"

#include <stdlib.h>

#include "kinematics.h"
#include "pool.h"
#include "search.h"
#include "tree.h"

enum { ROBOT_NONE = 0, ROBOT_DH = 1, ROBOT_TREE = 2 };
enum { MOTION_SAFE = 0, MOTION_UNSAFE = 1, MOTION_UNDECIDED = 2, MOTION_LIMIT = 3 };

typedef struct {
    PyObject_HEAD
    Py_ssize_t m, S, dof;    /* pairs; pose slots (posed clouds, then the identity); joints (0: no robot) */
    TreeObject **trees;      /* 2m references */
    int64_t *ia, *ib;        /* (m,) slots */
    double *margin, *cap;    /* (m,) */
    int64_t *hints;          /* (m, 2) warm starts: read at the start of a call, written by its last block */
    volatile int32_t hot;    /* the pair found within its margin last: tried first (any value in 0..m-1 is valid) */
    int robot;
    double T_base[16];
    double *jc;              /* (dof, 6) DH constants */
    int *src;                /* (S - 1,) */
    Py_ssize_t yaw_joint;
    double base_yaw;
    PyObject *ktree;         /* KinTree (ROBOT_TREE) */
    double *radii;           /* (S, dof), the identity slot zeros; NULL until set_radii */
} CheckerObject;

/* ------------------------------------------------------------------ poses */
static Py_ssize_t frames_len(const CheckerObject *C) {
    return C->robot == ROBOT_TREE ? ((KinTreeObject *)C->ktree)->t.n : C->dof + 1;
}

/* Forward kinematics into stack slots 0..S-2 (the identity slot is set once by the caller); F: frames scratch. */
static void robot_stack(const CheckerObject *C, const double *q, double *F, double *stack) {
    if (C->robot == ROBOT_TREE) {
        tree_frames(&((KinTreeObject *)C->ktree)->t, q, F);
        for (Py_ssize_t i = 0; i + 1 < C->S; i++) memcpy(stack + 16 * i, F + 16 * C->src[i], 16 * sizeof(double));
        return;
    }
    dh_frames(C->T_base, C->jc, C->dof, q, F);
    for (Py_ssize_t i = 0; i + 1 < C->S; i++) {
        double *out = stack + 16 * i;
        if (C->src[i] >= 0) {
            memcpy(out, F + 16 * C->src[i], 16 * sizeof(double));
            continue;
        }
        const double *tcp = F + 16 * C->dof; /* the grabber hangs at the TCP, yawing with the slew (kinematics.py) */
        const double yaw = C->base_yaw + q[C->yaw_joint], c = cos(yaw), s = sin(yaw);
        const double G[16] = {c, -s, 0.0, tcp[3], s, c, 0.0, tcp[7], 0.0, 0.0, 1.0, tcp[11], 0, 0, 0, 1};
        memcpy(out, G, sizeof G);
    }
}

static void set_identity(double *T) {
    memset(T, 0, 16 * sizeof(double));
    T[0] = T[5] = T[10] = T[15] = 1.0;
}

/* The pair order of one call: the hot pair first, then the others in their order. */
static void start_order(const CheckerObject *C, int32_t *order) {
    int32_t hot = C->hot;
    if (hot < 0 || hot >= C->m) hot = 0;
    order[0] = hot;
    for (Py_ssize_t p = 0, w = 1; p < C->m; p++)
        if (p != hot) order[w++] = (int32_t)p;
}

/* -1 when every pair of one configuration's stack is beyond its margin, else a pair within; the pair found
 * within moves to the front of this thread's order (neighbouring configurations fail alike). */
static int32_t stack_valid(const CheckerObject *C, const double *stack, int32_t *order, int64_t *hints) {
    for (Py_ssize_t k = 0; k < C->m; k++) {
        const int32_t p = order[k];
        if (solve_within(C->trees[2 * p], C->trees[2 * p + 1], stack + 16 * C->ia[p], stack + 16 * C->ib[p],
                         C->margin[p], hints + 2 * p)) {
            memmove(order + 1, order, sizeof(int32_t) * (size_t)k);
            order[0] = p;
            return p;
        }
    }
    return -1;
}

/* ------------------------------------------------------------------ batches */
typedef struct {
    const CheckerObject *C;
    const double *Q;     /* (k, dof), or NULL: poses */
    const double *poses; /* (k, S, 4, 4) */
    Py_ssize_t k, blocks;
    int64_t *out;
    int failed;          /* out of memory in a block */
} ValidJob;

static void valid_task(void *ctx, Py_ssize_t blk) {
    ValidJob *J = ctx;
    const CheckerObject *C = J->C;
    const Py_ssize_t c0 = J->k * blk / J->blocks, c1 = J->k * (blk + 1) / J->blocks, m = C->m;
    int32_t *order = malloc(sizeof(int32_t) * (size_t)m);
    int64_t *hints = malloc(sizeof(int64_t) * 2 * (size_t)m);
    double *stack = J->Q ? malloc(sizeof(double) * 16 * (size_t)C->S) : NULL;
    double *F = J->Q ? malloc(sizeof(double) * 16 * (size_t)frames_len(C)) : NULL;
    if (!order || !hints || (J->Q && (!stack || !F))) {
        J->failed = 1;
        goto out;
    }
    start_order(C, order);
    memcpy(hints, C->hints, sizeof(int64_t) * 2 * (size_t)m);
    if (stack) set_identity(stack + 16 * (C->S - 1));
    for (Py_ssize_t c = c0; c < c1; c++) {
        const double *T = J->poses ? J->poses + 16 * C->S * c : stack;
        if (J->Q) robot_stack(C, J->Q + C->dof * c, F, stack);
        J->out[c] = stack_valid(C, T, order, hints);
    }
    if (c1 == J->k) memcpy(C->hints, hints, sizeof(int64_t) * 2 * (size_t)m);
out:
    free(order);
    free(hints);
    free(stack);
    free(F);
}

static int run_valid(CheckerObject *self, const double *Q, const double *poses, Py_ssize_t k, int64_t *out) {
    const int threads_n = pool_threads();
    Py_ssize_t blocks = threads_n <= 1 ? 1 : 4 * threads_n;
    if (blocks > k) blocks = k;
    ValidJob J = {self, Q, poses, k, blocks, out, 0};
    Py_BEGIN_ALLOW_THREADS
    if (k > 0) pool_run(valid_task, &J, blocks);
    Py_END_ALLOW_THREADS
    if (J.failed) {
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t c = k - 1; c >= 0; c--)
        if (out[c] >= 0) {
            self->hot = (int32_t)out[c];
            break;
        }
    return 0;
}

/* ------------------------------------------------------------------ motion */
typedef struct {
    int status;
    double t_unsafe, distance, t_undecided;
    Py_ssize_t pair, evals;
} Motion;

/* mu of pair p: metres per unit t that its two clouds can approach each other along dq */
static double pair_mu(const CheckerObject *C, Py_ssize_t p, const double *dq) {
    const double *ra = C->radii + C->dof * C->ia[p], *rb = C->radii + C->dof * C->ib[p];
    double mu = 0.0;
    for (Py_ssize_t j = 0; j < C->dof; j++) mu += fabs(dq[j]) * (ra[j] + rb[j]);
    return mu;
}

/* Conservative advancement of pair p from t = 0 up to *stop (see engine/motion.py); 1 when it was found within
 * its margin (then *stop is that t), 0 when proven, -1 over the evaluation limit. */
static int advance_pair(const CheckerObject *C, Py_ssize_t p, const double *q0, const double *dq, double res,
                        Py_ssize_t max_evals, double *stop, double *scratch, Motion *R) {
    const Py_ssize_t dof = C->dof;
    double *q = scratch, *F = q + dof, *stack = F + 16 * frames_len(C);
    const double mu = pair_mu(C, p, dq), margin = C->margin[p];
    double t = 0.0, row[11];
    int64_t *hint = C->hints + 2 * p;
    while (t <= *stop) {
        if (R->evals >= max_evals) return -1;
        for (Py_ssize_t j = 0; j < dof; j++) q[j] = q0[j] + t * dq[j];
        robot_stack(C, q, F, stack);
        /* only up to the distance that finishes the rest in one step */
        double cutoff = margin + mu * (*stop - t);
        if (cutoff > C->cap[p]) cutoff = C->cap[p];
        if (cutoff < margin) cutoff = margin;
        solve_one(C->trees[2 * p], C->trees[2 * p + 1], stack + 16 * C->ia[p], stack + 16 * C->ib[p], cutoff, hint,
                  row);
        R->evals++;
        const double d = isfinite(row[0]) ? row[0] : row[1], clearance = d - margin;
        if (clearance <= 0.0) {
            if (!(t >= R->t_unsafe)) { /* the earliest; at a tie the pair first in order (NaN: none yet) */
                *stop = t;
                R->t_unsafe = t;
                R->pair = p;
                R->distance = row[0];
            }
            return 1;
        }
        /* (1 - 1e-9): the bound is exact arithmetic, d carries rounding */
        const double step = mu == 0.0 ? INFINITY : clearance / mu * (1.0 - 1e-9);
        if (step == INFINITY || t + step >= 1.0) return 0;
        double s = step;
        if (s < res) { /* too thin to prove: [t, t + res] unproven */
            if (t < R->t_undecided) R->t_undecided = t;
            s = res;
        }
        t += s;
    }
    return 0;
}

static void run_motion(const CheckerObject *C, const double *q0, const double *q1, double res, Py_ssize_t max_evals,
                       int first, int32_t *order, double *scratch, Motion *R) {
    double dq[64];
    for (Py_ssize_t j = 0; j < C->dof; j++) dq[j] = q1[j] - q0[j];
    R->status = MOTION_SAFE;
    R->t_unsafe = R->distance = NAN;
    R->t_undecided = INFINITY;
    R->pair = -1;
    R->evals = 0;
    double stop = 1.0;
    double *stack = scratch + C->dof + 16 * frames_len(C);
    set_identity(stack + 16 * (C->S - 1));
    for (Py_ssize_t k = 0; k < C->m; k++) {
        const int rc = advance_pair(C, order[k], q0, dq, res, max_evals, &stop, scratch, R);
        if (rc < 0) {
            R->status = MOTION_LIMIT;
            return;
        }
        if (rc == 1) {
            R->status = MOTION_UNSAFE;
            if (first) break; /* validity: one violation answers the question */
        }
    }
    if (R->status == MOTION_SAFE && isfinite(R->t_undecided)) R->status = MOTION_UNDECIDED;
}

/* ------------------------------------------------------------------ the Python type */
static void free_fields(CheckerObject *self) {
    if (self->trees)
        for (Py_ssize_t q = 0; q < 2 * self->m; q++) Py_XDECREF(self->trees[q]);
    PyMem_Free(self->trees);
    PyMem_Free(self->ia);
    PyMem_Free(self->ib);
    PyMem_Free(self->margin);
    PyMem_Free(self->cap);
    PyMem_Free(self->hints);
    PyMem_Free(self->jc);
    PyMem_Free(self->src);
    PyMem_Free(self->radii);
    Py_CLEAR(self->ktree);
    self->trees = NULL;
    self->ia = self->ib = self->hints = NULL;
    self->margin = self->cap = self->jc = self->radii = NULL;
    self->src = NULL;
    self->m = 0;
}

static void Checker_dealloc(CheckerObject *self) {
    free_fields(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* A C-contiguous float64 (or int64) buffer of exactly n elements, copied into a new array; NULL with an error set. */
static void *copy_array(PyObject *o, Py_ssize_t n, int want_int, const char *what) {
    Py_buffer v;
    if (PyObject_GetBuffer(o, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    void *out = NULL;
    const int ok = (want_int ? format_is(v.format, 'l', 'q') : format_is(v.format, 'd', 0)) && v.itemsize == 8 &&
                   v.len == 8 * n;
    if (!ok)
        PyErr_Format(PyExc_ValueError, "Checker: %s: expected %zd C-contiguous %s values", what, n,
                     want_int ? "int64" : "float64");
    else if (!(out = PyMem_Malloc((size_t)(8 * n + 8))))
        PyErr_NoMemory();
    else
        memcpy(out, v.buf, (size_t)(8 * n));
    PyBuffer_Release(&v);
    return out;
}

static int Checker_init(CheckerObject *self, PyObject *args, PyObject *kw) {
    PyObject *la, *lb, *oia, *oib, *omargin, *ocap;
    Py_ssize_t S;
    if (kw && PyDict_GET_SIZE(kw)) {
        PyErr_SetString(PyExc_TypeError, "Checker: expected positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOnOO:Checker", &la, &lb, &oia, &oib, &S, &omargin, &ocap)) return -1;
    free_fields(self);
    if (!PyList_Check(la) || !PyList_Check(lb) || PyList_GET_SIZE(la) != PyList_GET_SIZE(lb) || S < 1) {
        PyErr_SetString(PyExc_ValueError, "Checker: expected two lists of as many Trees, and slots >= 1");
        return -1;
    }
    const Py_ssize_t m = PyList_GET_SIZE(la);
    if (!(self->trees = PyMem_Calloc(2 * (size_t)m + 1, sizeof(TreeObject *)))) {
        PyErr_NoMemory();
        return -1;
    }
    self->m = m;
    for (Py_ssize_t p = 0; p < m; p++) {
        PyObject *x = PyList_GET_ITEM(la, p), *y = PyList_GET_ITEM(lb, p);
        if (!PyObject_TypeCheck(x, &TreeType) || !PyObject_TypeCheck(y, &TreeType) || !((TreeObject *)x)->nodes ||
            !((TreeObject *)y)->nodes) {
            PyErr_Format(PyExc_TypeError, "Checker: trees[%zd]: expected initialised Trees", p);
            return -1;
        }
        Py_INCREF(x);
        Py_INCREF(y);
        self->trees[2 * p] = (TreeObject *)x;
        self->trees[2 * p + 1] = (TreeObject *)y;
    }
    if (!(self->ia = copy_array(oia, m, 1, "idx_a")) || !(self->ib = copy_array(oib, m, 1, "idx_b")) ||
        !(self->margin = copy_array(omargin, m, 0, "margins")) || !(self->cap = copy_array(ocap, m, 0, "caps")))
        return -1;
    for (Py_ssize_t p = 0; p < m; p++) {
        if (self->ia[p] < 0 || self->ia[p] >= S || self->ib[p] < 0 || self->ib[p] >= S || !(self->margin[p] >= 0.0) ||
            !(self->cap[p] >= self->margin[p]) || !isfinite(self->cap[p])) {
            PyErr_Format(PyExc_ValueError, "Checker: pair %zd: expected slots in 0..%zd and 0 <= margin <= cap < inf", p,
                         S - 1);
            return -1;
        }
    }
    if (!(self->hints = PyMem_Malloc(sizeof(int64_t) * (2 * (size_t)m + 1)))) {
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t i = 0; i < 2 * m; i++) self->hints[i] = -1;
    self->S = S;
    self->hot = 0;
    return 0;
}

static int robot_free(CheckerObject *self, Py_ssize_t dof) {
    if (self->robot != ROBOT_NONE || self->m == 0) {
        PyErr_SetString(PyExc_RuntimeError, "Checker: expected an initialised checker without a robot");
        return 0;
    }
    if (dof < 1 || dof > 64) {
        PyErr_Format(PyExc_ValueError, "Checker: expected 1..64 joints, got %zd", dof);
        return 0;
    }
    return 1;
}

/* sources: one int per posed slot within [lo, hi]; a new array, NULL with an error set */
static int *read_sources(const CheckerObject *self, PyObject *o, long lo, long hi) {
    PyObject *t = PySequence_Tuple(o);
    if (!t) return NULL;
    int *src = NULL;
    if (PyTuple_GET_SIZE(t) != self->S - 1) {
        PyErr_Format(PyExc_ValueError, "Checker: sources: expected %zd (one per posed slot), got %zd", self->S - 1,
                     PyTuple_GET_SIZE(t));
    } else if ((src = PyMem_Malloc(sizeof(int) * (size_t)self->S))) {
        for (Py_ssize_t i = 0; i < self->S - 1; i++) {
            long v = PyLong_AsLong(PyTuple_GET_ITEM(t, i));
            if ((v == -1 && PyErr_Occurred()) || v < lo || v > hi) {
                if (!PyErr_Occurred()) PyErr_Format(PyExc_ValueError, "Checker: sources[%zd]: expected %ld..%ld", i, lo, hi);
                PyMem_Free(src);
                src = NULL;
                break;
            }
            src[i] = (int)v;
        }
    } else {
        PyErr_NoMemory();
    }
    Py_DECREF(t);
    return src;
}

PyDoc_STRVAR(Checker_set_dh_doc, "set_dh(T_world_base, joint_consts, sources, yaw_joint, base_yaw_rad) -> None\n\n"
             "The crane's standard-DH chain poses the slots: T_world_base 16 floats (row-major), joint_consts\n"
             "(dof, 6) float64 rows (revolute 1/0, theta, d, a, cos alpha, sin alpha), sources the DH frame\n"
             "(0..dof) of each posed slot or -1 for the grabber (at the TCP, yaw = base_yaw_rad + q[yaw_joint]).");

static PyObject *Checker_set_dh(CheckerObject *self, PyObject *args) {
    PyObject *obase, *ojc, *osrc;
    Py_ssize_t yaw_joint;
    double base_yaw;
    if (!PyArg_ParseTuple(args, "OOOnd:set_dh", &obase, &ojc, &osrc, &yaw_joint, &base_yaw)) return NULL;
    Py_ssize_t n = PyObject_Length(ojc);
    if (n < 0) return NULL;
    const Py_ssize_t dof = n;
    if (!robot_free(self, dof)) return NULL;
    if (yaw_joint < 0 || yaw_joint >= dof) return PyErr_Format(PyExc_ValueError, "Checker.set_dh: yaw_joint out of range");
    double *base = copy_array(obase, 16, 0, "T_world_base");
    if (!base) return NULL;
    double *jc = copy_array(ojc, 6 * dof, 0, "joint_consts");
    int *src = jc ? read_sources(self, osrc, -1, (long)dof) : NULL;
    if (!src) {
        PyMem_Free(base);
        PyMem_Free(jc);
        return NULL;
    }
    memcpy(self->T_base, base, sizeof self->T_base);
    PyMem_Free(base);
    self->jc = jc;
    self->src = src;
    self->yaw_joint = yaw_joint;
    self->base_yaw = base_yaw;
    self->dof = dof;
    self->robot = ROBOT_DH;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(Checker_set_tree_doc, "set_tree(tree, sources) -> None\n\n"
             "A URDF robot's KinTree poses the slots: sources the tree link (0..n-1) of each posed slot.");

static PyObject *Checker_set_tree(CheckerObject *self, PyObject *args) {
    PyObject *otree, *osrc;
    if (!PyArg_ParseTuple(args, "O!O:set_tree", &KinTreeType, &otree, &osrc)) return NULL;
    const KTree *t = &((KinTreeObject *)otree)->t;
    if (t->n == 0) return PyErr_Format(PyExc_ValueError, "Checker.set_tree: expected an initialised KinTree");
    if (!robot_free(self, t->dof)) return NULL;
    int *src = read_sources(self, osrc, 0, (long)t->n - 1);
    if (!src) return NULL;
    Py_INCREF(otree);
    self->ktree = otree;
    self->src = src;
    self->dof = t->dof;
    self->robot = ROBOT_TREE;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(Checker_set_radii_doc, "set_radii(radii) -> None\n\n"
             "(slots - 1, dof) float64, >= 0: a joint move dq moves no point of posed slot i farther than\n"
             "sum_j radii[i, j] |dq_j| (server/model/motion_bounds.py). The motion check needs them.");

static PyObject *Checker_set_radii(CheckerObject *self, PyObject *o) {
    if (self->robot == ROBOT_NONE) return PyErr_Format(PyExc_RuntimeError, "Checker.set_radii: set the robot first");
    const Py_ssize_t n = (self->S - 1) * self->dof;
    double *r = copy_array(o, n, 0, "radii");
    if (!r) return NULL;
    double *all = PyMem_Calloc((size_t)(self->S * self->dof), sizeof(double));
    if (!all) {
        PyMem_Free(r);
        return PyErr_NoMemory();
    }
    memcpy(all, r, sizeof(double) * (size_t)n);
    PyMem_Free(r);
    for (Py_ssize_t i = 0; i < n; i++)
        if (!(all[i] >= 0.0) || !isfinite(all[i])) {
            PyMem_Free(all);
            return PyErr_Format(PyExc_ValueError, "Checker.set_radii: expected finite radii >= 0");
        }
    PyMem_Free(self->radii);
    self->radii = all;
    Py_RETURN_NONE;
}

/* The float64 buffer o of shape (k, *tail) (ndim 1 + ntail) and a writable int64 out of k; -1 with an error set. */
static int get_in_out(PyObject *o, Py_buffer *v, PyObject *oo, Py_buffer *w, int ndim, const Py_ssize_t *tail,
                      Py_ssize_t div, const char *what) {
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    int ok = format_is(v->format, 'd', 0) && v->itemsize == 8 && v->ndim == ndim;
    for (int i = 1; ok && i < ndim; i++) ok = v->shape[i] == tail[i - 1];
    ok = ok && v->shape[0] % div == 0;
    if (!ok) {
        PyBuffer_Release(v);
        PyErr_Format(PyExc_ValueError, "Checker.%s: expected a C-contiguous float64 array of the checker's shape", what);
        return -1;
    }
    if (PyObject_GetBuffer(oo, w, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(v);
        return -1;
    }
    if (!format_is(w->format, 'l', 'q') || w->itemsize != 8 || w->ndim != 1 || w->shape[0] != v->shape[0] / div) {
        PyBuffer_Release(v);
        PyBuffer_Release(w);
        PyErr_Format(PyExc_ValueError, "Checker.%s: out: expected a writable int64 array of one entry per configuration",
                     what);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(Checker_valid_q_doc, "valid_q(Q, out) -> None\n\n"
             "Q (k, dof) float64 joint vectors (within the limits: the caller's check); out (k,) int64, written:\n"
             "-1 where every pair is beyond its margin, else a pair within its margin. GIL released.");

static PyObject *Checker_valid_q(CheckerObject *self, PyObject *args) {
    PyObject *oq, *oo;
    if (!PyArg_ParseTuple(args, "OO:valid_q", &oq, &oo)) return NULL;
    if (self->robot == ROBOT_NONE) return PyErr_Format(PyExc_RuntimeError, "Checker.valid_q: no robot set");
    Py_buffer v, w;
    const Py_ssize_t tail[1] = {self->dof};
    if (get_in_out(oq, &v, oo, &w, 2, tail, 1, "valid_q") < 0) return NULL;
    const int rc = run_valid(self, v.buf, NULL, v.shape[0], w.buf);
    PyBuffer_Release(&v);
    PyBuffer_Release(&w);
    if (rc < 0) return NULL;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(Checker_valid_poses_doc, "valid_poses(stack, out) -> None\n\n"
             "stack (k * slots, 4, 4) float64 as query_batch's (rigid: the caller's check); out (k,) int64 as\n"
             "valid_q's. GIL released.");

static PyObject *Checker_valid_poses(CheckerObject *self, PyObject *args) {
    PyObject *os, *oo;
    if (!PyArg_ParseTuple(args, "OO:valid_poses", &os, &oo)) return NULL;
    if (self->m == 0) return PyErr_Format(PyExc_RuntimeError, "Checker.valid_poses: not initialised");
    Py_buffer v, w;
    const Py_ssize_t tail[2] = {4, 4};
    if (get_in_out(os, &v, oo, &w, 3, tail, self->S, "valid_poses") < 0) return NULL;
    const int rc = run_valid(self, NULL, v.buf, v.shape[0] / self->S, w.buf);
    PyBuffer_Release(&v);
    PyBuffer_Release(&w);
    if (rc < 0) return NULL;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(Checker_motion_doc, "motion(q0, q1, resolution, max_evaluations, first) -> tuple\n\n"
             "Certify q0 + t (q1 - q0), t in [0, 1] (engine/motion.py): (status, t_unsafe, pair, distance_m,\n"
             "t_undecided, evaluations), status 0 safe, 1 unsafe, 2 undecided, 3 over max_evaluations; t_unsafe,\n"
             "distance_m NaN and pair -1 unless unsafe; t_undecided inf when every t was proven. first: stop at\n"
             "the first violation found (a planner's yes / no), else the earliest over every pair. GIL released.");

static PyObject *Checker_motion(CheckerObject *self, PyObject *args) {
    PyObject *o0, *o1;
    double res;
    Py_ssize_t max_evals;
    int first;
    if (!PyArg_ParseTuple(args, "OOdnp:motion", &o0, &o1, &res, &max_evals, &first)) return NULL;
    if (self->robot == ROBOT_NONE || !self->radii)
        return PyErr_Format(PyExc_RuntimeError, "Checker.motion: set the robot and its radii first");
    if (!(res > 0.0 && res <= 1.0)) return PyErr_Format(PyExc_ValueError, "Checker.motion: resolution in (0, 1]");
    double *q0 = copy_array(o0, self->dof, 0, "q0"), *q1 = q0 ? copy_array(o1, self->dof, 0, "q1") : NULL;
    const size_t ns = (size_t)(self->dof + 16 * frames_len(self) + 16 * self->S);
    double *scratch = q1 ? malloc(sizeof(double) * ns) : NULL;
    int32_t *order = scratch ? malloc(sizeof(int32_t) * (size_t)self->m) : NULL;
    PyObject *ret = NULL;
    if (q1 && !order) PyErr_NoMemory();
    if (order) {
        Motion R;
        if (first) {
            start_order(self, order); /* a planner's yes / no: the pair found within last goes first */
        } else {
            for (Py_ssize_t p = 0; p < self->m; p++) order[p] = (int32_t)p; /* the answer of engine/motion.py */
        }
        Py_BEGIN_ALLOW_THREADS
        run_motion(self, q0, q1, res, max_evals, first, order, scratch, &R);
        Py_END_ALLOW_THREADS
        if (R.status == MOTION_UNSAFE) self->hot = (int32_t)R.pair;
        ret = Py_BuildValue("(idnddn)", R.status, R.t_unsafe, R.pair, R.distance, R.t_undecided, R.evals);
    }
    PyMem_Free(q0);
    PyMem_Free(q1);
    free(scratch);
    free(order);
    return ret;
}

PyDoc_STRVAR(Checker_stack_doc, "stack(q) -> bytes\n\n"
             "The pose stack of joint vector q: (slots, 4, 4) float64 T_world_<slot>, the identity last (tests).");

static PyObject *Checker_stack(CheckerObject *self, PyObject *o) {
    if (self->robot == ROBOT_NONE) return PyErr_Format(PyExc_RuntimeError, "Checker.stack: no robot set");
    double *q = copy_array(o, self->dof, 0, "q");
    if (!q) return NULL;
    double *F = PyMem_Malloc(sizeof(double) * 16 * (size_t)frames_len(self));
    PyObject *out = F ? PyBytes_FromStringAndSize(NULL, (Py_ssize_t)(16 * sizeof(double) * (size_t)self->S)) : NULL;
    if (out) {
        double *stack = (double *)PyBytes_AS_STRING(out);
        robot_stack(self, q, F, stack);
        set_identity(stack + 16 * (self->S - 1));
    } else if (!F) {
        PyErr_NoMemory();
    }
    PyMem_Free(q);
    PyMem_Free(F);
    return out;
}

static PyObject *Checker_get_m(CheckerObject *self, void *c) { return PyLong_FromSsize_t(self->m); }
static PyObject *Checker_get_dof(CheckerObject *self, void *c) { return PyLong_FromSsize_t(self->dof); }

static PyGetSetDef Checker_getset[] = {
    {"m", (getter)Checker_get_m, NULL, "pairs", NULL},
    {"dof", (getter)Checker_get_dof, NULL, "joints of the robot (0: none set)", NULL},
    {NULL},
};

static PyMethodDef Checker_methods[] = {
    {"set_dh", (PyCFunction)Checker_set_dh, METH_VARARGS, Checker_set_dh_doc},
    {"set_tree", (PyCFunction)Checker_set_tree, METH_VARARGS, Checker_set_tree_doc},
    {"set_radii", (PyCFunction)Checker_set_radii, METH_O, Checker_set_radii_doc},
    {"valid_q", (PyCFunction)Checker_valid_q, METH_VARARGS, Checker_valid_q_doc},
    {"valid_poses", (PyCFunction)Checker_valid_poses, METH_VARARGS, Checker_valid_poses_doc},
    {"motion", (PyCFunction)Checker_motion, METH_VARARGS, Checker_motion_doc},
    {"stack", (PyCFunction)Checker_stack, METH_O, Checker_stack_doc},
    {NULL, NULL, 0, NULL},
};

PyTypeObject CheckerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "clearance.server.native._native.Checker",
    .tp_basicsize = sizeof(CheckerObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Checker(trees_a, trees_b, idx_a, idx_b, slots, margins, caps): validity of a fixed pair list "
              "(see valid_q, valid_poses, motion).",
    .tp_methods = Checker_methods,
    .tp_getset = Checker_getset,
    .tp_init = (initproc)Checker_init,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)Checker_dealloc,
};
