"""The safety budget: how fast a pair may close so that a stop, started now, ends before its safety distance.

A command qdot changes a pair's distance at the robot's own rate g.qdot (m/s,
negative when closing; g the pair's distance gradient, controller.robot), and
the pair's other side may close on its own at up to v_obs (the pair's
``obstacle_speed_m_s``: a moving obstacle's bound, 0 for static clouds). If the
command is the last one (a protective stop follows), it stays in force for the
latency tau, then the robot brakes along its path (controller.stopping: every
joint slowed by one factor, T = max_j |qdot_j| / a_j, the TCP within its own
deceleration bound); the obstacle keeps coming all along. The distance shrinks by

    c(qdot) = -g.qdot (tau + T / 2) + v_obs (tau + T)

until the robot is at rest, and the budget is c <= max(d - d_s, 0): a stop ends
at or beyond the safety distance d_s (and inside it, a pair may not close
further). With v_obs = 0 and a closing pair this is u (tau + T / 2) <= d - d_s,
u = -g.qdot: u tau + u^2 / (2 a) with a = u / T, the pair's own deceleration
along the path. With v_obs > 0 it can ask the robot to recede: at rest (T = 0)
a pair within v_obs tau of its safety distance is already over budget; the robot
cannot stop the obstacle, so near a moving one it must move away.

T depends on the command, but within the law's acceleration limits of the
previous command it lies in [T_lo, T_hi] (controller.stopping.brake_time_bounds_s),
and c is linear in T for a given rate, so the budget holds for every such command if

    g.qdot >= r = max over T in {T_lo, T_hi} of (v_obs (tau + T) - max(d - d_s, 0)) / (tau + T / 2)

(``required_rate_m_s``): one linear row per pair, used by the full law's scaling
(``budget_scale``), by the safety filter's rows and by the retreat when nothing
meets them (controller.evade). Following the budget down to d_s is braking at
the ramp's rate, so the budget stays feasible within the acceleration limits.

The latency is spent in three parts, and the controller's loop is held to
them (``answer_age_bound_s``):

    tau = answer age + period + actuator lag

the answer age running from the joint state the server's answer was computed
for to the command sent on it (the state's age, the query, the law), the
period until the next command replaces it, and the actuator (valve) lag until
the crane follows. With tau = 0.05 s, a period of 0.01 s and a valve lag of
0.01 s, no command may act on an answer whose poses are older than 0.03 s:
the loop stops instead (controller.late_answer, controller.loop).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def stopping_distance_m(speed_m_s: float, latency_s: float, decel_m_s2: float) -> float:
    """s(u) = u tau + u^2 / (2 a): distance covered from closing speed u until at rest (m)."""
    u = max(0.0, speed_m_s)
    return u * latency_s + u * u / (2.0 * decel_m_s2)


def allowed_closing_speed(d_m: float, d_safe_m: float, latency_s: float, decel_m_s2: float) -> float:
    """u_max(d) (m/s): the fastest closing speed from which the stop ends at or before d_safe."""
    gap = d_m - d_safe_m
    if not gap > 0.0:
        return 0.0
    if math.isinf(gap):
        return math.inf
    return decel_m_s2 * (math.sqrt(latency_s * latency_s + 2.0 * gap / decel_m_s2) - latency_s)


def required_rate_m_s(d_m: float, d_safe_m: float, obstacle_speed_m_s: float, latency_s: float, brake_lo_s: float,
                      brake_hi_s: float) -> float:
    """r (m/s): the smallest distance rate g.qdot of the robot's command whose stop ends at or beyond d_safe
    (module docstring) for every stop time in [brake_lo_s, brake_hi_s]; negative: the pair may close at |r|,
    positive: it must recede at r."""
    H = max(d_m - d_safe_m, 0.0)
    if math.isinf(H):
        return -math.inf
    r = -math.inf
    for T in (brake_lo_s, brake_hi_s):
        r = max(r, (obstacle_speed_m_s * (latency_s + T) - H) / max(latency_s + 0.5 * T, 1e-9))
    return r


def budget_scale(qdot: np.ndarray, gradients: Sequence[np.ndarray], required_m_s: Sequence[float]) -> tuple[float, int]:
    """The largest s in [0, 1] such that s qdot meets every pair's row g_i . (s qdot) >= r_i.

    gradients : per pair g_i (dof,); required_m_s : r_i (``required_rate_m_s``). Returns (s, index of the
    pair that set it, or -1); s is NaN when no s does (a pair that must recede, r_i > 0, and qdot does not
    make it recede fast enough: scaling cannot help)."""
    lo, hi, which = 0.0, 1.0, -1
    for i, (g, r) in enumerate(zip(gradients, required_m_s)):
        rate = float(g @ qdot)
        if rate >= r:  # at s = 1
            if r > 0.0:  # must recede: s >= r / rate
                lo = max(lo, r / rate)
            continue
        # rate < r: s rate >= r needs s <= r / rate (r <= 0), impossible for r > 0
        if r > 0.0:
            return math.nan, i
        f = r / rate
        if f < hi:
            hi, which = f, i
    if lo > hi:
        return math.nan, which
    return hi, which


def answer_age_bound_s(latency_s: float, period_s: float, actuator_lag_s: float) -> float:
    """The oldest answer (joint state to command, s) the budget's latency covers: tau - period - lag.

    Raises ValueError when nothing is left (the budget could not cover any answer)."""
    left = latency_s - period_s - actuator_lag_s
    if not left > 0.0:
        raise ValueError(f"budget latency {latency_s} s leaves no time for an answer after the period "
                         f"{period_s} s and the actuator lag {actuator_lag_s} s")
    return left
