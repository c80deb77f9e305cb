"""The certified safety filter of ``--law cbf``: the nominal command through a small quadratic program.

Decision variable: the joint velocity qdot (dof,). The program (a control
barrier function filter):

    minimise   w |J_G qdot - pdot_nom|^2 + eps |qdot - qdot_nom|^2
    subject to g_i . qdot >= r_i                       for every monitored pair i
               lb <= qdot <= ub                        joint speed, position and acceleration bounds
               |J_tcp (qdot - qdot_prev)| <= a_tcp dt        (26 rows inside the ball: linalg.ball_rows)

g_i is the pair's distance gradient (d_i' = g_i . qdot - v_obs_i, controller.robot)
and r_i the rate the pair needs (controller.law builds it): the robust barrier
g_i . qdot >= -gamma h_i + v_obs_i (the distance may shrink at most exponentially
towards the safety distance whatever the obstacle does within its speed bound
v_obs_i), and the safety budget's row (controller.budget: a stop started now ends
beyond the safety distance). The TCP task is a soft objective (its residual is the
slack): the TCP gives way, never a constraint. The acceleration rows are never
dropped (a command that reverses a joint in one step is no command the drives can
follow): when the program is infeasible, no command keeps every barrier, and the
filter returns the retreat within the same limits (controller.evade: the command
that maximises the smallest slack g_i . qdot - r_i), flagged ``evading``. Every
solution is checked against the constraints before use.

Solver: qpsolvers with the dense dual active-set solver DAQP (measured on this
machine, 4 variables and 8 constraints: 13 us p50 through qpsolvers; quadprog 25 us,
OSQP 0.7 ms, Clarabel 0.9 ms).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from clearance.controller.linalg import ball_rows

#: Constraint violation tolerated in a solver's answer (m/s, rad/s).
CHECK_TOL = 1e-7


@dataclass
class FilterResult:
    """qdot (dof,): the filtered command (None only when the solver fails). evading: no command met every row,
    qdot is the retreat (controller.evade). active: pair rows within 1e-9 of their bound. residual_m_s:
    |J_G qdot - pdot_nom|. slack_m_s: min_i g_i . qdot - r_i. worst: the pair row of that slack (-1: none).
    solve_s: time in the solver(s)."""

    qdot: np.ndarray | None
    evading: bool
    active: int
    residual_m_s: float
    solve_s: float
    slack_m_s: float = 0.0
    worst: int = -1


class SafetyFilter:
    """The QP above; ``solver`` is any qpsolvers backend (default daqp)."""

    def __init__(self, solver: str = "daqp") -> None:
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"QP solver {solver!r} is not installed; available: {qpsolvers.available_solvers}")
        self.solver = solver
        from clearance.controller.qp import solve_qp

        self._solve_qp = solve_qp  # DAQP directly (controller.qp), any other backend through qpsolvers

    def solve(self, J_G: np.ndarray, pdot_nom: np.ndarray, qdot_nom: np.ndarray, grads: np.ndarray,
              required: np.ndarray, lb: np.ndarray, ub: np.ndarray, *, qdot_prev: np.ndarray | None = None,
              dq_max: np.ndarray | None = None, dp_max: float | None = None, J_tcp: np.ndarray | None = None,
              w_task: float = 1.0, w_reg: float = 1e-3) -> FilterResult:
        """J_G (k, dof), pdot_nom (k,): the task. grads (m, dof), required (m,): the pair rows g_i . qdot >= r_i.
        lb, ub (dof,). qdot_prev, dq_max (dof,): the joint acceleration box; J_tcp (3, dof) (default: J_G's first
        three rows) and dp_max (m/s): the TCP's change of velocity in one period within dp_max."""
        from clearance.controller.evade import retreat

        dof = len(qdot_nom)
        P = 2.0 * (w_task * J_G.T @ J_G + w_reg * np.eye(dof))
        c = -2.0 * (w_task * J_G.T @ pdot_nom + w_reg * qdot_nom)
        G0 = -np.asarray(grads, dtype=float).reshape(-1, dof)
        h0 = -np.asarray(required, dtype=float).reshape(-1)
        t0 = time.perf_counter()
        lo, hi = np.asarray(lb, dtype=float), np.asarray(ub, dtype=float)
        if qdot_prev is not None and dq_max is not None:
            lo, hi = np.maximum(lo, qdot_prev - dq_max), np.minimum(hi, qdot_prev + dq_max)
            lo = np.minimum(lo, hi)  # a joint beyond its position bound: its box is its acceleration reach
        Jt = J_G[:3] if J_tcp is None else J_tcp
        G, h = G0, h0
        if qdot_prev is not None and dp_max is not None:
            Gb, hb = ball_rows(Jt, qdot_prev, dp_max)
            G, h = np.vstack([G0, Gb]), np.r_[h0, hb]
        x = self._solve_qp(P, c, G if len(h) else None, h if len(h) else None, lb=lo, ub=hi, solver=self.solver)
        if x is not None and np.all(np.isfinite(x)):
            viol = max(float(np.max(G @ x - h)) if len(h) else -1.0, float(np.max(lo - x)), float(np.max(x - hi)))
            if viol <= CHECK_TOL:
                active = int(np.sum(np.abs(G0 @ x - h0) < 1e-9)) if len(h0) else 0
                slack = -(G0 @ x - h0)
                return FilterResult(x, False, active, float(np.linalg.norm(J_G @ x - pdot_nom)),
                                    time.perf_counter() - t0, float(slack.min()) if len(slack) else 0.0,
                                    int(np.argmin(slack)) if len(slack) else -1)
        ev = retreat(-G0, -h0, lo, hi, qdot_nom, J_tcp=Jt if dp_max is not None else None, qdot_prev=qdot_prev,
                     dp_max=dp_max, solver=self.solver)
        solve_s = time.perf_counter() - t0
        if ev.qdot is None:
            return FilterResult(None, True, 0, float("nan"), solve_s)
        return FilterResult(ev.qdot, True, 0, float(np.linalg.norm(J_G @ ev.qdot - pdot_nom)), solve_s, ev.slack_m_s,
                            ev.worst)
