/* Shared by every C unit of clearance.server.native._native: headers and the buffer helpers. */
#ifndef CLEARANCE_COMMON_H
#define CLEARANCE_COMMON_H
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* "d", "<d", "=d", "@d" (little-endian hosts) */
int format_is(const char *fmt, char want1, char want2);
/* "shape (m, n), format 'd', itemsize 8" of a buffer, for error messages */
void describe_buffer(Py_buffer *v, char *buf, size_t len);
/* A C-contiguous buffer of int64 (want_int) or float64 elements of shape (m, *tail); -1 with an error set. */
int get_array(PyObject *obj, Py_buffer *v, int *have, const char *name, int want_int, int writable, int ndim,
              const Py_ssize_t *tail, Py_ssize_t m);

#endif
