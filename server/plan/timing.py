"""Time along a certified path: each straight segment timed within the joint limits, stopping at every via point.

The path's segments are certified straight lines in joint space; a trajectory that left them (a spline through
the via points, or a time-optimal parameterisation of one) would leave what was proven. So each segment
q(s) = q_a + s (q_b - q_a), s from 0 to 1, gets a jerk-limited rest-to-rest profile s(t) from ruckig (one
degree of freedom) whose limits are the tightest of the joints': v_s = min_j v_j / |dq_j|, likewise the
acceleration and the jerk. Every joint then stays within its limits and on the segment exactly, and the robot
comes to rest at each via point (where a following controller can hand over).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clearance.proto.errors import InvalidInput


@dataclass(frozen=True)
class Trajectory:
    """t_s : (T,) sample times from 0 to duration_s; q, qd : (T, dof) positions and velocities (rad, rad/s or
    m, m/s). waypoints_t_s : (n,) the time at each via point (the robot is at rest there)."""

    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    waypoints_t_s: np.ndarray
    duration_s: float


def _segment_profile(v_s: float, a_s: float, j_s: float):
    """ruckig's rest-to-rest profile of s from 0 to 1 within the limits: a ruckig.Trajectory of one DOF."""
    try:
        from ruckig import InputParameter, Result, Ruckig
        from ruckig import Trajectory as RTrajectory
    except ImportError:
        raise InvalidInput("planning needs ruckig for the timing: pip install 'clearance[plan]'") from None
    inp = InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [1.0], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_s], [a_s], [j_s]
    traj = RTrajectory(1)
    result = Ruckig(1).calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise InvalidInput(f"timing: ruckig could not time a segment ({result})")
    return traj


def parameterize(waypoints: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, j_max: np.ndarray, *,
                 dt_s: float = 0.01, velocity_scale: float = 1.0, acceleration_scale: float = 1.0) -> Trajectory:
    """The trajectory through ``waypoints`` (n, dof), sampled every ``dt_s`` (and at the end).

    v_max, a_max, j_max : (dof,) > 0, the joints' limits; the scales take a fraction of the velocity and of
    the acceleration (and jerk) limits.
    """
    W = np.asarray(waypoints, dtype=np.float64)
    v = np.asarray(v_max, dtype=np.float64) * velocity_scale
    a = np.asarray(a_max, dtype=np.float64) * acceleration_scale
    j = np.asarray(j_max, dtype=np.float64) * acceleration_scale
    profiles, starts, t = [], [0.0], 0.0
    for qa, qb in zip(W[:-1], W[1:]):
        dq = np.abs(qb - qa)
        moving = dq > 0.0
        if not moving.any():
            profiles.append(None)
            starts.append(t)
            continue
        prof = _segment_profile(float((v[moving] / dq[moving]).min()), float((a[moving] / dq[moving]).min()),
                                float((j[moving] / dq[moving]).min()))
        profiles.append(prof)
        t += prof.duration
        starts.append(t)
    n = max(1, int(math.floor(t / dt_s + 1e-9)) + 1)
    times = np.arange(n) * dt_s
    if times[-1] < t:
        times = np.append(times, t)
    q = np.empty((len(times), W.shape[1]))
    qd = np.zeros_like(q)
    seg = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, max(0, len(profiles) - 1))
    for i, (tt, k) in enumerate(zip(times, seg)):
        if not profiles or profiles[k] is None:
            q[i] = W[min(k + 1, len(W) - 1)] if profiles else W[0]
            continue
        s, sd, _ = profiles[k].at_time(min(tt - starts[k], profiles[k].duration))
        q[i] = W[k] + s[0] * (W[k + 1] - W[k])
        qd[i] = sd[0] * (W[k + 1] - W[k])
    return Trajectory(times, q, qd, np.array(starts), t)
