"""Pieces every distance method shares: posing points and writing result rows."""
from __future__ import annotations

import math

import numpy as np

#: Columns of a result row.
N_COLS = 11


def empty_rows(m: int, cutoff: np.ndarray) -> np.ndarray:
    """(m, 11) rows all "clear": distance inf, lower bound = cutoff, points NaN."""
    out = np.zeros((m, N_COLS))
    out[:, 0] = math.inf
    out[:, 1] = cutoff
    out[:, 2:8] = math.nan
    return out


def to_world(T_world_local: np.ndarray, points_local: np.ndarray) -> np.ndarray:
    """points_world (n, 3) = R @ p + t for points_local (n, 3)."""
    return points_local @ T_world_local[:3, :3].T + T_world_local[:3, 3]


def write_row(out_row: np.ndarray, pa_world: np.ndarray, pb_world: np.ndarray) -> None:
    """Fill a found pair: distance recomputed from the world points, direction b -> a."""
    v = pa_world - pb_world
    d = math.sqrt(float(v @ v))
    out_row[0] = d
    out_row[1] = d
    out_row[2:5] = pa_world
    out_row[5:8] = pb_world
    out_row[8:11] = v / d if d > 0.0 else 0.0
