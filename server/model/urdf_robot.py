"""Everything a scene needs of one URDF robot, built in one call: the model, its tree, link clouds and self-collision pairs.

``build_urdf_robot(path, name=...)`` reads the URDF (urdf), compiles its
kinematic tree (tree_kinematics) with the base pose, loads each link's shape once
(link_geometry) and from it samples the link clouds (link_clouds) and decides the
self-collision pairs (self_collision). The scene layer turns the result into
engine clouds (``cloud.name``, ``cloud.points_link``, ``cloud.frame``) and pairs.
"""
from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from clearance.server.model.link_clouds import DEFAULT_LINK_SPACING_M, LinkCloud, link_clouds
from clearance.server.model.link_geometry import link_meshes
from clearance.server.model.robots import finite_or_none
from clearance.server.model.self_collision import DEFAULT_SAMPLES, SelfCollisionPairs, compute_self_collision_pairs
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import Robot, load_urdf


@dataclass(frozen=True, eq=False)
class UrdfRobot:
    """A URDF robot ready for a scene.

    name : the robot's name in the scene (frames are ``<name>.<link>``).
    robot : the parsed URDF; tree : its kinematics with the base pose.
    clouds : link name -> LinkCloud (links with geometry); self_collision : the pairs and the disabled ones.
    build_s : wall time of the build, by stage ("load", "meshes", "clouds", "self_collision").
    """

    name: str
    robot: Robot
    tree: KinematicTree
    clouds: Mapping[str, LinkCloud]
    self_collision: SelfCollisionPairs
    build_s: Mapping[str, float]

    # ---------------------------------------------------------- the scene's robot interface (model/robots.py)
    kind = "urdf"

    @property
    def dof(self) -> int:
        return self.tree.dof

    @property
    def source(self) -> str:
        """The URDF file it was read from."""
        return self.robot.path

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The actuated joints, the order of q (the URDF's document order)."""
        return self.tree.joint_names

    @property
    def link_names(self) -> tuple[str, ...]:
        """Every link of the tree (clouds may be attached to links without geometry too: a tool flange)."""
        return self.tree.link_names

    def q_vector(self, q: Any) -> np.ndarray:
        """(dof,) float64 from a list in joint order or a name map; InvalidInput naming a joint outside its limits."""
        return self.tree.q_vector(q)

    def link_poses(self, q: Any) -> dict[str, np.ndarray]:
        """link name -> T_world_<link> (4, 4) for every link (limits checked)."""
        return self.tree.link_poses(q)

    def poses_from_joints(self, q: Any) -> dict[str, np.ndarray]:
        """cloud name -> T_world_<link> (4, 4) for every link cloud; q a vector or a name map (limits checked)."""
        F = self.tree.link_frames(q)
        return {c.name: F[self.tree.link_index(c.link)] for c in self.clouds.values()}

    def joint_table(self) -> list[dict]:
        """The actuated joints for the objects reply: name, type, limits, velocity, acceleration, effort (None: none)."""
        t = self.tree
        return [{"name": n, "type": t.joint_types[k], "lower": finite_or_none(t.lower[k]), "upper": finite_or_none(t.upper[k]),
                 "velocity_max": finite_or_none(t.velocity_max[k]), "acceleration_max": None,
                 "effort_max": finite_or_none(t.effort_max[k])}
                for k, n in enumerate(t.joint_names)]


def build_urdf_robot(
    path: str | os.PathLike,
    *,
    name: str | None = None,
    T_world_base: Any = None,
    package_paths: Iterable[str | os.PathLike] = (),
    env: Mapping[str, str] | None = None,
    spacing_m: float = DEFAULT_LINK_SPACING_M,
    seed: int = 0,
    self_collision_margin_m: float = 0.0,
    self_collision_samples: int = DEFAULT_SAMPLES,
    cache_dir: str | os.PathLike | None = None,
    self_margin_m: float | None = None,
) -> UrdfRobot:
    """Load and prepare a URDF robot (see the module docstring); errors are URDFError / InvalidInput naming the file.

    name : default the URDF's <robot name>. T_world_base : (4, 4) the base link in the world (identity).
    self_collision_margin_m : "never" means never within this distance (0: contact, MoveIt's test; see self_collision
        for the cost of a margin). cache_dir : where self-collision results are kept between starts.
    self_margin_m : the margin the self pairs are monitored at: a pair within it in nearly every configuration
        is monitored at a lowered margin (self_collision's step 3; None: no such step).
    """
    times = {}
    t0 = time.perf_counter()
    robot = load_urdf(path, package_paths=package_paths, env=env)
    name = name or robot.name
    tree = KinematicTree.from_robot(robot, T_world_base=T_world_base, name=name)
    times["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    meshes = link_meshes(robot)
    times["meshes"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    clouds = link_clouds(robot, robot_name=name, spacing_m=spacing_m, seed=seed, meshes=meshes)
    times["clouds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pairs = compute_self_collision_pairs(robot, margin_m=self_collision_margin_m, samples=self_collision_samples,
                                         seed=seed, meshes=meshes, cache_dir=cache_dir, monitor_margin_m=self_margin_m,
                                         clouds={n: c.points_link for n, c in clouds.items()})
    times["self_collision"] = time.perf_counter() - t0
    return UrdfRobot(name, robot, tree, clouds, pairs, times)
