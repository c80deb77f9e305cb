/* The robot's own points in a cloud: containment in and shadow behind its padded link pieces (server/scan/selffilter.py). */
#ifndef CLEARANCE_BODYFILTER_H
#define CLEARANCE_BODYFILTER_H
#include "common.h"

/* Piece kinds of the shape table (column 0). */
#define BF_SPHERE 0
#define BF_CYLINDER 1
#define BF_BOX 2
#define BF_POLYTOPE 3

PyObject *body_filter(PyObject *mod, PyObject *args);
extern const char body_filter_doc[];

#endif
