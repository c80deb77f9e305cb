/* The rigid-transform check of query poses (one batched pass; the hot path's too). */
#ifndef CLEARANCE_RIGID_H
#define CLEARANCE_RIGID_H
#include "common.h"

/* One row-major 4x4: finite, last row [0, 0, 0, 1] (within 1e-12), |R^T R - I| <= tol
 * entrywise, det R > 0, |t| <= max_t entrywise. */
int rigid_ok(const double *M, double tol, double max_t);
PyObject *check_rigid(PyObject *mod, PyObject *args);
extern const char check_rigid_doc[];

#endif
