"""Scene files: robots, clouds and collision pairs read from TOML, and the engine they build.

A scene file (see scenes/paper.toml, the shipped default) has ``name``,
``range_m``, ``[robots.<name>]`` (CraneModel.from_dict), ``[clouds.<name>]``
(generated or read from a file, attached to a robot link or the world) and
``[[pairs]]`` (a, b, margin_m). Relative file paths resolve against the scene
file's folder. Errors name the file and the field.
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
from clearance.proto.messages import DEFAULT_RANGE_M, WORLD_FRAME, Pair
from clearance.server.model import tables
from clearance.server.model.kinematics import CraneModel, link_poses

# Cloud generation and mesh sampling (server.model.scenario / meshes: trimesh, the
# [server] extra) are imported where a cloud is made, so that reading a scene's robot
# (scene_table, robot_from_scene: the controller's) needs numpy only.

#: The generators a cloud's ``generate`` field may name ("link:<name>" for any link).
GENERATORS = ("grabber", "link:<name>", "environment_grid")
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
    """

    name: str
    points_local: np.ndarray
    frame: str
    robot: str | None
    link: str | None
    source: str


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene: the engine's range, robot models, generated/loaded clouds and pairs.

    generation_s : wall time spent generating and loading the clouds.
    """

    name: str
    range_m: float
    robots: Mapping[str, CraneModel]
    clouds: Mapping[str, SceneCloud]
    pairs: tuple[Pair, ...]
    path: str | None = None
    generation_s: float = 0.0
    _by_robot: Mapping[str, tuple[tuple[str, str], ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_robot: dict[str, list[tuple[str, str]]] = {r: [] for r in self.robots}
        for c in self.clouds.values():
            if c.robot is not None:
                by_robot[c.robot].append((c.name, c.link))
        object.__setattr__(self, "_by_robot", {r: tuple(v) for r, v in by_robot.items()})

    def poses_from_joints(self, robot: str, q: Any) -> dict[str, np.ndarray]:
        """cloud name -> T_world_<link> (4, 4) for every cloud attached to ``robot``'s links.

        q : (dof,) joint values, rad / m. The result is what DistanceEngine.query
        takes as ``poses`` (world clouds need none).
        """
        model = self.robots.get(robot)
        if model is None:
            raise UnknownObject(f"no robot named {robot!r} in scene {self.name!r}; known: {sorted(self.robots)}")
        T = link_poses(model, q)
        return {cloud: T[link] for cloud, link in self._by_robot[robot]}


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
    return CraneModel.from_dict(robots[robot], name=robot, where=f"robots.{robot}")


def _read(path: str | os.PathLike | None) -> tuple[str, dict]:
    """(the file's path, its TOML mapping); SceneError when it cannot be read."""
    if path is None:
        ref = importlib.resources.files("clearance.server").joinpath("scenes", DEFAULT_SCENE)
        with importlib.resources.as_file(ref) as p:
            return _read(p)
    path = os.fspath(path)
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


def parse_scene(data: Mapping[str, Any], *, base_dir: str = ".", path: str | None = None) -> Scene:
    """Build a Scene from an already parsed TOML mapping (errors name the field)."""
    tables.check_keys(data, {"name", "range_m", "robots", "clouds", "pairs"}, "the scene")
    name = tables.required(data, "name", "")
    if not isinstance(name, str) or not _SCENE_NAME_RE.match(name):
        raise InvalidInput(f"name: expected 1-64 characters of [A-Za-z0-9_-] (it becomes part of Zenoh keys), got {name!r}")
    range_m = tables.number(data, "range_m", "", DEFAULT_RANGE_M, sign="> 0")

    robots: dict[str, CraneModel] = {}
    raw_robots = data.get("robots", {})
    if not isinstance(raw_robots, Mapping):
        raise InvalidInput(f"robots: expected a table of robot tables, got {raw_robots!r}")
    for rname, table in raw_robots.items():
        check_name(rname, f"robots.{rname}: robot name")
        robots[rname] = CraneModel.from_dict(table, name=rname, where=f"robots.{rname}")

    t0 = time.perf_counter()
    raw_clouds = tables.required(data, "clouds", "")
    if not isinstance(raw_clouds, Mapping) or not raw_clouds:
        raise InvalidInput("clouds: expected at least one [clouds.<name>] table")
    clouds = {cname: _cloud(cname, table, robots, base_dir) for cname, table in raw_clouds.items()}
    generation_s = time.perf_counter() - t0

    raw_pairs = data.get("pairs", [])
    if not isinstance(raw_pairs, list):
        raise InvalidInput(f"pairs: expected a list of [[pairs]] tables, got {raw_pairs!r}")
    pairs = []
    seen: set[frozenset[str]] = set()
    for i, p in enumerate(raw_pairs):
        w = f"pairs[{i}]"
        if not isinstance(p, Mapping):
            raise InvalidInput(f"{w}: expected a table with a, b, margin_m, got {p!r}")
        tables.check_keys(p, {"a", "b", "margin_m"}, w)
        a, b = tables.required(p, "a", w), tables.required(p, "b", w)
        for key, v in (("a", a), ("b", b)):
            if v not in clouds:
                raise InvalidInput(f"{w}.{key}: no cloud named {v!r}; known: {sorted(clouds)}")
        if a == b:
            raise InvalidInput(f"{w}: a cloud cannot be paired with itself ({a!r})")
        if frozenset((a, b)) in seen:
            raise InvalidInput(f"{w}: pair ({a!r}, {b!r}) is listed twice")
        seen.add(frozenset((a, b)))
        margin = tables.number(p, "margin_m", w, sign=">= 0")
        if margin > range_m:
            raise InvalidInput(f"{w}.margin_m: expected <= range_m = {range_m} m, got {margin}")
        pairs.append(Pair(a, b, margin))
    return Scene(name, range_m, robots, clouds, tuple(pairs), path, generation_s)


def _cloud(cname: str, t: Any, robots: Mapping[str, CraneModel], base_dir: str) -> SceneCloud:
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
    model: CraneModel | None = None
    if robot is not None:
        if robot not in robots:
            raise InvalidInput(f"{w}.robot: no robot named {robot!r}; known: {sorted(robots)}")
        if "frame" in t:
            raise InvalidInput(f"{w}.frame: give either frame = 'world' or robot + link, not both")
        model = robots[robot]
        if gen is not None and isinstance(gen, str) and gen.startswith("link:") and link is None:
            link = gen[len("link:"):]
        if gen == "grabber" and link is None and model.grabber is not None:
            link = model.grabber.name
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
        tables.check_keys(t, {"file", "points", "seed", "robot", "link", "frame"} | _POINT_FILE_FIELDS, w)
        pts, source = _file_cloud(t, w, base_dir)
    else:
        pts, source = _generated_cloud(t, w, gen, model, link), f"generate:{gen}"
    pts = check_points(pts, f"{w}: points")
    pts.flags.writeable = False
    return SceneCloud(cname, pts, frame, robot, link if robot is not None else None, source)


def _generated_cloud(t: Mapping[str, Any], w: str, gen: Any, model: CraneModel | None, link: str | None) -> np.ndarray:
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
    common = {"generate", "robot", "link", "frame"}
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
