"""Where a URDF's mesh URIs point: ``package://``, ``file://`` and relative paths, resolved as ROS tools do.

``package://<pkg>/<rest>`` names a file inside the ROS package ``<pkg>``. A package
is looked up, in this order, in

1. the explicit ``package_paths`` (a scene option or ``--package-path``);
2. ``ROS_PACKAGE_PATH`` (ROS 1; ``os.pathsep``-separated folders);
3. ``AMENT_PREFIX_PATH`` (ROS 2; install prefixes: their ``share`` folders);

each folder of these tried by three rules, in order (as ROS 2's ament index,
pinocchio's ``package_dirs`` and rospack find them):

   a. the **ament index**: the folder (a ``share`` folder) or its ``share`` (an install
      prefix) holds ``ament_index/resource_index/packages/<pkg>``: the package is
      ``<share>/<pkg>`` whatever its ``package.xml`` calls itself (example-robot-data's wheel
      installs ``share/example-robot-data`` whose ``package.xml`` says ``example_robot_descriptions``);
   b. **by folder name**: the folder is named ``<pkg>``, or holds a sub-folder ``<pkg>`` (pinocchio's rule);
   c. **by package.xml**: the folder's own ``package.xml``, or one up to two levels down
      (a catkin ``src/``), names ``<pkg>``;

4. the URDF's own folder and its ancestors (the folder is the package by name, or
   holds a sub-folder of that name; no deeper search): a description
   package laid out as ``<pkg>/urdf/robot.urdf`` with ``package://<pkg>/meshes/...``
   resolves with no set-up, and so do URDFs that ship their meshes beside them under
   the "package" name (pybullet_data's ``package://meshes/...``);
5. an installed Python package of that name (its folder; found without importing it):
   robot descriptions shipped as Python packages, e.g. ``package://pybullet_data/kuka_iiwa/model.urdf``
   (pybullet's wheel) -- how the shipped iiwa scene names its URDF without a copy of it.

``file://<path>`` is a path (absolute, or relative to the URDF's folder); a plain
path is relative to the URDF's folder. Nothing here opens the files.
"""
from __future__ import annotations

import importlib.util
import os
import re
import urllib.parse
from dataclasses import dataclass
from typing import Iterable, Mapping

#: Environment variables read for package search paths (ROS 1, ROS 2).
ROS_PACKAGE_PATH = "ROS_PACKAGE_PATH"
AMENT_PREFIX_PATH = "AMENT_PREFIX_PATH"
#: How many folders above the URDF are searched for the package (rule 4).
URDF_ANCESTORS = 3
#: Where an ament index (ROS 2) lists the packages of a share folder: one marker file per package name.
AMENT_INDEX = os.path.join("ament_index", "resource_index", "packages")
_PACKAGE_NAME_RE = re.compile(r"<name>\s*([^<\s]+)\s*</name>")


class UnresolvedPackage(LookupError):
    """package://<pkg>/... names a package found in none of the search folders (``searched``)."""

    def __init__(self, package: str, searched: tuple[str, ...], ancestors: tuple[str, ...] = ()) -> None:
        super().__init__(package)
        self.package = package
        self.searched = searched
        self.ancestors = ancestors

    def places(self) -> str:
        """Where it was looked for, by rule, in words (for the error message)."""
        p = self.package
        dirs = ", ".join(self.searched) or "none given"
        anc = ", ".join(self.ancestors) or "none"
        return (f"package paths [{dirs}] (an ament index listing {p!r}, a folder named {p!r}, a package.xml naming it); "
                f"the URDF's folder and its ancestors [{anc}] (a folder named {p!r}); the installed Python packages")


@dataclass(frozen=True)
class PackageSearch:
    """The folders searched for ``package://`` URIs, in order (see the module docstring).

    package_dirs : folders that are or hold packages (explicit, then ROS_PACKAGE_PATH,
        then AMENT_PREFIX_PATH's ``share`` folders).
    """

    package_dirs: tuple[str, ...] = ()

    @classmethod
    def from_sources(cls, package_paths: Iterable[str | os.PathLike] = (), env: Mapping[str, str] | None = None) -> "PackageSearch":
        """Explicit folders first, then the ROS environment variables of ``env`` (default os.environ)."""
        env = os.environ if env is None else env
        dirs = [os.path.abspath(os.fspath(p)) for p in package_paths]
        dirs += [os.path.abspath(p) for p in env.get(ROS_PACKAGE_PATH, "").split(os.pathsep) if p]
        dirs += [os.path.join(os.path.abspath(p), "share") for p in env.get(AMENT_PREFIX_PATH, "").split(os.pathsep) if p]
        return cls(tuple(dict.fromkeys(dirs)))

    def find_package(self, package: str, urdf_dir: str) -> str:
        """The folder of ``package``; UnresolvedPackage listing what was searched."""
        for d in self.package_dirs:
            found = _package_in(d, package, deep=True)
            if found is not None:
                return found
        ancestors = _ancestors(urdf_dir)
        for d in ancestors:
            found = _package_in(d, package, deep=False)
            if found is not None:
                return found
        found = _python_package(package)
        if found is not None:
            return found
        raise UnresolvedPackage(package, self.package_dirs, ancestors)

    def resolve(self, uri: str, urdf_dir: str) -> str:
        """The absolute path a mesh URI names (the file may not exist).

        Raises UnresolvedPackage for an unknown package, ValueError for a URI
        scheme other than package:// and file:// or an empty path.
        """
        if uri.startswith("package://"):
            package, _, rest = uri[len("package://"):].partition("/")
            if not package or not rest:
                raise ValueError("expected package://<package>/<path>")
            return os.path.normpath(os.path.join(self.find_package(package, urdf_dir), rest))
        if uri.startswith("file://"):
            path = urllib.parse.unquote(uri[len("file://"):])
        elif re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", uri):
            raise ValueError(f"unsupported URI scheme {uri.split('://')[0]!r} (expected package://, file:// or a path)")
        else:
            path = uri
        if not path:
            raise ValueError("empty path")
        return os.path.normpath(path if os.path.isabs(path) else os.path.join(urdf_dir, path))


def _ancestors(urdf_dir: str) -> tuple[str, ...]:
    out, d = [], os.path.abspath(urdf_dir)
    for _ in range(URDF_ANCESTORS + 1):
        out.append(d)
        parent = os.path.dirname(d)
        if parent == d:
            break
        d = parent
    return tuple(out)


def _declared_name(folder: str) -> str | None:
    try:
        with open(os.path.join(folder, "package.xml"), encoding="utf-8", errors="replace") as f:
            m = _PACKAGE_NAME_RE.search(f.read(65536))
    except OSError:
        return None
    return m.group(1) if m else None


def _package_in(folder: str, package: str, *, deep: bool) -> str | None:
    """The package's folder by the module docstring's rules a-c, or None. Not ``deep`` (rule 4's ancestors):
    no ament index, and only the folder's own package.xml."""
    if not os.path.isdir(folder):
        return None
    if deep:
        for share in (folder, os.path.join(folder, "share")):  # a: a share folder, or an install prefix
            if os.path.isfile(os.path.join(share, AMENT_INDEX, package)) and os.path.isdir(os.path.join(share, package)):
                return os.path.join(share, package)
    if os.path.basename(folder) == package:  # b: by folder name
        return folder
    direct = os.path.join(folder, package)
    if os.path.isdir(direct):
        return direct
    if _declared_name(folder) == package:  # c: by package.xml, the folder or (deep) up to two levels down
        return folder
    if not deep:
        return None
    for level1 in _subdirs(folder):
        if _declared_name(level1) == package:
            return level1
        for level2 in _subdirs(level1):
            if _declared_name(level2) == package:
                return level2
    return None


def _subdirs(folder: str) -> list[str]:
    try:
        return sorted(e.path for e in os.scandir(folder) if e.is_dir() and not e.name.startswith("."))
    except OSError:
        return []


def _python_package(package: str) -> str | None:
    """The folder of an installed top-level Python package named ``package`` (rule 5), or None.

    ``find_spec`` of a top-level name locates the package without running its ``__init__``.
    """
    if not package.isidentifier():
        return None
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return None
    locations = list(spec.submodule_search_locations or ()) if spec is not None else []
    return os.path.abspath(locations[0]) if locations and os.path.isdir(locations[0]) else None
