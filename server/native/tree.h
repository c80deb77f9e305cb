/* The kernel's index: a bounding-volume tree over one point cloud (see tree.c). */
#ifndef CLEARANCE_TREE_H
#define CLEARANCE_TREE_H
#include "common.h"

typedef struct {
    double c[3];   /* box centre = sphere centre */
    double h[3];   /* box half extents */
    double r;      /* sphere radius about c */
    int32_t start; /* first point (in the reordered array) */
    int32_t count; /* number of points */
    int32_t right; /* right child, -1 for a leaf; left child is self + 1 */
    int32_t depth;
} Node;

typedef struct {
    PyObject_HEAD
    Py_ssize_t n;
    int leaf_size;
    int32_t node_count;
    int32_t depth;     /* levels (a single leaf: 1) */
    double scale;      /* max |coordinate| + max radius, for the rounding slack */
    double bound_r;    /* a sphere about nodes[0].c enclosing the points and the solid (the broad phase's) */
    Node *nodes;
    double *pts;       /* (n, 3) reordered */
    double *soa;       /* (3, n) the same points by coordinate (x block, y block, z block): the leaf kernels' */
    int64_t *perm;     /* reordered position -> original index */
    int32_t *iperm;    /* original index -> reordered position */
    int building;      /* __init__ in progress (the GIL is released while building) */
    /* The closed solid the points sample, or none (nparts 0: an open surface, a scan): convex parts
     * (solid.h records) in the points' frame, set once by Tree.set_solid before any query. */
    int32_t nparts, nplanes;
    double *parts;     /* (nparts, SOLID_PART_STRIDE) */
    double *planes;    /* (nplanes, 4): n (unit, outward), d: inside n . x < d (convex meshes' faces) */
} TreeObject;

extern PyTypeObject TreeType;

#endif
