"""Teleoperation: an operator's TCP twist or one joint's jog in place of the goal's attraction pdot_G (eq. 3).

The law (controller.law.ControlLaw.set_twist / set_jog) takes one of these commands instead of a goal; every
other part of it acts on the command exactly as on the goal's attraction: the end-effector term (6) and the
sliding, the body term and the posture in the null space (11), the bound (7), the budget, the ``cbf`` filter,
the joint limits. A command lives ``command_timeout_s`` (the law's Gains): older, the operator has let go and the
law brings the robot to rest along its path (controller.stopping.stop_ramp), as it does without a goal.

A jog moves one joint at its velocity with the TCP held where the robot is redundant: the jog e_j v projected
into the task's null space, N e_j, scaled so that joint j still moves at v (z = N e_j v / N_jj; the other
joints move so that the TCP (and, for a pose task, its orientation) stays put). Where the null space hardly
moves joint j (N_jj below ``jog_hold_min``: the task needs that joint, e.g. the crane's slew, or the non-redundant
joints of an arm), the TCP cannot be held: the jog is then the joint's own motion (the task carries its TCP
velocity J_G e_j v, the null space the rest), and the avoidance acts on that TCP velocity as on a twist. A held
jog lets go at half the threshold (hysteresis); where N_jj falls that far mid-jog the TCP starts to move with
the joint (the acceleration limits smooth the change).

``servo_halt_scale``: MoveIt Servo's collision behaviour, the baseline ``servo-halt``: the command scaled by the
nearest distance, 1 at the proximity threshold down to 0 at the safety distance (the hard stop), no steering.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass
class TeleopCommand:
    """An operator's command as the law holds it.

    linear_m_s : (3,) TCP velocity, world frame, m/s (a twist; zeros for a jog). angular_rad_s : (3,) TCP angular
    velocity, world frame, rad/s, or None (the orientation held; a position task ignores it). joint : the jogged
    joint's index (None: a twist). jog_rad_s : its velocity, rad/s (m/s for a prismatic joint). age_s : the
    command's age, s (the law ages it by each step's dt).
    """

    linear_m_s: np.ndarray
    angular_rad_s: np.ndarray | None = None
    joint: int | None = None
    jog_rad_s: float = 0.0
    age_s: float = 0.0

    @classmethod
    def twist(cls, linear_m_s: Sequence[float], angular_rad_s: Sequence[float] | None = None,
              age_s: float = 0.0) -> "TeleopCommand":
        """A TCP twist, checked: ValueError on a shape other than (3,) or a non-finite number."""
        v = _vec3(linear_m_s, "linear_m_s")
        w = None if angular_rad_s is None or len(angular_rad_s) == 0 else _vec3(angular_rad_s, "angular_rad_s")
        return cls(v, w, None, 0.0, _age(age_s))

    @classmethod
    def jog(cls, joint: int, velocity: float, dof: int, age_s: float = 0.0) -> "TeleopCommand":
        """One joint's jog, checked: ValueError on a joint index outside 0..dof-1 or a non-finite velocity."""
        if isinstance(joint, bool) or not isinstance(joint, (int, np.integer)) or not 0 <= joint < dof:
            raise ValueError(f"jog joint: expected an index in 0..{dof - 1}, got {joint!r}")
        if not math.isfinite(velocity):
            raise ValueError(f"jog velocity: expected a finite number, got {velocity!r}")
        return cls(np.zeros(3), None, int(joint), float(velocity), _age(age_s))

    @property
    def is_jog(self) -> bool:
        return self.joint is not None

    def stale(self, timeout_s: float) -> bool:
        """The operator has let go: no command for longer than ``timeout_s``."""
        return not self.age_s <= timeout_s


def _vec3(v: Sequence[float], what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: expected 3 finite numbers, got {list(np.asarray(v).reshape(-1))}")
    return a


def _age(age_s: float) -> float:
    if not (math.isfinite(age_s) and age_s >= 0.0):
        raise ValueError(f"age_s: expected a finite age >= 0 s, got {age_s!r}")
    return float(age_s)


def jog_in_null_space(N: np.ndarray, joint: int, velocity: float, hold_min: float) -> np.ndarray | None:
    """z (dof,): the null-space motion (J_G z = 0, N the task's projector) that moves ``joint`` at ``velocity``,
    z = N e_j v / N_jj; None where the null space moves that joint less than ``hold_min`` (N_jj < hold_min: the
    TCP cannot be held while it moves)."""
    njj = float(N[joint, joint])
    if not njj >= hold_min:
        return None
    return N[:, joint] * (velocity / njj)


def servo_halt_scale(distances_m: Sequence[float], safe_m: Sequence[float], threshold_m: float) -> float:
    """MoveIt Servo's collision velocity scale over the pairs: per pair 1 at or beyond ``threshold_m``, 0 at or
    inside its safety distance (Servo's hard stop), linear between; the smallest of them (1 without pairs)."""
    s = 1.0
    for d, safe in zip(distances_m, safe_m):
        if not d > safe:
            return 0.0
        span = threshold_m - safe
        if span > 0.0 and d < threshold_m:
            s = min(s, (d - safe) / span)
    return s
