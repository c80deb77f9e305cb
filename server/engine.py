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
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from clearance.proto.checks import check_distance, check_name, check_points, check_pose
from clearance.proto.errors import InvalidInput, UnknownObject

from . import methods
from .cloud import WORLD_FRAME, Cloud

#: Default query range: distances up to this are exact, beyond it a pair is "clear".
DEFAULT_RANGE_M = 1.0
#: The methods ``query(method=...)`` accepts; "fast" is the default.
METHODS = ("fast", "paper", "fcl", "brute")


@dataclass(frozen=True)
class PairSpec:
    """A monitored collision pair: robot part vs environment, or part vs part.

    margin_m : the pair is ``within_margin`` when its distance is <= this.
    """

    a: str
    b: str
    margin_m: float = 0.1

    @property
    def key(self) -> tuple[str, str]:
        return (self.a, self.b)


@dataclass(frozen=True)
class PairDistance:
    """The shortest distance of one collision pair.

    distance_m : exact shortest distance between the two clouds, metres; ``inf``
        when the pair is clear (nothing within the query range).
    lower_bound_m : equals distance_m when that is finite; for a clear pair the
        lower bound the method proved (>= the range).
    point_a_world, point_b_world : (3,) float64, closest points on a and b, world
        frame; NaN when clear.
    direction_world : (3,) unit vector from point_b to point_a (the direction that
        moves a away from b); zeros when clear or when the clouds touch (distance 0).
    """

    a: str
    b: str
    distance_m: float
    lower_bound_m: float
    point_a_world: np.ndarray
    point_b_world: np.ndarray
    direction_world: np.ndarray
    margin_m: float
    within_margin: bool

    @property
    def clear(self) -> bool:
        return math.isinf(self.distance_m)


@dataclass(frozen=True)
class QueryResult:
    """All pair distances of one query, with the scene version they came from."""

    pairs: tuple[PairDistance, ...]
    scene_version: int
    compute_s: float
    method: str

    def pair(self, a: str, b: str) -> PairDistance:
        for p in self.pairs:
            if p.a == a and p.b == b:
                return p
        raise UnknownObject(f"no pair ({a!r}, {b!r}) in this result")

    @property
    def min_distance_m(self) -> float:
        return min((p.distance_m for p in self.pairs), default=math.inf)


@dataclass(frozen=True)
class SceneState:
    """One immutable version of the scene: clouds by name and the pair list."""

    clouds: Mapping[str, Cloud] = field(default_factory=dict)
    pairs: tuple[PairSpec, ...] = ()
    version: int = 0


class DistanceEngine:
    """Keeps clouds and collision pairs; answers distance queries.

    range_m : distances up to this are reported exactly (the paper's box
        extension delta); every pair margin must be <= range_m.
    """

    def __init__(self, range_m: float = DEFAULT_RANGE_M) -> None:
        self.range_m = check_distance(range_m, "range_m", allow_zero=False)
        self._state = SceneState()
        self._write_lock = threading.Lock()
        # Warm starts of the fast method: last closest point indices per pair key.
        self._hints: dict[tuple[str, str, int, int], np.ndarray] = {}

    # ---------------------------------------------------------------- state
    @property
    def state(self) -> SceneState:
        """The current snapshot (read it once per operation)."""
        return self._state

    def put_cloud(self, name: str, points_local: Any, *, frame: str = WORLD_FRAME) -> Cloud:
        """Add or atomically replace cloud ``name``; returns the new Cloud (version bumped).

        points_local : (n, 3) float, metres, in frame ``frame`` ("world" = static).
        """
        name = check_name(name, "cloud name")
        frame = check_name(frame, "frame")
        pts = check_points(points_local, f"points of cloud {name!r}")
        with self._write_lock:
            st = self._state
            old = st.clouds.get(name)
            cloud = Cloud(name, pts, frame=frame, version=(old.version + 1) if old else 1)
            clouds = dict(st.clouds)
            clouds[name] = cloud
            self._state = SceneState(clouds, st.pairs, st.version + 1)
        return cloud

    def delete_cloud(self, name: str) -> None:
        """Remove cloud ``name`` and every pair that names it."""
        with self._write_lock:
            st = self._state
            if name not in st.clouds:
                raise UnknownObject(f"no cloud named {name!r}; known: {sorted(st.clouds)}")
            clouds = {k: v for k, v in st.clouds.items() if k != name}
            pairs = tuple(p for p in st.pairs if name not in (p.a, p.b))
            self._state = SceneState(clouds, pairs, st.version + 1)

    def set_pairs(self, pairs: Iterable[PairSpec | tuple]) -> None:
        """Replace the collision pair list (each pair's clouds must exist)."""
        with self._write_lock:
            st = self._state
            specs = self._check_pairs(pairs, st)
            self._state = SceneState(st.clouds, specs, st.version + 1)

    def add_pairs(self, pairs: Iterable[PairSpec | tuple]) -> None:
        """Add pairs (replacing any with the same (a, b))."""
        with self._write_lock:
            st = self._state
            new = self._check_pairs(pairs, st)
            keys = {p.key for p in new}
            specs = tuple(p for p in st.pairs if p.key not in keys) + new
            self._state = SceneState(st.clouds, specs, st.version + 1)

    def _check_pairs(self, pairs: Iterable[PairSpec | tuple], st: SceneState) -> tuple[PairSpec, ...]:
        out: list[PairSpec] = []
        seen: set[tuple[str, str]] = set()
        for p in pairs:
            spec = p if isinstance(p, PairSpec) else PairSpec(*p)
            for n in (spec.a, spec.b):
                if n not in st.clouds:
                    raise UnknownObject(f"pair ({spec.a!r}, {spec.b!r}): no cloud named {n!r}; known: {sorted(st.clouds)}")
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
            "world" frame may be omitted (identity). Extra names are refused.
        pairs : optional subset of the monitored pairs, as (a, b) names.
        margin_m : overrides every selected pair's margin for this query.
        method : "fast" (default, compiled dual-tree), "paper" (the paper's
            Table I: EOBB, SAT, overlap, octree range query), "fcl" (python-fcl
            BVH distance), "brute" (numpy).
        exact : report the true distance however far apart (no range cutoff).
        """
        t0 = time.perf_counter()
        st = self._state
        if method not in METHODS:
            raise InvalidInput(f"method: expected one of {METHODS}, got {method!r}")
        if not isinstance(exact, bool):
            raise InvalidInput(f"exact: expected a bool, got {type(exact).__name__}")
        specs = self._select_pairs(st, pairs)
        if margin_m is not None:
            m = check_distance(margin_m, "margin_m")
            if m > self.range_m and not exact:
                raise InvalidInput(f"margin_m: expected <= the engine range {self.range_m} m (or exact=True), got {m}")
            specs = tuple(PairSpec(p.a, p.b, m) for p in specs)
        T_world = self._check_poses(st, poses)
        if method == "paper" and exact:
            raise InvalidInput("exact=True is not available with method 'paper' (its boxes are bounded by the range)")

        ca = [st.clouds[p.a] for p in specs]
        cb = [st.clouds[p.b] for p in specs]
        Ta = np.stack([T_world[p.a] for p in specs]) if specs else np.zeros((0, 4, 4))
        Tb = np.stack([T_world[p.b] for p in specs]) if specs else np.zeros((0, 4, 4))
        cutoff = np.full(len(specs), math.inf if exact else self.range_m)
        if method == "fast":
            hints = self._hint_array(specs, ca, cb)
            out = methods.fast.distances(ca, cb, Ta, Tb, cutoff, hints)
            self._store_hints(specs, ca, cb, hints)
        else:
            out = methods.BY_NAME[method].distances(ca, cb, Ta, Tb, cutoff, self.range_m)
        results = tuple(_pair_result(p, row) for p, row in zip(specs, out))
        return QueryResult(results, st.version, time.perf_counter() - t0, method)

    def _select_pairs(self, st: SceneState, pairs: Sequence[tuple[str, str]] | None) -> tuple[PairSpec, ...]:
        if pairs is None:
            return st.pairs
        by_key = {p.key: p for p in st.pairs}
        out = []
        for item in pairs:
            if not (isinstance(item, (tuple, list)) and len(item) == 2 and all(isinstance(x, str) for x in item)):
                raise InvalidInput(f"pairs: expected (a, b) name pairs, got {item!r}")
            spec = by_key.get((item[0], item[1]))
            if spec is None:
                raise UnknownObject(f"no monitored pair ({item[0]!r}, {item[1]!r}); monitored: {sorted(by_key)}")
            out.append(spec)
        return tuple(out)

    @staticmethod
    def _check_poses(st: SceneState, poses: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if not isinstance(poses, Mapping):
            raise InvalidInput(f"poses: expected a mapping of name -> (4, 4) pose, got {type(poses).__name__}")
        T: dict[str, np.ndarray] = {}
        for name, pose in poses.items():
            if name not in st.clouds:
                raise UnknownObject(f"poses: no cloud named {name!r}; known: {sorted(st.clouds)}")
            T[name] = check_pose(pose, f"pose of {name!r}")
        for name, cloud in st.clouds.items():
            if name not in T:
                if not cloud.is_static:
                    # Only checked lazily per pair below would give a worse message.
                    T[name] = _MISSING
                else:
                    T[name] = _IDENTITY
        missing = [n for n, v in T.items() if v is _MISSING and any(True for p in st.pairs if n in (p.a, p.b))]
        if missing:
            raise InvalidInput(f"poses: expected a pose for every posed cloud in the pairs, missing {sorted(missing)}")
        return T

    def _hint_array(self, specs, ca, cb) -> np.ndarray:
        hints = np.full((len(specs), 2), -1, dtype=np.int64)
        for i, (p, a, b) in enumerate(zip(specs, ca, cb)):
            h = self._hints.get((p.a, p.b, a.version, b.version))
            if h is not None:
                hints[i] = h
        return hints

    def _store_hints(self, specs, ca, cb, hints: np.ndarray) -> None:
        for i, (p, a, b) in enumerate(zip(specs, ca, cb)):
            if hints[i, 0] >= 0:
                self._hints[(p.a, p.b, a.version, b.version)] = hints[i].copy()
        if len(self._hints) > 4 * max(1, len(self._state.pairs)) + 64:
            self._hints.clear()  # stale versions; cheap to rebuild


_IDENTITY = np.eye(4)
_IDENTITY.flags.writeable = False
_MISSING = np.full((4, 4), np.nan)
_ZERO3 = np.zeros(3)


def _pair_result(spec: PairSpec, row: np.ndarray) -> PairDistance:
    d = float(row[0])
    return PairDistance(
        a=spec.a,
        b=spec.b,
        distance_m=d,
        lower_bound_m=float(row[1]),
        point_a_world=row[2:5].copy(),
        point_b_world=row[5:8].copy(),
        direction_world=row[8:11].copy(),
        margin_m=spec.margin_m,
        within_margin=d <= spec.margin_m,
    )
