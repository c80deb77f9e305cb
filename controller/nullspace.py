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
from scipy.optimize import nnls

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
    lam, _ = nnls(A.T, -y0)
    y = y0 + A.T @ lam
    # NNLS stops at its own tolerance: a row it left closing by more than rounding gets no motion at all
    rates = A @ y
    if np.any(rates < -TOL_M_S):
        return np.zeros_like(z_want)
    return basis @ y
