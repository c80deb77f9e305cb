"""The joints of an electric arm for the simulator: velocity commands through a first-order lag, 1 kHz; pure numpy.

Per joint, in sub-steps of ``substep_s`` (1 ms):

1. the command in force (the last one that arrived by the end of the sub-step)
   is clipped to v_max;
2. the drive follows it through a first-order lag, tau dv/dt = v_cmd - v (the
   velocity loop of a servo drive; exact step), its change per sub-step limited
   to a_max dt by one factor for all joints (a change of speed keeps its
   direction: braking is path-preserving, as controller.stopping assumes);
3. end stops at the position limits (a joint at a limit does not move on into it);
4. sensing: positions quantised to ``quant_rad``.

The same watchdog and fail-safe as the crane's (controller.sim.hydraulics): no
command for ``watchdog_s`` (100 ms), or a command with the stop flag, is a
protective stop: the drives brake to rest without the lag and hold there, a
path-maintaining stop (as an industrial arm's category 1 stop): the joint
velocity vector is scaled down by one factor per sub-step, at the rate the
joint nearest its limit ``stop_decel * a_max`` allows, so the arm keeps the
direction it was moving in (the TCP stays on its path) while it stops. The interface is
HydraulicCrane's: ``command``, ``advance``, ``measured_q``, ``v``,
``watchdog``, ``rest_since_s``, ``cmd_age``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class ArmJointParams:
    """substep_s : integration step. tau_s : the drives' velocity lag. watchdog_s : commands older than this
    stop the arm. stop_decel : braking in a stop, as a multiple of a_max. quant_rad : sensor resolution."""

    substep_s: float = 0.001
    tau_s: float = 0.015
    watchdog_s: float = 0.100
    stop_decel: float = 1.0
    quant_rad: float = 1e-6


class KinematicArm:
    """Joint state, commands with their arrival times, integration (module docstring).

    v_max, a_max, lower, upper : (dof,). q0 : initial joints (clipped into the limits). The arm
    starts at rest with its watchdog tripped (no command yet).
    """

    def __init__(self, v_max: Sequence[float], a_max: Sequence[float], lower: Sequence[float], upper: Sequence[float],
                 q0: Sequence[float], params: ArmJointParams = ArmJointParams(), t0_s: float = 0.0) -> None:
        self.p = params
        self.v_max = np.asarray(v_max, dtype=float)
        self.a_max = np.asarray(a_max, dtype=float)
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.q = np.clip(np.asarray(q0, dtype=float).copy(), self.lower, self.upper)
        self.v = np.zeros(len(self.q))
        self.t = float(t0_s)
        self._pending: list[tuple[float, np.ndarray, bool]] = []
        self._cmd = np.zeros(len(self.q))
        self._stop = True
        self._last_cmd_t = -math.inf
        self.watchdog = True
        self.rest_since_s: float | None = self.t

    @classmethod
    def for_model(cls, kin, q0: Sequence[float], params: ArmJointParams = ArmJointParams(), t0_s: float = 0.0) -> "KinematicArm":
        """From a controller.arm.ArmKinematics (its limits)."""
        return cls(kin.v_max, kin.a_max, kin.lower, kin.upper, q0, params, t0_s)

    @property
    def dof(self) -> int:
        return len(self.q)

    def command(self, qdot: Sequence[float], t_s: float, *, stop: bool = False) -> None:
        """A joint velocity command (dof,) that arrived at time t_s (>= the last one's)."""
        self._pending.append((float(t_s), np.asarray(qdot, dtype=float).copy(), bool(stop)))

    def cmd_age(self, t_s: float) -> float:
        return t_s - self._last_cmd_t

    def measured_q(self) -> np.ndarray:
        """q as the encoders report it (quantised)."""
        qr = self.p.quant_rad
        return np.round(self.q / qr) * qr if qr > 0.0 else self.q.copy()

    def advance(self, t_to_s: float) -> None:
        """Integrate from self.t to t_to_s in sub-steps (the last one may be shorter)."""
        p = self.p
        pending = self._pending
        while self.t < t_to_s - 1e-12:
            dt = min(p.substep_s, t_to_s - self.t)
            t_end = self.t + dt
            while pending and pending[0][0] <= t_end:
                t_arr, qdot, stop = pending.pop(0)
                self._cmd, self._stop, self._last_cmd_t = qdot, stop, t_arr
            self.watchdog = (t_end - self._last_cmd_t) > p.watchdog_s
            self._substep(dt, stop=self._stop or self.watchdog)
            self.t = t_end

    def _substep(self, dt: float, *, stop: bool) -> None:
        p = self.p
        if stop:  # a path-maintaining stop: every joint slowed by one factor, as fast as the slowest allows
            a = np.abs(self.v)
            with np.errstate(divide="ignore"):
                f = np.where(a > 0.0, p.stop_decel * self.a_max * dt / np.where(a > 0.0, a, 1.0), np.inf)
            v = self.v * (1.0 - min(1.0, float(f.min())))
        else:
            target = np.clip(self._cmd, -self.v_max, self.v_max)
            dv = (target - self.v) * (1.0 - math.exp(-dt / p.tau_s))
            over = float(np.max(np.abs(dv) / self.a_max)) / dt  # > 1: the joint with least room sets the factor
            v = self.v + (dv if over <= 1.0 else dv / over)
        q = self.q + 0.5 * (self.v + v) * dt
        hit_hi, hit_lo = q >= self.upper, q <= self.lower
        v = np.where((hit_hi & (v > 0)) | (hit_lo & (v < 0)), 0.0, v)
        self.q = np.clip(q, self.lower, self.upper)
        self.v = v
        if np.any(v != 0.0):
            self.rest_since_s = None
        elif self.rest_since_s is None:
            self.rest_since_s = self.t + dt
