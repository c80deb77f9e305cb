/* Sensor frames into the world, cropped in the same pass: world points in a region, depth pixels placed and cropped. */
#ifndef CLEARANCE_FRAMECROP_H
#define CLEARANCE_FRAMECROP_H
#include "common.h"

/* The region's table (server/scan/cloudproc.py Crop.region): z_min, z_max, box lo x y z, box hi x y z (+-inf: no
 * box), r_min, r_max, half angle about +x (r_max inf and half angle >= pi: no working area). */
#define REGION_LEN 11

PyObject *crop_mask(PyObject *mod, PyObject *args);
extern const char crop_mask_doc[];
PyObject *depth_world(PyObject *mod, PyObject *args);
extern const char depth_world_doc[];

#endif
