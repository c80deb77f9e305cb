"""A URDF arm's scene as the controller, the simulator and the demo read it: robot, world solids, pairs, control settings.

A scene file's robot is a URDF arm when its table has ``urdf`` (the crane's has
DH ``joints``). The fields this module reads (the shipped example:
``server/scenes/iiwa_table.toml``)::

    [robots.<name>]                    # the fields the server reads too (server.scene's URDF robots)
    urdf = "iiwa14/iiwa14.urdf"        # relative to the scene file
    base_xyz_m = [0, 0, 0]             # T_world_base: translation ...
    base_rpy_deg = [0, 0, 0]           # ... and fixed-axis roll, pitch, yaw
    package_paths = []                 # folders for package:// mesh URIs
    spacing_m = 0.009                  # the link clouds' spacing
    env_margin_m = 0.05                # every moving link with geometry against every world cloud
    self_margin_m = 0.03               # the self-collision pairs (MoveIt's rule, server.model.self_collision)
    self_range_m = 0.1                 # optional: how far the server computes the self pairs (default range_m)
    env_range_m = 0.3                  # optional: ... and the environment pairs
    disable_pairs = [["iiwa_link_1", "table"]]   # generated pairs not to monitor (either order)

    [control.<name>]                   # the controller's side (a URDF has no acceleration limits)
    tcp_link = "iiwa_tool"
    tcp_offset_m = [0, 0, 0.10]        # the TCP in tcp_link's frame
    task = "position"                  # or "pose" (6 rows; the orientation held)
    a_max = [...]                      # rad/s^2 per joint, or one number for all
    v_max = [...]                      # optional override of the URDF's velocity limits
    velocity_scale = 1.0               # the URDF's velocity limits scaled by this
    q_centre_deg = [...]               # the law's joint-centring posture (default mid-range)
    posture_weights = [...]
    gains = { rho_0_m = 0.5, ... }     # controller.law.Gains fields (rho_0_self_m: the self pairs')

World clouds with ``generate = "solids"`` (server.model.solids) give the true
geometry of the ground truth as well. Top-level ``[[pairs]]`` naming a link of
the robot are added (or replace an automatic pair's margin).

Until the server reads URDF robots itself, the demo puts the link clouds and
these pairs to it (``server_setup``) and the controller sends poses.

Every monitored pair must be computed by the server at least out to the law's
influence distance for it (``Gains.rho_0_m``, a self pair's ``rho_0_self_m``):
``ArmSetup.pair_ranges`` gives each pair's range (``range_m``, ``self_range_m``,
``env_range_m``, a ``[[pairs]]`` entry's ``range_m``) with its field, and
controller.law.arm_gains refuses a scene that falls short, naming the field,
instead of a protective stop at every cycle.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from clearance.controller.arm import TASK_POSITION, ArmKinematics
from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.proto.messages import DEFAULT_RANGE_M
from clearance.server.model import tables

#: The robot table's fields: the server's (server.scene's URDF robots), read alike here.
ROBOT_FIELDS = {"urdf", "base_xyz_m", "base_rpy_deg", "package_paths", "spacing_m", "seed", "cloud_prefix",
                "env_margin_m", "env_clouds", "self_margin_m", "self_range_m", "env_range_m", "disable_pairs", "self_collision_samples",
                "self_collision_margin_m", "self_collision_cache"}
CONTROL_FIELDS = {"tcp_link", "tcp_offset_m", "task", "a_max", "v_max", "velocity_scale", "q_centre_deg",
                  "posture_weights", "gains", "q_hold"}
#: The server's defaults of the generated pairs' margins (server.scene).
DEFAULT_ENV_MARGIN_M = 0.10
DEFAULT_SELF_MARGIN_M = 0.05


def is_urdf_robot(table: Mapping[str, Any], robot: str) -> bool:
    """True when ``[robots.<robot>]`` of a scene table is a URDF robot."""
    r = table.get("robots", {}).get(robot)
    return isinstance(r, Mapping) and "urdf" in r


def resolve_scene(path_or_name: str | os.PathLike) -> str:
    """A scene file's path: the path itself when it exists, else a shipped scene of that name
    (server.scene.resolve_scene_path; InvalidInput otherwise)."""
    from clearance.server.scene import resolve_scene_path

    return resolve_scene_path(path_or_name)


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
    Gains overrides from the scene (checked with the pair ranges by controller.law.arm_gains).
    spacing_m : the link clouds' spacing. pair_ranges : (a, b) of each pair -> (how far the server
    computes it, m: its own range, else range_m; the scene field that sets it).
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
    pair_ranges: Mapping[tuple[str, str], tuple[float, str]] = field(default_factory=dict)

    @property
    def link_clouds_names(self) -> tuple[str, ...]:
        """The robot's link clouds in the monitored pairs (the clouds the server must hold and pose)."""
        return tuple(sorted({n for a, b, _ in self.pairs for n in (a, b) if n in self.kin.links}))

    @property
    def moving_links(self) -> tuple[str, ...]:
        """The link clouds that a joint moves (the base's never comes closer to anything: nothing to watch)."""
        tree = self.kin.tree
        return tuple(n for n in self.link_clouds_names if np.any(tree.q_index[_ancestor_links(tree, n)] >= 0))

    @property
    def env_margin_m(self) -> float:
        """The environment pairs' margin (of the robot table; the one a run-time world cloud's pairs get)."""
        return tables.number(self.table["robots"][self.robot], "env_margin_m", f"robots.{self.robot}",
                             DEFAULT_ENV_MARGIN_M, sign=">= 0")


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
    if rt.get("cloud_prefix", ""):
        raise InvalidInput(f"{w}.cloud_prefix: the controller names link clouds after their links; a prefix "
                           f"({rt['cloud_prefix']!r}) is not supported for a robot it drives")
    model = load_urdf(urdf_path, package_paths=pkg)
    tree = KinematicTree.from_robot(model, T_world_base=_base_pose(rt, w), name=robot)
    kin = _kinematics(table, robot, tree)
    spacing = tables.number(rt, "spacing_m", w, 0.009, sign="> 0")
    world, world_spacing = _world_solids(table)
    range_m = float(table.get("range_m", DEFAULT_RANGE_M))
    pairs, ranges = _pairs(table, robot, kin, model, rt, w, with_self_pairs, base_dir, range_m)
    gains = dict(table.get("control", {}).get(robot, {}).get("gains", {}))
    return ArmSetup(robot, str(table.get("name", "")), range_m, kin, urdf_path, pkg, world,
                    world_spacing, pairs, gains, spacing, os.path.abspath(scene_path), table,
                    {(a, b): ranges[frozenset((a, b))] for a, b, _ in pairs})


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
           with_self: bool, base_dir: str, range_m: float
           ) -> tuple[tuple[tuple[str, str, float], ...], dict[frozenset, tuple[float, str]]]:
    """The server's rules (server.scene): environment pairs (every link with geometry that a joint moves x every
    world cloud, or env_clouds), self pairs (MoveIt's, server.model.self_collision), minus disable_pairs
    (which must name generated pairs); then the top-level [[pairs]] naming a link are added or override.
    Also each pair's range (the server's: its own, else range_m) with the field that sets it."""
    env_m = tables.number(rt, "env_margin_m", w, DEFAULT_ENV_MARGIN_M, sign=">= 0")
    self_m = tables.number(rt, "self_margin_m", w, DEFAULT_SELF_MARGIN_M, sign=">= 0")
    whole = (range_m, "range_m")
    env_r = (tables.number(rt, "env_range_m", w, sign="> 0"), f"{w}.env_range_m") if "env_range_m" in rt else whole
    self_r = (tables.number(rt, "self_range_m", w, sign="> 0"), f"{w}.self_range_m") if "self_range_m" in rt else whole
    ranges: dict[frozenset, tuple[float, str]] = {}
    geom = [l.name for l in model.links if l.collisions or l.visuals]
    tree = kin.tree
    moving = [n for n in geom if np.any(tree.q_index[_ancestor_links(tree, n)] >= 0)]
    world = world_cloud_names(table)
    env = rt.get("env_clouds")
    if env is not None:
        if not (isinstance(env, list) and all(c in world for c in env)):
            raise InvalidInput(f"{w}.env_clouds: expected a list of world clouds ({', '.join(world)}), got {env!r}")
        world = tuple(env)
    out: dict[frozenset, tuple[str, str, float]] = {}
    for cloud in world:
        for link in moving:
            out[frozenset((link, cloud))] = (link, cloud, env_m)
            ranges[frozenset((link, cloud))] = env_r
    if with_self:
        from clearance.server.model.self_collision import compute_self_collision_pairs

        sc = compute_self_collision_pairs(
            model, margin_m=tables.number(rt, "self_collision_margin_m", w, 0.0, sign=">= 0"),
            samples=tables.integer(rt, "self_collision_samples", w, 10_000), seed=tables.integer(rt, "seed", w, 0, minimum=0),
            cache_dir=_cache_dir(rt.get("self_collision_cache", False), w, base_dir))
        for a, b in sc.checked:
            out[frozenset((a, b))] = (a, b, self_m)
            ranges[frozenset((a, b))] = self_r
    dis = rt.get("disable_pairs", [])
    if not (isinstance(dis, list) and all(isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)
                                          for p in dis)):
        raise InvalidInput(f"{w}.disable_pairs: expected a list of [a, b] name pairs, got {dis!r}")
    for i, (a, b) in enumerate(dis):
        if frozenset((a, b)) not in out:
            raise InvalidInput(f"{w}.disable_pairs[{i}]: ({a!r}, {b!r}) is not a generated pair of robot {robot!r} "
                               "(name two of its links, or a link and a world cloud)")
        out.pop(frozenset((a, b)))
    for i, p in enumerate(table.get("pairs", [])):
        a, b = p.get("a"), p.get("b")
        if a in kin.links or b in kin.links:
            out[frozenset((a, b))] = (a, b, tables.number(p, "margin_m", f"pairs[{i}]", sign=">= 0"))
            ranges[frozenset((a, b))] = ((tables.number(p, "range_m", f"pairs[{i}]", sign="> 0"), f"pairs[{i}].range_m")
                                         if "range_m" in p else whole)
    return tuple(out.values()), {k: ranges[k] for k in out}


def _ancestor_links(tree: Any, link: str) -> list[int]:
    """The link and every link above it (indices of the tree)."""
    out, k = [], tree.link_index(link)
    while k >= 0:
        out.append(k)
        k = int(tree.parent[k])
    return out


def _cache_dir(v: Any, w: str, base_dir: str) -> str | None:
    """The self-collision cache (the server's option): false none, true $XDG_CACHE_HOME/clearance, or a folder."""
    if v is False:
        return None
    if v is True:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return os.path.join(base, "clearance")
    if isinstance(v, str) and v:
        return v if os.path.isabs(v) else os.path.normpath(os.path.join(base_dir, v))
    raise InvalidInput(f"{w}.self_collision_cache: expected true, false or a folder path, got {v!r}")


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
