"""The robot's own points out of a cloud: containment in its padded links and the shadow behind them, any served robot.

A robot's links are convex pieces built from the server's own link geometry
(the shapes its link clouds come from): a URDF robot's collision elements (its
visual ones for a link without any, as the link clouds) with boxes, cylinders
and spheres kept exact and each mesh as its convex hull; a DH crane's link
meshes (model/meshes.py), each connected part as its hull. Each piece is padded
by ``padding_m`` (per link overridable). A point is removed when

- it is **contained**: inside a padded piece, or on it (spheres, cylinders and
  boxes by their exact distance; a hull by its face planes moved out by the
  padding: a superset of the padded hull, more removed at its edges), or
- it is **shadowed** (when the sensor's origin is known): the segment from the
  origin to the point meets a piece padded by ``shadow_padding_m``, i.e. the
  sensor could only have seen it through the robot (a ghost of a link that
  moved, a mixed pixel at its silhouette), as robot_body_filter does for ROS
  (its padding by default 1 cm, less than the containment's).
  A piece whose shadow shape holds the origin (a camera on the link) is left out
  of the shadow test: every ray would start in it.

Hull pieces have at most MAX_PLANES planes: a hull with more faces keeps the six
axis planes and the spread-out rest of its face normals, each plane moved out
to the hull's farthest vertex (still a superset). The classification runs in C
(server/native/bodyfilter.c: a bounding sphere of the robot, then one per
piece, cull every point far from the robot); the link poses come from the
model's forward kinematics, one set per group of points (a spinning LiDAR's
time blocks: ``classify(points, Q, group=...)``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput

#: Default padding of the crane's links, metres (covers the grabber's free swing, range noise, the coarse meshes).
SELF_PADDING_M = 0.10
#: Default padding of a URDF robot's links, metres (an arm's scale: below its safety distance, above 3 sigma of a
#: depth camera's 1 cm noise).
URDF_PADDING_M = 0.03
#: Default padding of the shadow test, metres: a point seen through a link needs less margin than one near it (the
#: link's silhouette's mixed pixels and the pose's error at the stamp); the containment padding there would take the
#: environment behind the link's padded outline (1.5 % of a depth frame's far points at 3 cm, 0.5 % at 1 cm).
SHADOW_PADDING_M = 0.01
#: Planes of a hull piece at most (the cost of a point near the robot grows with it).
MAX_PLANES = 32
SPHERE, CYLINDER, BOX, POLYTOPE = 0, 1, 2, 3
KEPT, CONTAINED, SHADOWED = 0, 1, 2
_AXES = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


@dataclass(frozen=True, eq=False)
class Piece:
    """One convex piece of a link, in the piece's frame.

    link : the link it belongs to. kind : SPHERE (dims[0] radius), CYLINDER (along z: dims radius, half
    length), BOX (dims half extents) or POLYTOPE (planes (m, 4): unit normal n, offset d, inside n . y <= d).
    T_link_piece : (4, 4) the piece's frame in the link's. source : where it came from, for messages.
    interior : (3,) a point strictly inside a POLYTOPE (the mean of its hull's vertices).
    """

    link: str
    kind: int
    dims: tuple[float, float, float]
    T_link_piece: np.ndarray
    source: str
    planes: np.ndarray | None = None
    interior: np.ndarray | None = None

    def bounds(self, pad_m: float) -> tuple[np.ndarray, float]:
        """(centre (3,) piece frame, radius) of a sphere holding the piece padded by pad_m (both tests' shapes)."""
        a, b, c = self.dims
        if self.kind == SPHERE:
            return np.zeros(3), a + pad_m
        if self.kind == CYLINDER:
            return np.zeros(3), math.hypot(a + pad_m, b + pad_m)
        if self.kind == BOX:
            return np.zeros(3), float(np.linalg.norm(np.asarray(self.dims) + pad_m))
        v = _polytope_vertices(self.planes, self.interior, pad_m)
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        return centre, float(np.linalg.norm(v - centre, axis=1).max()) * (1 + 1e-9) + 1e-9


def _polytope_vertices(planes: np.ndarray, interior: np.ndarray, pad_m: float) -> np.ndarray:
    """(k, 3) the vertices of {y : n . y <= d + pad_m} (bounded: it holds the six axis planes)."""
    from scipy.spatial import HalfspaceIntersection

    hs = np.c_[planes[:, :3], -(planes[:, 3] + pad_m)]
    return HalfspaceIntersection(hs, interior).intersections


def hull_planes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """((m, 4) planes (unit n, d), (3,) an interior point) of the convex hull of (k, 3) vertices, m <= MAX_PLANES;
    None when the vertices are flat (no volume)."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    try:
        hull = ConvexHull(v)
    except (QhullError, ValueError):
        return None
    eq = hull.equations  # n . y + off <= 0 inside
    normals = np.unique(np.round(eq[:, :3], 9), axis=0)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    if len(normals) + 6 > MAX_PLANES:
        normals = _spread(normals, MAX_PLANES - 6)
    normals = np.vstack([_AXES, normals])
    d = (v[hull.vertices] @ normals.T).max(axis=0)  # each plane at the farthest vertex: a superset of the hull
    return np.c_[normals, d], v[hull.vertices].mean(axis=0)


def _spread(normals: np.ndarray, k: int) -> np.ndarray:
    """k of the unit normals, spread out (farthest-point sampling on the sphere, from the first)."""
    chosen = [0]
    dist = 1.0 - normals @ normals[0]
    for _ in range(k - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, 1.0 - normals @ normals[i])
    return normals[chosen]


def _mesh_pieces(link: str, mesh: Any, source: str) -> list[Piece]:
    """A mesh (trimesh, link frame) as one hull piece per connected part (an axis box where a part is flat)."""
    parts = mesh.split(only_watertight=False) if len(mesh.faces) else []
    out = []
    for k, part in enumerate(parts or [mesh]):
        hull = hull_planes(part.vertices)
        if hull is None:  # flat or a line: its axis-aligned box, thickened to a micrometre
            lo, hi = part.vertices.min(axis=0), part.vertices.max(axis=0)
            T = np.eye(4)
            T[:3, 3] = 0.5 * (lo + hi)
            half = np.maximum(0.5 * (hi - lo), 1e-6)
            out.append(Piece(link, BOX, tuple(float(x) for x in half), T, f"{source} part {k} (flat: its box)"))
        else:
            out.append(Piece(link, POLYTOPE, (0.0, 0.0, 0.0), np.eye(4), f"{source} part {k}", *hull))
    return out


def urdf_pieces(robot: Any) -> list[Piece]:
    """The pieces of a URDF robot (model.urdf.Robot): each link's collision elements, its visual ones without any."""
    from clearance.server.model.link_geometry import geometry_mesh

    out: list[Piece] = []
    for link in robot.links:
        geoms = link.collisions or link.visuals
        for g in geoms:
            T = np.asarray(g.T_link_geometry, dtype=np.float64)
            if g.kind == "sphere":
                out.append(Piece(link.name, SPHERE, (float(g.radius_m), 0.0, 0.0), T, g.element))
            elif g.kind == "cylinder":
                out.append(Piece(link.name, CYLINDER, (float(g.radius_m), 0.5 * float(g.length_m), 0.0), T, g.element))
            elif g.kind == "box":
                out.append(Piece(link.name, BOX, tuple(0.5 * float(x) for x in g.size_m), T, g.element))
            else:
                out.extend(_mesh_pieces(link.name, geometry_mesh(g, robot.path), g.element))
    return out


def crane_pieces(model: Any) -> list[Piece]:
    """The pieces of a DH crane (model.kinematics.CraneModel): each link mesh's parts (model/meshes.link_mesh)."""
    from clearance.server.model.meshes import link_mesh

    out: list[Piece] = []
    for link in model.link_names:
        out.extend(_mesh_pieces(link, link_mesh(model, link), f"link {link!r} mesh"))
    return out


def robot_pieces(model: Any) -> list[Piece]:
    """The pieces of any served robot: a UrdfRobot (kind "urdf") or a CraneModel (kind "dh")."""
    kind = getattr(model, "kind", "dh")
    return urdf_pieces(model.robot) if kind == "urdf" else crane_pieces(model)


def default_padding_m(model: Any) -> float:
    """The default padding of a robot's links: SELF_PADDING_M for a DH crane, URDF_PADDING_M for a URDF robot."""
    return URDF_PADDING_M if getattr(model, "kind", "dh") == "urdf" else SELF_PADDING_M


def _check_pad(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise InvalidInput(f"{what}: expected a finite number of metres >= 0, got {v!r}")
    return float(v)


class SelfFilter:
    """Removes a robot's own points from clouds (see the module docstring); any served robot.

    model : a UrdfRobot or a CraneModel (model/robots.py's SceneRobot). padding_m : metres around every
    piece (the containment test); link_padding_m : link -> metres, overriding it per link.
    shadow_padding_m : the shadow test's padding (None: SHADOW_PADDING_M).
    links : the links filtered (default: every link with geometry).
    After each call, ``last_counts`` is (contained, shadowed) and ``origin_inside`` names the pieces the
    origin was in (left out of that call's shadow test).
    """

    def __init__(self, model: Any, *, padding_m: float = SELF_PADDING_M,
                 link_padding_m: Mapping[str, float] | None = None, shadow_padding_m: float | None = None,
                 links: Sequence[str] | None = None) -> None:
        self.model = model
        self.padding_m = _check_pad(padding_m, "self padding_m")
        pieces = robot_pieces(model)
        known = sorted({p.link for p in pieces})
        for name, what in ((links or (), "links"), ((link_padding_m or {}).keys(), "link_padding_m")):
            bad = [n for n in name if n not in known]
            if bad:
                raise InvalidInput(f"self-filter {what}: robot {model.name!r} has no link with geometry named "
                                   f"{', '.join(map(repr, bad))}; those with geometry: {', '.join(known)}")
        if links is not None:
            pieces = [p for p in pieces if p.link in set(links)]
        self.pieces = tuple(pieces)
        self.link_padding_m = {k: _check_pad(v, f"self padding of link {k!r}")
                               for k, v in (link_padding_m or {}).items()}
        self.shadow_padding_m = None if shadow_padding_m is None else _check_pad(shadow_padding_m, "shadow padding_m")
        self.links = tuple(dict.fromkeys(p.link for p in self.pieces))
        self._piece_link = np.array([self.links.index(p.link) for p in self.pieces], dtype=np.int64)
        self._T_link_piece = np.array([p.T_link_piece for p in self.pieces]).reshape(-1, 4, 4)
        self._build_tables()
        self.last_counts = (0, 0)
        self.origin_inside: tuple[str, ...] = ()

    # -------------------------------------------------------------- pickling (a worker process gets a copy)
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        model = state.pop("model")
        if getattr(model, "kind", "dh") == "urdf":  # the kinematics only: a URDF robot's tree, as its fields
            import dataclasses

            tree = model.tree
            fields = {f.name: getattr(tree, f.name) for f in dataclasses.fields(tree) if f.init}
            fields["mimic_joints"] = dict(fields["mimic_joints"])
            state["_urdf_tree"] = (model.name, fields)
        else:
            state["_dh_model"] = model
        return state

    def __setstate__(self, state: dict) -> None:
        tree = state.pop("_urdf_tree", None)
        model = state.pop("_dh_model", None)
        self.__dict__.update(state)
        if tree is not None:
            from clearance.server.model.tree_kinematics import KinematicTree

            model = _TreeModel(tree[0], KinematicTree(**tree[1]))
        self.model = model

    def pad_of(self, link: str) -> tuple[float, float]:
        """(containment, shadow) padding of a link, metres."""
        pc = self.link_padding_m.get(link, self.padding_m)
        return pc, SHADOW_PADDING_M if self.shadow_padding_m is None else self.shadow_padding_m

    def _build_tables(self) -> None:
        shape, planes, centre, radius = [], [], [], []
        n_planes = 0
        for p in self.pieces:
            pc, ps = self.pad_of(p.link)
            m = 0 if p.planes is None else len(p.planes)
            shape.append([p.kind, *p.dims, pc, ps, n_planes if m else 0, m])
            if m:
                planes.append(p.planes)
                n_planes += m
            c, r = p.bounds(max(pc, ps))
            centre.append(c)
            radius.append(r)
        self._shape = np.ascontiguousarray(np.array(shape, dtype=np.float64).reshape(-1, 8))
        self._planes = np.ascontiguousarray(np.vstack(planes) if planes else np.zeros((0, 4)))
        self._centre = np.c_[np.array(centre).reshape(-1, 3), np.ones(len(centre))]  # (P, 4) homogeneous, piece frame
        self._radius = np.array(radius, dtype=np.float64)

    # -------------------------------------------------------------- poses
    def link_frames(self, Q: np.ndarray) -> np.ndarray:
        """T_world_link (G, L, 4, 4) of the filtered links (``links`` order) for joint states Q (G, dof)."""
        Q = np.asarray(Q, dtype=np.float64).reshape(-1, self.model.dof)
        if getattr(self.model, "kind", "dh") == "urdf":
            tree = self.model.tree
            idx = [tree.link_index(n) for n in self.links]
            return tree.frames_batch(Q, check_limits=False)[:, idx]  # measured states may pass a limit a little
        return np.array([[poses[n] for n in self.links] for poses in (self.model.link_poses(q) for q in Q)])

    def placed(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The kernel's (pose (G, P, 12), sphere (G, P, 4)) for joint states Q (G, dof), world frame."""
        F = self.link_frames(Q)[:, self._piece_link] @ self._T_link_piece  # (G, P, 4, 4) T_world_piece
        pose = np.concatenate([F[:, :, :3, :3].reshape(len(F), -1, 9), F[:, :, :3, 3]], axis=2)
        c = np.einsum("gpij,pj->gpi", F[:, :, :3, :], self._centre)
        r = np.broadcast_to(self._radius[None, :, None], (len(F), len(self.pieces), 1))
        sphere = np.concatenate([c, r], axis=2)
        return np.ascontiguousarray(pose), np.ascontiguousarray(sphere)

    # -------------------------------------------------------------- filtering
    def classify(self, points_world: np.ndarray, q: Any, *, origin_world: Any = None,
                 group: np.ndarray | None = None) -> np.ndarray:
        """(n,) uint8 codes KEPT, CONTAINED or SHADOWED of (n, 3) float64 world points.

        q : (dof,) one joint state, or (G, dof) one per group with ``group`` (n,) int in [0, G) naming each
        point's. origin_world : (3,) the sensor's origin, metres (None: no shadow test).
        """
        from clearance.server.native import _native

        pts = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 3)
        Q = np.asarray(q, dtype=np.float64)
        Q = Q.reshape(1, -1) if Q.ndim == 1 else Q
        if Q.ndim != 2 or Q.shape[1] != self.model.dof or (group is None and len(Q) != 1) or not len(Q):
            raise InvalidInput(f"self-filter q: expected ({self.model.dof},) or (G, {self.model.dof}) with a group "
                               f"per point, got shape {np.shape(q)}")
        order, bounds = _group_order(group, len(Q), len(pts))
        origin = None if origin_world is None else np.ascontiguousarray(origin_world, dtype=np.float64).reshape(3)
        pose, sphere = self.placed(Q)
        out = np.empty(len(pts), dtype=np.uint8)
        inside = np.zeros((len(Q), len(self.pieces)), dtype=np.uint8)
        self.last_counts = _native.body_filter(len(pts), len(Q), len(self.pieces), len(self._planes), pts, pose, sphere,
                                               self._shape, self._planes, origin, order, bounds, out, inside)
        self.origin_inside = tuple(self.pieces[k].source for k in np.flatnonzero(inside.any(axis=0)))
        return out

    def mask(self, points_world: np.ndarray, q: Any, *, origin_world: Any = None,
             group: np.ndarray | None = None) -> np.ndarray:
        """(n,) bool: True for the points that are not the robot's at q (see classify)."""
        return self.classify(points_world, q, origin_world=origin_world, group=group) == KEPT

    def apply(self, points_world: np.ndarray, q: Any, *, origin_world: Any = None,
              group: np.ndarray | None = None) -> np.ndarray:
        """(m, 3) float64: the points kept (see classify)."""
        pts = np.asarray(points_world, dtype=np.float64)
        return pts[self.mask(pts, q, origin_world=origin_world, group=group)]


def _group_order(group: np.ndarray | None, n_groups: int, n: int) -> tuple[np.ndarray | None, np.ndarray]:
    """The kernel's (order (n,) int64 or None, bounds (G + 1,) int64): the points sorted by group, stably."""
    if group is None:
        return None, np.array([0, n], dtype=np.int64)
    g = np.asarray(group).reshape(-1)
    if len(g) != n or (n and (g.min() < 0 or g.max() >= n_groups)):
        raise InvalidInput(f"self-filter group: expected {n} group numbers in [0, {n_groups}), got shape {g.shape}"
                           + (f" from {g.min()} to {g.max()}" if len(g) else ""))
    order = np.argsort(g, kind="stable").astype(np.int64, copy=False)
    bounds = np.searchsorted(g[order], np.arange(n_groups + 1)).astype(np.int64)
    return order, bounds


@dataclass(frozen=True, eq=False)
class _TreeModel:
    """What a SelfFilter uses of a URDF robot once it crossed to another process: its name and kinematic tree."""

    name: str
    tree: Any
    kind: str = "urdf"

    @property
    def dof(self) -> int:
        return self.tree.dof
