"""A real-CAD arm for the benchmarks: a URDF of pybullet_data, its link clouds, pairs, environment and poses.

Until the URDF model layer (server/model/urdf*) is merged, this one module
holds what the benchmarks need of a URDF robot, kept small so it can be
swapped for that layer: a URDF tree walk (fixed / revolute / continuous /
prismatic joints, mimic), batched forward kinematics in numpy (checked against
pybullet in tests/server/bench/test_arm_case.py), link clouds sampled from the
collision meshes (trimesh, Poisson-disk), the self pairs (links at least two
joints apart, links without geometry contracted as MoveIt does), a generated
table / box / post environment, and the per-joint sweep radii a certified
motion check needs (engine/motion.py).

Frames: ``T_world_<link>`` = T_world_base @ FK; the URDF root link's frame is
the robot base, placed at the world origin. Angles in rad, lengths in m.
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from clearance.proto.errors import InvalidInput

#: Built-in arms: name -> URDF path inside pybullet_data.
ARMS = {
    "iiwa": "kuka_iiwa/model.urdf",
    "panda": "franka_panda/panda.urdf",
    "xarm6": "xarm/xarm6_robot.urdf",
}
#: The controller's influence distance of the arm scenes (rho_0 of eqs 4-5) for
#: link-environment pairs: the engine's range, so every distance the controller uses is exact.
ARM_RANGE_M = 0.3
#: The influence distance of the self pairs (links of one arm, 2 cm margin): each
#: self pair's own range (DistanceEngine.set_pair_ranges).
SELF_RANGE_M = 0.1
#: Safety distances: link-environment and link-link.
ENV_MARGIN_M = 0.05
SELF_MARGIN_M = 0.02
#: Points per link cloud (about: Poisson-disk spacing chosen from the mesh area).
LINK_POINTS = 1000
#: Environment surface spacing, metres.
ENV_SPACING_M = 0.02
ENVIRONMENT = "environment"


def pybullet_data_path() -> str:
    """The folder of pybullet_data (the [bench] extra installs pybullet)."""
    try:
        import pybullet_data
    except ImportError:
        raise InvalidInput("the arm benchmarks need pybullet's data: pip install 'clearance[bench]'") from None
    return pybullet_data.getDataPath()


# ------------------------------------------------------------------ the URDF tree
def _floats(s: str | None, default: tuple) -> np.ndarray:
    return np.array(default if s is None else [float(x) for x in s.split()], dtype=np.float64)


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF rpy (fixed axes X, Y, Z): R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(el: ET.Element | None) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        T[:3, :3] = _rpy(*_floats(el.get("rpy"), (0, 0, 0)))
        T[:3, 3] = _floats(el.get("xyz"), (0, 0, 0))
    return T


@dataclass(frozen=True)
class UJoint:
    """One URDF joint. origin : (4, 4) T_parent_joint; axis : (3,) unit, joint frame."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    mimic: tuple[str, float, float] | None  # (source joint, multiplier, offset)


@dataclass(frozen=True)
class UMesh:
    """A collision mesh of a link: resolved file, (4, 4) T_link_mesh, (3,) scale."""

    path: str
    origin: np.ndarray
    scale: np.ndarray


def _mesh_path(filename: str, urdf_dir: str) -> str:
    rest = filename[len("package://"):] if filename.startswith("package://") else filename
    for cand in (os.path.join(urdf_dir, rest), os.path.join(urdf_dir, rest.partition("/")[2])):
        if os.path.isfile(cand):
            return cand
    raise InvalidInput(f"URDF mesh {filename!r}: no such file under {urdf_dir}")


def parse_urdf(path: str) -> tuple[str, list[UJoint], dict[str, list[UMesh]]]:
    """(root link, joints parent before child, link -> collision meshes) of a trusted URDF file."""
    root = ET.parse(path).getroot()
    d = os.path.dirname(os.path.abspath(path))
    meshes: dict[str, list[UMesh]] = {}
    for link in root.findall("link"):
        ms = []
        for col in link.findall("collision"):
            m = col.find("geometry/mesh")
            if m is None:
                raise InvalidInput(f"{path}: link {link.get('name')!r}: only mesh collision geometry is supported")
            ms.append(UMesh(_mesh_path(m.get("filename"), d), _origin(col.find("origin")), _floats(m.get("scale"), (1, 1, 1))))
        meshes[link.get("name")] = ms
    joints = []
    for j in root.findall("joint"):
        lim, mim, ax = j.find("limit"), j.find("mimic"), j.find("axis")
        axis = _floats(ax.get("xyz") if ax is not None else None, (1, 0, 0))
        t = j.get("type")
        if t not in ("fixed", "revolute", "continuous", "prismatic"):
            raise InvalidInput(f"{path}: joint {j.get('name')!r}: unsupported type {t!r}")
        lo, hi = (-math.pi, math.pi) if t == "continuous" else (0.0, 0.0)
        if lim is not None and t in ("revolute", "prismatic"):
            lo, hi = float(lim.get("lower", 0)), float(lim.get("upper", 0))
        joints.append(UJoint(
            j.get("name"), t, j.find("parent").get("link"), j.find("child").get("link"), _origin(j.find("origin")),
            axis / np.linalg.norm(axis) if t != "fixed" else axis, lo, hi,
            None if mim is None else (mim.get("joint"), float(mim.get("multiplier", 1)), float(mim.get("offset", 0))),
        ))
    children = {j.child for j in joints}
    roots = [n for n in meshes if n not in children]
    if len(roots) != 1:
        raise InvalidInput(f"{path}: expected one root link, got {roots}")
    order, frontier = [], [roots[0]]
    while frontier:  # breadth first: a parent's frame before its children's
        p = frontier.pop(0)
        for j in joints:
            if j.parent == p:
                order.append(j)
                frontier.append(j.child)
    return roots[0], order, meshes


def _rotations(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(B, 4, 4) rotations by theta (B,) about a unit axis (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(theta), np.sin(theta)
    C = 1.0 - c
    M = np.zeros(theta.shape + (4, 4))
    M[:, 0, 0], M[:, 0, 1], M[:, 0, 2] = c + x * x * C, x * y * C - z * s, x * z * C + y * s
    M[:, 1, 0], M[:, 1, 1], M[:, 1, 2] = y * x * C + z * s, c + y * y * C, y * z * C - x * s
    M[:, 2, 0], M[:, 2, 1], M[:, 2, 2] = z * x * C - y * s, z * y * C + x * s, c + z * z * C
    M[:, 3, 3] = 1.0
    return M


# ------------------------------------------------------------------ sampling
def poisson_sample(mesh: Any, spacing_m: float, seed: int = 0, oversample: int = 30) -> np.ndarray:
    """Surface points of a trimesh, no two closer than spacing_m, covering it to about 1.1 spacing_m."""
    import trimesh
    from scipy.spatial import cKDTree

    n = int(oversample * mesh.area / spacing_m**2) + 100
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    tree = cKDTree(pts)
    alive = np.ones(n, bool)
    keep = []
    for i in range(n):  # greedy sequential Poisson disk over dense candidates
        if alive[i]:
            keep.append(i)
            alive[tree.query_ball_point(pts[i], spacing_m)] = False
    return np.ascontiguousarray(pts[keep], dtype=np.float64)


def link_cloud(meshes: list[UMesh], n_points: int, seed: int) -> np.ndarray | None:
    """About n_points surface points of a link's collision meshes, link frame (None: no geometry)."""
    import trimesh

    parts = []
    for m in meshes:
        tm = trimesh.load(m.path, force="mesh")
        tm.apply_scale(m.scale)
        tm.apply_transform(m.origin)
        parts.append(tm)
    if not parts:
        return None
    mesh = trimesh.util.concatenate(parts)
    # Poisson-disk count ~ 0.59 A / d^2 (measured on these meshes)
    return poisson_sample(mesh, math.sqrt(0.59 * mesh.area / n_points), seed=seed)


def table_box_post(spacing_m: float = ENV_SPACING_M, seed: int = 0) -> np.ndarray:
    """The arm scenes' environment, world frame: a table in front of the robot, a box on it, a post beside it.

    Table: top 0.8 x 1.2 m at z = 0.10 m (4 cm thick, four 5 cm legs down to
    z = -0.6 m), its near edge 0.35 m in front of the base; a 0.2 x 0.3 x 0.25 m
    box on it; a post (radius 4 cm, 1.4 m tall) at (-0.35, 0.45). Surface
    points no closer than spacing_m.
    """
    import trimesh

    def box(ext, xyz):
        b = trimesh.creation.box(extents=ext)
        b.apply_translation(xyz)
        return b

    parts = [box((0.8, 1.2, 0.04), (0.75, 0.0, 0.08)), box((0.2, 0.3, 0.25), (0.6, 0.25, 0.225))]
    for x in (0.4, 1.1):
        for y in (-0.55, 0.55):
            parts.append(box((0.05, 0.05, 0.66), (x, y, -0.27)))
    post = trimesh.creation.cylinder(radius=0.04, height=1.4, sections=48)
    post.apply_translation((-0.35, 0.45, 0.1))
    parts.append(post)
    return poisson_sample(trimesh.util.concatenate(parts), spacing_m, seed=seed)


# ------------------------------------------------------------------ the case
@dataclass(eq=False)
class ArmCase:
    """A URDF arm with link clouds, pairs and an environment, as the benchmarks use it.

    links : names of the links that carry geometry (their clouds' names too).
    clouds : link -> (n, 3) float64 points in the link frame; plus ENVIRONMENT (world).
    pairs : (a, b, margin_m): every link with the environment, then the self pairs.
    actuated : the configuration's joints (non-fixed, non-mimic), document order;
        lower, upper : (dof,) their limits.
    """

    name: str
    urdf_path: str
    root: str
    joints: list[UJoint]
    links: tuple[str, ...]
    clouds: dict[str, np.ndarray]
    pairs: list[tuple[str, str, float]]
    actuated: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    range_m: float = ARM_RANGE_M
    _slot: dict = field(default_factory=dict, repr=False)

    @property
    def dof(self) -> int:
        return len(self.actuated)

    def joint_values(self, Q: np.ndarray) -> dict[str, np.ndarray]:
        """joint name -> (B,) value of every moving joint (mimic ones from their source)."""
        vals = {n: Q[:, i] for i, n in enumerate(self.actuated)}
        for j in self.joints:
            if j.mimic is not None:
                src, mul, off = j.mimic
                vals[j.name] = mul * vals[src] + off
        return vals

    def fk(self, Q: Any) -> np.ndarray:
        """(B, len(links), 4, 4) T_world_<link> of every geometry link for Q (B, dof)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        if Q.shape[1] != self.dof:
            raise InvalidInput(f"q of {self.name}: expected {self.dof} values, got shape {Q.shape}")
        B = len(Q)
        vals = self.joint_values(Q)
        frames = {self.root: np.broadcast_to(np.eye(4), (B, 4, 4))}
        for j in self.joints:  # T_world_child = T_world_parent T_origin M(q)
            T = frames[j.parent] @ j.origin
            if j.type in ("revolute", "continuous"):
                T = T @ _rotations(j.axis, vals[j.name])
            elif j.type == "prismatic":
                T = T.copy()
                T[:, :3, 3] += (T[:, :3, :3] @ j.axis) * vals[j.name][:, None]
            frames[j.child] = T
        return np.ascontiguousarray(np.stack([frames[n] for n in self.links], axis=1))

    def poses(self, q: Any) -> dict[str, np.ndarray]:
        """cloud name -> T_world_<link> (4, 4) for one configuration q (dof,): DistanceEngine.query's poses."""
        F = self.fk(q)[0]
        return {n: F[i] for i, n in enumerate(self.links)}

    @cached_property
    def sweep_radii(self) -> dict[str, np.ndarray]:
        """link -> (dof,) r_j: a move dq of the configuration moves no point of the link farther than sum_j r_j |dq_j|.

        Revolute joint j: r_j bounds the distance of the link's points from
        j's axis in every configuration: the lengths of the joint origins
        between j and the link, plus the link cloud's radius about its frame
        (rotations keep lengths; a prismatic joint in between adds its largest
        stroke). Prismatic joint j: r_j = 1 (it translates the link rigidly).
        A mimic joint adds |multiplier| times its own bound to its source's.
        """
        by_child = {j.child: j for j in self.joints}
        col = {n: i for i, n in enumerate(self.actuated)}
        out = {}
        for link in self.links:
            r = np.zeros(self.dof)
            reach = float(np.linalg.norm(self.clouds[link], axis=1).max())  # from the link frame's origin
            name = link
            while name in by_child:
                j = by_child[name]
                if j.type != "fixed":
                    src, mul = (j.mimic[0], abs(j.mimic[1])) if j.mimic else (j.name, 1.0)
                    r[col[src]] += mul * (1.0 if j.type == "prismatic" else reach)
                # from the parent joint's axis point: this joint's origin offset, and its stroke
                reach += float(np.linalg.norm(j.origin[:3, 3]))
                if j.type == "prismatic":
                    reach += max(abs(j.lower), abs(j.upper))
                name = j.parent
            out[link] = r
        return out

    # ------------------------------------------------------------ configurations
    def random_configurations(self, n: int, seed: int) -> np.ndarray:
        """(n, dof) uniform within the joint limits: a sampling planner's view."""
        rng = np.random.default_rng(seed)
        return self.lower + rng.random((n, self.dof)) * (self.upper - self.lower)

    def trajectory(self, n: int, seed: int, *, rate_hz: float = 100.0, v_max: float = 1.0) -> np.ndarray:
        """(n, dof) a smooth 100 Hz path: minimum-jerk legs between random waypoints (a controller's view).

        Waypoints are drawn within the middle 80 % of each joint's range; each
        leg lasts long enough that no joint exceeds v_max rad/s (m/s).
        """
        rng = np.random.default_rng(seed)
        mid, half = (self.lower + self.upper) / 2, 0.4 * (self.upper - self.lower)
        out, q = [], mid + (2 * rng.random(self.dof) - 1) * half
        while sum(len(o) for o in out) < n:
            nxt = mid + (2 * rng.random(self.dof) - 1) * half
            # min-jerk peak speed is 1.875 delta / T
            steps = max(2, int(math.ceil(1.875 * np.abs(nxt - q).max() / v_max * rate_hz)))
            s = np.arange(steps) / steps
            s = (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None]
            out.append(q + s * (nxt - q))
            q = nxt
        return np.concatenate(out)[:n]


def self_pairs(root: str, joints: list[UJoint], links: tuple[str, ...]) -> list[tuple[str, str]]:
    """Geometry links at least two joints apart (links without geometry contracted, MoveIt's 'Adjacent')."""
    nbr: dict[str, set[str]] = {}
    for j in joints:
        nbr.setdefault(j.parent, set()).add(j.child)
        nbr.setdefault(j.child, set()).add(j.parent)
    has = set(links)
    changed = True
    while changed:  # connect the neighbours of every link without geometry
        changed = False
        for n, s in nbr.items():
            if n not in has:
                for a in s:
                    for b in s:
                        if a != b and b not in nbr[a]:
                            nbr[a].add(b)
                            changed = True
    return [(a, b) for i, a in enumerate(links) for b in links[i + 1:] if b not in nbr.get(a, ())]


def load_arm(name: str = "iiwa", *, points_per_link: int = LINK_POINTS, env_spacing_m: float = ENV_SPACING_M,
             seed: int = 0) -> ArmCase:
    """The built-in arm ``name`` (ARMS) with its clouds, pairs and environment."""
    if name not in ARMS:
        raise InvalidInput(f"robot: expected one of {sorted(ARMS)}, got {name!r}")
    path = os.path.join(pybullet_data_path(), ARMS[name])
    root, joints, meshes = parse_urdf(path)
    clouds: dict[str, np.ndarray] = {}
    for i, link in enumerate([root] + [j.child for j in joints]):
        pts = link_cloud(meshes[link], points_per_link, seed + i)
        if pts is not None:
            clouds[link] = pts
    links = tuple(clouds)
    clouds[ENVIRONMENT] = table_box_post(env_spacing_m, seed)
    pairs = [(link, ENVIRONMENT, ENV_MARGIN_M) for link in links]
    pairs += [(a, b, SELF_MARGIN_M) for a, b in self_pairs(root, joints, links)]
    actuated = tuple(j.name for j in joints if j.type != "fixed" and j.mimic is None)
    by_name = {j.name: j for j in joints}
    return ArmCase(
        name, path, root, joints, links, clouds, pairs, actuated,
        np.array([by_name[n].lower for n in actuated]), np.array([by_name[n].upper for n in actuated]),
    )


def engine_of(case: ArmCase, range_m: float | None = None, self_range_m: float | None = None):
    """A DistanceEngine holding the case's clouds (links posed, the environment static) and pairs.

    range_m : the engine's range (default the case's, ARM_RANGE_M); self_range_m :
    the self pairs' own range (None: the engine's).
    """
    from clearance.server.engine import DistanceEngine

    engine = DistanceEngine(range_m=case.range_m if range_m is None else range_m)
    for n, pts in case.clouds.items():
        engine.put_cloud(n, pts, frame="world" if n == ENVIRONMENT else n)
    engine.set_pairs(case.pairs)
    if self_range_m is not None:
        engine.set_pair_ranges([(a, b, self_range_m) for a, b, _ in case.pairs if ENVIRONMENT not in (a, b)])
    return engine
