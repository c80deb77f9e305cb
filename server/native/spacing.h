/* A minimum-spacing subset of a cloud that covers it: the sequential greedy (server/scan/cloudproc.py). */
#ifndef CLEARANCE_SPACING_H
#define CLEARANCE_SPACING_H
#include "common.h"

PyObject *spacing_select(PyObject *mod, PyObject *args);
extern const char spacing_select_doc[];

#endif
