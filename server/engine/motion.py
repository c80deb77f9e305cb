"""Certified motion checks: does a straight joint-space segment q0 -> q1 keep every pair above its margin?

Conservative advancement (Schwarzer, Saha, Latombe, "Exact collision checking
of robot paths", 2002): along q(t) = q0 + t (q1 - q0), t in [0, 1], no point of
a cloud moves farther than ``t_step * sum_j |q1_j - q0_j| r_j`` between t and
t + t_step, where r_j bounds the distance of the cloud's points from joint j's
axis in every configuration (1 for a prismatic joint): the model's sweep radii.
A pair's distance is 1-Lipschitz in each cloud's motion, so a pair at distance
d with margin m at t stays above m for every t' with
|t' - t| < (d - m) / mu, mu = sum_j |dq_j| (r_a,j + r_b,j). Each pair advances
on its own from t = 0: evaluate at t, jump to t + (d - m) / mu, and so on, so a
far pair costs one query and a near one as many as its clearance needs.

Result: ``safe`` (every pair proven above its margin on all of [0, 1]),
``unsafe`` (a configuration at ``t_unsafe`` has a pair at or within its margin;
every t before it is proven clear unless ``t_undecided`` is earlier), or
``undecided`` (no violation found, but a pair's clearance was too thin to
advance by ``resolution``: it stays above its margin at the samples, 1 /
resolution apart, not proven in between).

The engine knows no robot: a ``MotionModel`` says how clouds are posed from a
joint vector and how far each can sweep (server.model.motion_bounds.RobotMotion for a
scene robot, DH or URDF; bench.arm_case.ArmCase for a URDF arm).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput


class MotionModel(Protocol):
    """What a motion check needs of a robot."""

    dof: int

    def poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        """cloud name -> T_world_<cloud> (4, 4) at joint vector q (dof,)."""

    @property
    def sweep_radii(self) -> Mapping[str, np.ndarray]:
        """cloud name -> (dof,) r_j (metres per rad, or 1 per metre of a prismatic joint):
        a joint move dq moves no point of the cloud farther than sum_j r_j |dq_j|.
        Clouds not listed do not move with the joints."""


@dataclass(frozen=True)
class SegmentCheck:
    """The verdict on one segment. t values are the segment parameter in [0, 1]."""

    status: str                          # "safe" | "unsafe" | "undecided"
    t_unsafe: float | None = None        # first violating configuration found (unsafe)
    pair: tuple[str, str] | None = None  # the pair violating at t_unsafe
    distance_m: float | None = None      # its distance there (<= its margin)
    t_undecided: float | None = None     # the first t left unproven (thin clearance)
    queries: int = 0                     # distance evaluations (pair-configurations)


def check_segment(
    engine: Any,
    model: MotionModel,
    q0: Sequence[float],
    q1: Sequence[float],
    *,
    pairs: Sequence[tuple[str, str]] | None = None,
    margin_m: float | None = None,
    resolution: float = 1e-3,
    max_steps: int = 100_000,
) -> SegmentCheck:
    """Certify q0 -> q1 (see the module docstring) against the engine's monitored pairs (or ``pairs``)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    if q0.shape != (model.dof,) or q1.shape != (model.dof,) or not (np.isfinite(q0).all() and np.isfinite(q1).all()):
        raise InvalidInput(f"q0, q1: expected two finite ({model.dof},) joint vectors, got shapes {q0.shape}, {q1.shape}")
    if not 0.0 < resolution <= 1.0:
        raise InvalidInput(f"resolution: expected 0 < resolution <= 1, got {resolution}")
    specs = engine.state.pairs if pairs is None else engine._select_pairs(engine.state, pairs)
    radii = model.sweep_radii
    dq = np.abs(q1 - q0)
    zero = np.zeros(model.dof)
    first_bad: tuple[float, tuple[str, str], float] | None = None
    first_gap: float | None = None
    queries = 0
    for spec in specs:
        margin = spec.margin_m if margin_m is None else margin_m
        mu = float(dq @ (radii.get(spec.a, zero) + radii.get(spec.b, zero)))  # metres per unit t
        t = 0.0
        stop = 1.0 if first_bad is None else first_bad[0]  # nothing after a known violation matters
        while t <= stop:
            if queries >= max_steps:
                raise InvalidInput(f"motion check: more than max_evaluations = {max_steps} distance evaluations "
                                   "(a coarser resolution or a shorter segment takes fewer)")
            # margin_m passed on: the pair is then computed at least up to it (a clear pair's bound exceeds it)
            row = engine.query(model.poses(q0 + t * (q1 - q0)), pairs=[spec.key], margin_m=margin_m).table[0]
            queries += 1
            d = row[0] if math.isfinite(row[0]) else row[1]  # clear: a proven lower bound beyond the range
            clearance = d - margin
            if clearance <= 0.0:
                if first_bad is None or t < first_bad[0]:
                    first_bad = (t, spec.key, float(row[0]))
                break
            # (1 - 1e-9): the bound is exact arithmetic, d carries rounding
            step = math.inf if mu == 0.0 else clearance / mu * (1.0 - 1e-9)
            if t + step >= 1.0 or step == math.inf:
                break
            if step < resolution:  # too thin to prove: leave [t, t + resolution] unproven, go on
                if first_gap is None or t < first_gap:
                    first_gap = t
                step = resolution
            # the bound holds for |t' - t| < step: evaluate at the first t' it does not cover
            t = t + step
    if first_bad is not None:
        t_bad, key, d = first_bad
        gap = first_gap if first_gap is not None and first_gap < t_bad else None
        return SegmentCheck("unsafe", t_bad, key, d, gap, queries)
    if first_gap is not None:
        return SegmentCheck("undecided", t_undecided=first_gap, queries=queries)
    return SegmentCheck("safe", queries=queries)
