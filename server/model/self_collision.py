"""Which link pairs of a robot to check for self-collision, decided as MoveIt's Setup Assistant does.

The steps and thresholds of ``computeDefaultCollisions`` (moveit_setup_srdf_plugins,
compute_default_collisions.cpp), on our forward kinematics and python-fcl's
mesh-mesh tests, each pair of links with geometry starting enabled:

1. **adjacent**: the two links are joined by a joint, or through links without
   geometry (a geometry-less link connects all its neighbours, repeatedly).
2. **default**: the links touch at the default configuration (every joint at 0,
   or mid-range where 0 is outside its limits).
3. **always**: batches of 200 uniform random configurations within the limits;
   a pair in contact -- or, with ``margin_m`` > 0, within the margin (issue 16) --
   in more than ``int(200 * always_fraction)`` of a batch (191 of 200 at the
   default 0.95) is disabled; batches repeat until one disables nothing. A pair
   within the margin in (nearly) every configuration would read "within margin"
   at every query and hold the controller's repulsion on for ever, telling it
   nothing (the iiwa's link_5 and link_7 are 3.1 cm apart in every sample).
4. **never**: ``samples`` more random configurations (MoveIt's default 10,000);
   a pair that never comes within ``margin_m`` (contact when 0, MoveIt's test) in
   any of them, nor touched in step 3, is disabled.

The rest are the pairs to check at run time. Continuous joints are sampled over
[-pi, pi]. The result is reproducible for a seed (one generator draws the
batches, then the samples), and the same on any machine (no threads).

Mesh-mesh contact is FCL's: triangle surfaces that intersect (one mesh wholly
inside another is not a contact, as in MoveIt). "Never" is a sampling result:
a rare configuration can be missed, which is why ``margin_m`` (the scene's
self-collision margin) pads the test.

Cost: each (pair, configuration) test is prefiltered by the links' bounding
spheres (vectorised over all configurations); contact is one ``fcl.collide``
(about 5 µs on the iiwa's meshes), a margin one ``fcl.distance`` more when
the meshes do not touch (about 0.4 ms). The iiwa at 10,000 samples: 0.2-0.5 s
for contact (margin 0), 6-14 s with a 0.05 m margin (links two apart hover
within centimetres of each other, so most of their samples need a distance);
``cache_dir`` keeps results keyed by the URDF's and meshes' content and every
parameter (a hit reads one small JSON file, ~1 ms).
"""
from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass
from typing import Mapping

import fcl
import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.model.link_geometry import LinkMesh, link_meshes
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import Robot

log = logging.getLogger(__name__)

ADJACENT, DEFAULT, ALWAYS, NEVER = "adjacent", "default", "always", "never"
REASONS = (ADJACENT, DEFAULT, ALWAYS, NEVER)
#: MoveIt's defaults: the Setup Assistant's sample count and "min. collisions for always-colliding pairs".
DEFAULT_SAMPLES = 10_000
DEFAULT_ALWAYS_FRACTION = 0.95
#: MoveIt's SMALL_TRIAL_COUNT: configurations per batch of the "always" step.
ALWAYS_BATCH = 200
#: Bump when the algorithm changes: it is part of the cache key (2: "always" within the margin).
ALGORITHM_VERSION = 2


@dataclass(frozen=True)
class SelfCollisionPairs:
    """The outcome: the link pairs to check and the disabled ones with their reasons.

    checked : ((a, b), ...) pairs to monitor, a before b in the robot's link order.
    disabled : {(a, b): reason}, reason one of REASONS.
    samples, seed, margin_m, always_fraction : the parameters; elapsed_s : the computation's wall time
        (of the first computation, for a cached result).
    """

    robot: str
    checked: tuple[tuple[str, str], ...]
    disabled: Mapping[tuple[str, str], str]
    samples: int
    seed: int
    margin_m: float
    always_fraction: float
    elapsed_s: float

    def reason(self, a: str, b: str) -> str | None:
        """Why the pair (either order) is disabled; None when it is checked."""
        return self.disabled.get((a, b), self.disabled.get((b, a)))


class _Checker:
    """Contact / within-margin tests of link pairs at given link frames (python-fcl)."""

    def __init__(self, names: list[str], meshes: Mapping[str, LinkMesh], margin_m: float) -> None:
        self.margin_m = margin_m
        self.objects = {}
        self.centre, self.radius = {}, {}
        for n in names:
            m = meshes[n].mesh
            bvh = fcl.BVHModel()
            bvh.beginModel(len(m.vertices), len(m.faces))
            bvh.addSubModel(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int32))
            bvh.endModel()
            self.objects[n] = fcl.CollisionObject(bvh)
            lo, hi = m.bounds
            c = (lo + hi) / 2.0
            self.centre[n] = c
            self.radius[n] = float(np.linalg.norm(m.vertices - c, axis=1).max())
        self._creq, self._dreq = fcl.CollisionRequest(), fcl.DistanceRequest()

    def _place(self, n: str, T: np.ndarray) -> fcl.CollisionObject:
        o = self.objects[n]
        o.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
        return o

    def sphere_gaps(self, a: str, b: str, Fa: np.ndarray, Fb: np.ndarray) -> np.ndarray:
        """(B,) lower bounds of the pair's distance from the bounding spheres, frames (B, 4, 4)."""
        ca = Fa[:, :3, :3] @ self.centre[a] + Fa[:, :3, 3]
        cb = Fb[:, :3, :3] @ self.centre[b] + Fb[:, :3, 3]
        return np.linalg.norm(ca - cb, axis=1) - self.radius[a] - self.radius[b]

    def contact(self, a: str, b: str, Ta: np.ndarray, Tb: np.ndarray) -> bool:
        return fcl.collide(self._place(a, Ta), self._place(b, Tb), self._creq, fcl.CollisionResult()) > 0

    def within(self, a: str, b: str, Ta: np.ndarray, Tb: np.ndarray) -> bool:
        """In contact, or (margin > 0) closer than the margin."""
        if self.contact(a, b, Ta, Tb):
            return True
        if self.margin_m <= 0.0:
            return False
        return fcl.distance(self.objects[a], self.objects[b], self._dreq, fcl.DistanceResult()) < self.margin_m


def adjacent_pairs(robot: Robot, with_geometry: set[str]) -> set[tuple[str, str]]:
    """Pairs of links with geometry joined by a joint, or through links without geometry (MoveIt's graph)."""
    graph: dict[str, set[str]] = {l: set() for l in robot.link_names}
    for j in robot.joints:
        graph[j.parent].add(j.child)
        graph[j.child].add(j.parent)
    changed = True
    while changed:  # a geometry-less link joins all its neighbours, until nothing changes
        changed = False
        for l in robot.link_names:
            if l in with_geometry:
                continue
            for a, b in itertools.combinations(sorted(graph[l]), 2):
                if b not in graph[a]:
                    graph[a].add(b)
                    graph[b].add(a)
                    changed = True
    return {(a, b) for a in graph for b in graph[a] if a in with_geometry and b in with_geometry}


def default_configuration(tree: KinematicTree) -> np.ndarray:
    """(dof,) MoveIt's setToDefaultValues: 0, or mid-range where 0 is outside the limits."""
    inside = (tree.lower <= 0.0) & (0.0 <= tree.upper)  # always for continuous joints (-inf, inf)
    lo, hi = tree.sampling_bounds()
    return np.where(inside, 0.0, (lo + hi) / 2.0)


def compute_self_collision_pairs(
    robot: Robot,
    *,
    margin_m: float,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    always_fraction: float = DEFAULT_ALWAYS_FRACTION,
    meshes: Mapping[str, LinkMesh] | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> SelfCollisionPairs:
    """The self-collision pairs of ``robot`` (see the module docstring for the steps).

    margin_m : a pair is "never" only if it never comes within this distance, metres (0: contact, as MoveIt).
    samples : configurations of the "never" step (>= 1). seed : of the random configurations.
    meshes : link_meshes(robot), when the caller has them. cache_dir : a folder for cached results
        (created if missing), keyed by content and parameters; None computes every time.
    """
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InvalidInput(f"samples: expected an integer >= 1, got {samples!r}")
    if isinstance(margin_m, bool) or not isinstance(margin_m, (int, float)) or not (math.isfinite(margin_m) and margin_m >= 0.0):
        raise InvalidInput(f"margin_m: expected a number of metres >= 0, got {margin_m!r}")
    if not (isinstance(always_fraction, (int, float)) and 0.0 < always_fraction <= 1.0):
        raise InvalidInput(f"always_fraction: expected a number in (0, 1], got {always_fraction!r}")
    meshes = link_meshes(robot) if meshes is None else meshes
    params = {"samples": int(samples), "seed": int(seed), "margin_m": float(margin_m), "always_fraction": float(always_fraction)}
    key = _cache_key(robot, meshes, params) if cache_dir is not None else None
    if key is not None:
        cached = _read_cache(cache_dir, key, robot.name, params)
        if cached is not None:
            return cached
    t0 = time.perf_counter()
    checked, disabled = _compute(robot, meshes, **params)
    result = SelfCollisionPairs(robot.name, checked, disabled, elapsed_s=time.perf_counter() - t0, **params)
    log.info("%s: %d link pairs checked, %d disabled (%s) from %d samples in %.2f s", robot.path, len(checked), len(disabled),
             ", ".join(f"{sum(r == x for r in disabled.values())} {x}" for x in REASONS), samples, result.elapsed_s)
    if key is not None:
        _write_cache(cache_dir, key, result)
    return result


def _compute(robot: Robot, meshes: Mapping[str, LinkMesh], *, samples: int, seed: int, margin_m: float,
             always_fraction: float) -> tuple[tuple[tuple[str, str], ...], dict[tuple[str, str], str]]:
    tree = KinematicTree.from_robot(robot)
    names = [n for n in robot.link_names if n in meshes]
    index = {n: tree.link_index(n) for n in names}
    pairs = list(itertools.combinations(names, 2))  # a before b in link order
    disabled: dict[tuple[str, str], str] = {}
    adjacent = adjacent_pairs(robot, set(names))
    for p in pairs:
        if p in adjacent:
            disabled[p] = ADJACENT
    checker = _Checker(names, meshes, margin_m)

    def enabled() -> list[tuple[str, str]]:
        return [p for p in pairs if p not in disabled]

    F0 = tree.frames_batch(default_configuration(tree)[None, :], check_limits=False)[0]
    for a, b in enabled():
        if checker.contact(a, b, F0[index[a]], F0[index[b]]):
            disabled[(a, b)] = DEFAULT
    rng = np.random.default_rng(seed)
    lo, hi = tree.sampling_bounds()
    seen: set[tuple[str, str]] = set()
    limit = int(ALWAYS_BATCH * always_fraction)
    while True:  # "always": until a batch disables nothing
        F = tree.frames_batch(rng.uniform(lo, hi, size=(ALWAYS_BATCH, tree.dof)), check_limits=False)
        found = []
        for a, b in enabled():
            hits = _count_within(checker, a, b, F[:, index[a]], F[:, index[b]])
            if hits:
                seen.add((a, b))
            if hits > limit:
                found.append((a, b))
        for p in found:
            disabled[p] = ALWAYS
        if not found:
            break
    F = tree.frames_batch(rng.uniform(lo, hi, size=(samples, tree.dof)), check_limits=False)
    for a, b in enabled():
        if (a, b) not in seen and not _ever_within(checker, a, b, F[:, index[a]], F[:, index[b]]):
            disabled[(a, b)] = NEVER
    return tuple(enabled()), disabled


def _count_within(checker: _Checker, a: str, b: str, Fa: np.ndarray, Fb: np.ndarray) -> int:
    """In how many of the configurations the pair is in contact (margin 0) or within the margin."""
    near = np.flatnonzero(checker.sphere_gaps(a, b, Fa, Fb) <= checker.margin_m)
    return sum(checker.within(a, b, Fa[k], Fb[k]) for k in near)


def _ever_within(checker: _Checker, a: str, b: str, Fa: np.ndarray, Fb: np.ndarray) -> bool:
    gaps = checker.sphere_gaps(a, b, Fa, Fb)
    near = np.flatnonzero(gaps <= checker.margin_m)
    for k in near[np.argsort(gaps[near], kind="stable")]:  # nearest first: a pair that comes close is found soonest
        if checker.within(a, b, Fa[k], Fb[k]):
            return True
    return False


# ------------------------------------------------------------------ cache
def _cache_key(robot: Robot, meshes: Mapping[str, LinkMesh], params: dict) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"version": ALGORITHM_VERSION, "urdf": robot.sha256, **params}, sort_keys=True).encode())
    for name, lm in meshes.items():  # the geometry as loaded: mesh files, origins, scales and primitives
        h.update(name.encode())
        h.update(np.ascontiguousarray(lm.mesh.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(lm.mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _cache_path(cache_dir: str | os.PathLike, key: str) -> str:
    return os.path.join(os.fspath(cache_dir), f"self_collision-{key[:32]}.json")


def _read_cache(cache_dir, key: str, robot: str, params: dict) -> SelfCollisionPairs | None:
    path = _cache_path(cache_dir, key)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        if data.get("key") != key:
            return None
        checked = tuple((a, b) for a, b in data["checked"])
        disabled = {(a, b): r for a, b, r in data["disabled"]}
        if any(r not in REASONS for r in disabled.values()):
            return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    log.info("self-collision pairs of %s from the cache %s", robot, path)
    return SelfCollisionPairs(robot, checked, disabled, elapsed_s=float(data.get("elapsed_s", 0.0)), **params)


def _write_cache(cache_dir, key: str, result: SelfCollisionPairs) -> None:
    folder = os.fspath(cache_dir)
    data = {"key": key, "robot": result.robot, "checked": [list(p) for p in result.checked],
            "disabled": [[a, b, r] for (a, b), r in result.disabled.items()], "elapsed_s": result.elapsed_s}
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".self_collision-", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f)
        os.replace(tmp, _cache_path(folder, key))
    except OSError as exc:  # a cache that cannot be written costs time at the next start, nothing else
        log.warning("cannot write the self-collision cache in %s: %s", folder, exc)
