"""Closed solids as the kernel reads them: convex parts (spheres, boxes, cylinders, convex polytopes) in a cloud's frame.

A cloud sampled from a closed surface carries its solid (``Tree.set_solid``), so that the points of another
cloud inside it answer as penetrating (server/native/solid.c). This module builds the part records of
solid.h from shapes, and computes the same depths in numpy (the Python methods' and the tests' oracle).

Frames: every part is given in the cloud's own frame (``T_cloud_part`` maps the part's frame to it); a
cylinder's axis is its z, centred; a box is centred, with ``size`` its full extents.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Doubles per part record (server/native/solid.h).
PART_STRIDE = 24
SPHERE, BOX, CYLINDER, CONVEX = 0, 1, 2, 3


def _record(kind: int, T: np.ndarray, sizes: tuple[float, ...], centre: np.ndarray, radius: float) -> np.ndarray:
    rec = np.zeros(PART_STRIDE)
    rec[0] = kind
    rec[1:10] = np.asarray(T, dtype=np.float64)[:3, :3].ravel()
    rec[10:13] = np.asarray(T, dtype=np.float64)[:3, 3]
    rec[13:13 + len(sizes)] = sizes
    rec[16:19] = centre
    rec[19] = radius
    return rec


@dataclass(frozen=True, eq=False)
class Solid:
    """A union of convex parts, in one cloud's frame.

    parts : (k, PART_STRIDE) float64 records (solid.h); planes : (p, 4) [n, d] face planes of the convex
    parts, n unit and outward (inside: n . x < d).
    """

    parts: np.ndarray
    planes: np.ndarray

    @staticmethod
    def sphere(T_cloud_part: np.ndarray, radius_m: float) -> Solid:
        T = np.asarray(T_cloud_part, dtype=np.float64)
        return Solid(_record(SPHERE, T, (radius_m,), T[:3, 3], radius_m)[None], np.zeros((0, 4)))

    @staticmethod
    def box(T_cloud_part: np.ndarray, size_m) -> Solid:
        T = np.asarray(T_cloud_part, dtype=np.float64)
        h = np.asarray(size_m, dtype=np.float64) / 2.0
        return Solid(_record(BOX, T, tuple(h), T[:3, 3], float(np.linalg.norm(h)))[None], np.zeros((0, 4)))

    @staticmethod
    def cylinder(T_cloud_part: np.ndarray, radius_m: float, length_m: float) -> Solid:
        T = np.asarray(T_cloud_part, dtype=np.float64)
        return Solid(_record(CYLINDER, T, (radius_m, length_m / 2.0), T[:3, 3], math.hypot(radius_m, length_m / 2.0))[None],
                     np.zeros((0, 4)))

    @staticmethod
    def convex(planes: np.ndarray, vertices: np.ndarray) -> Solid:
        """A convex polytope: its face planes (p, 4) (n unit, outward; n . x < d inside) and its vertices (for the
        enclosing sphere), cloud frame."""
        planes = np.ascontiguousarray(planes, dtype=np.float64).reshape(-1, 4)
        v = np.asarray(vertices, dtype=np.float64)
        centre = (v.min(axis=0) + v.max(axis=0)) / 2.0
        half = (v.max(axis=0) - v.min(axis=0)) / 2.0 * (1 + 1e-12) + 1e-15  # the hull's box: the kernel's quick reject
        rec = _record(CONVEX, np.eye(4), tuple(half), centre, float(np.linalg.norm(v - centre, axis=1).max()) * (1 + 1e-12))
        rec[20], rec[21] = 0, len(planes)
        return Solid(rec[None], planes)

    @staticmethod
    def union(solids) -> Solid | None:
        """One solid of several (None when there are none); the planes renumbered."""
        solids = [s for s in solids if s is not None]
        if not solids:
            return None
        parts, planes, n = [], [], 0
        for s in solids:
            p = s.parts.copy()
            p[p[:, 0] == CONVEX, 20] += n
            parts.append(p)
            planes.append(s.planes)
            n += len(s.planes)
        return Solid(np.ascontiguousarray(np.vstack(parts)), np.ascontiguousarray(np.vstack(planes)))

    def transformed(self, T_new_cloud: np.ndarray) -> Solid:
        """The same solid in another frame (x_new = T x_cloud)."""
        T = np.asarray(T_new_cloud, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        parts = self.parts.copy()
        for p in parts:
            Rp, tp = p[1:10].reshape(3, 3), p[10:13]
            if p[0] != CONVEX:
                p[1:10], p[10:13] = (R @ Rp).ravel(), R @ tp + t
            p[16:19] = R @ p[16:19] + t
        planes = self.planes.copy()
        planes[:, :3] = self.planes[:, :3] @ R.T
        planes[:, 3] = self.planes[:, 3] + planes[:, :3] @ t
        return Solid(parts, planes)

    def depth(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How deep each point (n, 3) (cloud frame) lies inside: (n,) depth (0 outside or on the surface) and
        (n, 3) the nearest surface point of the part holding it deepest (NaN outside). What solid.c computes."""
        x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        best = np.zeros(len(x))
        surface = np.full((len(x), 3), np.nan)
        for p in self.parts:
            sd, s = _part_sd(p, self.planes, x)
            deeper = -sd > best
            best[deeper] = -sd[deeper]
            surface[deeper] = s[deeper]
        return best, surface


def _part_sd(p: np.ndarray, planes: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n,) signed distances to one part (negative inside) and (n, 3) the nearest surface points (valid inside)."""
    kind = int(p[0])
    if kind == CONVEX:
        pl = planes[int(p[20]):int(p[20]) + int(p[21])]
        v = x @ pl[:, :3].T - pl[:, 3]
        k = v.argmax(axis=1)
        sd = v[np.arange(len(x)), k]
        return sd, x - sd[:, None] * pl[k, :3]
    R, t, q = p[1:10].reshape(3, 3), p[10:13], p[13:16]
    y = (x - t) @ R
    z = y.copy()
    if kind == SPHERE:
        r = np.linalg.norm(y, axis=1)
        sd = r - q[0]
        safe = np.where(r > 0, r, 1.0)
        z = np.where((r > 0)[:, None], y * (q[0] / safe)[:, None], np.array([0.0, 0.0, q[0]]))
    elif kind == BOX:
        v = np.abs(y) - q
        k = v.argmax(axis=1)
        sd = v[np.arange(len(x)), k]
        z[np.arange(len(x)), k] = np.where(y[np.arange(len(x)), k] < 0, -q[k], q[k])
    else:
        rho = np.hypot(y[:, 0], y[:, 1])
        vr, vz = rho - q[0], np.abs(y[:, 2]) - q[1]
        sd = np.maximum(vr, vz)
        radial = vr >= vz
        scale = np.where(rho > 0, q[0] / np.where(rho > 0, rho, 1.0), 0.0)
        z[radial, 0] = np.where(rho[radial] > 0, y[radial, 0] * scale[radial], q[0])
        z[radial, 1] = y[radial, 1] * scale[radial]
        z[~radial, 2] = np.where(y[~radial, 2] < 0, -q[1], q[1])
    return sd, z @ R.T + t
