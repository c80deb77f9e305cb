"""The safety budget: how fast a pair may close at distance d so the crane can still stop before its safety distance.

A pair closing at speed u (m/s, u = -d') keeps closing for the latency tau
before a new command acts (the state's age, the query, the period, the valve
lag), then brakes at most at the deceleration a. Its stopping distance is

    s(u) = u tau + u^2 / (2 a)

and the speed allowed at distance d, with safety distance d_s, is the one with
s(u) = d - d_s:

    u_max(d) = a (sqrt(tau^2 + 2 (d - d_s) / a) - tau)      for d > d_s, else 0.

Following u_max(d) down to d_s needs a deceleration of at most a (it is the
braking curve, shifted by the latency), so a command that never closes a pair
faster than u_max(d_i) can always be stopped before d_s by a crane that brakes at
a. The law enforces it on its final command (``budget_scale``): every closing
pair over its budget slows the whole command by one factor (the direction is
kept; a pair that is receding is never a reason to slow down).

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


def budget_scale(qdot: np.ndarray, gradients: Sequence[np.ndarray], distances_m: Sequence[float],
                 safe_m: Sequence[float], latency_s: float, decel_m_s2: float) -> tuple[float, int]:
    """The largest s in [0, 1] such that s qdot closes no pair faster than its u_max.

    gradients : per pair g_i (dof,), d_i' = g_i . qdot. Returns (s, index of the
    pair that set it, or -1).
    """
    s, which = 1.0, -1
    for i, (g, d, ds) in enumerate(zip(gradients, distances_m, safe_m)):
        closing = -float(g @ qdot)
        if closing <= 0.0:
            continue
        u = allowed_closing_speed(d, ds, latency_s, decel_m_s2)
        if closing > u:
            f = u / closing
            if f < s:
                s, which = f, i
    return s, which


def answer_age_bound_s(latency_s: float, period_s: float, actuator_lag_s: float) -> float:
    """The oldest answer (joint state to command, s) the budget's latency covers: tau - period - lag.

    Raises ValueError when nothing is left (the budget could not cover any answer)."""
    left = latency_s - period_s - actuator_lag_s
    if not left > 0.0:
        raise ValueError(f"budget latency {latency_s} s leaves no time for an answer after the period "
                         f"{period_s} s and the actuator lag {actuator_lag_s} s")
    return left
