"""Null-space terms that cannot close a near pair: z projected onto the cone of motions under which none closes.

The law's secondary terms act in the null space of the TCP task (z = N z, J z = 0):
the posture / centring term, the push from the joint limits, the body term. They
move the links while the TCP is held, and with them every pair's points: a
centring motion can turn an end-effector link, or swing the jib, into an obstacle
the TCP never comes near. The term that goes out is therefore the motion of the
null space closest to the wanted one under which no pair inside its influence
distance closes (g_i the pair's distance gradient, controller.robot):

    z* = argmin |z - z_want|^2   over z = V y (V an orthonormal basis of the null space)
         subject to g_i . z >= 0 for every near pair i

a projection onto a polyhedral cone, solved through its dual as a non-negative
least-squares problem (scipy.optimize.nnls): with A = G V and y0 = V^T z_want,
lambda = argmin_{lambda >= 0} |A^T lambda + y0|, y = y0 + A^T lambda satisfies
A y >= 0 and is the projection (the NNLS optimality conditions are the
projection's KKT conditions). Any number of pairs; zero when no null-space motion
opens them all.
"""
from __future__ import annotations

import numpy as np

#: A rate g . z above -this counts as not closing (m/s): the solution's rounding.
TOL_M_S = 1e-12


def keep_pairs_open(z_want: np.ndarray, basis: np.ndarray, grads: np.ndarray) -> np.ndarray:
    """z* (dof,): the null-space motion closest to ``z_want`` (dof,) with grads @ z* >= 0.

    basis : (dof, k) orthonormal columns spanning the task's null space (k may be 0).
    grads : (m, dof) the near pairs' distance gradients (m may be 0)."""
    z_want = np.asarray(z_want, dtype=float)
    G = np.asarray(grads, dtype=float).reshape(-1, len(z_want))
    if basis.shape[1] == 0:
        return np.zeros_like(z_want)
    y0 = basis.T @ z_want
    if not len(G):
        return basis @ y0
    A = G @ basis
    if np.all(A @ y0 >= -TOL_M_S):
        return basis @ y0
    from scipy.optimize import nnls  # [control]: a controller host's extra, not the base install's

    lam, _ = nnls(A.T, -y0)
    y = y0 + A.T @ lam
    # NNLS stops at its own tolerance: a row it left closing by more than rounding gets no motion at all
    rates = A @ y
    if np.any(rates < -TOL_M_S):
        return np.zeros_like(z_want)
    return basis @ y


def rates_within_cone(A: np.ndarray, r: np.ndarray, basis: np.ndarray, grads: np.ndarray, lambda2: float,
                      solver: str = "daqp") -> np.ndarray:
    """z* (dof,): the body term as a least-squares solution inside the cone, min |A z - r|^2 + lambda2 |z|^2
    over z = basis y with grads @ z >= 0 (a small QP in y, qpsolvers + DAQP).

    A : (p, dof) the body pairs' rows g_i^T N; r : (p,) their wanted rates; basis, grads as keep_pairs_open;
    lambda2 : the damping (the unconstrained term's Chiaverini lambda^2). Projecting the unconstrained solution
    instead would throw away more of what the rows ask for: a term that cannot push one pair without closing
    another pushes as much as it can otherwise. Falls back to that projection if the solver fails."""
    from clearance.controller import qp  # DAQP directly, any other backend through qpsolvers

    B = basis
    M = np.asarray(A, dtype=float) @ B
    k = B.shape[1]
    P = 2.0 * (M.T @ M + (lambda2 + 1e-9) * np.eye(k))
    c = -2.0 * M.T @ np.asarray(r, dtype=float)
    G = -np.asarray(grads, dtype=float).reshape(-1, B.shape[0]) @ B
    y = qp.solve_qp(P, c, G, np.zeros(len(G)), solver=solver)
    if y is None or not np.all(np.isfinite(y)):
        return keep_pairs_open(B @ np.linalg.lstsq(M, r, rcond=None)[0], B, grads)
    z = B @ np.asarray(y, dtype=float)
    return z if np.all(np.asarray(grads).reshape(-1, B.shape[0]) @ z >= -1e-9) else keep_pairs_open(z, B, grads)
