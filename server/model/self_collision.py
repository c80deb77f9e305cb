"""Which link pairs of a robot to check for self-collision, decided as MoveIt's Setup Assistant does.

The steps and thresholds of ``computeDefaultCollisions`` (moveit_setup_srdf_plugins,
compute_default_collisions.cpp), on our forward kinematics and python-fcl's
mesh-mesh tests, each pair of links with geometry starting enabled:

1. **adjacent**: the two links are joined by a joint, or through links without
   geometry (a geometry-less link connects all its neighbours, repeatedly).
2. **default**: the links touch at the default configuration (every joint at 0,
   or mid-range where 0 is outside its limits).
3. **always**: batches of 200 uniform random configurations within the limits;
   a pair in contact -- or, with ``margin_m`` > 0, within the margin --
   in more than ``int(200 * always_fraction)`` of a batch (191 of 200 at the
   default 0.95) is disabled; batches repeat until one disables nothing.
   **At the monitoring margin** (``monitor_margin_m``, the scene's self_margin_m): a pair
   within it in more than that share of the last batch would read "within margin" at every query
   and hold the controller's repulsion on for ever, telling it nothing (UR10's forearm and wrist_2,
   19 mm apart at q = 0): it stays monitored at a **lowered margin**, the distance it keeps in all
   but ``1 - always_fraction`` of the batch (its 5th percentile, rounded down to the mm), listed in
   ``lowered`` (reason "margin"). Distances for this step come from the link clouds (the kernel's
   trees, exact to the clouds: at most 2.2 x their spacing above the meshes' distance).
4. **never**: random configurations until the pairs ever seen in contact (or within ``margin_m``)
   stop growing -- at least ``samples`` (MoveIt's 10,000), and then until ``samples`` more in a
   row find no new one, at most ``max_samples`` -- **per kinematic chain group**: a pair's relative
   pose depends only on the actuated joints on the path between its two links, and pairs of the
   same joint set form a group that settles on its own (a gripper's pairs after 10,000 samples, an
   arm against a leg later) and is no longer tested once settled. A pair never seen, nor touched in
   step 3, is disabled. **Confidence**: when a group settled after ``samples`` clear
   configurations in a row, each of its disabled pairs is in contact in less than 3 / samples of
   the configurations with 95 % confidence (the rule of three; 3e-4 at 10,000); a group cut off
   at ``max_samples`` is logged with what it reached.

The rest are the pairs to check at run time. Continuous joints are sampled over
[-pi, pi]. The result is reproducible for a seed (one generator draws the
batches, then the samples), and the same on any machine (no threads).

Contact is FCL's mesh-mesh test -- triangle surfaces that intersect -- or, where the
surfaces do not meet, one link wholly inside the other's closed solid (link_geometry's
solids: a few of its vertices inside; MoveIt misses these: Baxter's arm inside its head's
sphere). "Never" is a sampling result, hence the confidence above, and ``margin_m``
(the scene's self-collision margin) pads the test.

Cost: each (pair, configuration) test is prefiltered by the links' bounding
spheres (vectorised over all configurations); contact is one ``fcl.collide``
(about 5 µs on the iiwa's meshes), a margin one ``fcl.distance`` more when
the meshes do not touch (about 0.4 ms). ``cache_dir`` keeps results keyed by the
URDF's and meshes' content and every parameter (a hit reads one small JSON file, ~1 ms).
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
from dataclasses import dataclass, field
from typing import Mapping

import fcl
import numpy as np
import trimesh

from clearance.proto.errors import InvalidInput
from clearance.server.model.link_geometry import LinkMesh, link_meshes
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import Robot

log = logging.getLogger(__name__)

ADJACENT, DEFAULT, ALWAYS, NEVER = "adjacent", "default", "always", "never"
REASONS = (ADJACENT, DEFAULT, ALWAYS, NEVER)
#: The reason of a monitored pair whose margin was lowered (step 3 at the monitoring margin).
MARGIN = "margin"
#: At most this many "never" samples, whatever the groups (a cap on the start-up time).
DEFAULT_MAX_SAMPLES = 200_000
#: Configurations drawn at once in the "never" step.
NEVER_BATCH = 1000
#: MoveIt's defaults: the Setup Assistant's sample count and "min. collisions for always-colliding pairs".
DEFAULT_SAMPLES = 10_000
DEFAULT_ALWAYS_FRACTION = 0.95
#: MoveIt's SMALL_TRIAL_COUNT: configurations per batch of the "always" step.
ALWAYS_BATCH = 200
#: Bump when the algorithm changes: it is part of the cache key (2: "always" within the margin; 3: containment,
#: lowered margins, "never" until the groups settle).
ALGORITHM_VERSION = 4


@dataclass(frozen=True)
class SelfCollisionPairs:
    """The outcome: the link pairs to check and the disabled ones with their reasons.

    checked : ((a, b), ...) pairs to monitor, a before b in the robot's link order.
    disabled : {(a, b): reason}, reason one of REASONS.
    lowered : {(a, b): margin_m} monitored pairs whose margin was lowered below monitor_margin_m (step 3).
    samples, seed, margin_m, always_fraction, monitor_margin_m, max_samples : the parameters;
    samples_drawn : configurations the "never" step drew; unsettled : chain groups cut off at max_samples
        (their pairs' names); elapsed_s : the computation's wall time (of the first computation, for a cached result).
    """

    robot: str
    checked: tuple[tuple[str, str], ...]
    disabled: Mapping[tuple[str, str], str]
    samples: int
    seed: int
    margin_m: float
    always_fraction: float
    elapsed_s: float
    monitor_margin_m: float | None = None
    max_samples: int = DEFAULT_MAX_SAMPLES
    lowered: Mapping[tuple[str, str], float] = field(default_factory=dict)
    samples_drawn: int = 0
    unsettled: tuple[tuple[str, str], ...] = ()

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
        # a few vertices of each mesh (every component's first among them) and its solid: a link wholly inside
        # another's closed solid touches no triangle of it, and is in contact all the same
        self.solid = {n: meshes[n].solid for n in names}
        self.probe = {n: _probe_vertices(meshes[n].mesh) for n in names}
        self.solid_centre, self.solid_radius = {}, {}  # a sphere about the mesh's centre enclosing the solid
        for n in names:
            sol = self.solid[n]
            self.solid_centre[n] = self.centre[n]
            self.solid_radius[n] = 0.0 if sol is None else float(
                (np.linalg.norm(sol.parts[:, 16:19] - self.centre[n], axis=1) + sol.parts[:, 19]).max())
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
        """The meshes' triangles intersect, or one lies inside the other's closed solid."""
        if fcl.collide(self._place(a, Ta), self._place(b, Tb), self._creq, fcl.CollisionResult()) > 0:
            return True
        return bool(self.inside(a, b, Ta[None], Tb[None])[0])

    def inside(self, a: str, b: str, Fa: np.ndarray, Fb: np.ndarray) -> np.ndarray:
        """(B,) bool: a probe vertex of one link strictly inside the other's closed solid, frames (B, 4, 4) (then all
        of that link is, where the surfaces do not meet); vectorised over the configurations. Only where one
        link's bounding sphere fits in the other's solid's and its centre lies in it are the probes posed."""
        out = np.zeros(len(Fa), dtype=bool)
        for x, y, Fx, Fy in ((a, b, Fa, Fb), (b, a, Fb, Fa)):
            solid = self.solid[y]
            if solid is None or not len(Fa) or self.radius[x] > 2.0 * self.solid_radius[y]:  # x fits in no ball of y
                continue
            cx = Fx[:, :3, :3] @ self.centre[x] + Fx[:, :3, 3]
            cy = Fy[:, :3, :3] @ self.solid_centre[y] + Fy[:, :3, 3]
            k = np.flatnonzero(np.linalg.norm(cx - cy, axis=1) < self.solid_radius[y])
            if not len(k):
                continue
            R = np.swapaxes(Fy[k, :3, :3], 1, 2) @ Fx[k, :3, :3]  # T_y_x, rigid: R_y^T R_x, R_y^T (t_x - t_y)
            t = np.einsum("bji,bj->bi", Fy[k, :3, :3], Fx[k, :3, 3] - Fy[k, :3, 3])
            pts = self.probe[x] @ np.swapaxes(R, 1, 2) + t[:, None, :]
            out[k] |= (solid.depth(pts.reshape(-1, 3))[0] > 0.0).reshape(len(k), -1).any(axis=1)
        return out

    def within(self, a: str, b: str, Ta: np.ndarray, Tb: np.ndarray) -> bool:
        """Triangles in contact, or (margin > 0) closer than the margin (containment: ``inside``, batched)."""
        if fcl.collide(self._place(a, Ta), self._place(b, Tb), self._creq, fcl.CollisionResult()) > 0:
            return True
        if self.margin_m <= 0.0:
            return False
        return fcl.distance(self.objects[a], self.objects[b], self._dreq, fcl.DistanceResult()) < self.margin_m


def _probe_vertices(mesh, count: int = 8) -> np.ndarray:
    """(<= 2 count, 3) vertices of a mesh: evenly spread, and the first of each of its largest components."""
    v = np.asarray(mesh.vertices)
    comps = sorted(trimesh.graph.connected_components(mesh.edges), key=len, reverse=True)[:count] if len(v) else []
    firsts = [int(c[0]) for c in comps if len(c)]
    idx = np.unique(np.concatenate([np.linspace(0, len(v) - 1, min(count, len(v))).astype(int), firsts]).astype(int))
    return v[idx]


def chain_joints(tree: KinematicTree, a: str, b: str) -> frozenset[int]:
    """The actuated joints (q indices) that move links a and b relative to each other: those on the path
    between them through their common ancestor (mimic joints count as their source)."""
    def up(link: int) -> list[int]:
        out = [link]
        while tree.parent[out[-1]] >= 0:
            out.append(int(tree.parent[out[-1]]))
        return out

    pa, pb = up(tree.link_index(a)), up(tree.link_index(b))
    common = set(pa) & set(pb)
    path = [k for k in pa + pb if k not in common]
    return frozenset(int(tree.q_index[k]) for k in path if tree.q_index[k] >= 0)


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
    monitor_margin_m: float | None = None,
    clouds: Mapping[str, np.ndarray] | None = None,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> SelfCollisionPairs:
    """The self-collision pairs of ``robot`` (see the module docstring for the steps).

    margin_m : a pair is "never" only if it never comes within this distance, metres (0: contact, as MoveIt).
    samples : the "never" step's minimum and its window of clear configurations (>= 1). seed : of the random
        configurations. max_samples : the "never" step's cap (>= samples).
    meshes : link_meshes(robot), when the caller has them. cache_dir : a folder for cached results
        (created if missing), keyed by content and parameters; None computes every time.
    monitor_margin_m, clouds : the margin the pairs are monitored at and the link clouds (link -> (n, 3) points,
        link frame): pairs within it in nearly every configuration get a lowered margin (step 3); None: no such step.
    """
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InvalidInput(f"samples: expected an integer >= 1, got {samples!r}")
    if isinstance(max_samples, bool) or not isinstance(max_samples, (int, np.integer)) or max_samples < samples:
        raise InvalidInput(f"max_samples: expected an integer >= samples ({samples}), got {max_samples!r}")
    if isinstance(margin_m, bool) or not isinstance(margin_m, (int, float)) or not (math.isfinite(margin_m) and margin_m >= 0.0):
        raise InvalidInput(f"margin_m: expected a number of metres >= 0, got {margin_m!r}")
    if not (isinstance(always_fraction, (int, float)) and 0.0 < always_fraction <= 1.0):
        raise InvalidInput(f"always_fraction: expected a number in (0, 1], got {always_fraction!r}")
    if monitor_margin_m is not None and clouds is None:
        raise InvalidInput("monitor_margin_m: needs the link clouds (clouds=...)")
    meshes = link_meshes(robot) if meshes is None else meshes
    params = {"samples": int(samples), "seed": int(seed), "margin_m": float(margin_m), "always_fraction": float(always_fraction),
              "monitor_margin_m": None if monitor_margin_m is None else float(monitor_margin_m), "max_samples": int(max_samples)}
    key = _cache_key(robot, meshes, params, clouds) if cache_dir is not None else None
    if key is not None:
        cached = _read_cache(cache_dir, key, robot.name, params)
        if cached is not None:
            _log_result(robot, cached, " (cached)")
            return cached
    t0 = time.perf_counter()
    out = _compute(robot, meshes, clouds, **params)
    result = SelfCollisionPairs(robot.name, *out[:2], elapsed_s=time.perf_counter() - t0, lowered=out[2],
                                samples_drawn=out[3], unsettled=out[4], **params)
    _log_result(robot, result, "")
    if key is not None:
        _write_cache(cache_dir, key, result)
    return result


def _log_result(robot: Robot, r: SelfCollisionPairs, cached: str) -> None:
    n = len(r.checked) + len(r.disabled)
    reasons = ", ".join(f"{sum(x == y for y in r.disabled.values())} {x}" for x in REASONS)
    log.info("%s: %d link pairs: %d monitored, %d disabled (%s); 'never' from %d samples, %d in a row without a new "
             "contact per chain group (each disabled pair in contact in < %.1g of configurations, 95 %% confidence) "
             "in %.2f s%s", robot.path, n, len(r.checked), len(r.disabled), reasons, r.samples_drawn, r.samples,
             3.0 / r.samples, r.elapsed_s, cached)
    if r.lowered:
        log.warning("%s: %d monitored pair(s) within the %g m margin in more than %.0f %% of configurations, monitored at "
                    "a lowered margin instead: %s", robot.path, len(r.lowered), r.monitor_margin_m, 100 * r.always_fraction,
                    ", ".join(f"{a} x {b} {m:g} m" for (a, b), m in r.lowered.items()))
    if r.unsettled:
        log.warning("%s: 'never' stopped at max_samples = %d with pairs still found late in the chain groups of %s: "
                    "their disabled pairs hold a weaker confidence", robot.path, r.max_samples,
                    ", ".join(f"{a} x {b}" for a, b in r.unsettled))


def _compute(robot: Robot, meshes: Mapping[str, LinkMesh], clouds: Mapping[str, np.ndarray] | None, *, samples: int,
             seed: int, margin_m: float, always_fraction: float, monitor_margin_m: float | None, max_samples: int):
    """(checked, disabled, lowered, samples drawn, unsettled groups) as the module docstring's steps decide them."""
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
    lowered = {} if monitor_margin_m is None else _lowered_margins(F, index, enabled(), clouds, monitor_margin_m, limit,
                                                                    always_fraction)
    drawn, unsettled = _never(tree, checker, index, enabled(), seen, rng, samples=samples, max_samples=max_samples)
    for p in enabled():
        if p not in seen:
            disabled[p] = NEVER
    lowered = {p: m for p, m in lowered.items() if p not in disabled}  # a pair never in contact is not monitored at all
    return tuple(enabled()), disabled, lowered, drawn, unsettled


def _never(tree: KinematicTree, checker: _Checker, index: Mapping[str, int], candidates: list[tuple[str, str]],
           seen: set[tuple[str, str]], rng: np.random.Generator, *, samples: int, max_samples: int):
    """Step 4: draw configurations until every chain group settles (``samples`` drawn, and the last ``samples``
    found no new pair of the group) or ``max_samples``; adds the pairs seen to ``seen``. Returns (drawn, one
    pair of each group cut off unsettled)."""
    groups: dict[frozenset[int], list[tuple[str, str]]] = {}
    for p in candidates:
        if p not in seen:
            groups.setdefault(chain_joints(tree, *p), []).append(p)
    clear = {g: 0 for g in groups}  # configurations in a row without a new pair, per group
    lo, hi = tree.sampling_bounds()
    drawn = 0
    while groups and drawn < max_samples:
        k = min(NEVER_BATCH, max_samples - drawn)
        F = tree.frames_batch(rng.uniform(lo, hi, size=(k, tree.dof)), check_limits=False)
        drawn += k
        for g in list(groups):
            left = []
            for a, b in groups[g]:
                if _ever_within(checker, a, b, F[:, index[a]], F[:, index[b]]):
                    seen.add((a, b))
                else:
                    left.append((a, b))
            clear[g] = clear[g] + k if len(left) == len(groups[g]) else 0
            groups[g] = left
            if not left or (drawn >= samples and clear[g] >= samples):
                del groups[g]
    return drawn, tuple(ps[0] for ps in groups.values() if ps)


def _lowered_margins(F: np.ndarray, index: Mapping[str, int], candidates: list[tuple[str, str]],
                     clouds: Mapping[str, np.ndarray], margin_m: float, limit: int, always_fraction: float
                     ) -> dict[tuple[str, str], float]:
    """Pairs within ``margin_m`` in more than ``limit`` of the configurations' frames F (B, n, 4, 4), by the link
    clouds' distances (the kernel's, exact up to the margin): (a, b) -> the distance they keep in all but
    1 - always_fraction of them, rounded down to the mm."""
    from clearance.server.native import _native

    pairs = [p for p in candidates if p[0] in clouds and p[1] in clouds]
    if not pairs:
        return {}
    trees = {n: _native.Tree(np.ascontiguousarray(clouds[n], dtype=np.float64), 4) for n in {x for p in pairs for x in p}}
    B, n = F.shape[0], F.shape[1]
    m = len(pairs)
    out = np.empty((B * m, 2))
    _native.query_batch([trees[a] for a, _ in pairs], [trees[b] for _, b in pairs], np.ascontiguousarray(F.reshape(-1, 4, 4)),
                        n, np.array([index[a] for a, _ in pairs], dtype=np.int64),
                        np.array([index[b] for _, b in pairs], dtype=np.int64), np.full(m, float(margin_m)),
                        np.full((m, 2), -1, dtype=np.int64), out)
    d = out[:, 0].reshape(B, m)
    lowered = {}
    for k, p in enumerate(pairs):
        if int((d[:, k] <= margin_m).sum()) > limit:
            keep = float(np.quantile(d[:, k], 1.0 - always_fraction, method="lower"))
            lowered[p] = max(0.0, math.floor(keep * 1000.0) / 1000.0)
    return lowered


def _count_within(checker: _Checker, a: str, b: str, Fa: np.ndarray, Fb: np.ndarray) -> int:
    """In how many of the configurations the pair is in contact (margin 0) or within the margin."""
    near = np.flatnonzero(checker.sphere_gaps(a, b, Fa, Fb) <= checker.margin_m)
    inside = checker.inside(a, b, Fa[near], Fb[near])
    return int(inside.sum()) + sum(checker.within(a, b, Fa[k], Fb[k]) for k in near[~inside])


def _ever_within(checker: _Checker, a: str, b: str, Fa: np.ndarray, Fb: np.ndarray) -> bool:
    gaps = checker.sphere_gaps(a, b, Fa, Fb)
    near = np.flatnonzero(gaps <= checker.margin_m)
    if checker.inside(a, b, Fa[near], Fb[near]).any():
        return True
    for k in near[np.argsort(gaps[near], kind="stable")]:  # nearest first: a pair that comes close is found soonest
        if checker.within(a, b, Fa[k], Fb[k]):
            return True
    return False


# ------------------------------------------------------------------ cache
def _cache_key(robot: Robot, meshes: Mapping[str, LinkMesh], params: dict, clouds: Mapping[str, np.ndarray] | None) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"version": ALGORITHM_VERSION, "urdf": robot.sha256, **params}, sort_keys=True).encode())
    for name, lm in meshes.items():  # the geometry as loaded: mesh files, origins, scales and primitives
        h.update(name.encode())
        h.update(np.ascontiguousarray(lm.mesh.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(lm.mesh.faces, dtype=np.int64).tobytes())
        if lm.solid is not None:
            h.update(lm.solid.parts.tobytes())
            h.update(lm.solid.planes.tobytes())
    for name in sorted(clouds or {}):  # the lowered margins are measured on them
        h.update(name.encode())
        h.update(np.ascontiguousarray(clouds[name], dtype=np.float64).tobytes())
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
        lowered = {(a, b): float(m) for a, b, m in data["lowered"]}
        unsettled = tuple((a, b) for a, b in data["unsettled"])
        drawn = int(data["samples_drawn"])
        if any(r not in REASONS for r in disabled.values()):
            return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    log.info("self-collision pairs of %s from the cache %s", robot, path)
    return SelfCollisionPairs(robot, checked, disabled, elapsed_s=float(data.get("elapsed_s", 0.0)), lowered=lowered,
                              samples_drawn=drawn, unsettled=unsettled, **params)


def _write_cache(cache_dir, key: str, result: SelfCollisionPairs) -> None:
    folder = os.fspath(cache_dir)
    data = {"key": key, "robot": result.robot, "checked": [list(p) for p in result.checked],
            "disabled": [[a, b, r] for (a, b), r in result.disabled.items()], "elapsed_s": result.elapsed_s,
            "lowered": [[a, b, m] for (a, b), m in result.lowered.items()], "samples_drawn": result.samples_drawn,
            "unsettled": [list(p) for p in result.unsettled]}
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".self_collision-", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f)
        os.replace(tmp, _cache_path(folder, key))
    except OSError as exc:  # a cache that cannot be written costs time at the next start, nothing else
        log.warning("cannot write the self-collision cache in %s: %s", folder, exc)
