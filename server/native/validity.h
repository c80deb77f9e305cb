/* Validity at planner rates: is every pair beyond its margin, for configurations and certified segments (see validity.c). */
#ifndef CLEARANCE_VALIDITY_H
#define CLEARANCE_VALIDITY_H
#include "common.h"

extern PyTypeObject CheckerType;

#endif
