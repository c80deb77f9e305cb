"""The retreat when no command keeps every barrier: the command maximising the smallest barrier slack, within limits.

Each monitored pair i asks for a distance rate g_i . qdot >= r_i (its barrier or
budget row: controller.budget, controller.safety_filter). When no command within
the joint speed, position and acceleration bounds meets every row (an obstacle
faster than the robot can recede, a pair inside its safety distance that cannot
recede fast enough), the robot neither freezes nor stops (a stop lets a moving
obstacle come on): it takes

    maximise  t   subject to   g_i . qdot - r_i >= t  for every pair,   lb <= qdot <= ub,
                               |J_tcp (qdot - qdot_prev)| <= dp_max (as rows: linalg.ball_rows),   t <= 0

a linear programme in (qdot, t) (solved as a QP with a small regularisation
towards the nominal command, qpsolvers + DAQP). For the pairs at their safety
distance, g_i . qdot - r_i is their distance rate beyond what they need: the
retreat makes the worst of them recede as fast as the limits allow. A second
stage keeps the pairs that set t* at it and maximises the others' slack the same
way, so a pair nothing can help (a link no joint moves) does not license the
others to close. t = 0 means the rows are all met (a safe command exists).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from clearance.controller.linalg import ball_rows

#: Regularisation of the retreat: towards the nominal command (per (rad/s)^2) and of t (per (m/s)^2).
W_REG = 1e-3
W_T = 1e-4
#: Slack within this of t* marks a pair as binding (m/s).
BINDING_TOL_M_S = 1e-6


@dataclass
class Retreat:
    """qdot (dof,): the retreat command (None: the solver failed). slack_m_s : min_i g_i . qdot - r_i (m/s; < 0: a
    row is not met). worst : the index of the pair with the smallest slack. solve_s : time in the solver."""

    qdot: np.ndarray | None
    slack_m_s: float
    worst: int
    solve_s: float


def retreat(grads: np.ndarray, required_m_s: np.ndarray, lb: np.ndarray, ub: np.ndarray, qdot_nom: np.ndarray, *,
            J_tcp: np.ndarray | None = None, qdot_prev: np.ndarray | None = None, dp_max: float | None = None,
            solver: str = "daqp") -> Retreat:
    """The retreat above. grads (m, dof), required_m_s (m,): the rows g_i . qdot >= r_i. lb, ub (dof,): joint
    bounds (speed, position and the per-joint acceleration box). J_tcp (3, dof), qdot_prev, dp_max (m/s): the
    TCP's change of velocity in one period within dp_max (omitted when None)."""
    from clearance.controller import qp  # DAQP directly, any other backend through qpsolvers

    G = np.asarray(grads, dtype=float).reshape(-1, len(qdot_nom))
    r = np.asarray(required_m_s, dtype=float).reshape(-1)
    t0 = time.perf_counter()
    x = _stage(qp, solver, G, r, lb, ub, qdot_nom, J_tcp, qdot_prev, dp_max, fixed=None)
    if x is None or not len(r):
        return Retreat(x, 0.0, -1, time.perf_counter() - t0)
    slack = G @ x - r
    t_star = float(slack.min())
    binding = slack <= t_star + BINDING_TOL_M_S
    if t_star < 0.0 and not binding.all():
        x2 = _stage(qp, solver, G, r, lb, ub, qdot_nom, J_tcp, qdot_prev, dp_max, fixed=(binding, t_star))
        if x2 is not None:
            x = x2
            slack = G @ x - r
    return Retreat(x, float(slack.min()), int(np.argmin(slack)), time.perf_counter() - t0)


def _stage(qp, solver, G, r, lb, ub, qdot_nom, J_tcp, qdot_prev, dp_max, fixed) -> np.ndarray | None:
    """One LP stage in (qdot, t); ``fixed`` = (mask, t*): those rows held at slack >= t*, the others maximised."""
    dof = len(qdot_nom)
    m = len(r)
    P = np.diag(np.r_[np.full(dof, 2.0 * W_REG), 2.0 * W_T])
    c = np.r_[-2.0 * W_REG * np.asarray(qdot_nom, dtype=float), -1.0]
    # -g_i . qdot + t <= -r_i   (slack >= t); fixed rows: -g_i . qdot <= -(r_i + t*)
    G_rows = np.hstack([-G, np.ones((m, 1))])
    h_rows = -r.copy()
    if fixed is not None:
        mask, t_star = fixed
        G_rows[mask, -1] = 0.0
        h_rows[mask] = -(r[mask] + t_star) + 1e-9
    rows, hs = [G_rows], [h_rows]
    if J_tcp is not None and qdot_prev is not None and dp_max is not None:
        Gb, hb = ball_rows(J_tcp, qdot_prev, dp_max)
        rows.append(np.hstack([Gb, np.zeros((len(hb), 1))]))
        hs.append(hb)
    Gm, hm = np.vstack(rows), np.concatenate(hs)
    t_lo = -1e3  # bounded below: the programme has a finite optimum whatever the rows
    lo, hi = np.r_[lb, t_lo], np.r_[ub, 0.0]
    x = qp.solve_qp(P, c, Gm, hm, lb=lo, ub=hi, solver=solver)
    if x is None or not np.all(np.isfinite(x)):
        return None
    return np.clip(np.asarray(x[:dof], dtype=float), lb, ub)  # the solver's tolerance off the bounds
