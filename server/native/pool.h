/* The kernel's worker threads: one query's pairs (or one batch's configurations) shared across cores (see pool.c). */
#ifndef CLEARANCE_POOL_H
#define CLEARANCE_POOL_H
#include "common.h"

typedef void (*PoolTask)(void *ctx, Py_ssize_t i);

/* Run task(ctx, i) for every i in [0, n) on the calling thread and the pool's workers; returns once all
 * are done. Call with the GIL released. Tasks must not touch Python objects. With one thread
 * configured, or while another call is using the pool, it runs them all on the calling thread. */
void pool_run(PoolTask task, void *ctx, Py_ssize_t n);

/* The threads configured (the caller included). */
int pool_threads(void);

PyObject *set_threads(PyObject *mod, PyObject *args);
PyObject *get_threads(PyObject *mod, PyObject *noargs);
extern const char set_threads_doc[];
#endif
