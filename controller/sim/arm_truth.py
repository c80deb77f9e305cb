"""Ground truth for a URDF arm: signed clearance of every monitored pair against the TRUE geometry.

Not the clouds: each link's ``<collision>`` elements as python-fcl shapes (box,
cylinder and sphere as exact primitives; a mesh as the convex hulls of its
connected parts, as the crane's truth does), and the world clouds' solids
(server.model.solids: boxes, upright cylinders) as exact primitives. Distances
are signed (negative: penetration depth, FCL's GJK/EPA on convex solids), per
pair the smallest over the shapes of its two sides: link–environment and
link–link pairs alike.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import fcl
import numpy as np

from clearance.controller.sim.groundtruth import convex_parts


def _transform(T: np.ndarray) -> Any:
    return fcl.Transform(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def geometry_shapes(g: Any, file: str) -> list[tuple[Any, np.ndarray]]:
    """(fcl geometry, T_link_shape (4, 4)) of one URDF collision element (server.model.urdf.Geometry)."""
    T = np.asarray(g.T_link_geometry, dtype=float)
    if g.kind == "box":
        return [(fcl.Box(*np.asarray(g.size_m, dtype=float)), T)]
    if g.kind == "cylinder":
        return [(fcl.Cylinder(float(g.radius_m), float(g.length_m)), T)]
    if g.kind == "sphere":
        return [(fcl.Sphere(float(g.radius_m)), T)]
    from clearance.server.model.link_geometry import geometry_mesh

    return [(c, np.eye(4)) for c in convex_parts(geometry_mesh(g, file))]  # the mesh comes with its origin applied


def solid_shape(s: Any) -> tuple[Any, np.ndarray]:
    """(fcl geometry, T_world_shape) of a server.model.solids.Solid."""
    if s.kind == "box":
        return fcl.Box(*np.asarray(s.size_m, dtype=float)), s.T_world_solid
    return fcl.Cylinder(float(s.radius_m), float(s.height_m)), s.T_world_solid


class ArmTruth:
    """Signed clearance of pairs between an arm's links and world solids.

    link_poses : q -> {link: T_world_link}. links : link name -> [(fcl geometry, T_link_shape)].
    world : world cloud name -> [(fcl geometry, T_world_shape)]. pairs : (a, b) names of either kind.
    """

    def __init__(self, link_poses: Any, links: Mapping[str, Sequence[tuple[Any, np.ndarray]]],
                 world: Mapping[str, Sequence[tuple[Any, np.ndarray]]], pairs: Sequence[tuple[str, str]]) -> None:
        self._poses = link_poses
        self.pairs = tuple((str(a), str(b)) for a, b in pairs)
        for a, b in self.pairs:
            for n in (a, b):
                if n not in links and n not in world:
                    raise ValueError(f"truth pair ({a}, {b}): {n!r} is neither a link with geometry nor a world solid")
        self._links = {n: [(fcl.CollisionObject(g, fcl.Transform()), np.asarray(T)) for g, T in parts]
                       for n, parts in links.items() if any(n in p for p in self.pairs)}
        self._world = {n: [fcl.CollisionObject(g, _transform(np.asarray(T))) for g, T in parts] for n, parts in world.items()}
        self._req = fcl.DistanceRequest(enable_nearest_points=False, enable_signed_distance=True)

    @property
    def pair_names(self) -> tuple[str, ...]:
        """"a:b" per pair."""
        return tuple(f"{a}:{b}" for a, b in self.pairs)

    def move_world(self, name: str, T_world_shapes: Sequence[np.ndarray]) -> None:
        """Place world cloud ``name``'s shapes anew (a moving obstacle): one (4, 4) pose per shape."""
        objs = self._world[name]
        if len(T_world_shapes) != len(objs):
            raise ValueError(f"move_world({name!r}): expected {len(objs)} poses, got {len(T_world_shapes)}")
        for o, T in zip(objs, T_world_shapes):
            o.setTransform(_transform(np.asarray(T, dtype=float)))

    def _objects(self, name: str) -> list[Any]:
        w = self._world.get(name)
        return w if w is not None else [o for o, _ in self._links[name]]

    def clearances(self, q: Sequence[float]) -> np.ndarray:
        """(m,) signed distance per pair at joints q (the arm's controlled joints), metres."""
        P = self._poses(q)
        for name, parts in self._links.items():
            T_link = P[name]
            for o, T in parts:
                o.setTransform(_transform(T_link @ T))
        out = np.empty(len(self.pairs))
        for i, (a, b) in enumerate(self.pairs):
            d = math.inf
            for oa in self._objects(a):
                for ob in self._objects(b):
                    d = min(d, fcl.distance(oa, ob, self._req, fcl.DistanceResult()))
            out[i] = d
        return out


def arm_truth(setup: Any, *, extra_world: Mapping[str, Sequence[Any]] | None = None,
              pairs: Sequence[tuple[str, str]] | None = None) -> ArmTruth:
    """The ground truth of an ArmSetup (controller.arm_scene): its monitored pairs (or ``pairs``) whose both
    sides have a true geometry (links with collision elements, world clouds made of solids; extra_world:
    name -> solids, e.g. an obstacle put at run time)."""
    from clearance.server.model.link_geometry import link_meshes  # noqa: F401  (trimesh: meshes only when needed)
    from clearance.server.model.urdf import load_urdf

    model = load_urdf(setup.urdf_path, package_paths=setup.package_paths)
    links = {}
    for link in model.links:
        geoms = link.collisions or link.visuals
        if geoms:
            links[link.name] = [s for g in geoms for s in geometry_shapes(g, model.path)]
    solids = dict(setup.world)
    solids.update(extra_world or {})
    world = {n: [solid_shape(s) for s in ss] for n, ss in solids.items()}
    wanted = [(a, b) for a, b, _ in setup.pairs] if pairs is None else list(pairs)
    pairs = [(a, b) for a, b in wanted if (a in links or a in world) and (b in links or b in world)]
    return ArmTruth(setup.kin.link_poses, links, world, pairs)
