/* Forward kinematics, the one implementation every path calls (see kinematics.c): a standard-DH chain (the
 * crane's, DHChain) and a tree of fixed transforms and joint axes (URDF robots, KinTree). */
#ifndef CLEARANCE_KINEMATICS_H
#define CLEARANCE_KINEMATICS_H
#include "common.h"

#define DH_MAX_DOF 32

/* F: (dof + 1) x 16 doubles, row-major; frame 0 is T_base, frame i = frame i-1 @ A_i. jc: dof rows
 * (revolute 1 / 0, theta, d, a, cos alpha, sin alpha). */
void dh_frames(const double *T_base, const double *jc, Py_ssize_t dof, const double *q, double *F);

extern PyTypeObject DHChainType;

/* Joint type codes of a tree link (server/model/tree_kinematics.py: JOINT_FIXED, JOINT_REVOLUTE, JOINT_PRISMATIC). */
enum { KT_FIXED = 0, KT_REVOLUTE = 1, KT_PRISMATIC = 2 };

/* A kinematic tree as flat arrays, n links in topological order (a parent before its children):
 *   F[0] = T[0]   (the base pose in the world; parent[0] = -1)
 *   F[i] = F[parent[i]] @ T[i] @ M_i(v_i),  v_i = mult[i] * q[qidx[i]] + off[i]  (qidx[i] = -1: v_i = 0)
 *   M_i = Rot(axis[i], v_i) (KT_REVOLUTE), Trans(axis[i] * v_i) (KT_PRISMATIC), I (KT_FIXED)
 * lower / upper: dof position limits (-inf / inf for continuous joints), for the hot path's check. */
typedef struct {
    Py_ssize_t n, dof;
    Py_ssize_t *parent; /* n */
    double *T;          /* n x 16, row-major */
    int *type;          /* n */
    double *axis;       /* n x 3, unit vectors in the link's frame */
    Py_ssize_t *qidx;   /* n */
    double *mult, *off; /* n */
    double *lower, *upper; /* dof */
} KTree;

typedef struct {
    PyObject_HEAD
    KTree t; /* t.n == 0: not initialised */
} KinTreeObject;

/* F: n x 16 doubles, row-major: T_world_<link i> for the joint values q (dof; finiteness is the caller's check). */
void tree_frames(const KTree *t, const double *q, double *F);
/* 1 when every q[k] lies in [lower[k] - tol, upper[k] + tol] (the model's check, same arithmetic). */
int tree_q_within(const KTree *t, const double *q, double tol);

extern PyTypeObject KinTreeType;

#endif
