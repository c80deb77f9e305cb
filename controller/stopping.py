"""Path-preserving braking (ISO 10218 stop category 2): every joint slowed by one factor, as fast as the slowest allows.

A joint velocity command qdot (dof,) brought to rest along its own direction,
qdot(t) = qdot (1 - t / T), takes

    T(qdot) = max( max_j |qdot_j| / a_j ,  |J_tcp qdot| / a_tcp )

seconds: the joint that needs longest at its own braking rate a_j sets the
pace for all of them (the others brake less hard, so the path is kept), and
the TCP's deceleration stays within a_tcp where one is given (the law's own
acceleration limit, grabber sway). T is homogeneous of degree one (T(s qdot) =
s T(qdot)) and, for a command within a_j dt per joint and its TCP velocity within
a_tcp dt of the previous one's, within [T_joints(prev) - dt, T(prev) + dt]
(``brake_time_bounds_s``).

Along that ramp a pair whose distance changes at rate g.qdot (m/s, the
gradient held for the short stop) covers g.qdot T / 2 while braking; the
safety budget (controller.budget) counts exactly that. The loop's protective
stop commands the ramp (``StopRamp``: one command per period, with the stop
flag), and the simulated drives follow the same ramp (controller.sim).
"""
from __future__ import annotations

import numpy as np


def brake_time_s(qdot: np.ndarray, a_brake: np.ndarray, J_tcp: np.ndarray | None = None,
                 a_tcp_m_s2: float | None = None) -> float:
    """T (s): the time the path-preserving ramp takes from ``qdot`` (dof,) to rest.

    a_brake : (dof,) each joint's braking rate (rad/s^2, m/s^2). J_tcp : (3, dof) the
    TCP's Jacobian and a_tcp_m_s2 its deceleration bound (both None: joints only)."""
    qdot = np.asarray(qdot, dtype=float)
    T = float(np.max(np.abs(qdot) / a_brake)) if qdot.size else 0.0
    if J_tcp is not None and a_tcp_m_s2 is not None:
        T = max(T, float(np.linalg.norm(J_tcp @ qdot)) / a_tcp_m_s2)
    return T


def stop_ramp(qdot: np.ndarray, a_brake: np.ndarray, dt_s: float, J_tcp: np.ndarray | None = None,
              a_tcp_m_s2: float | None = None) -> np.ndarray:
    """(dof,) the command dt_s later on the ramp from ``qdot`` to rest: qdot (1 - dt / T), zero once T <= dt.

    Applied once per period to its own output it is the linear ramp qdot0 (1 - t / T0)."""
    qdot = np.asarray(qdot, dtype=float)
    T = brake_time_s(qdot, a_brake, J_tcp, a_tcp_m_s2)
    if not T > dt_s:
        return np.zeros_like(qdot)
    return qdot * (1.0 - dt_s / T)


def brake_time_bounds_s(qdot_prev: np.ndarray, a_brake: np.ndarray, dt_s: float, J_tcp: np.ndarray | None = None,
                        a_tcp_m_s2: float | None = None, tcp_step_m_s2: float | None = None) -> tuple[float, float]:
    """(T_lo, T_hi) s: bounds on T(qdot) for every qdot within a_brake dt per joint of ``qdot_prev`` whose TCP
    velocity is within tcp_step_m_s2 dt (default a_tcp_m_s2) of the previous one's (the law's acceleration
    limits): T_joints(prev) - dt and T(prev) + dt max(1, tcp_step / a_tcp)."""
    t_joints = brake_time_s(qdot_prev, a_brake)
    if J_tcp is None or a_tcp_m_s2 is None:
        return max(0.0, t_joints - dt_s), t_joints + dt_s
    t_all = brake_time_s(qdot_prev, a_brake, J_tcp, a_tcp_m_s2)
    step = a_tcp_m_s2 if tcp_step_m_s2 is None else tcp_step_m_s2
    return max(0.0, t_joints - dt_s), t_all + dt_s * max(1.0, step / a_tcp_m_s2)


def closing_while_stopping_m(rate_m_s: float, obstacle_speed_m_s: float, latency_s: float, brake_s: float) -> float:
    """How much a pair's distance shrinks from a command until the robot is at rest (m; negative: it grows).

    rate_m_s : the robot's own distance rate g.qdot under the command (negative: closing). The
    command stays in force for the latency, then the ramp of ``brake_s``; the obstacle keeps
    closing at its bound all along: -rate (tau + T / 2) + v_obs (tau + T)."""
    return -rate_m_s * (latency_s + 0.5 * brake_s) + obstacle_speed_m_s * (latency_s + brake_s)


class StopRamp:
    """The protective stop as the loop commands it: the ramp from the last command sent, one step per period.

    a_brake : (dof,) the joints' braking rates (the robot's a_max). ``sent(qdot)`` records a normal
    command; ``next(dt)`` gives the stop command of the next period (zeros once at rest)."""

    def __init__(self, a_brake: np.ndarray) -> None:
        self.a_brake = np.asarray(a_brake, dtype=float)
        self._last = np.zeros(len(self.a_brake))

    def sent(self, qdot: np.ndarray) -> None:
        self._last = np.asarray(qdot, dtype=float).copy()

    def next(self, dt_s: float) -> np.ndarray:
        self._last = stop_ramp(self._last, self.a_brake, dt_s)
        return self._last.copy()
