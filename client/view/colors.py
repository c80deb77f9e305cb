"""The view's colours: the height colour map of static clouds, robot clouds, and pair states.

RGB as uint8 triples. The height map is a five-stop approximation of matplotlib's
viridis (dark violet at the lowest point, yellow at the highest), interpolated
linearly; no state colour (red, orange, green) is near it.
"""
from __future__ import annotations

import math

import numpy as np

#: viridis at 0, 0.25, 0.5, 0.75, 1 (matplotlib's table, rounded)
HEIGHT_STOPS = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64)

#: Colours of posed (robot) clouds, cycled in the order the server lists them.
ROBOT_PALETTE = ((96, 96, 112), (150, 112, 80), (128, 128, 150), (110, 84, 64), (160, 160, 176), (72, 72, 88))

#: Pair states, from the closest: within the margin, within twice the margin, clear (farther, or beyond range).
WITHIN_MARGIN, WITHIN_2X, CLEAR = "within margin", "within 2x margin", "clear"
STATE_RGB = {WITHIN_MARGIN: (230, 0, 0), WITHIN_2X: (255, 150, 0), CLEAR: (0, 190, 0)}

TRAIL_RGB = (20, 40, 230)
GOAL_RGB = (230, 0, 230)


def height_colors(z: np.ndarray, z_lo: float | None = None, z_hi: float | None = None) -> np.ndarray:
    """(n, 3) uint8 colours of heights z (n,) metres: z_lo (default min) -> dark violet, z_hi (max) -> yellow."""
    z = np.asarray(z, dtype=np.float64)
    if z.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo = float(z.min()) if z_lo is None else z_lo
    hi = float(z.max()) if z_hi is None else z_hi
    t = np.clip((z - lo) / max(hi - lo, 1e-9), 0.0, 1.0) * (len(HEIGHT_STOPS) - 1)
    i = np.minimum(t.astype(np.int64), len(HEIGHT_STOPS) - 2)
    f = (t - i)[:, None]
    rgb = HEIGHT_STOPS[i] * (1.0 - f) + HEIGHT_STOPS[i + 1] * f
    return np.rint(rgb).astype(np.uint8)


def pair_state(distance_m: float, margin_m: float) -> str:
    """WITHIN_MARGIN (d <= margin), WITHIN_2X (d <= 2 margin) or CLEAR (farther; inf: beyond the range)."""
    if not math.isfinite(distance_m) or distance_m > 2.0 * margin_m:
        return CLEAR
    return WITHIN_MARGIN if distance_m <= margin_m else WITHIN_2X
