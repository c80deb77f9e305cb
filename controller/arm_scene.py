"""A URDF arm's scene as the controller, the simulator and the demo read it: robot, world solids, pairs, control settings.

A scene file's robot is a URDF arm when its table has ``urdf`` (the crane's has
DH ``joints``). The fields this module reads (the shipped example:
``server/scenes/iiwa_table.toml``)::

    [robots.<name>]
    urdf = "iiwa14/iiwa14.urdf"        # relative to the scene file
    base_xyz_m = [0, 0, 0]             # T_world_base: translation ...
    base_rpy_deg = [0, 0, 0]           # ... and fixed-axis roll, pitch, yaw
    package_paths = []                 # folders for package:// mesh URIs
    link_spacing_m = 0.009             # the link clouds' spacing
    environment_margin_m = 0.05        # every link with geometry against every world cloud
    self_margin_m = 0.03               # the self-collision pairs (MoveIt's rule, server.model.self_collision)
    disable_pairs = [["iiwa_link_0", "table"]]   # pairs not to monitor (either order)

    [control.<name>]                   # the controller's side (a URDF has no acceleration limits)
    tcp_link = "iiwa_tool"
    tcp_offset_m = [0, 0, 0.10]        # the TCP in tcp_link's frame
    task = "position"                  # or "pose" (6 rows; the orientation held)
    a_max = [...]                      # rad/s^2 per joint, or one number for all
    v_max = [...]                      # optional override of the URDF's velocity limits
    velocity_scale = 1.0               # the URDF's velocity limits scaled by this
    q_centre_deg = [...]               # the law's joint-centring posture (default mid-range)
    posture_weights = [...]
    gains = { rho_0_m = 0.5, ... }     # controller.law.Gains fields

World clouds with ``generate = "solids"`` (server.model.solids) give the true
geometry of the ground truth as well. Top-level ``[[pairs]]`` naming a link of
the robot are added (or replace an automatic pair's margin).

Until the server reads URDF robots itself, the demo puts the link clouds and
these pairs to it (``server_setup``) and the controller sends poses.
"""
from __future__ import annotations

import importlib.resources
import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from clearance.controller.arm import TASK_POSITION, ArmKinematics
from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model import tables

ROBOT_FIELDS = {"urdf", "base_xyz_m", "base_rpy_deg", "package_paths", "link_spacing_m", "environment_margin_m",
                "self_margin_m", "disable_pairs", "self_collision_samples"}
CONTROL_FIELDS = {"tcp_link", "tcp_offset_m", "task", "a_max", "v_max", "velocity_scale", "q_centre_deg",
                  "posture_weights", "gains", "q_hold"}
DEFAULT_ENVIRONMENT_MARGIN_M = 0.05
DEFAULT_SELF_MARGIN_M = 0.03


def is_urdf_robot(table: Mapping[str, Any], robot: str) -> bool:
    """True when ``[robots.<robot>]`` of a scene table is a URDF robot."""
    r = table.get("robots", {}).get(robot)
    return isinstance(r, Mapping) and "urdf" in r


def resolve_scene(path_or_name: str | os.PathLike) -> str:
    """A scene file's path: the path itself when it exists, else a shipped scene of that name
    (``iiwa_table`` or ``iiwa_table.toml`` in clearance.server's scenes/)."""
    p = os.fspath(path_or_name)
    if os.path.exists(p):
        return os.path.abspath(p)
    name = p if p.endswith(".toml") else f"{p}.toml"
    ref = importlib.resources.files("clearance.server").joinpath("scenes", name)
    if os.sep not in p and ref.is_file():
        return str(ref)
    raise InvalidInput(f"{p}: no such scene file (nor a shipped scene of that name)")


def default_scene_name(path_or_name: str | None) -> str:
    """The ``name`` of a scene file (the server's default key prefix), "paper" without one or when unreadable
    (the process that reads the file then says what is wrong with it)."""
    if not path_or_name:
        return "paper"
    try:
        from clearance.server.scene import scene_table

        name = scene_table(resolve_scene(path_or_name)).get("name")
    except (InvalidInput, OSError):
        return "paper"
    return name if isinstance(name, str) and name else "paper"


@dataclass(frozen=True, eq=False)
class ArmSetup:
    """One URDF arm of a scene, ready for the controller and the simulator.

    kin : the law's model. urdf_path : the resolved URDF. world : world cloud name ->
    its solids (only clouds with ``generate = "solids"``). pairs : ((a, b, margin_m), ...)
    the monitored pairs naming the robot's links (links are cloud names). gains :
    Gains overrides from the scene. spacing_m : the link clouds' spacing.
    """

    robot: str
    scene_name: str
    range_m: float
    kin: ArmKinematics
    urdf_path: str
    package_paths: tuple[str, ...]
    world: Mapping[str, tuple]
    world_spacing_m: Mapping[str, float]
    pairs: tuple[tuple[str, str, float], ...]
    gains: Mapping[str, Any]
    spacing_m: float
    scene_path: str
    table: Mapping[str, Any] = field(repr=False)

    @property
    def link_clouds_names(self) -> tuple[str, ...]:
        return tuple(sorted({n for a, b, _ in self.pairs for n in (a, b) if n in self.kin.links}))


def load_arm(table: Mapping[str, Any], robot: str, scene_path: str, *, with_self_pairs: bool = True) -> ArmSetup:
    """The ArmSetup of ``[robots.<robot>]`` (a URDF robot) of a scene table read from ``scene_path``.

    Raises InvalidInput / UnknownObject naming the field (a URDF the model layer refuses, a TCP
    link that does not exist, a chain with fewer joints than the task, a bad limit).
    """
    from clearance.server.model.tree_kinematics import KinematicTree
    from clearance.server.model.urdf import load_urdf

    robots = table.get("robots", {})
    if robot not in robots:
        raise UnknownObject(f"scene: no robot named {robot!r}; known: {sorted(robots)}")
    w = f"robots.{robot}"
    rt = robots[robot]
    tables.check_keys(rt, ROBOT_FIELDS, w)
    base_dir = os.path.dirname(os.path.abspath(scene_path))
    urdf = tables.required(rt, "urdf", w)
    if not isinstance(urdf, str) or not urdf:
        raise InvalidInput(f"{w}.urdf: expected a path string, got {urdf!r}")
    urdf_path = urdf if os.path.isabs(urdf) else os.path.normpath(os.path.join(base_dir, urdf))
    pkg = rt.get("package_paths", [])
    if not (isinstance(pkg, list) and all(isinstance(x, str) for x in pkg)):
        raise InvalidInput(f"{w}.package_paths: expected a list of folder paths, got {pkg!r}")
    pkg = tuple(x if os.path.isabs(x) else os.path.normpath(os.path.join(base_dir, x)) for x in pkg)
    model = load_urdf(urdf_path, package_paths=pkg)
    tree = KinematicTree.from_robot(model, T_world_base=_base_pose(rt, w), name=robot)
    kin = _kinematics(table, robot, tree)
    spacing = tables.number(rt, "link_spacing_m", w, 0.009, sign="> 0")
    world, world_spacing = _world_solids(table)
    pairs = _pairs(table, robot, kin, model, rt, w, with_self_pairs)
    gains = dict(table.get("control", {}).get(robot, {}).get("gains", {}))
    return ArmSetup(robot, str(table.get("name", "")), float(table.get("range_m", 1.0)), kin, urdf_path, pkg, world,
                    world_spacing, pairs, gains, spacing, os.path.abspath(scene_path), table)


def _base_pose(rt: Mapping[str, Any], w: str) -> np.ndarray:
    xyz = tables.vector(rt, "base_xyz_m", w, 3, (0.0, 0.0, 0.0))
    r, p, y = (math.radians(a) for a in tables.vector(rt, "base_rpy_deg", w, 3, (0.0, 0.0, 0.0)))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


def _per_joint(ct: Mapping[str, Any], key: str, w: str, dof: int, *, sign: str = "> 0") -> np.ndarray | None:
    if key not in ct:
        return None
    v = ct[key]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return np.full(dof, tables.number(ct, key, w, sign=sign))
    return np.asarray(tables.vector(ct, key, w, dof, sign=sign))


def _kinematics(table: Mapping[str, Any], robot: str, tree: Any) -> ArmKinematics:
    w = f"control.{robot}"
    ct = table.get("control", {}).get(robot)
    if not isinstance(ct, Mapping):
        raise InvalidInput(f"{w}: missing (expected a table with tcp_link = '<link>' for URDF robot {robot!r})")
    tables.check_keys(ct, CONTROL_FIELDS, w)
    tcp = tables.required(ct, "tcp_link", w)
    offset = tables.vector(ct, "tcp_offset_m", w, 3, (0.0, 0.0, 0.0))
    task = ct.get("task", TASK_POSITION)
    # the chain is known once the TCP link is: build once without the per-joint fields, then with them
    probe = ArmKinematics(tree, tcp, offset, task=task)
    n = probe.dof
    v_max = _per_joint(ct, "v_max", w, n)
    scale = tables.number(ct, "velocity_scale", w, 1.0, sign="> 0")
    v_max = (probe.v_max if v_max is None else v_max) * scale
    qc = _per_joint(ct, "q_centre_deg", w, n, sign="")
    hold = ct.get("q_hold")
    return ArmKinematics(tree, tcp, offset, task=task, a_max=_per_joint(ct, "a_max", w, n), v_max=v_max,
                         posture_weights=_per_joint(ct, "posture_weights", w, n, sign=">= 0"),
                         q_centre=None if qc is None else np.radians(qc),
                         q_hold=None if hold is None else tables.vector(ct, "q_hold", w, tree.dof))


def _world_solids(table: Mapping[str, Any]) -> tuple[dict, dict]:
    from clearance.server.model.solids import parse_solids

    world, spacing = {}, {}
    for name, c in table.get("clouds", {}).items():
        if isinstance(c, Mapping) and c.get("generate") == "solids":
            w = f"clouds.{name}"
            world[name] = parse_solids(c.get("solids"), f"{w}.solids")
            spacing[name] = tables.number(c, "spacing_m", w, 0.02, sign="> 0")
    return world, spacing


def world_cloud_names(table: Mapping[str, Any]) -> tuple[str, ...]:
    """The scene's world clouds (no robot attached)."""
    return tuple(n for n, c in table.get("clouds", {}).items() if isinstance(c, Mapping) and "robot" not in c)


def _pairs(table: Mapping[str, Any], robot: str, kin: ArmKinematics, model: Any, rt: Mapping[str, Any], w: str,
           with_self: bool) -> tuple[tuple[str, str, float], ...]:
    """Environment pairs (every link with geometry x every world cloud), self pairs (MoveIt's rule at margin 0),
    minus disable_pairs, plus / overridden by the top-level [[pairs]] naming a link."""
    env_m = tables.number(rt, "environment_margin_m", w, DEFAULT_ENVIRONMENT_MARGIN_M, sign=">= 0")
    self_m = tables.number(rt, "self_margin_m", w, DEFAULT_SELF_MARGIN_M, sign=">= 0")
    geom = [l.name for l in model.links if l.collisions or l.visuals]
    out: dict[frozenset, tuple[str, str, float]] = {}
    for cloud in world_cloud_names(table):
        for link in geom:
            out[frozenset((link, cloud))] = (link, cloud, env_m)
    if with_self:
        from clearance.server.model.self_collision import compute_self_collision_pairs

        samples = tables.integer(rt, "self_collision_samples", w, 10_000)
        sc = compute_self_collision_pairs(model, margin_m=0.0, samples=samples, seed=0, cache_dir=_cache_dir())
        for a, b in sc.checked:
            out[frozenset((a, b))] = (a, b, self_m)
    dis = rt.get("disable_pairs", [])
    if not (isinstance(dis, list) and all(isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)
                                          for p in dis)):
        raise InvalidInput(f"{w}.disable_pairs: expected a list of [a, b] name pairs, got {dis!r}")
    known = set(geom) | set(world_cloud_names(table))
    for a, b in dis:
        for x in (a, b):
            if x not in known:
                raise InvalidInput(f"{w}.disable_pairs: no link or world cloud named {x!r}; known: {sorted(known)}")
        out.pop(frozenset((a, b)), None)
    for i, p in enumerate(table.get("pairs", [])):
        a, b = p.get("a"), p.get("b")
        if a in kin.links or b in kin.links:
            out[frozenset((a, b))] = (a, b, tables.number(p, "margin_m", f"pairs[{i}]", sign=">= 0"))
    return tuple(out.values())


def _cache_dir() -> str:
    """Where self-collision results are kept between starts ($CLEARANCE_CACHE, else ~/.cache/clearance)."""
    return os.environ.get("CLEARANCE_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "clearance")


# ------------------------------------------------------------------ what the server must hold
def world_clouds(setup: ArmSetup) -> dict[str, np.ndarray]:
    """world cloud name -> (n, 3) points of every solids cloud of the scene."""
    from clearance.server.model.solids import solids_cloud

    return {n: solids_cloud(s, setup.world_spacing_m[n]) for n, s in setup.world.items()}


def link_clouds(setup: ArmSetup) -> dict[str, Any]:
    """link name -> server.model.link_clouds.LinkCloud (frame ``<robot>.<link>``) of every link in a pair."""
    from clearance.server.model.link_clouds import link_clouds as sample
    from clearance.server.model.urdf import load_urdf

    model = load_urdf(setup.urdf_path, package_paths=setup.package_paths)
    clouds = sample(model, robot_name=setup.robot, spacing_m=setup.spacing_m, seed=0)
    wanted = set(setup.link_clouds_names)
    return {k: v for k, v in clouds.items() if k in wanted}


def cloud_poses(setup: ArmSetup, q: Any, clouds: Any = None) -> dict[str, np.ndarray]:
    """cloud name -> T_world_<link> (4, 4) for the robot's link clouds at q (the poses of a distance request)."""
    P = setup.kin.link_poses(q)
    return {n: P[n] for n in (clouds or setup.link_clouds_names)}
