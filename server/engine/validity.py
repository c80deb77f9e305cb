"""Validity at planner rates: is every pair beyond its margin? (native/validity.c ``Checker``.)

A planner asks one bit per configuration (and per segment), millions of times:
the answer stops at the first pair proven within its margin and proves the
others with node bounds only (search.c ``solve_within``): no distance is
computed. Within includes penetration (a point of one cloud inside the other's
solid), so "valid" means every pair's distance_m, as ``DistanceEngine.query``
reports it, is above its margin -- never valid when one is at or within it.

Two ways in: poses (``validity_batch``: any posed clouds, (k, 4, 4) each) and
joints (``RobotChecker``: a robot's joint vectors posed by its forward kinematics
in C, the same code as every other path; and certified segments, engine/motion.py's
conservative advancement in C). The engine knows no robot: a model that says how
its joints pose clouds (``NativeJoints``: server.model.motion_bounds.RobotMotion,
bench.arm_case.ArmCase) brings the kinematics.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.engine import methods
from clearance.server.native import _native

#: Status codes of _native.Checker.motion.
MOTION_STATUS = ("safe", "unsafe", "undecided")
_MOTION_LIMIT = 3


class NativeJoints(Protocol):
    """A robot model whose joints pose clouds in C (what a RobotChecker needs)."""

    dof: int

    def native_robot(self, clouds: Sequence[str]) -> tuple[str, tuple] | None:
        """How the joints pose each of ``clouds``: ("set_tree", (KinTree, sources)) or ("set_dh", (T_world_base
        (16,), joint_consts (dof, 6), sources, yaw_joint, base_yaw_rad)) as _native.Checker takes them; None when
        a cloud is not posed by these joints."""

    @property
    def sweep_radii(self) -> Mapping[str, np.ndarray]:
        """cloud name -> (dof,) r_j (engine/motion.MotionModel)."""


@dataclass(frozen=True)
class ValidityResult:
    """The validity of k configurations.

    valid : (k,) bool, every pair beyond its margin. pair_index : (k,) int64, -1 where valid, else the index
    (into ``specs``) of a pair proven within its margin -- one such pair, not necessarily the first.
    """

    specs: tuple[Any, ...]
    valid: np.ndarray
    pair_index: np.ndarray
    scene_version: int
    compute_s: float

    def pair(self, c: int) -> tuple[str, str] | None:
        """The (a, b) found within its margin at configuration c, or None when it is valid."""
        p = int(self.pair_index[c])
        return None if p < 0 else self.specs[p].key


def _native_checker(engine: Any, st: Any, plan: Any) -> _native.Checker:
    """A Checker over a plan's pairs (poses only), cached on the plan."""
    got = plan.prepared.get("checker")
    if got is None:
        trees = plan.prepared.get("fast")
        if trees is None:
            trees = plan.prepared["fast"] = methods.fast.prepare(plan.clouds_a, plan.clouds_b)
        got = plan.prepared["checker"] = _native.Checker(
            list(trees[0]), list(trees[1]), plan.idx_a, plan.idx_b, len(plan.posed) + 1, plan.margins,
            engine.cutoffs(st, plan.specs))
    return got


def validity_batch(engine: Any, poses: Mapping[str, Any], *, pairs: Sequence[tuple[str, str]] | None = None,
                   margin_m: float | None = None) -> ValidityResult:
    """Is every pair (or every one of ``pairs``) beyond its margin (or ``margin_m``) at each of k configurations?

    poses : name -> T_world_<name>, (k, 4, 4) or (4, 4) shared, as DistanceEngine.query_batch takes them.
    """
    t0 = time.perf_counter()
    st = engine.state
    specs = engine.selected_specs(st, pairs, margin_m)
    plan, stack = engine.batch_plan(st, specs, poses)
    out = np.empty(len(stack), dtype=np.int64)
    _native_checker(engine, st, plan).valid_poses(stack.reshape(-1, 4, 4), out)
    return ValidityResult(specs, out < 0, out, st.version, time.perf_counter() - t0)


class RobotChecker:
    """Validity of a robot's joint vectors and segments over one snapshot's pairs (``DistanceEngine.checker``).

    The pairs' posed clouds must all be posed by the model's joints (world clouds are static). Bound to the
    snapshot it was made from: ``scene_version`` says which; a new one is needed after a change of the scene.
    """

    def __init__(self, engine: Any, model: NativeJoints, *, pairs: Sequence[tuple[str, str]] | None = None,
                 margin_m: float | None = None) -> None:
        st = engine.state
        self.specs = engine.selected_specs(st, pairs, margin_m)
        if not self.specs:
            raise InvalidInput("validity: expected at least one pair to check")
        plan = st.plan(self.specs)
        robot = model.native_robot(plan.posed)
        if robot is None:
            raise InvalidInput(f"validity: the clouds {list(plan.posed)} are not all posed by the robot's joints")
        trees = plan.prepared.get("fast")
        if trees is None:
            trees = plan.prepared["fast"] = methods.fast.prepare(plan.clouds_a, plan.clouds_b)
        self.native = _native.Checker(list(trees[0]), list(trees[1]), plan.idx_a, plan.idx_b, len(plan.posed) + 1,
                                      plan.margins, engine.cutoffs(st, self.specs))
        setter, args = robot
        getattr(self.native, setter)(*args)
        radii = model.sweep_radii
        self.native.set_radii(np.ascontiguousarray([radii[n] for n in plan.posed], dtype=np.float64).reshape(
            len(plan.posed), model.dof))
        self.dof = int(model.dof)
        self.posed = plan.posed
        self.scene_version = st.version

    def valid(self, Q: Any) -> ValidityResult:
        """Q : (k, dof) or (dof,) joint vectors, rad / m, within the joint limits (the sweep radii and the
        model assume them; the caller's check)."""
        t0 = time.perf_counter()
        Q = np.ascontiguousarray(np.atleast_2d(np.asarray(Q, dtype=np.float64)))
        if Q.ndim != 2 or Q.shape[1] != self.dof or not np.isfinite(Q).all():
            raise InvalidInput(f"Q: expected finite (k, {self.dof}) joint vectors, got shape {Q.shape}")
        out = np.empty(len(Q), dtype=np.int64)
        self.native.valid_q(Q, out)
        return ValidityResult(self.specs, out < 0, out, self.scene_version, time.perf_counter() - t0)

    def is_valid(self, q: np.ndarray) -> bool:
        """One configuration (dof,), finite, within the limits: a planner's state check, no checks here."""
        out = np.empty(1, dtype=np.int64)
        self.native.valid_q(q.reshape(1, -1), out)
        return bool(out[0] < 0)

    def segment(self, q0: Any, q1: Any, *, resolution: float = 1e-3, max_steps: int = 100_000,
                first: bool = False):
        """engine.motion.check_segment in C over these pairs; ``first``: stop at the first violation found
        (``t_unsafe`` is then a violating t, not the earliest). Returns an engine.motion.SegmentCheck."""
        from clearance.server.engine.motion import SegmentCheck

        q0 = np.ascontiguousarray(q0, dtype=np.float64)
        q1 = np.ascontiguousarray(q1, dtype=np.float64)
        if q0.shape != (self.dof,) or q1.shape != (self.dof,) or not (np.isfinite(q0).all() and np.isfinite(q1).all()):
            raise InvalidInput(f"q0, q1: expected two finite ({self.dof},) joint vectors, got shapes {q0.shape}, "
                               f"{q1.shape}")
        if not 0.0 < resolution <= 1.0:
            raise InvalidInput(f"resolution: expected 0 < resolution <= 1, got {resolution}")
        status, t_bad, p, d, t_gap, evals = self.native.motion(q0, q1, float(resolution), int(max_steps), bool(first))
        if status == _MOTION_LIMIT:
            raise InvalidInput(f"motion check: more than max_evaluations = {max_steps} distance evaluations "
                               "(a coarser resolution or a shorter segment takes fewer)")
        gap = float(t_gap) if np.isfinite(t_gap) else None
        if status == 1:
            return SegmentCheck("unsafe", float(t_bad), self.specs[p].key, float(d),
                                gap if gap is not None and gap < t_bad else None, int(evals))
        if status == 2:
            return SegmentCheck("undecided", t_undecided=gap, queries=int(evals))
        return SegmentCheck("safe", queries=int(evals))
