/*
 * clearance.server.native._native -- the compiled core, one extension module built from C units of one concept each:
 *
 *   tree.c        Tree: the bounding-volume index over one point cloud
 *   search.c      query_pairs, query_batch: exact closest pairs of posed trees (dual-tree branch and bound)
 *   pool.c        the worker threads that share one query's pairs
 *   rigid.c       check_rigid: the batched rigid-transform check of query poses
 *   kinematics.c  DHChain, KinTree: the forward kinematics every path calls (DH chains, URDF trees)
 *   wire.c        WirePlan: the server's distance hot path, msgpack request to msgpack reply
 *   validity.c    Checker: is every pair beyond its margin, for configurations and certified segments
 *   bodyfilter.c  body_filter: the robot's own points in a cloud (containment in and shadow behind its links)
 *   framecrop.c   crop_mask, depth_world: a sensor frame's points in the world and cropped (depth pixels in one pass)
 *   spacing.c     spacing_select: the minimum-spacing subset of a cloud that covers it (the sequential greedy)
 *   buffers.c     the buffer-protocol checks they share
 *
 * This unit only registers them.
 */
#include "bodyfilter.h"
#include "framecrop.h"
#include "kinematics.h"
#include "rigid.h"
#include "pool.h"
#include "search.h"
#include "validity.h"
#include "spacing.h"
#include "wire.h"

static PyMethodDef methods[] = {
    {"query_pairs", (PyCFunction)query_pairs, METH_VARARGS, query_pairs_doc},
    {"query_batch", (PyCFunction)query_batch, METH_VARARGS, query_batch_doc},
    {"set_threads", (PyCFunction)set_threads, METH_VARARGS, set_threads_doc},
    {"get_threads", (PyCFunction)get_threads, METH_NOARGS, "get_threads() -> int: the kernel's threads (see set_threads)"},
    {"check_rigid", (PyCFunction)check_rigid, METH_VARARGS, check_rigid_doc},
    {"body_filter", (PyCFunction)body_filter, METH_VARARGS, body_filter_doc},
    {"crop_mask", (PyCFunction)crop_mask, METH_VARARGS, crop_mask_doc},
    {"depth_world", (PyCFunction)depth_world, METH_VARARGS, depth_world_doc},
    {"spacing_select", (PyCFunction)spacing_select, METH_VARARGS, spacing_select_doc},
#ifdef CLEARANCE_STATS
    {"_stats", (PyCFunction)search_stats, METH_NOARGS, "debug counters since the last call (reset)"},
#endif
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef mod = {
    PyModuleDef_HEAD_INIT, "_native",
    "The compiled core of clearance: the dual-tree kernel (Tree, query_pairs), the pose check (check_rigid),\n"
    "forward kinematics (DHChain, KinTree) and the server's distance hot path (WirePlan).",
    -1, methods,
};

static int add_type(PyObject *m, const char *name, PyTypeObject *type) {
    if (PyType_Ready(type) < 0) return -1;
    Py_INCREF(type);
    if (PyModule_AddObject(m, name, (PyObject *)type) < 0) {
        Py_DECREF(type);
        return -1;
    }
    return 0;
}

static int add_keys(PyObject *m, const char *name, const char *const *keys) {
    PyObject *t = wire_keys(keys);
    if (!t) return -1;
    if (PyModule_AddObject(m, name, t) < 0) {
        Py_DECREF(t);
        return -1;
    }
    return 0;
}

PyMODINIT_FUNC PyInit__native(void) {
    PyObject *m = PyModule_Create(&mod);
    if (!m) return NULL;
    search_init();
    if (add_type(m, "Tree", &TreeType) < 0 || add_type(m, "DHChain", &DHChainType) < 0 ||
        add_type(m, "KinTree", &KinTreeType) < 0 ||
        add_type(m, "WirePlan", &WirePlanType) < 0 || add_type(m, "Checker", &CheckerType) < 0 || add_keys(m, "WIRE_REQUEST_KEYS", WIRE_REQUEST_KEYS) < 0 ||
        add_keys(m, "WIRE_REPLY_KEYS", WIRE_REPLY_KEYS) < 0 || add_keys(m, "WIRE_PAIR_KEYS", WIRE_PAIR_KEYS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
