"""A robot from its URDF: links, joints, geometry and the actuated-joint order, as an immutable model.

yourdfpy reads the URDF's elements (origins, axes, limits, mimic tags, geometry);
the model is ours and so is the validation, which yourdfpy barely does (it
recovers from malformed XML, warns about a missing mesh, loads a joint cycle,
and fails on a link with two parents with ``list.remove(x): x not in list``).
Every problem is a ``URDFError`` (an ``InvalidInput``) whose message reads
``<file>: <element>: <what is wrong>``; the subclasses tell the kinds apart.

Conventions (the URDF specification): a joint's ``<origin>`` is the child link's
frame in the parent link's frame at q = 0, ``T_parent_child(q) = T_origin @ M(q)``
with ``M`` a rotation by q about ``axis`` (revolute, continuous) or a translation
by q along it (prismatic); ``rpy`` are fixed-axis X, Y, Z rotations
(``R = Rz(y) Ry(p) Rx(r)``). A mimic joint's value is ``multiplier * q_source + offset``.
The actuated joints are the moving joints that mimic none, in document order
(yourdfpy's and pybullet's order).

Supported joint types: fixed, revolute, continuous, prismatic (floating and
planar joints are refused; a ``<mimic>`` on a fixed joint is ignored, with one warning). Geometry: mesh (STL, OBJ, DAE, PLY; any format
trimesh reads), box, cylinder, sphere. Mesh URIs resolve through
``ros_packages.PackageSearch``; a missing file or an unknown package is an error
here, at load time, so a server never starts with a hole in its robot.
"""
from __future__ import annotations

import hashlib
import io
import logging
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Mapping

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.model.ros_packages import PackageSearch, UnresolvedPackage

log = logging.getLogger(__name__)

FIXED = "fixed"
REVOLUTE = "revolute"
CONTINUOUS = "continuous"
PRISMATIC = "prismatic"
JOINT_TYPES = (FIXED, REVOLUTE, CONTINUOUS, PRISMATIC)
GEOMETRY_KINDS = ("mesh", "box", "cylinder", "sphere")


# ------------------------------------------------------------------ errors
class URDFError(InvalidInput):
    """A URDF that cannot make a robot. ``str(e)`` is ``<file>: <element>: <what is wrong>``."""

    def __init__(self, file: str, element: str, problem: str) -> None:
        super().__init__(f"{file}: {element}: {problem}")
        self.file, self.element, self.problem = file, element, problem

    def __reduce__(self):  # picklable across processes despite the 3-argument constructor
        return (type(self), (self.file, self.element, self.problem))


class URDFParseError(URDFError):
    """Not XML, not a <robot>, or an element missing / malformed (a name, a number)."""


class URDFTreeError(URDFError):
    """The links and joints do not form one tree."""


class JointCycle(URDFTreeError):
    """Joints form a cycle (or no link is free to be the root)."""


class TwoParents(URDFTreeError):
    """A link is the child of two joints."""


class UnknownLink(URDFTreeError):
    """A joint names a link that is not defined."""


class SeveralRoots(URDFTreeError):
    """More than one link is the child of no joint: the robot is not connected."""


class URDFMeshError(URDFError):
    """A mesh cannot be had."""


class MeshFileMissing(URDFMeshError):
    """A mesh URI resolves to no file."""


class UnknownPackage(URDFMeshError):
    """A package:// URI names a package found in none of the search folders."""


class EmptyMesh(URDFMeshError):
    """A mesh file loads as nothing (no triangles with area)."""


# ------------------------------------------------------------------ the model
def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Geometry:
    """One ``<collision>`` or ``<visual>`` shape of a link, in the link's frame.

    kind : "mesh", "box", "cylinder" (along z, centred) or "sphere" (centred).
    T_link_geometry : (4, 4) the element's ``<origin>`` (identity when absent).
    mesh_path : the resolved absolute file path (mesh); mesh_uri : as written in the URDF.
    scale : (3,) the mesh's scale (ones when absent).
    size_m : (3,) box extents; radius_m, length_m : cylinder / sphere.
    element : where it is in the URDF, for messages ("link 'l' <collision 0>").
    """

    kind: str
    T_link_geometry: np.ndarray
    element: str
    mesh_path: str | None = None
    mesh_uri: str | None = None
    scale: np.ndarray | None = None
    size_m: np.ndarray | None = None
    radius_m: float | None = None
    length_m: float | None = None


@dataclass(frozen=True, eq=False)
class Link:
    """A URDF link: its collision and visual shapes (either may be empty)."""

    name: str
    collisions: tuple[Geometry, ...] = ()
    visuals: tuple[Geometry, ...] = ()


@dataclass(frozen=True)
class Mimic:
    """``value = multiplier * value(joint) + offset`` (the URDF ``<mimic>`` tag)."""

    joint: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True, eq=False)
class Joint:
    """A URDF joint.

    type : fixed, revolute, continuous or prismatic.
    T_parent_origin : (4, 4) the child's frame in the parent's at q = 0 (``<origin>``).
    axis : (3,) unit vector in the child's (= joint) frame; (1, 0, 0) for fixed joints.
    lower, upper : position limits, rad or m (-inf / inf for continuous; 0 / 0 for fixed).
    velocity_max, effort_max : the ``<limit>`` velocity (rad/s or m/s) and effort (N m or N);
        inf when not given.
    mimic : the joint this one follows, or None.
    """

    name: str
    type: str
    parent: str
    child: str
    T_parent_origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    velocity_max: float = math.inf
    effort_max: float = math.inf
    mimic: Mimic | None = None

    @property
    def actuated(self) -> bool:
        """A joint with a value of its own (moving, mimicking none)."""
        return self.type != FIXED and self.mimic is None


@dataclass(frozen=True, eq=False)
class Robot:
    """A robot read from a URDF.

    links : every link, parents before children (the base first; otherwise document order).
    joints : every joint, in the same order as the links they move (joints[i].child is links[i + 1].name).
    actuated_joints : names of the joints q is given for, in URDF document order.
    path : the URDF file as given; sha256 : of its bytes.
    """

    name: str
    path: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    actuated_joints: tuple[str, ...]
    sha256: str
    _link_by_name: Mapping[str, Link] = field(init=False, repr=False)
    _joint_by_name: Mapping[str, Joint] = field(init=False, repr=False)
    _joint_by_child: Mapping[str, Joint] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_link_by_name", {l.name: l for l in self.links})
        object.__setattr__(self, "_joint_by_name", {j.name: j for j in self.joints})
        object.__setattr__(self, "_joint_by_child", {j.child: j for j in self.joints})

    @property
    def base_link(self) -> str:
        """The root of the tree: the one link that is no joint's child."""
        return self.links[0].name

    @property
    def link_names(self) -> tuple[str, ...]:
        return tuple(l.name for l in self.links)

    def link(self, name: str) -> Link:
        return self._link_by_name[name]

    def joint(self, name: str) -> Joint:
        return self._joint_by_name[name]

    def parent_joint(self, link: str) -> Joint | None:
        """The joint whose child ``link`` is (None for the base)."""
        return self._joint_by_child.get(link)


# ------------------------------------------------------------------ loading
def load_urdf(
    path: str | os.PathLike,
    *,
    package_paths: Iterable[str | os.PathLike] = (),
    env: Mapping[str, str] | None = None,
) -> Robot:
    """Read, check and resolve a URDF file into a Robot.

    package_paths : folders for package:// URIs, searched before ROS_PACKAGE_PATH
        and AMENT_PREFIX_PATH of ``env`` (default os.environ); see ros_packages.
    Raises a URDFError subclass naming the file, the element and the problem.
    Meshes are found (their files must exist) but not loaded: link_geometry does that.
    """
    file = os.fspath(path)
    try:
        with open(file, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise URDFParseError(file, "file", f"cannot read: {exc.strerror or exc}") from None
    return parse_urdf(data, file=file, package_search=PackageSearch.from_sources(package_paths, env))


def parse_urdf(data: bytes, *, file: str, package_search: PackageSearch | None = None) -> Robot:
    """A Robot from URDF bytes; ``file`` names it in messages and anchors relative mesh paths."""
    root = _strict_xml(data, file)
    _check_elements(root, file)
    parsed = _yourdfpy_robot(data, file)
    search = package_search or PackageSearch()
    urdf_dir = os.path.dirname(os.path.abspath(file))
    links = {l.name: _link(l, file, urdf_dir, search) for l in parsed.links}
    joints = [_joint(j, file) for j in parsed.joints]
    _warn_fixed_mimics(file, parsed.joints)
    order = _tree_order(file, [l.name for l in parsed.links], joints)
    by_child = {j.child: j for j in joints}
    _check_mimics(file, joints)
    return Robot(
        name=parsed.name,
        path=file,
        links=tuple(links[n] for n in order),
        joints=tuple(by_child[n] for n in order[1:]),
        actuated_joints=tuple(j.name for j in joints if j.actuated),
        sha256=hashlib.sha256(data).hexdigest(),
    )


def _strict_xml(data: bytes, file: str) -> ET.Element:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        line, col = exc.position
        raise URDFParseError(file, f"line {line}, column {col + 1}", f"not well-formed XML ({str(exc).split(':')[0]})") from None
    if root.tag != "robot":
        raise URDFParseError(file, f"<{root.tag}>", "expected the root element <robot>")
    if not root.get("name"):
        raise URDFParseError(file, "<robot>", "missing the attribute name")
    return root


# attribute -> the counts of numbers it may hold, per tag (what yourdfpy would fail on without saying where)
_NUMBERS: Mapping[str, Mapping[str, tuple[int, ...]]] = {
    "origin": {"xyz": (3,), "rpy": (3,)},
    "axis": {"xyz": (3,)},
    "limit": {"lower": (1,), "upper": (1,), "effort": (1,), "velocity": (1,)},
    "mimic": {"multiplier": (1,), "offset": (1,)},
    "box": {"size": (3,)},
    "cylinder": {"radius": (1,), "length": (1,)},
    "sphere": {"radius": (1,)},
    "mesh": {"scale": (1, 3)},
    "mass": {"value": (1,)},
    "inertia": {k: (1,) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
    "color": {"rgba": (4,)},
}
_REQUIRED: Mapping[str, tuple[str, ...]] = {
    "box": ("size",), "cylinder": ("radius", "length"), "sphere": ("radius",), "mesh": ("filename",),
    "parent": ("link",), "child": ("link",), "mimic": ("joint",),
}


def _numbers(text: str) -> list[float]:
    return [float(v) for v in text.replace(",", " ").split()]


def _walk(el: ET.Element, label: str) -> Iterator[tuple[ET.Element, str]]:
    counts: dict[str, int] = {}
    for child in el:
        if not isinstance(child.tag, str):
            continue  # comments, processing instructions
        k = counts.get(child.tag, 0)
        counts[child.tag] = k + 1
        sub = f"{label} <{child.tag} {k}>" if child.tag in ("visual", "collision") else f"{label} <{child.tag}>"
        yield child, sub
        yield from _walk(child, sub)


def _check_elements(root: ET.Element, file: str) -> None:
    """Names, parents / children, geometry and every number, checked where they are (before yourdfpy)."""
    for el in root:
        if el.tag not in ("link", "joint", "material"):
            continue
        name = el.get("name")
        if not name:
            raise URDFParseError(file, f"<{el.tag}>", "missing the attribute name")
        label = f"{el.tag} {name!r}"
        if el.tag == "joint":
            if not el.get("type"):
                raise URDFParseError(file, label, "missing the attribute type")
            for tag in ("parent", "child"):
                if el.find(tag) is None:
                    raise URDFParseError(file, label, f"missing the element <{tag} link=...>")
        for sub, where in _walk(el, label):
            if sub.tag in ("visual", "collision"):
                g = sub.find("geometry")
                shapes = [] if g is None else [c for c in g if isinstance(c.tag, str)]
                if len(shapes) != 1 or shapes[0].tag not in GEOMETRY_KINDS:
                    got = ", ".join(f"<{c.tag}>" for c in shapes) or "nothing"
                    raise URDFParseError(file, where, f"expected <geometry> holding one of <mesh>, <box>, <cylinder>, <sphere>, got {got}")
            for attr in _REQUIRED.get(sub.tag, ()):
                if not sub.get(attr):
                    raise URDFParseError(file, where, f"missing the attribute {attr}")
            for attr, counts in _NUMBERS.get(sub.tag, {}).items():
                text = sub.get(attr)
                if text is None:
                    continue
                try:
                    vals = _numbers(text)
                except ValueError:
                    vals = None
                if vals is None or len(vals) not in counts or not all(math.isfinite(v) for v in vals):
                    want = " or ".join(str(c) for c in counts)
                    raise URDFParseError(file, f"{where} {attr}", f"expected {want} finite number(s), got {text!r}")


def _yourdfpy_robot(data: bytes, file: str):
    import yourdfpy  # imported here: it pulls in trimesh's optional modules, and only URDF users pay for that

    try:
        urdf = yourdfpy.URDF.load(
            io.BytesIO(data), build_scene_graph=False, build_collision_scene_graph=False, load_meshes=False,
            load_collision_meshes=False, mesh_dir=os.path.dirname(os.path.abspath(file)),
        )
    except Exception as exc:  # anything _check_elements did not foresee
        raise URDFParseError(file, "<robot>", f"cannot be read ({type(exc).__name__}: {exc})") from None
    return urdf.robot


def _geometry(g, file: str, where: str, urdf_dir: str, search: PackageSearch) -> Geometry:
    T = _frozen(np.eye(4) if g.origin is None else g.origin)
    shape = g.geometry
    if shape.mesh is not None:
        uri = shape.mesh.filename
        path = _resolve(uri, file, f"{where} <mesh filename={uri!r}>", urdf_dir, search)
        s = shape.mesh.scale
        scale = np.ones(3) if s is None else np.broadcast_to(np.asarray(s, dtype=np.float64), (3,))
        if not np.all(scale != 0.0):
            raise URDFParseError(file, f"{where} <mesh scale>", f"expected non-zero scale factors, got {scale.tolist()}")
        return Geometry("mesh", T, where, mesh_path=path, mesh_uri=uri, scale=_frozen(scale))
    if shape.box is not None:
        size = np.asarray(shape.box.size, dtype=np.float64)
        if not np.all(size > 0.0):
            raise URDFParseError(file, f"{where} <box size>", f"expected 3 positive extents, got {size.tolist()}")
        return Geometry("box", T, where, size_m=_frozen(size))
    if shape.cylinder is not None:
        r, h = float(shape.cylinder.radius), float(shape.cylinder.length)
        if not (r > 0.0 and h > 0.0):
            raise URDFParseError(file, f"{where} <cylinder>", f"expected a positive radius and length, got {r}, {h}")
        return Geometry("cylinder", T, where, radius_m=r, length_m=h)
    r = float(shape.sphere.radius)
    if not r > 0.0:
        raise URDFParseError(file, f"{where} <sphere radius>", f"expected a positive radius, got {r}")
    return Geometry("sphere", T, where, radius_m=r)


def _resolve(uri: str, file: str, where: str, urdf_dir: str, search: PackageSearch) -> str:
    try:
        path = search.resolve(uri, urdf_dir)
    except UnresolvedPackage as exc:
        raise UnknownPackage(
            file, where, f"unknown package {exc.package!r} (searched {exc.places()}; "
            "give package_paths, or set ROS_PACKAGE_PATH / AMENT_PREFIX_PATH)"
        ) from None
    except ValueError as exc:
        raise URDFParseError(file, where, str(exc)) from None
    if not os.path.isfile(path):
        raise MeshFileMissing(file, where, f"no such mesh file {path}")
    return path


def _link(l, file: str, urdf_dir: str, search: PackageSearch) -> Link:
    label = f"link {l.name!r}"
    cols = tuple(_geometry(c, file, f"{label} <collision {i}>", urdf_dir, search) for i, c in enumerate(l.collisions))
    vis = tuple(_geometry(v, file, f"{label} <visual {i}>", urdf_dir, search) for i, v in enumerate(l.visuals))
    return Link(l.name, cols, vis)


def _joint(j, file: str) -> Joint:
    label = f"joint {j.name!r}"
    if j.type not in JOINT_TYPES:
        raise URDFParseError(file, label, f"unsupported type {j.type!r} (expected one of {', '.join(JOINT_TYPES)})")
    T = _frozen(np.eye(4) if j.origin is None else j.origin)
    axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
    if j.type == FIXED:
        axis = np.array([1.0, 0.0, 0.0])  # unused; URDFs write "0 0 0" here too
    else:
        n = float(np.linalg.norm(axis))
        if not n > 1e-12:
            raise URDFParseError(file, f"{label} <axis xyz>", f"expected a non-zero axis for a {j.type} joint, got {axis.tolist()}")
        axis = axis / n
    lim = j.limit
    lower, upper = (0.0, 0.0) if j.type == FIXED else (-math.inf, math.inf)
    if j.type in (REVOLUTE, PRISMATIC):
        if lim is None:
            raise URDFParseError(file, label, f"a {j.type} joint needs <limit lower=... upper=...>")
        # the URDF specification's defaults: lower and upper 0 when absent
        lower = 0.0 if lim.lower is None else float(lim.lower)
        upper = 0.0 if lim.upper is None else float(lim.upper)
        if not lower <= upper:
            raise URDFParseError(file, f"{label} <limit>", f"expected lower <= upper, got lower {lower}, upper {upper}")
    velocity = math.inf if lim is None or lim.velocity is None else float(lim.velocity)
    effort = math.inf if lim is None or lim.effort is None else float(lim.effort)
    if velocity < 0.0 or effort < 0.0:
        raise URDFParseError(file, f"{label} <limit>", f"expected velocity and effort >= 0, got {velocity}, {effort}")
    mimic = None
    if j.mimic is not None and j.type != FIXED:  # a fixed joint's <mimic> means nothing: parse_urdf warns, once
        mimic = Mimic(j.mimic.joint, float(j.mimic.multiplier), float(j.mimic.offset))
    return Joint(j.name, j.type, j.parent, j.child, T, _frozen(axis), lower, upper, velocity, effort, mimic)


def _tree_order(file: str, link_names: list[str], joints: list[Joint]) -> list[str]:
    """Link names, parents first (document order among the ready ones); one root, no cycle."""
    seen: set[str] = set()
    for name in link_names:
        if name in seen:
            raise URDFParseError(file, f"link {name!r}", "defined twice")
        seen.add(name)
    joint_names: set[str] = set()
    parent_of: dict[str, Joint] = {}
    for j in joints:
        label = f"joint {j.name!r}"
        if j.name in joint_names:
            raise URDFParseError(file, label, "defined twice")
        joint_names.add(j.name)
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in seen:
                raise UnknownLink(file, f"{label} <{role} link={link!r}>", f"unknown link {link!r} (links: {', '.join(link_names)})")
        if j.child in parent_of:
            raise TwoParents(file, label, f"link {j.child!r} already has a parent, joint {parent_of[j.child].name!r}: a link has one parent")
        if j.parent == j.child:
            raise JointCycle(file, label, f"joins link {j.child!r} to itself")
        parent_of[j.child] = j
    roots = [n for n in link_names if n not in parent_of]
    if not roots:
        raise JointCycle(file, "<robot>", "no root link: every link is the child of a joint, so the joints form a cycle")
    children: dict[str, list[str]] = {n: [] for n in link_names}
    for j in joints:
        children[j.parent].append(j.child)
    index = {n: i for i, n in enumerate(link_names)}
    order, reached = [], {roots[0]}
    frontier = [roots[0]]
    while frontier:  # parents first; among links ready at once, document order
        frontier.sort(key=index.__getitem__)
        n = frontier.pop(0)
        order.append(n)
        for c in children[n]:
            reached.add(c)
            frontier.append(c)
    if len(roots) > 1:
        raise SeveralRoots(
            file, "<robot>", f"{len(roots)} root links ({', '.join(repr(r) for r in roots)}): every link but the base "
            "must be the child of a joint"
        )
    unreached = [n for n in link_names if n not in reached]
    if unreached:
        cycle, n = [], unreached[0]
        while n not in cycle:
            cycle.append(n)
            n = parent_of[n].parent
        cycle = cycle[cycle.index(n):]
        path = " -> ".join(reversed(cycle + [cycle[0]]))
        raise JointCycle(file, f"joint {parent_of[cycle[0]].name!r}", f"closes a cycle of joints ({path})")
    return order


def _warn_fixed_mimics(file: str, parsed_joints) -> None:
    """One warning naming every fixed joint with a <mimic> (ignored: a fixed joint has no value to follow with;
    pinocchio and yourdfpy load such URDFs, e.g. talos_reduced.urdf's gripper joints)."""
    names = [j.name for j in parsed_joints if j.type == FIXED and j.mimic is not None]
    if names:
        log.warning("%s: %d fixed joint(s) carry a <mimic> tag, which means nothing on a fixed joint: ignored (%s)",
                    file, len(names), ", ".join(repr(n) for n in names))


def _check_mimics(file: str, joints: list[Joint]) -> None:
    by_name = {j.name: j for j in joints}
    for j in joints:
        if j.mimic is None:
            continue
        src = by_name.get(j.mimic.joint)
        label = f"joint {j.name!r} <mimic joint={j.mimic.joint!r}>"
        if src is None:
            raise URDFParseError(file, label, f"unknown joint {j.mimic.joint!r} (joints: {', '.join(by_name)})")
        if src.type == FIXED:
            raise URDFParseError(file, label, f"joint {src.name!r} is fixed: there is nothing to follow")
        seen = [j.name]
        while src is not None and src.mimic is not None:  # chains resolve (tree_kinematics composes them); loops do not
            if src.name in seen:
                raise URDFParseError(file, label, f"mimic joints follow each other in a loop ({' -> '.join(seen + [src.name])})")
            seen.append(src.name)
            src = by_name.get(src.mimic.joint)
            if src is None:
                break  # that joint's own check names the unknown one
