"""A server cloud made ready to draw: decimated when too big for a browser, coloured.

A browser rendering in software (or a small laptop) freezes on a cloud of a
million points; above ``max_points`` a cloud is shown as an even random subset
of that many (seeded: the same subset every time), and the page says so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clearance.client.view.colors import ROBOT_PALETTE, height_colors

#: Points per cloud sent to the browser unless told otherwise (`clearance view --max-points`).
DEFAULT_MAX_POINTS = 100_000


@dataclass(frozen=True)
class ShownCloud:
    """What the view draws of one cloud.

    points_local : (k, 3) float32, metres, the cloud's own frame (world for static clouds).
    colors : (k, 3) uint8. n_points : the server's count; k < n_points when decimated.
    """

    name: str
    frame: str
    n_points: int
    points_local: np.ndarray
    colors: np.ndarray

    @property
    def decimated(self) -> bool:
        return len(self.points_local) < self.n_points

    @property
    def static(self) -> bool:
        return self.frame == "world"


def decimate(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """(k, 3) rows of points (n, 3): all when n <= max_points, else a random subset of max_points, in order."""
    n = len(points)
    if n <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(n, size=max_points, replace=False)
    keep.sort()
    return points[keep]


def shown_cloud(name: str, frame: str, points_local: np.ndarray, *, max_points: int, index: int = 0,
                z_range: tuple[float, float] | None = None) -> ShownCloud:
    """Decimate and colour one cloud: static (world-frame) clouds by height over z_range (default their own),
    posed clouds in one colour of ROBOT_PALETTE (picked by ``index``)."""
    pts = decimate(np.asarray(points_local), max_points)
    p32 = np.ascontiguousarray(pts, dtype=np.float32)
    if frame == "world":
        lo, hi = z_range if z_range is not None else (None, None)
        cols = height_colors(pts[:, 2], lo, hi)
    else:
        cols = np.tile(np.array(ROBOT_PALETTE[index % len(ROBOT_PALETTE)], np.uint8), (len(pts), 1))
    return ShownCloud(name, frame, len(points_local), p32, cols)
