/* Forward kinematics of a standard-DH chain: the one implementation every path calls (see kinematics.c). */
#ifndef CLEARANCE_KINEMATICS_H
#define CLEARANCE_KINEMATICS_H
#include "common.h"

#define DH_MAX_DOF 32

/* F: (dof + 1) x 16 doubles, row-major; frame 0 is T_base, frame i = frame i-1 @ A_i. jc: dof rows
 * (revolute 1 / 0, theta, d, a, cos alpha, sin alpha). */
void dh_frames(const double *T_base, const double *jc, Py_ssize_t dof, const double *q, double *F);

extern PyTypeObject DHChainType;

#endif
