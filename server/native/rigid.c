/* Proper rigid transforms: the engine's batched boundary check of query poses, and the hot path's. */
#include "rigid.h"

/* One row-major 4x4: finite, last row [0, 0, 0, 1] (within 1e-12), |R^T R - I| <= tol
 * entrywise, det R > 0, |t| <= max_t entrywise. */
int rigid_ok(const double *M, double tol, double max_t) {
    int ok = 1;
    for (int e = 0; e < 16; e++) ok &= isfinite(M[e]) != 0;
    ok &= fabs(M[12]) <= 1e-12 && fabs(M[13]) <= 1e-12 && fabs(M[14]) <= 1e-12 && fabs(M[15] - 1.0) <= 1e-12;
    ok &= fabs(M[3]) <= max_t && fabs(M[7]) <= max_t && fabs(M[11]) <= max_t;
    for (int i = 0; ok && i < 3; i++)
        for (int j = 0; j < 3; j++) {
            /* (R^T R)_ij = sum_r R_ri R_rj */
            double d = M[i] * M[j] + M[4 + i] * M[4 + j] + M[8 + i] * M[8 + j] - (i == j ? 1.0 : 0.0);
            ok &= fabs(d) <= tol;
        }
    if (ok) {
        double det = M[0] * (M[5] * M[10] - M[6] * M[9]) - M[1] * (M[4] * M[10] - M[6] * M[8]) +
                     M[2] * (M[4] * M[9] - M[5] * M[8]);
        ok &= det > 0.0;
    }
    return ok;
}

const char check_rigid_doc[] = 
             "check_rigid(T, count, tol, max_abs_t) -> int\n\n"
             "Index of the first of T[:count] that is not a proper rigid transform, or -1.\n\n"
             "T : C-contiguous float64 (k, 4, 4), k >= count. A proper rigid transform has\n"
             "finite entries, last row [0, 0, 0, 1] (within 1e-12), |R^T R - I| <= tol entrywise\n"
             "det R > 0 and |t| <= max_abs_t entrywise. The engine's batched boundary check\n"
             "of query poses.";

PyObject *check_rigid(PyObject *mod, PyObject *args) {
    PyObject *oT;
    Py_ssize_t count;
    double tol, max_t;
    if (!PyArg_ParseTuple(args, "Ondd:check_rigid", &oT, &count, &tol, &max_t)) return NULL;
    Py_buffer v;
    if (PyObject_GetBuffer(oT, &v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0) return NULL;
    if (!format_is(v.format, 'd', 'd') || v.ndim != 3 || v.shape[1] != 4 || v.shape[2] != 4 || count < 0 ||
        count > v.shape[0]) {
        PyBuffer_Release(&v);
        PyErr_SetString(PyExc_ValueError, "check_rigid: expected a C-contiguous float64 (k, 4, 4) array and 0 <= count <= k");
        return NULL;
    }
    const double *T = v.buf;
    Py_ssize_t bad = -1;
    for (Py_ssize_t k = 0; k < count && bad < 0; k++)
        if (!rigid_ok(T + 16 * k, tol, max_t)) bad = k;
    PyBuffer_Release(&v);
    return PyLong_FromSsize_t(bad);
}

