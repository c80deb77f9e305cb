"""Hydraulic-like joint dynamics of the crane simulator; pure numpy, no Zenoh.

Per joint, in sub-steps of ``substep_s`` (1 ms) (control.md, "Hydraulic joint
dynamics"):

1. the valve driver (the crane's own electronics) clips the velocity command
   to v_max and ramps its reference towards it with every joint's change scaled
   by one factor, as fast as the joint with least room (a_max_j dt) allows, so a
   change of speed keeps the direction of motion (braking is path-preserving,
   controller.stopping), and maps it to a normalised valve command u in [-1, 1],
   compensating the deadband with its calibrated estimate ``deadband_comp`` and
   the in/out flow asymmetry with its nominal gains;
2. valve lag: tau du_s/dt = u - u_s (exact first-order step);
3. deadband: u_eff = 0 for |u_s| < u0, else sign(u_s) (|u_s| - u0)/(1 - u0);
4. pressure-compensated flow: joint speed linear in u_eff, with different
   true gains for extending and retracting (the area ratio the driver only
   nominally compensates), optional pump-flow sharing;
5. end stops at the joint limits;
6. sensing: quantised positions.

The cylinder geometry dL/dq of control.md is folded into the per-joint gain:
the driver inverts the same geometry, so joint velocity is linear in the
valve opening at every q. A watchdog brings the joints to rest (a protective
stop) when no command has arrived for ``watchdog_s``. A stop (the command's
stop flag or the watchdog) is a category 2 stop (ISO 10218): the driver brings
its reference to rest along the path at the slowest joint's a_max (the
controller's stop commands are that same ramp, controller.stopping.StopRamp;
the driver does not wait for them, so a silent controller gets the same stop),
and once the reference is at rest it
de-energises a cut-off valve that blocks the cylinders after its switching time
(``stop_valve_s``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class HydraulicParams:
    """Valve and drive parameters (shared by all joints unless given per joint).

    tau_valve_s : valve time constant (5-20 ms servo valve; 50-150 ms mobile sectional).
    deadband : u0, the true valve deadband (normalised); deadband_comp : the
        driver's estimate of it (0 = uncompensated).
    gain_out, gain_in : true flow gain for u > 0 and u < 0, relative to nominal;
        driver_gain_in : the driver's estimate of gain_in (the area ratio is
        compensated imperfectly, so retracting runs about 2 % slow).
    pump_share : None, or the pump's flow as a multiple of one joint at v_max:
        when the sum of |v_j| / v_max_j exceeds it, all joints are slowed alike.
    quant_rad, quant_m : sensor resolution of revolute / prismatic joints.
    watchdog_s : commands older than this stop the joints.
    stop_valve_s : switching time of the cut-off (load-holding / dump) valve that a
        protective or watchdog stop de-energises: after it the cylinders are
        blocked whatever the spool does; None = stop by closing the spools only.
    """

    substep_s: float = 0.001
    tau_valve_s: float = 0.010
    deadband: float = 0.15
    deadband_comp: float = 0.15
    gain_out: float = 1.0
    gain_in: float = 0.96
    driver_gain_in: float = 0.98
    pump_share: float | None = None
    quant_rad: float = math.radians(0.01)
    quant_m: float = 1e-4
    watchdog_s: float = 0.100
    stop_valve_s: float | None = 0.008


def valve_lag_step(u_s: np.ndarray, u: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """Exact step of tau du_s/dt = u - u_s over dt (zero-order hold on u)."""
    return u + (u_s - u) * math.exp(-dt / tau)


def deadband(u_s: np.ndarray, u0: float) -> np.ndarray:
    """u_eff = 0 where |u_s| < u0, else sign(u_s) (|u_s| - u0)/(1 - u0)."""
    a = np.abs(u_s)
    return np.where(a < u0, 0.0, np.sign(u_s) * (a - u0) / (1.0 - u0))


def driver_command(v_ref: np.ndarray, v_max: np.ndarray, u0_comp: float, gain_out: float = 1.0,
                   gain_in: float = 1.0) -> np.ndarray:
    """The valve command u in [-1, 1] the driver sends for a joint velocity v_ref.

    Inverse of the nominal valve: u = sign(v) (u0c + (1 - u0c) |v| / (v_max g)),
    zero for a zero command (the valve closes).
    """
    g = np.where(v_ref >= 0.0, gain_out, gain_in)
    x = np.abs(v_ref) / (v_max * g)
    u = np.where(x > 1e-9, np.sign(v_ref) * (u0_comp + (1.0 - u0_comp) * x), 0.0)
    return np.clip(u, -1.0, 1.0)


class HydraulicCrane:
    """The joints of a hydraulic crane: state, commands with arrival times, integration.

    v_max, a_max, lower, upper : (dof,) per joint (rad, m). revolute : (dof,) bool
    (picks the quantisation). q0 : initial joints. The crane starts at rest with
    its watchdog tripped (no command yet).
    """

    def __init__(self, v_max: Sequence[float], a_max: Sequence[float], lower: Sequence[float], upper: Sequence[float],
                 revolute: Sequence[bool], q0: Sequence[float], params: HydraulicParams = HydraulicParams(),
                 t0_s: float = 0.0) -> None:
        self.p = params
        self.v_max = np.asarray(v_max, dtype=float)
        self.a_max = np.asarray(a_max, dtype=float)
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.quant = np.where(np.asarray(revolute, dtype=bool), params.quant_rad, params.quant_m)
        n = len(self.v_max)
        self.q = np.clip(np.asarray(q0, dtype=float).copy(), self.lower, self.upper)
        self.v = np.zeros(n)  # true joint velocity
        self.u_s = np.zeros(n)  # valve spool position
        self.v_ref = np.zeros(n)  # the driver's ramped reference
        self.t = float(t0_s)
        # Command timeline: (arrival time, qdot, stop); the one in force is the
        # last that arrived at or before the sub-step's time.
        self._pending: list[tuple[float, np.ndarray, bool]] = []
        self._cmd = np.zeros(n)
        self._stop = True
        self._last_cmd_t = -math.inf
        self.watchdog = True
        self.rest_since_s = self.t  # when every joint last came to rest (None while moving)
        self._stop_since = -math.inf  # when the current stop began
        self._stopping = True
        self._rest_ref_since: float | None = None  # when the driver's reference came to rest in a stop

    @classmethod
    def for_model(cls, model, q0: Sequence[float], params: HydraulicParams = HydraulicParams(), t0_s: float = 0.0) -> "HydraulicCrane":
        """From a CraneModel (its joints' v_max, a_max and limits)."""
        return cls(model.v_max, model.a_max, model.lower, model.upper, model._c.revolute, q0, params, t0_s)

    @property
    def dof(self) -> int:
        return len(self.q)

    def command(self, qdot: Sequence[float], t_s: float, *, stop: bool = False) -> None:
        """A joint velocity command (dof,) that arrived at time t_s (>= the last one's)."""
        self._pending.append((float(t_s), np.asarray(qdot, dtype=float).copy(), bool(stop)))

    def cmd_age(self, t_s: float) -> float:
        return t_s - self._last_cmd_t

    def measured_q(self) -> np.ndarray:
        """q as the sensors report it: quantised to the sensor resolution."""
        return np.round(self.q / self.quant) * self.quant

    def advance(self, t_to_s: float) -> None:
        """Integrate from self.t to t_to_s in sub-steps (the last one may be shorter)."""
        p = self.p
        pending = self._pending
        while self.t < t_to_s - 1e-12:
            dt = min(p.substep_s, t_to_s - self.t)
            t_mid = self.t + dt  # commands that arrived by the end of the sub-step act on it
            while pending and pending[0][0] <= t_mid:
                t_arr, qdot, stop = pending.pop(0)
                self._cmd, self._stop, self._last_cmd_t = qdot, stop, t_arr
            self.watchdog = (t_mid - self._last_cmd_t) > p.watchdog_s
            stop = self._stop or self.watchdog
            if stop and not self._stopping:
                self._stop_since = self.t
            self._stopping = stop
            at_rest = stop and not np.any(self.v_ref)
            if at_rest and self._rest_ref_since is None:
                self._rest_ref_since = self.t
            elif not at_rest:
                self._rest_ref_since = None
            blocked = (at_rest and p.stop_valve_s is not None
                       and t_mid - max(self._stop_since, self._rest_ref_since) >= p.stop_valve_s)
            self._substep(dt, stop=stop, blocked=blocked)
            self.t += dt

    def _reference(self, dt: float, *, stop: bool) -> np.ndarray:
        """The driver's reference after one sub-step: towards the command, every joint's change scaled by one
        factor. A stop: to rest along the path at the slowest joint's rate (the controller's stop commands are
        that ramp; a stale command under the watchdog is not followed)."""
        cmd = np.zeros_like(self.v_ref) if stop else np.clip(self._cmd, -self.v_max, self.v_max)
        dv = cmd - self.v_ref
        over = float(np.max(np.abs(dv) / self.a_max)) / dt  # > 1: the joint with least room sets the factor
        return cmd if over <= 1.0 else self.v_ref + dv / over

    def _substep(self, dt: float, *, stop: bool, blocked: bool = False) -> None:
        p = self.p
        self.v_ref = self._reference(dt, stop=stop)
        u = driver_command(self.v_ref, self.v_max, p.deadband_comp, 1.0, p.driver_gain_in)
        self.u_s = valve_lag_step(self.u_s, u, dt, p.tau_valve_s)
        ue = deadband(self.u_s, p.deadband)
        v = ue * self.v_max * np.where(ue >= 0.0, p.gain_out, p.gain_in)
        if blocked:
            v = np.zeros_like(v)
        if p.pump_share is not None:
            demand = float(np.sum(np.abs(v) / self.v_max))
            if demand > p.pump_share:
                v = v * (p.pump_share / demand)
        # end stops
        q = self.q + v * dt
        hit_hi, hit_lo = q >= self.upper, q <= self.lower
        v = np.where((hit_hi & (v > 0)) | (hit_lo & (v < 0)), 0.0, v)
        self.q = np.clip(q, self.lower, self.upper)
        self.v = v
        moving = bool(np.any(v != 0.0))
        if moving:
            self.rest_since_s = None
        elif self.rest_since_s is None:
            self.rest_since_s = self.t + dt
