"""The paper's scenario: crane part clouds, the floor-and-box environment, pairs.

Numbers follow control.md's acceptance scenario: slew axis at the world origin,
z up, floor at z = 0, a box obstacle 0.4 m (radial) × 1.2 m (tangential) × 1.3 m
high centred at r = 2.4 m on the x-axis. All generation is seeded and takes
well under a second; nothing is cached on disk.

Point counts (the paper's "1000 points each"): grabber 1000; column, boom, jib
and telescope 1000 each; the base pedestal 500 (a small static part, paired
with nothing by default). Environment: about 5500 points on a 3 cm grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.proto.messages import Pair
from clearance.server.model.kinematics import CraneModel
from clearance.server.model.meshes import grabber_mesh, link_mesh, sample_surface_points

#: Points per robot part (the paper's CAD clouds) and for the small base pedestal.
PART_POINTS = 1000
BASE_POINTS = 500

#: Safety distance of the environment pairs (control.md: 0.10 m; it must exceed
#: v (tau + latency) + v^2 / (2 a_max) ≈ 0.1 m at 0.3 m/s).
ENV_MARGIN_M = 0.10
#: Self-collision pairs move together and slowly relative to each other; the
#: clouds are surface samples about 3-4 cm apart, so 0.05 m keeps a real gap.
SELF_MARGIN_M = 0.05

#: The paper's collision pairs: grabber and the links that can reach the
#: obstacle against the environment, and the grabber against the column and
#: the boom (self-collision when the jib is folded in).
PAPER_PAIRS: tuple[Pair, ...] = (
    Pair("grabber", "environment", ENV_MARGIN_M),
    Pair("boom", "environment", ENV_MARGIN_M),
    Pair("jib", "environment", ENV_MARGIN_M),
    Pair("telescope", "environment", ENV_MARGIN_M),
    Pair("grabber", "column", SELF_MARGIN_M),
    Pair("grabber", "boom", SELF_MARGIN_M),
)


@dataclass(frozen=True)
class BoxObstacle:
    """An axis-aligned box standing on the floor.

    centre_xy_m : (2,) centre of its footprint, world frame; size_m : (3,)
    extents along x (radial for a box on the x-axis), y (tangential), z (height).
    """

    centre_xy_m: tuple[float, float] = (2.4, 0.0)
    size_m: tuple[float, float, float] = (0.4, 1.2, 1.3)

    @property
    def lo(self) -> np.ndarray:
        return np.array([self.centre_xy_m[0] - self.size_m[0] / 2, self.centre_xy_m[1] - self.size_m[1] / 2, 0.0])

    @property
    def hi(self) -> np.ndarray:
        return np.array([self.centre_xy_m[0] + self.size_m[0] / 2, self.centre_xy_m[1] + self.size_m[1] / 2, self.size_m[2]])


@dataclass(frozen=True)
class WorkingArea:
    """The floor region kept after cropping: an annulus sector about the x-axis.

    r_min_m, r_max_m : radial range from the slew axis (r_min_m keeps the
    crane's own base area out); half_angle_rad : the sector spans ±this about +x.
    """

    r_min_m: float = 1.8
    r_max_m: float = 2.8
    half_angle_rad: float = math.radians(45.0)


#: A scanner mast beside the slew axis, above the box top: it sees the box's
#: front and top faces; the back and side faces and the floor behind the box
#: are occluded (the paper's "region behind the obstacle with no points").
DEFAULT_SCANNER_XYZ_M = (0.0, 0.0, 2.0)
#: The grid spacing of the paper's downsampled scan.
GRID_SPACING_M = 0.03


# ------------------------------------------------------------------ robot parts
def grabber_cloud(n_points: int = PART_POINTS, seed: int = 1) -> np.ndarray:
    """points_grabber : (n_points, 3) float64, metres, grabber frame (origin at the TCP)."""
    return sample_surface_points(grabber_mesh(), n_points, seed)


def link_cloud(model: CraneModel, link: str, n_points: int | None = None, seed: int = 2, *, width_m: float | None = None) -> np.ndarray:
    """points_<link> : (n_points, 3) float64, metres, in the link's DH frame (meshes.link_mesh).

    n_points defaults to PART_POINTS (BASE_POINTS for the base, DH frame 0).
    """
    if n_points is None:
        n_points = BASE_POINTS if model.link_frame(link) == 0 else PART_POINTS
    return sample_surface_points(link_mesh(model, link, width_m=width_m), n_points, seed)


# ------------------------------------------------------------------ environment
def _face_grid(origin: np.ndarray, u: np.ndarray, v: np.ndarray, spacing_m: float) -> np.ndarray:
    """Grid points on the rectangle origin + s u + t v (s, t in [0, 1]), edges included."""
    nu = int(math.ceil(np.linalg.norm(u) / spacing_m - 1e-9)) + 1
    nv = int(math.ceil(np.linalg.norm(v) / spacing_m - 1e-9)) + 1
    s, t = np.meshgrid(np.linspace(0.0, 1.0, nu), np.linspace(0.0, 1.0, nv), indexing="ij")
    return origin + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v


def _segment_hits_box(start: np.ndarray, ends: np.ndarray, lo: np.ndarray, hi: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(m,) bool: the open segment start -> ends[i] passes through the box interior (slab test)."""
    d = ends - start
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - start) / d
        t2 = (hi - start) / d
    inside_slab = (start > lo) & (start < hi)  # for d == 0 along an axis
    tmin_ax = np.where(d == 0.0, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
    tmax_ax = np.where(d == 0.0, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
    tmin = tmin_ax.max(axis=1)
    tmax = tmax_ax.min(axis=1)
    return (tmax - tmin > eps) & (tmax > eps) & (tmin < 1.0 - eps)


def environment_grid_cloud(
    *,
    spacing_m: float = GRID_SPACING_M,
    box: BoxObstacle = BoxObstacle(),
    area: WorkingArea = WorkingArea(),
    scanner_xyz_m: Sequence[float] | None = DEFAULT_SCANNER_XYZ_M,
) -> np.ndarray:
    """points_world : (n, 3) float64, metres, world frame: the floor (z = 0) and a box on a grid.

    The floor is a square grid of ``spacing_m`` cropped to ``area`` (outside the
    box's footprint); each box face a grid with the same spacing, edges
    included, the bottom face left out. With ``scanner_xyz_m`` (3,) only what a
    scanner there sees is kept: box faces facing it, floor points whose line of
    sight does not pass through the box. None keeps every face and all the floor.
    A stand-in for a simulated laser scan (which replaces it later).
    """
    if not (isinstance(spacing_m, (int, float)) and math.isfinite(spacing_m) and spacing_m > 0.0):
        raise InvalidInput(f"spacing_m: expected a number > 0, got {spacing_m!r}")
    lo, hi = box.lo, box.hi
    # Floor grid on multiples of the spacing.
    r_max = area.r_max_m
    xs = np.arange(math.floor(-r_max / spacing_m), math.ceil(r_max / spacing_m) + 1) * spacing_m
    x, y = np.meshgrid(xs, xs, indexing="ij")
    x, y = x.ravel(), y.ravel()
    r = np.hypot(x, y)
    keep = (r >= area.r_min_m) & (r <= r_max) & (np.abs(np.arctan2(y, x)) <= area.half_angle_rad)
    keep &= ~((x > lo[0]) & (x < hi[0]) & (y > lo[1]) & (y < hi[1]))
    floor = np.column_stack([x[keep], y[keep], np.zeros(int(keep.sum()))])

    # Box faces: (origin, u, v, outward normal); z = 0 edges belong to the floor.
    ex, ey, ez = hi - lo
    X, Y, Z = np.eye(3)
    faces = [
        (lo, Y * ey, Z * ez, -X),  # front, facing the crane
        (np.array([hi[0], lo[1], 0.0]), Y * ey, Z * ez, X),  # back
        (lo, X * ex, Z * ez, -Y),  # right side (y = lo)
        (np.array([lo[0], hi[1], 0.0]), X * ex, Z * ez, Y),  # left side (y = hi)
        (np.array([lo[0], lo[1], hi[2]]), X * ex, Y * ey, Z),  # top
    ]
    parts = []
    s = None if scanner_xyz_m is None else np.asarray(scanner_xyz_m, dtype=np.float64)
    for origin, u, v, n in faces:
        if s is not None and float(np.dot(s - origin, n)) <= 0.0:
            continue
        g = _face_grid(origin, u, v, spacing_m)
        parts.append(g[g[:, 2] > 1e-9])
    box_pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    box_pts = np.unique(np.round(box_pts, 9), axis=0)  # shared edges once
    if s is not None:
        floor = floor[~_segment_hits_box(s, floor, lo, hi)]
    return np.ascontiguousarray(np.concatenate([floor, box_pts]))
