"""Where a URDF's mesh URIs point: ``package://``, ``file://`` and relative paths, resolved as ROS tools do.

``package://<pkg>/<rest>`` names a file inside the ROS package ``<pkg>``. A package
is looked up, in this order, in

1. the explicit ``package_paths`` (a scene option or ``--package-path``): each
   entry a folder that either *is* the package (its name is ``<pkg>``, or its
   ``package.xml`` says so) or *holds* it (a sub-folder ``<pkg>``, or a
   ``package.xml`` naming ``<pkg>`` up to two levels down, as a catkin ``src/``);
2. ``ROS_PACKAGE_PATH`` (ROS 1; ``os.pathsep``-separated folders, same rule);
3. ``AMENT_PREFIX_PATH`` (ROS 2; install prefixes: the package is ``<prefix>/share/<pkg>``);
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
_PACKAGE_NAME_RE = re.compile(r"<name>\s*([^<\s]+)\s*</name>")


class UnresolvedPackage(LookupError):
    """package://<pkg>/... names a package found in none of the search folders (``searched``)."""

    def __init__(self, package: str, searched: tuple[str, ...]) -> None:
        super().__init__(package)
        self.package = package
        self.searched = searched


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
        raise UnresolvedPackage(package, self.package_dirs + ancestors + ("the installed Python packages",))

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
    """``folder`` itself, ``folder/<package>``, or (deep) a package.xml naming it up to two levels down."""
    if not os.path.isdir(folder):
        return None
    if _declared_name(folder) == package or (os.path.basename(folder) == package and _declared_name(folder) is None):
        return folder
    direct = os.path.join(folder, package)
    if os.path.isdir(direct) and _declared_name(direct) in (None, package):
        return direct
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
