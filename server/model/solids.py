"""World solids of a scene (a table, a box, a post): their description, and their surfaces as a point cloud.

A solid is a box (centre, size, a yaw about z) or an upright cylinder (centre,
radius, height), world frame, metres. The same description gives the server
its cloud (``solids_cloud``: each surface sampled on a grid of ``spacing_m``,
points inside another solid of the list or on its surface dropped, so a post
standing on a table shows no table points under its foot, nor its own sole) and the simulator its true geometry (the
controller's ground truth builds python-fcl shapes from it).

In a scene file (``generate = "solids"``)::

    [clouds.obstacles]
    generate = "solids"
    spacing_m = 0.015
    solids = [
      { kind = "box", centre_m = [0.55, 0.0, 0.11], size_m = [0.16, 0.20, 0.22] },
      { kind = "cylinder", centre_m = [0.2, -0.6, 0.45], radius_m = 0.03, height_m = 0.9 },
    ]
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.model import tables
from clearance.server.native.solids import Solid as NativeSolid

BOX, CYLINDER = "box", "cylinder"
KINDS = (BOX, CYLINDER)
#: Finest spacing a solids cloud may ask for, metres (finer grids grow too large).
MIN_SPACING_M = 0.002


@dataclass(frozen=True)
class Solid:
    """One solid, world frame, metres.

    kind : "box" (size_m: extents along its own x, y, z; yaw_rad about z) or
    "cylinder" (upright: radius_m, height_m). centre_m : (3,) its centre.
    """

    kind: str
    centre_m: tuple[float, float, float]
    size_m: tuple[float, float, float] | None = None
    radius_m: float | None = None
    height_m: float | None = None
    yaw_rad: float = 0.0
    name: str = ""

    @property
    def T_world_solid(self) -> np.ndarray:
        """(4, 4) the solid's frame: origin at its centre, z up, turned by yaw."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.centre_m
        return T

    def contains(self, points_world: np.ndarray, tol_m: float = 1e-9) -> np.ndarray:
        """(n,) bool: the points inside the solid deeper than tol_m (a negative tol_m takes in its surface too)."""
        T = self.T_world_solid
        local = (np.asarray(points_world, dtype=float) - T[:3, 3]) @ T[:3, :3]
        if self.kind == BOX:
            return np.all(np.abs(local) < np.asarray(self.size_m) / 2 - tol_m, axis=1)
        r = np.hypot(local[:, 0], local[:, 1])
        return (r < self.radius_m - tol_m) & (np.abs(local[:, 2]) < self.height_m / 2 - tol_m)

    def as_solid(self) -> NativeSolid:
        """The kernel's solid of it (native.solids), world frame: the cloud of a list of solids is a closed
        surface, so a robot point inside one answers its pair as penetrating."""
        if self.kind == BOX:
            return NativeSolid.box(self.T_world_solid, self.size_m)
        return NativeSolid.cylinder(self.T_world_solid, self.radius_m, self.height_m)

    def surface_points(self, spacing_m: float) -> np.ndarray:
        """(n, 3) world points on the solid's surface, about spacing_m apart (a grid per face)."""
        local = _box_surface(np.asarray(self.size_m), spacing_m) if self.kind == BOX else \
            _cylinder_surface(self.radius_m, self.height_m, spacing_m)
        T = self.T_world_solid
        return local @ T[:3, :3].T + T[:3, 3]


def _grid(length: float, spacing: float) -> np.ndarray:
    """Points from -length/2 to length/2 (both ends), at most spacing apart."""
    n = max(1, math.ceil(length / spacing))
    return np.linspace(-length / 2, length / 2, n + 1)


def _box_surface(size: np.ndarray, spacing: float) -> np.ndarray:
    gx, gy, gz = (_grid(float(s), spacing) for s in size)
    faces = []
    for axis, (ga, gb) in enumerate(((gy, gz), (gx, gz), (gx, gy))):
        A, B = np.meshgrid(ga, gb, indexing="ij")
        for sign in (-1.0, 1.0):
            f = np.zeros((A.size, 3))
            others = [k for k in range(3) if k != axis]
            f[:, others[0]], f[:, others[1]] = A.ravel(), B.ravel()
            f[:, axis] = sign * size[axis] / 2
            faces.append(f)
    return np.unique(np.round(np.vstack(faces), 12), axis=0)


def _cylinder_surface(radius: float, height: float, spacing: float) -> np.ndarray:
    n_around = max(8, math.ceil(2 * math.pi * radius / spacing))
    ang = np.linspace(0.0, 2 * math.pi, n_around, endpoint=False)
    z = _grid(height, spacing)
    A, Z = np.meshgrid(ang, z, indexing="ij")
    side = np.column_stack([radius * np.cos(A.ravel()), radius * np.sin(A.ravel()), Z.ravel()])
    caps = []
    for r in np.arange(radius, 0.0, -spacing)[1:]:  # rings inside the rim (the rim is the side's top / bottom row)
        m = max(6, math.ceil(2 * math.pi * r / spacing))
        a = np.linspace(0.0, 2 * math.pi, m, endpoint=False)
        caps.append(np.column_stack([r * np.cos(a), r * np.sin(a)]))
    caps.append(np.zeros((1, 2)))
    disc = np.vstack(caps)
    top = np.column_stack([disc, np.full(len(disc), height / 2)])
    bottom = np.column_stack([disc, np.full(len(disc), -height / 2)])
    return np.vstack([side, top, bottom])


def solids_solid(solids: Sequence[Solid]) -> NativeSolid | None:
    """The union of the solids as the kernel's solid (world frame)."""
    return NativeSolid.union(s.as_solid() for s in solids)


def solids_cloud(solids: Sequence[Solid], spacing_m: float) -> np.ndarray:
    """(n, 3) the surfaces of every solid, points inside (or on) another solid of the list dropped."""
    if not (math.isfinite(spacing_m) and spacing_m >= MIN_SPACING_M):
        raise InvalidInput(f"spacing_m: expected >= {MIN_SPACING_M} m, got {spacing_m!r}")
    out = []
    for i, s in enumerate(solids):
        pts = s.surface_points(spacing_m)
        for j, other in enumerate(solids):
            if j != i:  # inside another solid, or on its surface (faces in contact: a foot on the table)
                pts = pts[~other.contains(pts, tol_m=-1e-9)]
        out.append(pts)
    return np.vstack(out) if out else np.zeros((0, 3))


# ------------------------------------------------------------------ from a scene table
def parse_solids(items: Any, where: str) -> tuple[Solid, ...]:
    """Solids from a scene's list of tables (module docstring); InvalidInput names the field."""
    if not isinstance(items, list) or not items:
        raise InvalidInput(f"{where}: expected a non-empty list of solid tables, got {items!r}")
    out = []
    for i, t in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(t, Mapping):
            raise InvalidInput(f"{w}: expected a table with kind = {KINDS}, got {t!r}")
        kind = t.get("kind")
        if kind not in KINDS:
            raise InvalidInput(f"{w}.kind: expected one of {KINDS}, got {kind!r}")
        name = t.get("name", "")
        if not isinstance(name, str):
            raise InvalidInput(f"{w}.name: expected a string, got {name!r}")
        centre = tables.vector(t, "centre_m", w, 3)
        if kind == BOX:
            tables.check_keys(t, {"kind", "name", "centre_m", "size_m", "yaw_deg"}, w)
            size = tables.vector(t, "size_m", w, 3, sign="> 0")
            yaw = math.radians(tables.number(t, "yaw_deg", w, 0.0))
            out.append(Solid(BOX, centre, size_m=size, yaw_rad=yaw, name=name))  # type: ignore[arg-type]
        else:
            tables.check_keys(t, {"kind", "name", "centre_m", "radius_m", "height_m"}, w)
            out.append(Solid(CYLINDER, centre, radius_m=tables.number(t, "radius_m", w, sign="> 0"),  # type: ignore[arg-type]
                             height_m=tables.number(t, "height_m", w, sign="> 0"), name=name))
    return tuple(out)
