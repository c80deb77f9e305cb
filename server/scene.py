"""Scene files: robots, clouds and collision pairs read from TOML, and the engine they build.

A scene file (see scenes/paper.toml, the shipped default, and scenes/iiwa.toml) has ``name``,
``range_m``, ``[robots.<name>]`` (a DH crane, CraneModel.from_dict; or a URDF robot,
``urdf = "robot.urdf"``: its link clouds and generated pairs, see URDF_FIELDS),
``[clouds.<name>]`` (generated or read from a file, attached to a robot link or
the world) and ``[[pairs]]`` (a, b, margin_m, optional range_m: the pair's own range,
see DistanceEngine.set_pair_ranges). Relative file paths resolve
against the scene file's folder. Errors name the file and the field.
``urdf_scene`` is the scene of ``clearance serve --urdf`` (a URDF robot, no file).
"""
from __future__ import annotations

import importlib.resources
import math
import os
import re
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from clearance.proto.checks import check_name, check_points
from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.proto.messages import DEFAULT_RANGE_M, WORLD_FRAME, GeneratedPair, Pair
from clearance.server.model import tables
from clearance.server.model.kinematics import CraneModel
from clearance.server.model.robots import SceneRobot, attached_clouds

# Cloud generation and mesh sampling (server.model.scenario / meshes: trimesh, the
# [server] extra) are imported where a cloud is made, so that reading a scene's robot
# (scene_table, robot_from_scene: the controller's) needs numpy only.

#: The generators a cloud's ``generate`` field may name ("link:<name>" for any link).
GENERATORS = ("grabber", "link:<name>", "environment_grid", "solids")
#: Top-level tables of a scene that belong to the controller (controller/arm_scene.py: the
#: task, limits and gains of a robot it drives; the demo's runs): accepted, not read here.
CONTROLLER_TABLES = ("control", "demo")
#: The shipped default scene (package clearance.server, folder scenes/).
DEFAULT_SCENE = "paper.toml"
_SCENE_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class SceneError(InvalidInput):
    """A scene file is missing, unreadable, or has a bad field (the message names both)."""


@dataclass(frozen=True, eq=False)
class SceneCloud:
    """One cloud of a scene.

    points_local : (n, 3) float64, metres, in ``frame`` (read-only).
    frame : the engine frame, "world" (static) or "<robot>.<link>".
    robot, link : the robot link it is attached to (None for world clouds).
    source : "generate:<generator>" or the resolved file path.
    solid : the closed solid the points sample (native.solids.Solid, in ``frame``): a URDF link's closed
        shapes, a ``solids`` cloud's boxes and cylinders; None for open surfaces (scans, mesh and point files).
    speed_bound_m_s : the declared bound on how fast its points move unposed (m/s), or None
        (server.service.speeds: 0 as loaded).
    """

    name: str
    points_local: np.ndarray
    frame: str
    robot: str | None
    link: str | None
    source: str
    solid: Any = None
    speed_bound_m_s: float | None = None


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene: the engine's range, robot models, generated/loaded clouds and pairs.

    generation_s : wall time spent generating and loading the clouds.
    """

    name: str
    range_m: float
    robots: Mapping[str, SceneRobot]
    clouds: Mapping[str, SceneCloud]
    pairs: tuple[Pair, ...]
    path: str | None = None
    generation_s: float = 0.0
    #: robot name -> the pairs generated for a URDF robot, monitored or disabled with the reason
    generated_pairs: Mapping[str, tuple[GeneratedPair, ...]] = field(default_factory=dict)
    #: (a, b, range_m) of the monitored pairs with a range of their own (<= range_m, >= their margin):
    #: a [[pairs]] entry's range_m, a URDF robot's self_range_m / env_range_m; the others' is range_m
    pair_ranges: tuple[tuple[str, str, float], ...] = ()
    _by_robot: Mapping[str, tuple[tuple[str, str], ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_robot: dict[str, list[tuple[str, str]]] = {r: [] for r in self.robots}
        for c in self.clouds.values():
            if c.robot is not None:
                by_robot[c.robot].append((c.name, c.link))
        object.__setattr__(self, "_by_robot", {r: tuple(v) for r, v in by_robot.items()})

    def robot(self, robot: str) -> SceneRobot:
        """The robot model named ``robot``; UnknownObject listing the known ones."""
        model = self.robots.get(robot)
        if model is None:
            raise UnknownObject(f"no robot named {robot!r} in scene {self.name!r}; known: {sorted(self.robots)}")
        return model

    def poses_from_joints(self, robot: str, q: Any, frames: Mapping[str, str] | None = None) -> dict[str, np.ndarray]:
        """cloud name -> T_world_<link> (4, 4) for every cloud attached to ``robot``'s links.

        q : (dof,) joint values, rad / m, in the robot's joint order, or a map joint name -> value
            (checked by the robot: a URDF robot refuses values outside its limits, naming the joint).
        frames : cloud name -> frame of the clouds to pose (the server passes its current clouds: a cloud
            put at run time in frame "<robot>.<link>" is posed too); default: the scene's clouds.
        The result is what DistanceEngine.query takes as ``poses`` (world clouds need none).
        """
        model = self.robot(robot)
        links = self._by_robot[robot] if frames is None else tuple(attached_clouds(model, frames).items())
        T = model.link_poses(q)
        return {cloud: T[link] for cloud, link in links}


# ------------------------------------------------------------------ loading
def load_scene(path: str | os.PathLike | None = None) -> Scene:
    """Read and build a scene file; None loads the shipped scenes/paper.toml.

    Raises SceneError (an InvalidInput) naming the file and the field.
    """
    path, data = _read(path)
    return _parse(path, data)


def scene_table(path: str | os.PathLike | None = None) -> dict:
    """The raw TOML mapping of a scene file (None: the shipped paper scene); no clouds are built."""
    return _read(path)[1]


def robot_from_scene(table: Mapping[str, Any], robot: str = "crane") -> CraneModel:
    """The CraneModel of ``[robots.<robot>]`` of a scene table (``scene_table``)."""
    robots = table.get("robots", {})
    if robot not in robots:
        raise UnknownObject(f"scene: no robot named {robot!r}; known: {sorted(robots)}")
    if isinstance(robots[robot], Mapping) and "urdf" in robots[robot]:
        raise InvalidInput(f"robots.{robot}: a URDF robot; the controller and the simulator drive DH cranes only")
    return CraneModel.from_dict(robots[robot], name=robot, where=f"robots.{robot}")


def resolve_scene_path(path_or_name: str | os.PathLike) -> str:
    """A scene file's path: the path itself when it exists, else a shipped scene of that name
    (``iiwa_table`` or ``iiwa_table.toml`` in clearance.server's scenes/); SceneError otherwise."""
    p = os.fspath(path_or_name)
    if os.path.exists(p):
        return os.path.abspath(p)
    name = p if p.endswith(".toml") else f"{p}.toml"
    ref = importlib.resources.files("clearance.server").joinpath("scenes", name)
    if os.sep not in p and ref.is_file():
        return str(ref)
    shipped = sorted(x.name[:-5] for x in importlib.resources.files("clearance.server").joinpath("scenes").iterdir()
                     if x.name.endswith(".toml"))
    raise SceneError(f"{p}: no such scene file (nor a shipped scene of that name: {', '.join(shipped)})")


def _read(path: str | os.PathLike | None) -> tuple[str, dict]:
    """(the file's path, its TOML mapping); SceneError when it cannot be read. ``path`` may name a
    shipped scene (resolve_scene_path); None is the default scene."""
    if path is None:
        ref = importlib.resources.files("clearance.server").joinpath("scenes", DEFAULT_SCENE)
        with importlib.resources.as_file(ref) as p:
            return _read(p)
    path = os.fspath(path)
    if not os.path.exists(path) and os.sep not in path:
        path = resolve_scene_path(path)
    try:
        with open(path, "rb") as f:
            return path, tomllib.load(f)
    except FileNotFoundError:
        raise SceneError(f"{path}: no such scene file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read the scene file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from None


def _parse(path: str, data: Mapping[str, Any]) -> Scene:
    try:
        return parse_scene(data, base_dir=os.path.dirname(os.path.abspath(path)), path=path)
    except SceneError:
        raise
    except (InvalidInput, UnknownObject) as exc:
        raise SceneError(f"{path}: {exc}") from None


def parse_scene(data: Mapping[str, Any], *, base_dir: str = ".", path: str | None = None,
                extra_clouds: Mapping[str, SceneCloud] | None = None) -> Scene:
    """Build a Scene from an already parsed TOML mapping (errors name the field).

    extra_clouds : clouds made elsewhere (``urdf_scene``'s environment), added beside [clouds].
    """
    tables.check_keys(data, {"name", "range_m", "robots", "clouds", "pairs", *CONTROLLER_TABLES}, "the scene")
    name = tables.required(data, "name", "")
    if not isinstance(name, str) or not _SCENE_NAME_RE.match(name):
        raise InvalidInput(f"name: expected 1-64 characters of [A-Za-z0-9_-] (it becomes part of Zenoh keys), got {name!r}")
    range_m = tables.number(data, "range_m", "", DEFAULT_RANGE_M, sign="> 0")

    robots: dict[str, SceneRobot] = {}
    urdf_options: dict[str, _UrdfOptions] = {}
    raw_robots = data.get("robots", {})
    if not isinstance(raw_robots, Mapping):
        raise InvalidInput(f"robots: expected a table of robot tables, got {raw_robots!r}")
    t0 = time.perf_counter()
    for rname, table in raw_robots.items():
        check_name(rname, f"robots.{rname}: robot name")
        if isinstance(table, Mapping) and "urdf" in table:
            urdf_options[rname] = opts = _urdf_options(table, f"robots.{rname}", base_dir, range_m)
            robots[rname] = _build_urdf_robot(rname, opts, f"robots.{rname}")
        else:
            robots[rname] = CraneModel.from_dict(table, name=rname, where=f"robots.{rname}")

    raw_clouds = data.get("clouds", {})
    if not isinstance(raw_clouds, Mapping):
        raise InvalidInput(f"clouds: expected a table of [clouds.<name>] tables, got {raw_clouds!r}")
    clouds = {cname: _cloud(cname, table, robots, base_dir) for cname, table in raw_clouds.items()}
    clouds.update(extra_clouds or {})
    for rname, opts in urdf_options.items():
        _add_link_clouds(rname, robots[rname], opts, clouds)
    if not clouds:
        raise InvalidInput("clouds: expected at least one [clouds.<name>] table (or a URDF robot with link geometry)")
    generation_s = time.perf_counter() - t0

    generated: dict[str, tuple[GeneratedPair, ...]] = {}
    pairs: dict[frozenset[str], Pair] = {}
    ranges: dict[frozenset[str], float] = {}
    for rname, opts in urdf_options.items():
        generated[rname], monitored = _generated_pairs(rname, robots[rname], opts, clouds)
        for p, r in monitored:
            pairs[frozenset((p.a, p.b))] = p
            if r is not None:
                ranges[frozenset((p.a, p.b))] = r
    for rname in urdf_options:
        for p, r in _cross_generated(rname, robots, urdf_options, generated, range_m):
            pairs[frozenset((p.a, p.b))] = p
            if r is not None:
                ranges[frozenset((p.a, p.b))] = r
    listed, listed_ranges = _listed_pairs(data, clouds, range_m)
    for key, p in listed.items():  # the scene's word wins over a generated pair: its margin, or a disabled one,
        pairs[key] = p             # and its range (none given: the scene's)
        ranges.pop(key, None)
    ranges.update(listed_ranges)
    generated = {r: tuple(_listed_in_scene(g, listed) for g in gs) for r, gs in generated.items()}
    pair_ranges = tuple((pairs[k].a, pairs[k].b, r) for k, r in ranges.items())
    return Scene(name, range_m, robots, clouds, tuple(pairs.values()), path, generation_s, generated, pair_ranges)


def _pair_range(t: Mapping[str, Any], key: str, w: str, margin_m: float, margin_key: str, range_m: float) -> float | None:
    """An optional per-pair range ``t[key]``: None when absent; else checked >= the pairs' margin and <= the
    scene's range (InvalidInput naming the field, what was expected and what came)."""
    if key not in t:
        return None
    r = tables.number(t, key, w, sign="> 0")
    if r > range_m:
        raise InvalidInput(f"{w}.{key}: expected <= range_m = {range_m} m (the engine computes no farther), got {r}")
    if r < margin_m:
        raise InvalidInput(f"{w}.{key}: expected >= {margin_key} = {margin_m} m (a pair is always computed out to "
                           f"its margin), got {r}")
    return r


def _listed_pairs(data: Mapping[str, Any], clouds: Mapping[str, SceneCloud], range_m: float
                  ) -> tuple[dict[frozenset[str], Pair], dict[frozenset[str], float]]:
    """The scene's [[pairs]], checked, by unordered key; and the ranges of those that give one."""
    raw_pairs = data.get("pairs", [])
    if not isinstance(raw_pairs, list):
        raise InvalidInput(f"pairs: expected a list of [[pairs]] tables, got {raw_pairs!r}")
    pairs: dict[frozenset[str], Pair] = {}
    ranges: dict[frozenset[str], float] = {}
    for i, p in enumerate(raw_pairs):
        w = f"pairs[{i}]"
        if not isinstance(p, Mapping):
            raise InvalidInput(f"{w}: expected a table with a, b, margin_m (and optional range_m), got {p!r}")
        tables.check_keys(p, {"a", "b", "margin_m", "range_m"}, w)
        a, b = tables.required(p, "a", w), tables.required(p, "b", w)
        for key, v in (("a", a), ("b", b)):
            if v not in clouds:
                raise InvalidInput(f"{w}.{key}: no cloud named {v!r}; known: {sorted(clouds)}")
        if a == b:
            raise InvalidInput(f"{w}: a cloud cannot be paired with itself ({a!r})")
        if frozenset((a, b)) in pairs:
            raise InvalidInput(f"{w}: pair ({a!r}, {b!r}) is listed twice")
        margin = tables.number(p, "margin_m", w, sign=">= 0")
        if margin > range_m:
            raise InvalidInput(f"{w}.margin_m: expected <= range_m = {range_m} m, got {margin}")
        pairs[frozenset((a, b))] = Pair(a, b, margin)
        r = _pair_range(p, "range_m", w, margin, "margin_m", range_m)
        if r is not None:
            ranges[frozenset((a, b))] = r
    return pairs, ranges


def _listed_in_scene(g: GeneratedPair, listed: Mapping[frozenset[str], Pair]) -> GeneratedPair:
    """A generated pair the scene's [[pairs]] also lists is monitored, at the scene's margin: reason "scene"."""
    return GeneratedPair(g.a, g.b, g.kind, True, "scene") if frozenset((g.a, g.b)) in listed else g


def _cloud(cname: str, t: Any, robots: Mapping[str, SceneRobot], base_dir: str) -> SceneCloud:
    w = f"clouds.{cname}"
    check_name(cname, f"{w}: cloud name")
    if not isinstance(t, Mapping):
        raise InvalidInput(f"{w}: expected a table, got {t!r}")
    gen, fname = t.get("generate"), t.get("file")
    if (gen is None) == (fname is None):
        raise InvalidInput(f"{w}: expected exactly one of generate = {GENERATORS} or file = '<path>'")

    # Attachment: a robot link, or the world.
    robot, link = t.get("robot"), t.get("link")
    frame = t.get("frame", WORLD_FRAME if robot is None else None)
    model: SceneRobot | None = None
    if robot is not None:
        if robot not in robots:
            raise InvalidInput(f"{w}.robot: no robot named {robot!r}; known: {sorted(robots)}")
        if "frame" in t:
            raise InvalidInput(f"{w}.frame: give either frame = 'world' or robot + link, not both")
        model = robots[robot]
        if gen is not None and isinstance(gen, str) and gen.startswith("link:") and link is None:
            link = gen[len("link:"):]
        grabber = getattr(model, "grabber", None)  # the crane's (a URDF robot has none)
        if gen == "grabber" and link is None and grabber is not None:
            link = grabber.name
        if link is None:
            raise InvalidInput(f"{w}.link: missing (expected one of robot {robot!r}'s links {list(model.link_names)})")
        if link not in model.link_names:
            key = "link" if "link" in t else "generate"
            raise InvalidInput(f"{w}.{key}: robot {robot!r} has no link {link!r}; known: {list(model.link_names)}")
        frame = f"{robot}.{link}"
        check_name(frame, f"{w}: frame name {frame!r}")
    elif link is not None:
        raise InvalidInput(f"{w}.link: needs robot = '<name>' as well")
    elif frame != WORLD_FRAME:
        raise InvalidInput(f"{w}.frame: expected 'world' (or robot + link), got {frame!r}")

    if fname is not None:
        tables.check_keys(t, {"file", "points", "seed", "robot", "link", "frame", "speed_bound_m_s"}
                          | _POINT_FILE_FIELDS, w)
        pts, source = _file_cloud(t, w, base_dir)
    else:
        pts, source = _generated_cloud(t, w, gen, model, link), f"generate:{gen}"
    solid = None
    if isinstance(pts, tuple):  # a generator of closed surfaces gives their solid too
        pts, solid = pts
    pts = check_points(pts, f"{w}: points")
    pts.flags.writeable = False
    # how fast its points can move unposed (server.service.speeds); None: the server's rule (0 as loaded)
    speed = tables.number(t, "speed_bound_m_s", w, sign=">= 0") if "speed_bound_m_s" in t else None
    return SceneCloud(cname, pts, frame, robot, link if robot is not None else None, source, solid, speed)


def _generated_cloud(t: Mapping[str, Any], w: str, gen: Any, model: SceneRobot | None, link: str | None) -> np.ndarray:
    from clearance.server.model.scenario import (
        DEFAULT_SCANNER_XYZ_M,
        GRID_SPACING_M,
        BoxObstacle,
        WorkingArea,
        environment_grid_cloud,
        grabber_cloud,
        link_cloud,
    )

    if not isinstance(gen, str):
        raise InvalidInput(f"{w}.generate: expected one of {GENERATORS}, got {gen!r}")
    common = {"generate", "robot", "link", "frame", "speed_bound_m_s"}
    if model is not None and model.kind != "dh" and gen != "environment_grid":
        raise InvalidInput(f"{w}.generate: {gen!r} makes crane parts; robot {model.name!r} is a URDF robot, whose link "
                           "clouds come from its URDF (attach other clouds with file = '<path>')")
    if gen == "grabber":
        tables.check_keys(t, common | {"points", "seed"}, w)
        if model is not None and (model.grabber is None or link != model.grabber.name):
            raise InvalidInput(f"{w}.link: the grabber cloud belongs on the robot's grabber link, got {link!r}")
        return grabber_cloud(tables.integer(t, "points", w, 1000), tables.integer(t, "seed", w, 1, minimum=0))
    if gen.startswith("link:"):
        tables.check_keys(t, common | {"points", "seed", "width_m"}, w)
        gen_link = gen[len("link:"):]
        if model is None:
            raise InvalidInput(f"{w}.robot: generate = {gen!r} needs robot = '<name>'")
        if gen_link not in model.link_names:
            raise InvalidInput(f"{w}.generate: robot {model.name!r} has no link {gen_link!r}; known: {list(model.link_names)}")
        if link != gen_link:
            raise InvalidInput(f"{w}.link: expected {gen_link!r} for generate = {gen!r}, got {link!r}")
        width = tables.number(t, "width_m", w, sign="> 0") if "width_m" in t else None
        n = tables.integer(t, "points", w) if "points" in t else None
        return link_cloud(model, gen_link, n, tables.integer(t, "seed", w, 2, minimum=0), width_m=width)
    if gen == "environment_grid":
        tables.check_keys(
            t,
            common | {"spacing_m", "box_centre_xy_m", "box_size_m", "area_r_min_m", "area_r_max_m",
                      "area_half_angle_deg", "scanner_xyz_m"},
            w,
        )
        if model is not None:
            raise InvalidInput(f"{w}.robot: the environment is a world cloud (frame = 'world')")
        box0, area0 = BoxObstacle(), WorkingArea()
        box = BoxObstacle(
            tables.vector(t, "box_centre_xy_m", w, 2, box0.centre_xy_m),  # type: ignore[arg-type]
            tables.vector(t, "box_size_m", w, 3, box0.size_m, sign="> 0"),  # type: ignore[arg-type]
        )
        area = WorkingArea(
            tables.number(t, "area_r_min_m", w, area0.r_min_m, sign=">= 0"),
            tables.number(t, "area_r_max_m", w, area0.r_max_m, sign="> 0"),
            math.radians(tables.number(t, "area_half_angle_deg", w, math.degrees(area0.half_angle_rad), sign="> 0")),
        )
        if not area.r_min_m < area.r_max_m:
            raise InvalidInput(f"{w}.area_r_max_m: expected > area_r_min_m = {area.r_min_m}, got {area.r_max_m}")
        scanner = t.get("scanner_xyz_m", list(DEFAULT_SCANNER_XYZ_M))
        if scanner is not False:
            scanner = tables.vector(t, "scanner_xyz_m", w, 3, DEFAULT_SCANNER_XYZ_M)
        else:
            scanner = None
        spacing = tables.number(t, "spacing_m", w, GRID_SPACING_M, sign="> 0")
        if spacing < 0.001:
            raise InvalidInput(f"{w}.spacing_m: expected >= 0.001 m (finer grids are too large), got {spacing}")
        return environment_grid_cloud(spacing_m=spacing, box=box, area=area, scanner_xyz_m=scanner)
    if gen == "solids":
        from clearance.server.model.solids import parse_solids, solids_cloud, solids_solid

        tables.check_keys(t, common | {"solids", "spacing_m"}, w)
        if model is not None:
            raise InvalidInput(f"{w}.robot: solids make a world cloud (frame = 'world')")
        solids = parse_solids(t.get("solids"), f"{w}.solids")
        return solids_cloud(solids, tables.number(t, "spacing_m", w, 0.02, sign="> 0")), solids_solid(solids)
    raise InvalidInput(f"{w}.generate: unknown generator {gen!r}; expected one of {GENERATORS}")


#: Point-file suffixes a scene's ``file`` may name (read through scan/pointfiles.py; meshes are the others).
POINT_FILE_SUFFIXES = (".npy", ".las", ".laz", ".e57")
#: The fields of a point-file cloud beyond the common ones.
_POINT_FILE_FIELDS = {"offset_m", "las_classes", "spacing_m"}


def _file_cloud(t: Mapping[str, Any], w: str, base_dir: str) -> tuple[np.ndarray, str]:
    from clearance.server.model.meshes import MESH_SUFFIXES, load_mesh_cloud

    fname = t["file"]
    if not isinstance(fname, str) or not fname:
        raise InvalidInput(f"{w}.file: expected a path string, got {fname!r}")
    p = fname if os.path.isabs(fname) else os.path.normpath(os.path.join(base_dir, fname))
    suffix = os.path.splitext(p)[1].lower()
    seed = tables.integer(t, "seed", w, 0, minimum=0)
    if suffix in POINT_FILE_SUFFIXES:
        return _point_file_cloud(t, w, p, seed), p
    if suffix not in MESH_SUFFIXES:
        raise InvalidInput(f"{w}.file: {p}: expected a file ending in one of {MESH_SUFFIXES + POINT_FILE_SUFFIXES}")
    extra = sorted(set(t) & _POINT_FILE_FIELDS)
    if extra:
        raise InvalidInput(f"{w}: {extra} apply to point files ({', '.join(POINT_FILE_SUFFIXES)}), not to the mesh {p}")
    n = tables.integer(t, "points", w)
    try:
        return load_mesh_cloud(p, n, seed), p
    except InvalidInput as exc:
        raise InvalidInput(f"{w}.file: {exc}") from None


def _point_file_cloud(t: Mapping[str, Any], w: str, p: str, seed: int) -> np.ndarray:
    """A point file's points: origin offset_m subtracted (float64, first), LAS classes kept, spacing, then a count.

    offset_m = [x, y, z] (the file's units), las_classes = [2, 6], spacing_m
    (minimum spacing, cloudproc.downsample), points (at most this many, drawn
    without replacement after the spacing).
    """
    from clearance.server.scan.cloudproc import process_chunks
    from clearance.server.scan.pointfiles import open_points

    n = tables.integer(t, "points", w) if "points" in t else None
    options: dict[str, Any] = {}
    if "offset_m" in t:
        options["offset_m"] = list(tables.vector(t, "offset_m", w, 3, what="[x, y, z], 3 finite numbers"))
    if "las_classes" in t:
        v = t["las_classes"]
        if not (isinstance(v, list) and v and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255
                                                  for c in v)):
            raise InvalidInput(f"{w}.las_classes: expected a list of classification codes 0-255, got {v!r}")
        options["las_classes"] = v
    spacing = tables.number(t, "spacing_m", w, sign="> 0") if "spacing_m" in t else None
    try:
        with open_points(p, **options) as stream:
            arr = process_chunks(stream, crop=None, spacing_m=spacing)
    except InvalidInput as exc:
        raise InvalidInput(f"{w}.file: {exc}") from None
    arr = check_points(arr, f"{w}.file: {p}")
    if n is not None and len(arr) > n:
        arr = arr[np.sort(np.random.default_rng(seed).choice(len(arr), size=n, replace=False))]
    return arr


# ------------------------------------------------------------------ URDF robots
#: The fields of a URDF robot's table ([robots.<name>] with urdf = "<path>"), with their defaults.
URDF_FIELDS: Mapping[str, str] = {
    "urdf": "the URDF file: a path relative to the scene file, absolute, or package://<pkg>/<path> (required)",
    "package_paths": "folders for package:// URIs, relative to the scene file, searched before ROS_PACKAGE_PATH and "
                     "AMENT_PREFIX_PATH (default [])",
    "base_xyz_m": "the base link's position in the world, metres (default [0, 0, 0])",
    "base_rpy_deg": "the base link's orientation, fixed-axis roll, pitch, yaw as in URDF, degrees (or base_rpy_rad; "
                    "default [0, 0, 0])",
    "spacing_m": "link clouds: the surface sampling spacing, metres (default 0.009: about 1000 points per link of a "
                 "7-DOF arm)",
    "seed": "link clouds and self-collision samples: the random seed (default 0)",
    "cloud_prefix": "prepended to each link cloud's name (the link's name; default ''): two robots from one URDF need one",
    "self_margin_m": "the margin of the generated self-collision pairs, metres (default 0.05)",
    "env_margin_m": "the margin of the environment pairs (each moving link cloud x each world cloud), metres (default 0.10)",
    "self_range_m": "the generated self pairs' own range: computed up to it, clear beyond (>= self_margin_m, <= the "
                    "scene's range_m; default: the scene's range_m)",
    "env_range_m": "the environment pairs' own range (>= env_margin_m, <= the scene's range_m; default: range_m)",
    "env_clouds": "the world clouds of the environment pairs (default: every world-frame cloud of the scene)",
    "self_collision_samples": "random configurations of MoveIt's 'never' step (default 10000)",
    "self_collision_margin_m": "a pair is 'never' when it never comes within this distance, metres (default 0: "
                               "contact, as MoveIt); > 0 also disables pairs within it in every sample ('always')",
    "self_collision_cache": "a folder keeping self-collision results between starts, relative to the scene file; "
                            "true: $XDG_CACHE_HOME/clearance (default false: computed at every start)",
    "disable_pairs": "generated pairs not to monitor, [[a, b], ...] by link or cloud names (reason 'scene'); a cross "
                     "pair by its two cloud names",
    "cross_margin_m": "the margin of the cross pairs (each link x each link of another robot of the scene), metres; "
                      "the first robot's of the two (default 0.05)",
    "cross_range_m": "the cross pairs' own range (>= cross_margin_m, <= range_m; default: range_m); also their reach "
                     "in the 'never' step",
    "cross_samples": "random configuration pairs of the cross pairs' 'never' step (default 2000)",
}
DEFAULT_SELF_MARGIN_M = 0.05
DEFAULT_ENV_MARGIN_M = 0.10


@dataclass(frozen=True)
class _UrdfOptions:
    urdf: str
    package_paths: tuple[str, ...]
    T_world_base: np.ndarray
    spacing_m: float
    seed: int
    cloud_prefix: str
    self_margin_m: float
    env_margin_m: float
    self_range_m: float | None
    env_range_m: float | None
    env_clouds: tuple[str, ...] | None
    samples: int
    decision_margin_m: float
    cache_dir: str | None
    disable_pairs: tuple[tuple[str, str], ...]
    cross_margin_m: float = DEFAULT_SELF_MARGIN_M
    cross_range_m: float | None = None
    cross_samples: int = 2000


def rpy_matrix(rpy: Any) -> np.ndarray:
    """(3, 3) rotation of fixed-axis roll, pitch, yaw (URDF's convention): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def default_cache_dir() -> str:
    """$XDG_CACHE_HOME/clearance (default ~/.cache/clearance)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "clearance")


def _urdf_options(t: Mapping[str, Any], w: str, base_dir: str, range_m: float) -> _UrdfOptions:
    from clearance.server.model.link_clouds import DEFAULT_LINK_SPACING_M
    from clearance.server.model.self_collision import DEFAULT_SAMPLES

    tables.check_keys(t, set(URDF_FIELDS) | {"base_rpy_rad"}, w)
    paths = t.get("package_paths", [])
    if not (isinstance(paths, list) and all(isinstance(p, str) and p for p in paths)):
        raise InvalidInput(f"{w}.package_paths: expected a list of folder paths, got {paths!r}")
    paths = tuple(p if os.path.isabs(p) else os.path.normpath(os.path.join(base_dir, p)) for p in paths)
    urdf = _urdf_path(t.get("urdf"), f"{w}.urdf", base_dir, paths)
    T = np.eye(4)
    T[:3, 3] = tables.vector(t, "base_xyz_m", w, 3, (0.0, 0.0, 0.0), what="[x, y, z] in metres")
    if "base_rpy_deg" in t and "base_rpy_rad" in t:
        raise InvalidInput(f"{w}.base_rpy_deg: give base_rpy_deg or base_rpy_rad, not both")
    if "base_rpy_rad" in t:
        T[:3, :3] = rpy_matrix(tables.vector(t, "base_rpy_rad", w, 3, (0.0, 0.0, 0.0), what="[roll, pitch, yaw] in rad"))
    else:
        deg = tables.vector(t, "base_rpy_deg", w, 3, (0.0, 0.0, 0.0), what="[roll, pitch, yaw] in degrees")
        T[:3, :3] = rpy_matrix([math.radians(v) for v in deg])
    margins = {}
    for key, default in (("self_margin_m", DEFAULT_SELF_MARGIN_M), ("env_margin_m", DEFAULT_ENV_MARGIN_M)):
        margins[key] = tables.number(t, key, w, default, sign=">= 0")
        if margins[key] > range_m:
            raise InvalidInput(f"{w}.{key}: expected <= range_m = {range_m} m, got {margins[key]}")
    prefix = t.get("cloud_prefix", "")
    if not isinstance(prefix, str):
        raise InvalidInput(f"{w}.cloud_prefix: expected a string, got {prefix!r}")
    env = t.get("env_clouds")
    if env is not None and not (isinstance(env, list) and all(isinstance(c, str) for c in env)):
        raise InvalidInput(f"{w}.env_clouds: expected a list of cloud names, got {env!r}")
    return _UrdfOptions(
        urdf=urdf, package_paths=paths, T_world_base=T,
        spacing_m=tables.number(t, "spacing_m", w, DEFAULT_LINK_SPACING_M, sign="> 0"),
        seed=tables.integer(t, "seed", w, 0, minimum=0), cloud_prefix=prefix,
        self_margin_m=margins["self_margin_m"], env_margin_m=margins["env_margin_m"],
        self_range_m=_pair_range(t, "self_range_m", w, margins["self_margin_m"], "self_margin_m", range_m),
        env_range_m=_pair_range(t, "env_range_m", w, margins["env_margin_m"], "env_margin_m", range_m),
        env_clouds=None if env is None else tuple(env),
        samples=tables.integer(t, "self_collision_samples", w, DEFAULT_SAMPLES, minimum=1),
        decision_margin_m=tables.number(t, "self_collision_margin_m", w, 0.0, sign=">= 0"),
        cache_dir=_cache_option(t.get("self_collision_cache", False), f"{w}.self_collision_cache", base_dir),
        disable_pairs=_name_pairs(t.get("disable_pairs", []), f"{w}.disable_pairs"),
        **_cross_options(t, w, range_m),
    )


def _cross_options(t: Mapping[str, Any], w: str, range_m: float) -> dict[str, Any]:
    margin = tables.number(t, "cross_margin_m", w, DEFAULT_SELF_MARGIN_M, sign=">= 0")
    if margin > range_m:
        raise InvalidInput(f"{w}.cross_margin_m: expected <= range_m = {range_m} m, got {margin}")
    return {"cross_margin_m": margin,
            "cross_range_m": _pair_range(t, "cross_range_m", w, margin, "cross_margin_m", range_m),
            "cross_samples": tables.integer(t, "cross_samples", w, 2000, minimum=1)}


def _urdf_path(v: Any, w: str, base_dir: str, package_paths: tuple[str, ...]) -> str:
    from clearance.server.model.ros_packages import PackageSearch, UnresolvedPackage

    if not isinstance(v, str) or not v:
        raise InvalidInput(f"{w}: expected a path to a .urdf file, got {v!r}")
    try:
        path = PackageSearch.from_sources(package_paths).resolve(v, base_dir)
    except UnresolvedPackage as exc:
        raise InvalidInput(f"{w}: {v}: unknown package {exc.package!r} (searched {exc.places()}; give "
                           "package_paths, or set ROS_PACKAGE_PATH / AMENT_PREFIX_PATH)") from None
    except ValueError as exc:
        raise InvalidInput(f"{w}: {v}: {exc}") from None
    if not os.path.isfile(path):
        raise InvalidInput(f"{w}: {path}: no such URDF file")
    return path


def _cache_option(v: Any, w: str, base_dir: str) -> str | None:
    if v is False:
        return None
    if v is True:
        return default_cache_dir()
    if isinstance(v, str) and v:
        return v if os.path.isabs(v) else os.path.normpath(os.path.join(base_dir, v))
    raise InvalidInput(f"{w}: expected true, false or a folder path, got {v!r}")


def _name_pairs(v: Any, w: str) -> tuple[tuple[str, str], ...]:
    if not (isinstance(v, list) and all(isinstance(p, list) and len(p) == 2 and all(isinstance(n, str) for n in p)
                                        for p in v)):
        raise InvalidInput(f"{w}: expected a list of [a, b] name pairs, got {v!r}")
    return tuple((a, b) for a, b in v)


def _build_urdf_robot(name: str, o: _UrdfOptions, w: str) -> Any:
    """The UrdfRobot (model.urdf_robot: the URDF read, its link clouds sampled, its self pairs decided)."""
    from clearance.server.model.urdf import URDFError
    from clearance.server.model.urdf_robot import build_urdf_robot

    try:
        return build_urdf_robot(o.urdf, name=name, T_world_base=o.T_world_base, package_paths=o.package_paths,
                                spacing_m=o.spacing_m, seed=o.seed, self_collision_margin_m=o.decision_margin_m,
                                self_collision_samples=o.samples, cache_dir=o.cache_dir, self_margin_m=o.self_margin_m)
    except URDFError as exc:  # kept as the cause: urdf_scene reports the URDF's own line
        raise InvalidInput(f"{w}.urdf: {exc}") from exc


def _add_link_clouds(rname: str, robot: Any, o: _UrdfOptions, clouds: dict[str, SceneCloud]) -> None:
    """One cloud per link with geometry, named cloud_prefix + link, in frame <robot>.<link>."""
    for lc in robot.clouds.values():
        cname = o.cloud_prefix + lc.name
        check_name(cname, f"robots.{rname}.cloud_prefix: the cloud of link {lc.link!r}")
        if cname in clouds:
            raise InvalidInput(f"robots.{rname}: the cloud of link {lc.link!r} would be named {cname!r}, which "
                               f"{clouds[cname].source} already is; set cloud_prefix (e.g. cloud_prefix = '{rname}_')")
        clouds[cname] = SceneCloud(cname, lc.points_link, lc.frame, rname, lc.link, f"urdf:{robot.robot.path}#{lc.link}",
                                   lc.solid)


def _generated_pairs(rname: str, robot: Any, o: _UrdfOptions, clouds: Mapping[str, SceneCloud]
                     ) -> tuple[tuple[GeneratedPair, ...], list[tuple[Pair, float | None]]]:
    """Self pairs (MoveIt's, model.self_collision) and environment pairs (each link cloud x each world cloud);
    the records with their reasons, and the monitored pairs with their margins and ranges (None: the scene's)."""
    w = f"robots.{rname}"
    cloud_of = {link: o.cloud_prefix + link for link in robot.clouds}
    world = [c for c in clouds.values() if c.frame == WORLD_FRAME]
    if o.env_clouds is not None:
        for c in o.env_clouds:
            if c not in clouds or clouds[c].frame != WORLD_FRAME:
                raise InvalidInput(f"{w}.env_clouds: {c!r} is not a world-frame cloud; those are {[x.name for x in world]}")
        world = [clouds[c] for c in o.env_clouds]
    sc = robot.self_collision
    lowered = {frozenset((cloud_of[a], cloud_of[b])): m for (a, b), m in getattr(sc, "lowered", {}).items()}
    records = [GeneratedPair(cloud_of[a], cloud_of[b], "self", True,
                             "margin" if frozenset((cloud_of[a], cloud_of[b])) in lowered else "") for a, b in sc.checked]
    records += [GeneratedPair(cloud_of[a], cloud_of[b], "self", False, r) for (a, b), r in sc.disabled.items()]
    for link, cname in cloud_of.items():
        fixed = robot.tree.is_fixed_to_base(link)  # its distance to a world cloud never changes: nothing to watch
        records += [GeneratedPair(cname, wc.name, "environment", not fixed, "fixed" if fixed else "") for wc in world]
    by_key = {frozenset((g.a, g.b)): k for k, g in enumerate(records)}
    for i, (a, b) in enumerate(o.disable_pairs):
        names = tuple(cloud_of.get(n, n) for n in (a, b))
        k = by_key.get(frozenset(names))
        if k is None and any(clouds[n].robot not in (None, rname) for n in names if n in clouds):
            continue  # a cross pair: _cross_generated disables it
        if k is None:
            raise InvalidInput(f"{w}.disable_pairs[{i}]: ({a!r}, {b!r}) is not a generated pair of robot {rname!r} "
                               "(name two of its links, or a link and a world cloud)")
        g = records[k]
        records[k] = GeneratedPair(g.a, g.b, g.kind, False, "scene")
    pairs = [(Pair(g.a, g.b, lowered.get(frozenset((g.a, g.b)), o.self_margin_m)), o.self_range_m) if g.kind == "self" else
             (Pair(g.a, g.b, o.env_margin_m), o.env_range_m) for g in records if g.monitored]
    return tuple(records), pairs


def _cross_generated(rname: str, robots: Mapping[str, Any], options: Mapping[str, _UrdfOptions],
                     generated: dict[str, tuple[GeneratedPair, ...]], range_m: float
                     ) -> list[tuple[Pair, float | None]]:
    """The cross pairs (model.cross_pairs) of URDF robot ``rname`` with every URDF robot after it in the scene:
    their records added to both robots' ``generated`` (kind "cross"), the monitored ones returned with their
    margin and range (None: the scene's) -- ``rname``'s cross_margin_m and cross_range_m. A cross pair either
    robot's disable_pairs names (by cloud names) is disabled, reason "scene"."""
    from clearance.server.model.cross_pairs import cross_pairs

    names = list(options)
    o = options[rname]
    out: list[tuple[Pair, float | None]] = []
    for other in names[names.index(rname) + 1:]:
        ob = options[other]
        cp = cross_pairs(robots[rname], robots[other], reach_m=o.cross_range_m or range_m, samples=o.cross_samples,
                         seed=o.seed)
        off = {frozenset(p) for p in o.disable_pairs + ob.disable_pairs}
        records = []
        for (la, lb), reason in [*((k, "") for k in cp.checked), *cp.disabled.items()]:
            a, b = o.cloud_prefix + la, ob.cloud_prefix + lb
            if not reason and frozenset((a, b)) in off:
                reason = "scene"
            records.append(GeneratedPair(a, b, "cross", not reason, reason))
        generated[rname] += tuple(records)
        generated[other] += tuple(records)
        out += [(Pair(g.a, g.b, o.cross_margin_m), o.cross_range_m) for g in records if g.monitored]
    return out


def urdf_scene(urdf: str | os.PathLike, *, environment: str | os.PathLike | None = None,
               package_paths: Any = (), name: str | None = None, range_m: float = DEFAULT_RANGE_M) -> Scene:
    """The scene of ``clearance serve --urdf``: one URDF robot with the scene-file defaults (URDF_FIELDS), and the
    points of ``environment`` (any point file scan/pointfiles reads: PLY, PCD, XYZ, CSV, NPY, LAS, E57) as the
    world cloud "environment".

    name : the scene name (default: the URDF's robot name, made a valid scene name). Errors in the URDF are
    its URDFError (``<file>: <element>: <what is wrong>``), in the environment file its PointFileError.
    """
    from clearance.server.model.urdf import URDFError

    urdf = os.fspath(urdf)
    if not urdf.startswith("package://"):
        urdf = os.path.abspath(urdf)
    extra = {}
    if environment is not None:
        from clearance.server.scan.pointfiles import read_points

        env_path = os.path.abspath(os.fspath(environment))
        pts = check_points(read_points(env_path), f"{env_path}: points")
        pts.flags.writeable = False
        extra["environment"] = SceneCloud("environment", pts, WORLD_FRAME, None, None, env_path)
    paths = [os.path.abspath(os.fspath(p)) for p in package_paths]
    robot_name = _robot_name_of(urdf, paths)
    table = {"urdf": urdf, "package_paths": paths}
    data = {"name": name or _scene_name_from(robot_name), "range_m": range_m, "robots": {robot_name: table}}
    try:
        return parse_scene(data, base_dir=os.getcwd(), extra_clouds=extra)
    except InvalidInput as exc:
        if isinstance(exc.__cause__, URDFError):
            raise exc.__cause__ from None
        raise


def _robot_name_of(urdf: str, package_paths: list[str]) -> str:
    """The <robot name> of a URDF as a robot name of the scene (check_name's characters).

    A file that cannot be read or parsed raises load_urdf's URDFError (``<file>: <element>: <what>``).
    """
    import xml.etree.ElementTree as ET

    from clearance.server.model.urdf import load_urdf

    try:
        path = _urdf_path(urdf, "--urdf", os.getcwd(), tuple(package_paths))
    except InvalidInput:
        if not urdf.startswith("package://"):
            load_urdf(urdf)  # a missing or unreadable file: its own message
        raise
    try:
        raw = ET.parse(path).getroot().get("name") or ""
    except (ET.ParseError, OSError):
        load_urdf(path)  # raises URDFParseError with the line and column
        raise
    cleaned = re.sub(r"[^A-Za-z0-9_.-]", "_", raw).lstrip(".-")[:64]
    return cleaned or "robot"


def _scene_name_from(robot_name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", robot_name)[:64] or "robot"
