"""Ground truth for the simulator and the report: clearance against the TRUE geometry.

Not the scanned cloud: the box obstacle as a solid box, the floor as a solid
half-space (a large slab under z = 0), and the crane links and the grabber as
their meshes (clearance.server.model.meshes, the same meshes the server's clouds are
sampled from), each split into convex parts. Distances are signed (negative:
penetration depth, FCL's GJK/EPA on convex solids), so a part fully inside the
box is a contact too.

The environment source is pluggable: ``GroundTruth(..., environment=[...])``
takes any list of (name, fcl geometry, T_world_geometry) solids; the default
is ``box_and_floor(BoxObstacle())``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import fcl
import numpy as np

from clearance.server.model.kinematics import CraneModel, link_poses

#: Name of the world-frame environment in pair names (the scene's cloud name).
ENVIRONMENT = "environment"
#: The floor slab's half size in x and y, and its thickness, metres.
FLOOR_HALF_M = 50.0
FLOOR_THICKNESS_M = 1.0


@dataclass(frozen=True)
class Solid:
    """One convex solid of the true world geometry.

    geometry : an fcl collision geometry in its own frame; T_world : (4, 4) its pose.
    """

    name: str
    geometry: Any
    T_world: np.ndarray


def box_and_floor(box: Any, *, floor: bool = True) -> list[Solid]:
    """The paper's world: ``box`` (a scenario.BoxObstacle, lo / hi corners) and the floor z <= 0."""
    lo, hi = np.asarray(box.lo, dtype=float), np.asarray(box.hi, dtype=float)
    T = np.eye(4)
    T[:3, 3] = (lo + hi) / 2.0
    out = [Solid("box", fcl.Box(*(hi - lo)), T)]
    if floor:
        Tf = np.eye(4)
        Tf[2, 3] = -FLOOR_THICKNESS_M / 2.0
        out.append(Solid("floor", fcl.Box(2 * FLOOR_HALF_M, 2 * FLOOR_HALF_M, FLOOR_THICKNESS_M), Tf))
    return out


def convex_parts(mesh: Any) -> list[Any]:
    """fcl.Convex solids: the convex hulls of the connected parts of a trimesh mesh."""
    parts = mesh.split(only_watertight=False) if len(mesh.faces) else []
    out = []
    for part in parts or [mesh]:
        h = part.convex_hull
        faces = np.hstack([np.full((len(h.faces), 1), 3), h.faces]).ravel()
        out.append(fcl.Convex(np.asarray(h.vertices, dtype=float), len(h.faces), faces))
    return out


def _transform(T: np.ndarray) -> Any:
    return fcl.Transform(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


class GroundTruth:
    """Signed clearance of collision pairs between crane parts and the environment.

    model : the crane. pairs : (a, b) names: crane links (model.link_names) or
    ENVIRONMENT. environment : the world's solids (default: the paper's box and
    floor). meshes : link name -> trimesh (default: clearance.server.meshes.link_mesh).
    """

    def __init__(self, model: CraneModel, pairs: Sequence[tuple[str, str]], *, environment: Sequence[Solid] | None = None,
                 box: Any = None, meshes: dict | None = None) -> None:
        from clearance.server.model.meshes import link_mesh
        from clearance.server.model.scenario import BoxObstacle

        self.model = model
        self.pairs = tuple((str(a), str(b)) for a, b in pairs)
        env = list(environment) if environment is not None else box_and_floor(box or BoxObstacle())
        self._env = [fcl.CollisionObject(s.geometry, _transform(s.T_world)) for s in env]
        self.environment = env
        names = {n for pair in self.pairs for n in pair if n != ENVIRONMENT}
        self._parts: dict[str, list[Any]] = {}
        for n in sorted(names):
            mesh = (meshes or {}).get(n) or link_mesh(model, n)
            self._parts[n] = [fcl.CollisionObject(g, fcl.Transform()) for g in convex_parts(mesh)]
        self._req = fcl.DistanceRequest(enable_nearest_points=False, enable_signed_distance=True)

    @property
    def pair_names(self) -> tuple[str, ...]:
        """"a:b" per pair."""
        return tuple(f"{a}:{b}" for a, b in self.pairs)

    def move_environment(self, name: str, T_world: np.ndarray) -> None:
        """Place the environment's solid ``name`` at T_world (4, 4) (a moving obstacle); KeyError naming the
        solids when there is none of that name."""
        for s, o in zip(self.environment, self._env):
            if s.name == name:
                o.setTransform(_transform(np.asarray(T_world, dtype=float)))
                return
        raise KeyError(f"no environment solid named {name!r}; known: {[s.name for s in self.environment]}")

    def clearances(self, q: Sequence[float]) -> np.ndarray:
        """(m,) signed distance per pair at joints q, metres (negative: penetration depth)."""
        T = link_poses(self.model, q)
        for name, objs in self._parts.items():
            tf = _transform(T[name])
            for o in objs:
                o.setTransform(tf)
        out = np.empty(len(self.pairs))
        for i, (a, b) in enumerate(self.pairs):
            A = self._parts[a] if a != ENVIRONMENT else self._env
            B = self._parts[b] if b != ENVIRONMENT else self._env
            d = math.inf
            for oa in A:
                for ob in B:
                    res = fcl.DistanceResult()
                    d = min(d, fcl.distance(oa, ob, self._req, res))
            out[i] = d
        return out


class ContactTracker:
    """Contact episodes per pair from a stream of clearances: start, deepest penetration, end."""

    def __init__(self, pair_names: Sequence[str]) -> None:
        self.names = tuple(pair_names)
        self.in_contact = np.zeros(len(self.names), dtype=bool)
        self.depth = np.zeros(len(self.names))
        self.episodes: list[dict] = []  # {"pair", "t_start_s", "t_end_s", "depth_m"}
        self._open: dict[int, dict] = {}

    def update(self, t_s: float, clearance_m: np.ndarray) -> list[tuple[str, str, float]]:
        """Feed one sample; returns the events it caused: (kind, pair, depth_m)."""
        events = []
        now = clearance_m <= 0.0
        for i in np.flatnonzero(now | self.in_contact):
            name = self.names[i]
            if now[i]:
                depth = float(-clearance_m[i])
                if not self.in_contact[i]:
                    ep = {"pair": name, "t_start_s": t_s, "t_end_s": None, "depth_m": depth}
                    self._open[i] = ep
                    self.episodes.append(ep)
                    events.append(("contact_start", name, depth))
                ep = self._open[i]
                ep["depth_m"] = max(ep["depth_m"], depth)
            else:
                ep = self._open.pop(i)
                ep["t_end_s"] = t_s
                events.append(("contact_end", name, ep["depth_m"]))
        self.in_contact = now
        return events


# ------------------------------------------------------------------ from a scene file
def truth_from_scene(table: dict, robot: str = "crane") -> GroundTruth:
    """Ground truth for a scene: its pairs between the robot's links and its environment.

    The environment's true solids are the box (and the floor) that its
    ``environment_grid`` cloud table describes; pairs naming other world clouds
    are left out (no true geometry known for them).
    """
    from clearance.server.model.scenario import BoxObstacle
    from clearance.server.scene import robot_from_scene

    model = robot_from_scene(table, robot)
    clouds = table.get("clouds", {})
    link_of = {}
    for name, c in clouds.items():
        if c.get("robot") == robot:
            gen = str(c.get("generate", ""))
            link_of[name] = c.get("link") or (gen[5:] if gen.startswith("link:") else
                                              (model.grabber.name if gen == "grabber" and model.grabber else None))
    env = clouds.get(ENVIRONMENT, {})
    box0 = BoxObstacle()
    box = BoxObstacle(tuple(env.get("box_centre_xy_m", box0.centre_xy_m)), tuple(env.get("box_size_m", box0.size_m)))
    pairs = []
    for p in table.get("pairs", []):
        a, b = p["a"], p["b"]
        na = link_of.get(a, ENVIRONMENT if a == ENVIRONMENT else None)
        nb = link_of.get(b, ENVIRONMENT if b == ENVIRONMENT else None)
        if na is not None and nb is not None:
            pairs.append((na, nb))
    return GroundTruth(model, pairs, box=box)
