"""A real-CAD arm for the benchmarks: a URDF of pybullet_data, its link clouds, pairs, environment and poses.

Built on the URDF model layer (server/model: urdf, tree_kinematics,
link_geometry, poisson_disk, self_collision's adjacency), with the benchmark's
own choices: about LINK_POINTS points per link (a Poisson-disk spacing chosen
from each mesh's area, rather than the model layer's fixed spacing), the self
pairs as the issue defines them (links at least two joints apart, links
without geometry contracted as MoveIt does; not the sampled "never in
collision" matrix, so that a benchmark's pair count does not depend on
sampling), a generated table / box / post environment, the configurations
of a planner and of a controller, and the per-joint sweep radii a certified
motion check needs (engine/motion.py).

Frames: ``T_world_<link>``, the URDF root link at the world origin. Angles in rad, lengths in m.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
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


# ------------------------------------------------------------------ sampling
def surface_points(mesh: Any, spacing_m: float, seed: int = 0) -> np.ndarray:
    """Points on a trimesh's surface, no two closer than spacing_m, covering it (model/poisson_disk)."""
    from clearance.server.model.poisson_disk import poisson_disk_surface

    return poisson_disk_surface(np.asarray(mesh.triangles, dtype=np.float64), spacing_m, seed=seed)


def link_cloud(mesh: Any, n_points: int, seed: int) -> np.ndarray:
    """About n_points surface points of a link's mesh, link frame."""
    # a Poisson-disk sample holds about 0.59 A / d^2 points (measured on these meshes)
    return surface_points(mesh, math.sqrt(0.59 * mesh.area / n_points), seed=seed)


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
    return surface_points(trimesh.util.concatenate(parts), spacing_m, seed=seed)


# ------------------------------------------------------------------ the case
@dataclass(eq=False)
class ArmCase:
    """A URDF arm with link clouds, pairs and an environment, as the benchmarks use it.

    robot, tree : the model layer's URDF and kinematic tree (server/model).
    links : names of the links that carry geometry (their clouds' names too).
    clouds : link -> (n, 3) float64 points in the link frame; plus ENVIRONMENT (world).
    pairs : (a, b, margin_m): every link with the environment, then the self pairs.
    lower, upper : (dof,) the sampling bounds of the actuated joints (continuous: +-pi).
    """

    name: str
    robot: Any
    tree: Any
    links: tuple[str, ...]
    clouds: dict[str, np.ndarray]
    pairs: list[tuple[str, str, float]]
    lower: np.ndarray
    upper: np.ndarray
    range_m: float = ARM_RANGE_M

    @property
    def dof(self) -> int:
        return self.tree.dof

    @property
    def urdf_path(self) -> str:
        return self.robot.path

    @property
    def root(self) -> str:
        return self.robot.base_link

    @cached_property
    def _link_rows(self) -> np.ndarray:
        return np.array([self.tree.link_index(n) for n in self.links], dtype=np.int64)

    def joint_values(self, Q: np.ndarray) -> dict[str, np.ndarray]:
        """joint name -> (B,) value of every moving joint, mimic ones too (what pybullet is reset with)."""
        V = self.tree.joint_values(np.atleast_2d(np.asarray(Q, dtype=np.float64)))
        t = self.tree
        return {t.link_joints[i]: V[:, i] for i in range(len(t.link_names)) if t.q_index[i] >= 0}

    def fk(self, Q: Any) -> np.ndarray:
        """(B, len(links), 4, 4) T_world_<link> of every geometry link for Q (B, dof) (tree_kinematics)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        return np.ascontiguousarray(self.tree.frames_batch(Q, check_limits=False)[:, self._link_rows])

    def poses(self, q: Any) -> dict[str, np.ndarray]:
        """cloud name -> T_world_<link> (4, 4) for one configuration q (dof,): DistanceEngine.query's poses."""
        F = self.fk(q)[0]
        return {n: F[i] for i, n in enumerate(self.links)}

    @cached_property
    def sweep_radii(self) -> dict[str, np.ndarray]:
        """link -> (dof,) r_j: a move dq of the configuration moves no point of the link farther than
        sum_j r_j |dq_j| (server.model.motion_bounds.tree_sweep_radii; the tree's joint limits bound
        a prismatic stroke)."""
        from clearance.server.model.motion_bounds import tree_sweep_radii

        return {link: tree_sweep_radii(self.tree, link, float(np.linalg.norm(self.clouds[link], axis=1).max()))
                for link in self.links}

    def native_robot(self, clouds) -> tuple[str, tuple] | None:
        """How the joints pose ``clouds`` in C (engine.validity.NativeJoints): the tree's links, by name."""
        if not set(clouds) <= set(self.links):
            return None
        return "set_tree", (self.tree.native, [self.tree.link_index(c) for c in clouds])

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


def self_pairs(robot: Any, links: tuple[str, ...]) -> list[tuple[str, str]]:
    """Geometry links at least two joints apart: every pair but MoveIt's "Adjacent" ones (model/self_collision)."""
    from clearance.server.model.self_collision import adjacent_pairs

    adjacent = adjacent_pairs(robot, set(links))
    return [(a, b) for i, a in enumerate(links) for b in links[i + 1:] if (a, b) not in adjacent]


def load_arm(name: str = "iiwa", *, points_per_link: int = LINK_POINTS, env_spacing_m: float = ENV_SPACING_M,
             seed: int = 0) -> ArmCase:
    """The built-in arm ``name`` (ARMS) with its clouds, pairs and environment."""
    from clearance.server.model.link_geometry import link_meshes
    from clearance.server.model.tree_kinematics import KinematicTree
    from clearance.server.model.urdf import load_urdf

    if name not in ARMS:
        raise InvalidInput(f"robot: expected one of {sorted(ARMS)}, got {name!r}")
    robot = load_urdf(os.path.join(pybullet_data_path(), ARMS[name]))
    tree = KinematicTree.from_robot(robot)
    meshes = link_meshes(robot)
    clouds: dict[str, np.ndarray] = {}
    for i, link in enumerate(robot.link_names):  # parents before children
        if link in meshes:
            clouds[link] = link_cloud(meshes[link].mesh, points_per_link, seed + i)
    links = tuple(clouds)
    clouds[ENVIRONMENT] = table_box_post(env_spacing_m, seed)
    pairs = [(link, ENVIRONMENT, ENV_MARGIN_M) for link in links]
    pairs += [(a, b, SELF_MARGIN_M) for a, b in self_pairs(robot, links)]
    lower, upper = tree.sampling_bounds()
    return ArmCase(name, robot, tree, links, clouds, pairs, np.array(lower), np.array(upper))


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
