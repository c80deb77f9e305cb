"""The certified safety filter of ``--law cbf``: the nominal command through a small quadratic program.

Decision variable: the joint velocity qdot (dof,). The program (a control
barrier function filter):

    minimise   w |J_G qdot - pdot_nom|^2 + eps |qdot - qdot_nom|^2
    subject to g_i . qdot >= -alpha_i                 for every monitored pair i
               lb <= qdot <= ub                        joint speed and position bounds
               (first try) |qdot - qdot_prev| <= a_max dt per joint, |J_G (qdot - qdot_prev)|_k <= a_tcp dt per axis

g_i is the pair's distance gradient (d_i' = g_i . qdot, controller.robot) and
alpha_i = min(gamma (d_i - d_safe_i), u_max(d_i)) for d_i >= d_safe_i, gamma (d_i - d_safe_i)
below it (there the pair must recede): the distance may shrink at most
exponentially towards the safety distance, and never faster than the budget
(controller.budget) allows. The TCP task is a soft objective (its residual is the
slack): the TCP gives way, never a constraint. When the acceleration rows make
the program infeasible (braking harder than the limits) they are dropped, the
TCP's first, then the joints' (the crane brakes as hard as it can); when it
is still infeasible (a pair below its safety distance that cannot recede, a
joint beyond a limit) there is no safe command and the law stops
(``NoSafeCommand``). Every solution is checked against the constraints before use.

Solver: qpsolvers with the dense dual active-set solver DAQP (measured on this
machine, 4 variables and 8 constraints: 13 us p50 through qpsolvers; quadprog 25 us,
OSQP 0.7 ms, Clarabel 0.9 ms).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

#: Constraint violation tolerated in a solver's answer (m/s, rad/s).
CHECK_TOL = 1e-7


@dataclass
class FilterResult:
    """qdot (dof,): the filtered command (None when infeasible). relaxed: 0 all rows held,
    1 the TCP acceleration rows dropped, 2 the joint acceleration bounds too. active: constraints within 1e-9 of their bound. residual_m_s:
    |J_G qdot - pdot_nom|. solve_s: time in the solver(s)."""

    qdot: np.ndarray | None
    relaxed: int
    active: int
    residual_m_s: float
    solve_s: float


class SafetyFilter:
    """The QP above; ``solver`` is any qpsolvers backend (default daqp)."""

    def __init__(self, solver: str = "daqp") -> None:
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"QP solver {solver!r} is not installed; available: {qpsolvers.available_solvers}")
        self.solver = solver
        self._solve_qp = qpsolvers.solve_qp

    def solve(self, J_G: np.ndarray, pdot_nom: np.ndarray, qdot_nom: np.ndarray, grads: np.ndarray,
              alpha: np.ndarray, lb: np.ndarray, ub: np.ndarray, *, qdot_prev: np.ndarray | None = None,
              dq_max: np.ndarray | None = None, dp_max: float | None = None, w_task: float = 1.0,
              w_reg: float = 1e-3) -> FilterResult:
        """grads (m, dof), alpha (m,): the pair rows g_i . qdot >= -alpha_i. lb, ub (dof,).
        qdot_prev, dq_max (dof,), dp_max: the acceleration rows (per joint; per TCP axis)."""
        dof = len(qdot_nom)
        P = 2.0 * (w_task * J_G.T @ J_G + w_reg * np.eye(dof))
        c = -2.0 * (w_task * J_G.T @ pdot_nom + w_reg * qdot_nom)
        G0 = -np.asarray(grads, dtype=float).reshape(-1, dof)
        h0 = np.asarray(alpha, dtype=float).reshape(-1)
        t0 = time.perf_counter()
        tries = []  # strictest first: joint and TCP acceleration rows; then joint rows only; then neither
        if qdot_prev is not None and dq_max is not None:
            lb_a, ub_a = np.maximum(lb, qdot_prev - dq_max), np.minimum(ub, qdot_prev + dq_max)
            if np.all(lb_a <= ub_a):
                if dp_max is not None:
                    off = J_G @ qdot_prev
                    tries.append((np.vstack([G0, J_G, -J_G]), np.r_[h0, dp_max + off, dp_max - off], lb_a, ub_a, 0))
                tries.append((G0, h0, lb_a, ub_a, 1))
        tries.append((G0, h0, lb, ub, 2))
        for G, h, lo, hi, relaxed in tries:
            x = self._solve_qp(P, c, G if len(h) else None, h if len(h) else None, lb=lo, ub=hi, solver=self.solver)
            if x is None or not np.all(np.isfinite(x)):
                continue
            viol = max(float(np.max(G @ x - h)) if len(h) else -1.0, float(np.max(lo - x)), float(np.max(x - hi)))
            if viol > CHECK_TOL:
                continue
            active = int(np.sum(np.abs(G0 @ x - h0) < 1e-9)) if len(h0) else 0
            return FilterResult(x, relaxed, active, float(np.linalg.norm(J_G @ x - pdot_nom)), time.perf_counter() - t0)
        return FilterResult(None, 2, 0, float("nan"), time.perf_counter() - t0)
