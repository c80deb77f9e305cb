"""Boundary validation: one place that says what was expected and what came.

Inner code trusts its inputs; every public entry point calls these once.
"""
from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from clearance.proto.errors import InvalidInput

#: Tolerance on R^T R - I (max abs entry) for a pose's rotation block.
ORTHONORMAL_TOL = 1e-6
#: Largest |coordinate| of a cloud point or a pose translation, metres: far beyond
#: any crane site, and small enough that no squared distance overflows float64.
MAX_COORD_M = 1e6
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}")  # fullmatch: "$" would let "name\n" in


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"array of shape {value.shape} and dtype {value.dtype}"
    return f"{type(value).__name__}"


def check_name(name: Any, what: str = "name") -> str:
    """An object name: 1-64 of [A-Za-z0-9_.-], not starting with '.' or '-'.

    Names become parts of Zenoh key expressions and store file names, so
    '/', '*', '$', '?' and '#' are refused.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise InvalidInput(
            f"{what}: expected 1-64 characters of [A-Za-z0-9_.-] not starting with '.' or '-', got {name!r}"
        )
    return name


def check_points(points: Any, what: str = "points", *, allow_empty: bool = False) -> np.ndarray:
    """Return ``points`` as a C-contiguous (n, 3) float64 array, n >= 1.

    Raises InvalidInput for a wrong shape, a non-numeric dtype, NaN or inf.
    """
    try:
        arr = np.asarray(points)
    except Exception as exc:  # ragged nested lists and the like
        raise InvalidInput(f"{what}: expected an (n, 3) array of floats, got {_describe(points)} ({exc})") from None
    if arr.dtype.kind not in "fiu":
        raise InvalidInput(f"{what}: expected an (n, 3) array of floats, got {_describe(arr)}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInput(f"{what}: expected shape (n, 3), got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise InvalidInput(f"{what}: expected at least one point, got an empty (0, 3) array")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise InvalidInput(f"{what}: expected finite coordinates, got {arr[bad].tolist()} at row {bad}")
    extent = float(np.abs(arr).max()) if arr.size else 0.0
    if extent > MAX_COORD_M:
        raise InvalidInput(f"{what}: expected coordinates within +-{MAX_COORD_M:g} m, got |{extent:.6g}| m")
    return arr


def check_pose(T: Any, what: str = "pose") -> np.ndarray:
    """Return ``T`` as a (4, 4) float64 homogeneous transform.

    Expected: finite entries, last row [0, 0, 0, 1], and a rotation block with
    |R^T R - I| <= ORTHONORMAL_TOL and det(R) > 0.
    """
    try:
        arr = np.asarray(T, dtype=np.float64)
    except Exception:
        raise InvalidInput(f"{what}: expected a (4, 4) array of floats, got {_describe(T)}") from None
    if arr.shape != (4, 4):
        raise InvalidInput(f"{what}: expected shape (4, 4), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InvalidInput(f"{what}: expected finite entries, got {arr.tolist()}")
    if not np.allclose(arr[3], (0.0, 0.0, 0.0, 1.0), atol=1e-12, rtol=0.0):
        raise InvalidInput(f"{what}: expected last row [0, 0, 0, 1], got {arr[3].tolist()}")
    if np.abs(arr[:3, 3]).max() > MAX_COORD_M:
        raise InvalidInput(f"{what}: expected a translation within +-{MAX_COORD_M:g} m, got {arr[:3, 3].tolist()}")
    R = arr[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ORTHONORMAL_TOL or np.linalg.det(R) <= 0.0:
        raise InvalidInput(
            f"{what}: expected a proper rotation (|R^T R - I| <= {ORTHONORMAL_TOL:g}, det > 0), "
            f"got |R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.6g}"
        )
    return np.ascontiguousarray(arr)


def check_distance(value: Any, what: str, *, allow_zero: bool = True, allow_inf: bool = False) -> float:
    """A non-negative distance in metres (finite unless allow_inf)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInput(f"{what}: expected a number of metres, got {_describe(value)}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf) or v < 0.0 or (v == 0.0 and not allow_zero):
        lim = ">= 0" if allow_zero else "> 0"
        raise InvalidInput(f"{what}: expected a {'finite ' if not allow_inf else ''}number {lim} (metres), got {v!r}")
    return v


def check_speed(value: Any, what: str) -> float:
    """A speed bound in metres per second: a finite number >= 0 (an obstacle's, a cloud's)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInput(f"{what}: expected a number of metres per second, got {_describe(value)}")
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise InvalidInput(f"{what}: expected a finite number >= 0 (m/s), got {v!r}")
    return v


#: The largest request id (an unsigned 64-bit integer on the wire).
MAX_REQUEST_ID = 2**64 - 1


def check_request_id(value: Any, what: str = "request_id") -> int:
    """A request id: an integer 0 .. 2**64 - 1 (a controller sends its cycle's sequence number)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= int(value) <= MAX_REQUEST_ID:
        raise InvalidInput(f"{what}: expected an integer 0 .. 2**64 - 1, got {value!r}")
    return int(value)
