"""Teleoperation scenarios: an operator's constant TCP twist past an obstacle, into a corner, alongside a wall,
run in lockstep (controller.experiment.motion_scenarios.run_motion with ``twist_m_s``), and what the report
reads from each run.

``teleop_figures``: the fraction of the commanded motion achieved (the TCP's displacement along a reference
direction over the motion the operator asked for along it: the twist's own direction for a push past an obstacle
or into a corner, the wall's direction for a push at a slant along a wall), the smallest true clearance over each
pair's safety distance, and the time stuck: the total of the spells longer than ``stuck_min_s`` (0.5 s) in which
the TCP moved slower than ``stuck_fraction`` (10 %) of the commanded speed.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from clearance.controller.experiment.motion_scenarios import PERIOD_S, MotionRecord, summary

STUCK_FRACTION = 0.1
STUCK_MIN_S = 0.5


def stuck_s(tcp_m: np.ndarray, commanded_m_s: float, dt_s: float = PERIOD_S, fraction: float = STUCK_FRACTION,
            min_s: float = STUCK_MIN_S) -> float:
    """Seconds the TCP (n, 3) spent in spells longer than ``min_s`` at a speed below ``fraction`` of
    ``commanded_m_s`` (the speed from one sample to the next)."""
    speed = np.linalg.norm(np.diff(np.asarray(tcp_m, dtype=float), axis=0), axis=1) / dt_s
    slow = speed < fraction * commanded_m_s
    total, run = 0, 0
    for s in np.r_[slow, False]:
        if s:
            run += 1
            continue
        if run * dt_s > min_s:
            total += run
        run = 0
    return total * dt_s


def teleop_figures(rec: MotionRecord, start_tcp_m: Sequence[float], twist_m_s: Sequence[float],
                   along: Sequence[float] | None, pair_names: Sequence[str], margins_m: Mapping[str, float],
                   duration_s: float, reachable_m: float = math.inf) -> dict:
    """The run's figures. start_tcp_m (3,): the TCP at t = 0; twist_m_s (3,): the command; along (3,): the unit
    direction the achieved motion is measured along (None: the twist's). achieved: the displacement along it over
    the twist's component along it times duration_s, or reachable_m where less (into a corner: as far as the
    straight line keeps every safety distance, straight_line_reach_m). Adds summary()'s worst_over_margin,
    min_clearance_m, stops."""
    v = np.asarray(twist_m_s, dtype=float)
    u = v / np.linalg.norm(v) if along is None else np.asarray(along, dtype=float) / np.linalg.norm(along)
    asked_m = min(float(v @ u) * duration_s, reachable_m)
    tcp = np.asarray(rec.tcp, dtype=float)
    moved_m = float((tcp[-1] - np.asarray(start_tcp_m, dtype=float)) @ u)
    s = summary(rec, pair_names, margins_m)
    return {"achieved": moved_m / asked_m if asked_m > 0 else math.nan, "moved_m": moved_m, "asked_m": asked_m,
            "stuck_s": stuck_s(tcp, float(np.linalg.norm(v))), "worst_over_margin": s["worst_over_margin"],
            "worst_pair": s["worst_pair"], "min_clearance_m": s["min_clearance_m"], "stops": s["stops"],
            "evading_steps": s["evading_steps"]}


def straight_line_reach_m(kin: Any, start_tcp_m: Sequence[float], direction: Sequence[float], length_m: float,
                          q0: np.ndarray, clearances_over_margin: Callable[[np.ndarray], float],
                          step_m: float = 0.01) -> float:
    """How far (m) the TCP can go from start_tcp_m (3,) along ``direction`` (3,), world frame, in a straight
    line before the smallest true clearance over its pair's safety distance (``clearances_over_margin(q)``)
    falls below 1: the joints by IK from q0 (dof,) step by step (controller.law.solve_tcp_ik, each from the
    last), up to length_m."""
    from clearance.controller.law import solve_tcp_ik

    u = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    q, s = np.asarray(q0, dtype=float), 0.0
    while s + step_m <= length_m:
        q = solve_tcp_ik(kin, np.asarray(start_tcp_m, dtype=float) + (s + step_m) * u, q)
        if not clearances_over_margin(q) >= 1.0:
            return s
        s += step_m
    return s
