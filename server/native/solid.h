/* Closed solids of clouds (a link's primitives and convex meshes, a scene's boxes): how deep points lie inside
 * them (see solid.c). */
#ifndef CLEARANCE_SOLID_H
#define CLEARANCE_SOLID_H
#include "tree.h"

/* One convex part, SOLID_PART_STRIDE doubles:
 *   [0] kind (SOLID_SPHERE, SOLID_BOX, SOLID_CYLINDER, SOLID_CONVEX)
 *   [1..9] R, [10..12] t: the part's frame in the cloud's frame (x_cloud = R y + t; identity for SOLID_CONVEX)
 *   [13..15] sphere (r), box (hx, hy, hz), cylinder along the part's z (r, half height), convex: the half
 *            extents of an axis-aligned box about [16..18] enclosing it (cloud frame)
 *   [16..18] centre, [19] radius: a sphere enclosing the part, cloud frame
 *   [20] first plane, [21] plane count (SOLID_CONVEX: rows of the tree's planes) */
#define SOLID_PART_STRIDE 24
enum { SOLID_SPHERE = 0, SOLID_BOX = 1, SOLID_CYLINDER = 2, SOLID_CONVEX = 3 };

/* The deepest point of TP's points inside TS's solid. M (row-major 3x3), m: TP's frame -> TS's frame.
 * Returns the depth (> 0), or 0 when no point lies strictly inside; *point: the point's reordered
 * index in TP, surface: the nearest point of the solid's surface to it (TS's frame). */
double solid_depth(const TreeObject *TP, const TreeObject *TS, const double *M, const double *m, int32_t *point,
                   double *surface);

PyObject *Tree_set_solid(TreeObject *self, PyObject *args);
extern const char Tree_set_solid_doc[];

#endif
