/*
 * DHChain -- the standard-DH forward kinematics of server/model/kinematics.py, in C.
 * One C unit of clearance.server.native._native. One implementation serves the controller, the simulator,
 * the scene's joint-to-pose mapping and the server's hot path (WirePlan), so a
 * joint request gets bit-identical poses on every path.
 *
 *   DHChain(T_world_base, joint_consts)
 *       T_world_base: 16 floats, row-major. joint_consts: dof rows (revolute 1 / 0,
 *       theta, d, a, cos alpha, sin alpha); A_i = Rz(theta) Tz(d) Tx(a) Rx(alpha),
 *       theta = q + theta (revolute) or d = q + d (prismatic).
 *   DHChain.frames(q) -> bytearray
 *       T_world_<frame i>, i = 0..dof, as (dof + 1) x 16 float64 (row-major).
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
        PyErr_Format(PyExc_ValueError, "DHChain: %s: expected %zd numbers, got %zd", what, n, PyTuple_GET_SIZE(t));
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
    if (dh_floats(o_base, 16, self->T_base, "T_world_base") < 0) return -1;
    PyObject *rows = PySequence_Tuple(o_jc);
    if (!rows) return -1;
    Py_ssize_t dof = PyTuple_GET_SIZE(rows);
    if (dof < 1 || dof > DH_MAX_DOF) {
        PyErr_Format(PyExc_ValueError, "DHChain: joint_consts: expected 1..%d joints, got %zd", DH_MAX_DOF, dof);
        Py_DECREF(rows);
        return -1;
    }
    for (Py_ssize_t j = 0; j < dof; j++)
        if (dh_floats(PyTuple_GET_ITEM(rows, j), 6, self->jc + 6 * j, "joint_consts row") < 0) {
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
    if (dh_floats(o_q, self->dof, q, "q") < 0) return NULL;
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
