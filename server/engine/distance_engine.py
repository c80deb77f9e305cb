"""The distance engine: named clouds, collision pairs with margins, and the distance query.

Frames: a cloud's points are stored in its local frame; a query gives
``T_world_<object>`` (4x4, metres) for each posed object. Results are in the
world frame. The state is an immutable snapshot swapped atomically, so a query
running while a cloud is replaced sees the old scene or the new one, never a mix.
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from clearance.proto.checks import (
    MAX_COORD_M,
    ORTHONORMAL_TOL,
    check_distance,
    check_name,
    check_points,
    check_pose,
)
from clearance.proto.errors import InvalidInput, UnknownObject

# One result type in process and on the wire: the distance of one pair.
from clearance.proto.messages import (
    DEFAULT_RANGE_M,
    METHODS,
    WORLD_FRAME,
    Pair,
    find_pair,
)
from clearance.proto.messages import PairResult as PairDistance
from clearance.server.engine import methods
from clearance.server.engine.cloud import Cloud
from clearance.server.native import _native
from clearance.server.native.solids import Solid

#: A monitored collision pair (a, b, margin_m): the wire's Pair, one type in process and on the wire.
PairSpec = Pair


@dataclass(frozen=True)
class QueryResult:
    """All pair distances of one query, with the scene version they came from.

    table : (m, 11) float64 rows [distance_m, lower_bound_m, point_a_world (3),
        point_b_world (3), direction_world (3)], one per pair of ``specs`` (the
        compact form the server encodes; ``pairs`` gives the same as objects).
    """

    specs: tuple[PairSpec, ...]
    table: np.ndarray
    scene_version: int
    compute_s: float
    method: str

    @cached_property
    def pairs(self) -> tuple[PairDistance, ...]:
        return tuple(_pair_result(p, row) for p, row in zip(self.specs, self.table))

    def pair(self, a: str, b: str) -> PairDistance:
        return find_pair(self.pairs, a, b)

    @property
    def min_distance_m(self) -> float:
        return float(self.table[:, 0].min()) if len(self.table) else math.inf


@dataclass(frozen=True)
class BatchResult:
    """The pair distances of k configurations (``DistanceEngine.query_batch``).

    table : (k, m, 2) [distance_m, lower_bound_m] or, with points, (k, m, 11)
        rows as in QueryResult.table; pair p of ``specs`` at configuration c is
        table[c, p]. distance_m is inf where the pair is clear (beyond the range).
    """

    specs: tuple[PairSpec, ...]
    table: np.ndarray
    scene_version: int
    compute_s: float

    @property
    def distance_m(self) -> np.ndarray:
        """(k, m) metres, inf beyond the range."""
        return self.table[:, :, 0]

    @property
    def lower_bound_m(self) -> np.ndarray:
        """(k, m) a distance each pair is proven to be at least."""
        return self.table[:, :, 1]

    @property
    def within_margin(self) -> np.ndarray:
        """(k, m) bool: distance_m <= the pair's margin."""
        return self.table[:, :, 0] <= np.array([p.margin_m for p in self.specs])

    def _cols(self, lo: int) -> np.ndarray:
        if self.table.shape[2] != 11:
            raise InvalidInput("closest points were not requested (query_batch(..., points=True))")
        return self.table[:, :, lo:lo + 3]

    @property
    def point_a_world(self) -> np.ndarray:
        """(k, m, 3) closest point on a, world frame (NaN where clear)."""
        return self._cols(2)

    @property
    def point_b_world(self) -> np.ndarray:
        return self._cols(5)

    @property
    def direction_world(self) -> np.ndarray:
        """(k, m, 3) unit vector from point_b_world to point_a_world (0 where clear or touching)."""
        return self._cols(8)


@dataclass(frozen=True)
class _Plan:
    """What a query over a fixed pair selection needs, computed once per scene version.

    posed : names of the posed clouds the pairs use, in pose-stack order; the
        stack has one more slot at the end, the identity, for world-frame clouds.
    idx_a, idx_b : (m,) int64 pose-stack slots of each pair's clouds.
    """

    specs: tuple[PairSpec, ...]
    clouds_a: tuple[Cloud, ...]
    clouds_b: tuple[Cloud, ...]
    posed: tuple[str, ...]
    idx_a: np.ndarray
    idx_b: np.ndarray
    margins: np.ndarray
    #: World-frame clouds of the pairs (identity pose unless a query gives one).
    static: tuple[str, ...] = ()
    #: Warm starts of the fast method, (m, 2) int64: the last closest point
    #: indices per pair. Shared by concurrent queries on purpose: any value is
    #: a valid start (out-of-range ones are ignored), so races cost nothing.
    hints: np.ndarray = field(default=None)
    #: Per-method prepared inputs (the fast method's tree lists).
    prepared: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.hints is None:
            object.__setattr__(self, "hints", np.full((len(self.specs), 2), -1, dtype=np.int64))


@dataclass(frozen=True)
class SceneState:
    """One immutable version of the scene: clouds by name and the pair list."""

    clouds: Mapping[str, Cloud] = field(default_factory=dict)
    pairs: tuple[PairSpec, ...] = ()
    version: int = 0
    #: Per-pair ranges (a, b) -> metres, below the engine's: distances beyond a pair's
    #: range are not computed (clear, with a proven lower bound). Keys are monitored pairs.
    ranges: Mapping[tuple[str, str], float] = field(default_factory=dict)
    _plans: dict = field(default_factory=dict, repr=False, compare=False)

    def plan(self, specs: tuple[PairSpec, ...], posed_static: tuple[str, ...] = ()) -> _Plan:
        """The (cached) query plan for a pair selection of this version.

        posed_static : world-frame clouds of the pairs that this query gives a
            pose for anyway (then that pose is used instead of the identity).
        """
        if specs is self.pairs and not posed_static:
            # the common query (every monitored pair): no tuple-of-pairs hash per query
            got = self._plans.get(_ALL)
            if got is not None:
                return got
            got = self._plans[_ALL] = self._make_plan(specs, ())
            return got
        key = (specs, posed_static)
        got = self._plans.get(key)
        if got is None:
            got = self._make_plan(specs, posed_static)
            if len(self._plans) > 256:
                self._plans.clear()
            self._plans[key] = got
        return got

    def _make_plan(self, specs: tuple[PairSpec, ...], posed_static: tuple[str, ...]) -> _Plan:
        names = tuple(dict.fromkeys(n for p in specs for n in (p.a, p.b)))
        static = tuple(n for n in names if self.clouds[n].is_static)
        posed = tuple(n for n in names if n not in static or n in posed_static)
        slot = {n: i for i, n in enumerate(posed)}
        world = len(posed)
        return _Plan(
            specs,
            tuple(self.clouds[p.a] for p in specs),
            tuple(self.clouds[p.b] for p in specs),
            posed,
            np.array([slot.get(p.a, world) for p in specs], dtype=np.int64),
            np.array([slot.get(p.b, world) for p in specs], dtype=np.int64),
            np.array([p.margin_m for p in specs], dtype=np.float64),
            static,
        )


class DistanceEngine:
    """Keeps clouds and collision pairs; answers distance queries.

    range_m : distances up to this are reported exactly (the paper's box
        extension delta); every pair margin must be <= range_m.
    """

    def __init__(self, range_m: float = DEFAULT_RANGE_M) -> None:
        self.range_m = check_distance(range_m, "range_m", allow_zero=False)
        self._state = SceneState()
        self._write_lock = threading.Lock()
        # Called as fn(op, args, version) after each change, under the write
        # lock, in change order (the slow-lane worker mirrors the scene with it).
        self._listeners: list[Callable[[str, tuple, int], None]] = []

    @classmethod
    def of_scene(cls, scene: Any) -> "DistanceEngine":
        """A new engine holding every cloud of ``scene`` and its pairs.

        scene : a loaded scene (clearance.server.scene.Scene): its ``range_m``,
            ``clouds`` (name -> an object with name, points_local, frame),
            ``pairs`` and ``pair_ranges`` ((a, b, range_m) of the pairs with
            a range of their own: set_pair_ranges; optional).
        """
        engine = cls(range_m=scene.range_m)
        for c in scene.clouds.values():
            engine.put_cloud(c.name, c.points_local, frame=c.frame, solid=getattr(c, "solid", None))
        engine.set_pairs(scene.pairs)
        ranges = tuple(getattr(scene, "pair_ranges", ()))
        if ranges:
            engine.set_pair_ranges(ranges)
        return engine

    # ---------------------------------------------------------------- state
    @property
    def state(self) -> SceneState:
        """The current snapshot (read it once per operation)."""
        return self._state

    def put_cloud(
        self, name: str, points_local: Any, *, frame: str = WORLD_FRAME, pairs: Iterable[PairSpec | tuple] = (),
        solid: Solid | None = None,
    ) -> Cloud:
        """Add or atomically replace cloud ``name``; returns the new Cloud (version bumped).

        points_local : (n, 3) float, metres, in frame ``frame`` ("world" = static).
        pairs : collision pairs to add with it (replacing pairs of the same (a, b)),
            in the same snapshot: no query sees the cloud without them.
        solid : the closed solid the points sample (local frame; native.solids.Solid), or None: an open
            surface. Points of another cloud inside a solid make their pair penetrating (distance <= 0).
        The default method's index is built before the swap, so the first query
        after it pays nothing extra.
        """
        name = check_name(name, "cloud name")
        frame = check_name(frame, "frame")
        pts = check_points(points_local, f"points of cloud {name!r}")
        if solid is not None and not isinstance(solid, Solid):
            raise InvalidInput(f"solid of cloud {name!r}: expected a native.solids.Solid or None, got {type(solid).__name__}")
        with self._write_lock:
            st = self._state
            old = st.clouds.get(name)
            cloud = Cloud(name, pts, frame=frame, version=(old.version + 1) if old else 1, solid=solid)
            clouds = dict(st.clouds)
            clouds[name] = cloud
            new = self.check_pairs(pairs, clouds)
            keys = {p.key for p in new} | {(p.b, p.a) for p in new}
            specs = tuple(p for p in st.pairs if p.key not in keys) + new
            methods.fast.tree_of(cloud)
            self._state = SceneState(clouds, specs, st.version + 1, _kept(st.ranges, specs))
            self._changed("put_cloud", (name, pts, frame, tuple((p.a, p.b, p.margin_m) for p in new), solid))
        return cloud

    def delete_cloud(self, name: str) -> None:
        """Remove cloud ``name`` and every pair that names it."""
        with self._write_lock:
            st = self._state
            if name not in st.clouds:
                raise UnknownObject(f"no cloud named {name!r}; known: {sorted(st.clouds)}")
            clouds = {k: v for k, v in st.clouds.items() if k != name}
            pairs = tuple(p for p in st.pairs if name not in (p.a, p.b))
            self._state = SceneState(clouds, pairs, st.version + 1, _kept(st.ranges, pairs))
            self._changed("delete_cloud", (name,))

    def set_pairs(self, pairs: Iterable[PairSpec | tuple]) -> None:
        """Replace the collision pair list (each pair's clouds must exist)."""
        with self._write_lock:
            st = self._state
            specs = self.check_pairs(pairs, st.clouds)
            self._state = SceneState(st.clouds, specs, st.version + 1, _kept(st.ranges, specs))
            self._changed("set_pairs", (tuple((p.a, p.b, p.margin_m) for p in specs),))

    def add_pairs(self, pairs: Iterable[PairSpec | tuple]) -> None:
        """Add pairs (replacing any with the same (a, b))."""
        with self._write_lock:
            st = self._state
            new = self.check_pairs(pairs, st.clouds)
            keys = {p.key for p in new} | {(p.b, p.a) for p in new}
            specs = tuple(p for p in st.pairs if p.key not in keys) + new
            self._state = SceneState(st.clouds, specs, st.version + 1, _kept(st.ranges, specs))
            self._changed("add_pairs", (tuple((p.a, p.b, p.margin_m) for p in new),))

    def set_pair_ranges(self, ranges: Iterable[tuple[str, str, float]]) -> None:
        """Give pairs ranges of their own, below the engine's (replacing any set before).

        ranges : (a, b, range_m) of monitored pairs (either order). A pair farther
            apart than its range is clear (distance inf, a proven lower bound), as
            beyond the engine's range: a self pair of an arm needs distances only
            up to its own influence distance, and the distances in between are
            most of a query's cost. A pair's range is never below its margin (the
            larger is used), nor above the engine's. Pairs that go away lose theirs.
        """
        with self._write_lock:
            st = self._state
            by_key = {p.key: p for p in st.pairs}
            out: dict[tuple[str, str], float] = {}
            for item in ranges:
                if not (isinstance(item, (tuple, list)) and len(item) == 3):
                    raise InvalidInput(f"pair ranges: expected (a, b, range_m) items, got {item!r}")
                a, b, r = item
                key = (a, b) if (a, b) in by_key else (b, a)
                if key not in by_key:
                    raise UnknownObject(f"pair ranges: no monitored pair ({a!r}, {b!r}); monitored: {sorted(by_key)}")
                r = check_distance(r, f"range_m of pair ({a!r}, {b!r})", allow_zero=False)
                if r > self.range_m:
                    raise InvalidInput(f"range_m of pair ({a!r}, {b!r}): expected <= the engine range {self.range_m} m, got {r}")
                out[key] = r
            self._state = SceneState(st.clouds, st.pairs, st.version + 1, out)
            self._changed("set_pair_ranges", (tuple((a, b, r) for (a, b), r in out.items()),))

    def cutoffs(self, st: SceneState, specs: Sequence[PairSpec], range_m: float | None = None) -> np.ndarray:
        """(m,) the distance up to which each pair of ``specs`` is computed: the engine's range, or
        the pair's own, or ``range_m`` (a query's) if smaller, but never below the pair's margin."""
        cap = self.range_m if range_m is None else min(range_m, self.range_m)
        rs = st.ranges
        return np.array([max(p.margin_m, min(cap, rs.get(p.key, cap))) for p in specs], dtype=np.float64)

    def add_listener(self, fn: Callable[[str, tuple, int], None]) -> None:
        """Call ``fn(op, args, version)`` after every change: op is the method name
        ("put_cloud", "delete_cloud", "set_pairs", "add_pairs"), args its
        positional arguments (pairs as (a, b, margin_m)), version the new one."""
        self._listeners.append(fn)

    def _changed(self, op: str, args: tuple) -> None:
        for fn in self._listeners:
            fn(op, args, self._state.version)

    def snapshot(self) -> tuple[list, list, int, list]:
        """The scene as plain data: ([(name, points_local, frame, version, solid)], [(a, b, margin_m)], version,
        [(a, b, range_m)])."""
        st = self._state
        clouds = [(c.name, c.points_local, c.frame, c.version, c.solid) for c in st.clouds.values()]
        ranges = [(a, b, r) for (a, b), r in st.ranges.items()]
        return clouds, [(p.a, p.b, p.margin_m) for p in st.pairs], st.version, ranges

    def load_snapshot(self, clouds: list, pairs: list, version: int, ranges: list = ()) -> None:
        """Replace the scene by a ``snapshot()`` of another engine, versions included."""
        with self._write_lock:
            built = {c[0]: Cloud(c[0], check_points(c[1], f"points of cloud {c[0]!r}"), frame=c[2], version=c[3],
                                 solid=c[4] if len(c) > 4 else None) for c in clouds}
            for c in built.values():
                methods.fast.tree_of(c)
            specs = self.check_pairs(pairs, built)
            self._state = SceneState(built, specs, version, {(a, b): float(r) for a, b, r in ranges})

    def check_pairs(self, pairs: Iterable[PairSpec | tuple], clouds: Iterable[str]) -> tuple[PairSpec, ...]:
        """The pairs as PairSpecs, checked against cloud names ``clouds``: both clouds exist, not a
        cloud with itself, a margin >= 0 and <= the range, no pair twice (in either order)."""
        out: list[PairSpec] = []
        seen: set[tuple[str, str]] = set()
        names = clouds if isinstance(clouds, (set, frozenset, dict)) else set(clouds)
        for p in pairs:
            spec = p if isinstance(p, PairSpec) else PairSpec(*p)
            for n in (spec.a, spec.b):
                if n not in names:
                    raise UnknownObject(f"pair ({spec.a!r}, {spec.b!r}): no cloud named {n!r}; known: {sorted(names)}")
            if spec.a == spec.b:
                raise InvalidInput(f"pair ({spec.a!r}, {spec.b!r}): a cloud cannot be paired with itself")
            margin = check_distance(spec.margin_m, f"margin_m of pair ({spec.a!r}, {spec.b!r})")
            if margin > self.range_m:
                raise InvalidInput(
                    f"margin_m of pair ({spec.a!r}, {spec.b!r}): expected <= the engine range {self.range_m} m "
                    f"(distances beyond it are not computed), got {margin}"
                )
            if spec.key in seen or (spec.b, spec.a) in seen:
                raise InvalidInput(f"pair ({spec.a!r}, {spec.b!r}) is listed twice")
            seen.add(spec.key)
            out.append(PairSpec(spec.a, spec.b, margin))
        return tuple(out)

    # ---------------------------------------------------------------- query
    def query(
        self,
        poses: Mapping[str, Any],
        *,
        pairs: Sequence[tuple[str, str]] | None = None,
        margin_m: float | None = None,
        method: str = "fast",
        exact: bool = False,
    ) -> QueryResult:
        """Shortest distance of every monitored pair (or of ``pairs``) at ``poses``.

        poses : name -> T_world_<name>, (4, 4) float, metres. Clouds in the
            "world" frame may be omitted (identity); a pose given for one is
            used. Unknown names are refused.
        pairs : optional subset of the monitored pairs, as (a, b) names.
        margin_m : overrides every selected pair's margin for this query.
        method : "fast" (default, compiled dual-tree), "paper" (the paper's
            Table I: EOBB, SAT, overlap, octree range query), "fcl" (python-fcl
            BVH distance), "brute" (numpy).
        exact : report the true distance however far apart (no range cutoff).
        """
        t0 = time.perf_counter()
        st = self._state  # one snapshot for the whole query: no torn reads
        if method not in METHODS:
            raise InvalidInput(f"method: expected one of {METHODS}, got {method!r}")
        if not isinstance(exact, bool):
            raise InvalidInput(f"exact: expected a bool, got {type(exact).__name__}")
        if method == "paper" and exact:
            raise InvalidInput("exact=True is not available with method 'paper' (its boxes are bounded by the range)")
        specs = self._select_pairs(st, pairs)
        if margin_m is not None:
            m = check_distance(margin_m, "margin_m")
            if m > self.range_m and not exact:
                raise InvalidInput(f"margin_m: expected <= the engine range {self.range_m} m (or exact=True), got {m}")
            specs = tuple(PairSpec(p.a, p.b, m) for p in specs)
        plan = st.plan(specs)
        if plan.static and (type(poses) is dict or isinstance(poses, Mapping)) and not poses.keys().isdisjoint(plan.static):
            plan = st.plan(specs, tuple(n for n in plan.static if n in poses))
        stack = _pose_stack(st, plan.posed, poses)
        cutoff = plan.prepared.get(("cutoff", exact))
        if cutoff is None:
            cutoff = np.full(len(specs), math.inf) if exact else self.cutoffs(st, specs)
            plan.prepared[("cutoff", exact)] = cutoff
        if method == "fast":
            trees = plan.prepared.get("fast")
            if trees is None:
                trees = plan.prepared["fast"] = methods.fast.prepare(plan.clouds_a, plan.clouds_b)
            # the pose stack and each pair's slots go to C as they are (a batch of one): no gather
            table = _empty((len(specs), _N_COLS))
            _query_batch(trees[0], trees[1], stack, len(stack), plan.idx_a, plan.idx_b, cutoff, plan.hints, table)
        else:
            Ta, Tb = stack[plan.idx_a], stack[plan.idx_b]
            table = methods.BY_NAME[method].distances(plan.clouds_a, plan.clouds_b, Ta, Tb, cutoff, self.range_m)
            _penetration(plan.clouds_a, plan.clouds_b, Ta, Tb, table)  # the fast method's kernel does this itself
        return QueryResult(specs, table, st.version, time.perf_counter() - t0, method)

    def query_batch(
        self,
        poses: Mapping[str, Any],
        *,
        pairs: Sequence[tuple[str, str]] | None = None,
        margin_m: float | None = None,
        exact: bool = False,
        points: bool = False,
        range_m: float | None = None,
    ) -> "BatchResult":
        """``query`` for k configurations at once, the fast method, in one compiled call.

        poses : name -> T_world_<name> as a (k, 4, 4) array (one pose per
            configuration) or a (4, 4) one (the same in all); every batched pose
            has the same k >= 1. World-frame clouds may be omitted (identity).
        pairs, margin_m, exact : as in ``query``.
        points : also return the closest points and directions ((k, m, 3) each).
        range_m : compute distances only up to this (a planner asking whether
            pairs keep their margins passes the margins): never above the
            engine's range, or a pair's own, nor below a pair's margin.
        Answers equal k single ``query`` calls (tests hold them equal), warm
        starts chained from one configuration to the next.
        """
        t0 = time.perf_counter()
        st = self._state
        if not isinstance(exact, bool):
            raise InvalidInput(f"exact: expected a bool, got {type(exact).__name__}")
        specs = self._select_pairs(st, pairs)
        if margin_m is not None:
            m = check_distance(margin_m, "margin_m")
            if m > self.range_m and not exact:
                raise InvalidInput(f"margin_m: expected <= the engine range {self.range_m} m (or exact=True), got {m}")
            specs = tuple(PairSpec(p.a, p.b, m) for p in specs)
        plan = st.plan(specs)
        if plan.static and (type(poses) is dict or isinstance(poses, Mapping)) and not poses.keys().isdisjoint(plan.static):
            plan = st.plan(specs, tuple(n for n in plan.static if n in poses))
        stack = _batch_stack(st, plan.posed, poses)
        k, slots = stack.shape[0], stack.shape[1]
        trees = plan.prepared.get("fast")
        if trees is None:
            trees = plan.prepared["fast"] = methods.fast.prepare(plan.clouds_a, plan.clouds_b)
        if range_m is not None:
            range_m = check_distance(range_m, "range_m", allow_zero=False)
        cutoff = np.full(len(specs), math.inf) if exact else self.cutoffs(st, specs, range_m)
        out = np.empty((k * len(specs), methods.common.N_COLS if points else 2))
        _native.query_batch(trees[0], trees[1], stack.reshape(-1, 4, 4), slots, plan.idx_a, plan.idx_b, cutoff,
                            plan.hints, out)
        out = out.reshape(k, len(specs), -1)
        return BatchResult(specs, out, st.version, time.perf_counter() - t0)

    def _select_pairs(self, st: SceneState, pairs: Sequence[tuple[str, str]] | None) -> tuple[PairSpec, ...]:
        """The monitored pairs named by ``pairs`` (all when None). A pair is unordered: (b, a) names the
        monitored (a, b), and is answered as asked -- a and b, their points and the direction swapped."""
        if pairs is None:
            return st.pairs
        by_key = {p.key: p for p in st.pairs}
        out = []
        for item in pairs:
            if not (isinstance(item, (tuple, list)) and len(item) == 2 and all(isinstance(x, str) for x in item)):
                raise InvalidInput(f"pairs: expected (a, b) name pairs, got {item!r}")
            a, b = item
            spec = by_key.get((a, b))
            if spec is None:
                mirror = by_key.get((b, a))
                if mirror is None:
                    raise UnknownObject(f"no monitored pair ({a!r}, {b!r}) in either order; monitored: {sorted(by_key)}")
                spec = PairSpec(a, b, mirror.margin_m)  # computed from b's side: a's points, the direction from b to a
            out.append(spec)
        return tuple(out)

    def forget_warm_starts(self) -> None:
        """Make the next fast queries start cold (for benchmarks)."""
        for plan in self._state._plans.values():
            plan.hints.fill(-1)


_check_rigid = _native.check_rigid
_query_batch = _native.query_batch
_empty = np.empty
_N_COLS = methods.common.N_COLS


def _pose_stack(st: SceneState, posed: tuple[str, ...], poses: Mapping[str, Any]) -> np.ndarray:
    """Validate the query's poses in one batched pass; (k + 1, 4, 4) with identity last.

    Slot i holds T_world_<posed[i]>; the last slot is the identity for the
    clouds fixed in the world frame. On any failure the offending pose is
    re-checked alone for a message naming it.
    """
    if type(poses) is not dict and not isinstance(poses, Mapping):
        raise InvalidInput(f"poses: expected a mapping of name -> (4, 4) pose, got {type(poses).__name__}")
    unknown = poses.keys() - st.clouds.keys()
    if unknown:
        raise UnknownObject(f"poses: no cloud named {sorted(map(str, unknown))[0]!r}; known: {sorted(st.clouds)}")
    missing = [n for n in posed if n not in poses]
    if missing:
        raise InvalidInput(f"poses: expected a pose for every posed cloud of the pairs, missing {missing}")
    stack = np.empty((len(posed) + 1, 4, 4))
    try:
        for i, n in enumerate(posed):
            stack[i] = poses[n]
    except (ValueError, TypeError):
        check_pose(poses[posed[i]], f"pose of {posed[i]!r}")  # raises with the details
        raise
    stack[-1] = _IDENTITY
    # One compiled pass over all poses (finite, last row, R^T R = I, det > 0,
    # translation within MAX_COORD_M);
    # on a failure the offending pose is re-checked alone for a message naming it.
    bad = _check_rigid(stack, len(posed), ORTHONORMAL_TOL, MAX_COORD_M)
    if bad >= 0:
        check_pose(poses[posed[bad]], f"pose of {posed[bad]!r}")
        raise InvalidInput(f"pose of {posed[bad]!r}: expected a proper rigid transform")  # not reached
    return stack


def _batch_stack(st: SceneState, posed: tuple[str, ...], poses: Mapping[str, Any]) -> np.ndarray:
    """(k, len(posed) + 1, 4, 4) poses of a batch, identity in the last slot, checked rigid.

    Each pose is (k, 4, 4) or (4, 4) (broadcast); the batch size k comes from the
    batched ones (all equal, >= 1; a batch of only (4, 4) poses has k = 1).
    """
    if not isinstance(poses, Mapping):
        raise InvalidInput(f"poses: expected a mapping of name -> (k, 4, 4) poses, got {type(poses).__name__}")
    unknown = poses.keys() - st.clouds.keys()
    if unknown:
        raise UnknownObject(f"poses: no cloud named {sorted(map(str, unknown))[0]!r}; known: {sorted(st.clouds)}")
    missing = [n for n in posed if n not in poses]
    if missing:
        raise InvalidInput(f"poses: expected a pose for every posed cloud of the pairs, missing {missing}")
    arrays, shapes = [], {}
    for n in posed:
        try:
            a = np.asarray(poses[n], dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidInput(f"poses[{n!r}]: expected a (k, 4, 4) or (4, 4) array of floats") from None
        if a.shape != (4, 4) and (a.ndim != 3 or a.shape[1:] != (4, 4)):
            raise InvalidInput(f"poses[{n!r}]: expected shape (k, 4, 4) or (4, 4), got {a.shape}")
        arrays.append(a)
        if a.ndim == 3:
            shapes[n] = a.shape
    ks = {s[0] for s in shapes.values()}
    if len(ks) > 1:
        raise InvalidInput(f"poses: expected the same batch size k in every (k, 4, 4) pose, got {shapes}")
    k = ks.pop() if ks else 1
    if k == 0:
        raise InvalidInput(f"poses: expected a batch of k >= 1 configurations, got {shapes}")
    stack = np.empty((k, len(posed) + 1, 4, 4))
    for i, a in enumerate(arrays):
        stack[:, i] = a
    stack[:, -1] = _IDENTITY
    flat = stack.reshape(-1, 4, 4)
    bad = _check_rigid(flat, len(flat), ORTHONORMAL_TOL, MAX_COORD_M)
    if bad >= 0:
        c, i = divmod(bad, len(posed) + 1)
        where = f"poses[{posed[i]!r}][{c}]" if posed[i] in shapes else f"poses[{posed[i]!r}]"
        check_pose(flat[bad], where)  # raises with the details
        raise InvalidInput(f"{where}: expected a proper rigid transform")  # not reached
    return stack


def _kept(ranges: Mapping[tuple[str, str], float], pairs: Iterable[PairSpec]) -> dict:
    """The pair ranges of the pairs still monitored."""
    keys = {p.key for p in pairs}
    return {k: r for k, r in ranges.items() if k in keys}


_IDENTITY = np.eye(4)
#: SceneState._plans key of the plan over every monitored pair.
_ALL = object()
_IDENTITY.flags.writeable = False


def _deepest(points: Cloud, T_world_points: np.ndarray, solid: Cloud, T_world_solid: np.ndarray):
    """(depth, world point of ``points``, world surface point of ``solid``'s solid) of the deepest point inside."""
    if solid.solid is None:
        return 0.0, None, None
    T = np.linalg.inv(T_world_solid) @ T_world_points
    depth, surface = solid.solid.depth(points.points_local @ T[:3, :3].T + T[:3, 3])
    i = int(depth.argmax())
    p = T_world_points[:3, :3] @ points.points_local[i] + T_world_points[:3, 3]
    return float(depth[i]), p, T_world_solid[:3, :3] @ surface[i] + T_world_solid[:3, 3]


def _penetration(clouds_a: Sequence[Cloud], clouds_b: Sequence[Cloud], Ta: np.ndarray, Tb: np.ndarray,
                 table: np.ndarray) -> None:
    """Rows of penetrating pairs rewritten as the kernel writes them (native/search.c ``penetration``), in numpy:
    every point of each side against the other's solid; the deeper side (a's on a tie) gives
    [-depth, -depth, pa, pb, (pb - pa) / depth]."""
    for k, (ca, cb) in enumerate(zip(clouds_a, clouds_b)):
        if ca.solid is None and cb.solid is None:
            continue
        da, pa_in, sb = _deepest(ca, Ta[k], cb, Tb[k])  # a's points inside b's solid
        db, pb_in, sa = _deepest(cb, Tb[k], ca, Ta[k])  # b's points inside a's solid
        if not (da > 0.0 or db > 0.0):
            continue
        pa, pb = (pa_in, sb) if da >= db else (sa, pb_in)
        v = pb - pa
        depth = float(np.linalg.norm(v))
        table[k, 0] = table[k, 1] = -depth
        table[k, 2:5], table[k, 5:8] = pa, pb
        table[k, 8:11] = v / depth if depth > 0 else 0.0


def _pair_result(spec: PairSpec, row: np.ndarray) -> PairDistance:
    d = float(row[0])
    return PairDistance(
        a=spec.a,
        b=spec.b,
        distance_m=d,
        lower_bound_m=float(row[1]),
        point_a_world=row[2:5],
        point_b_world=row[5:8],
        direction_world=row[8:11],
        margin_m=spec.margin_m,
        within_margin=d <= spec.margin_m,
    )
