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


def _joint_value_type(x: Any) -> str | None:
    """None when ``x`` is a joint value (an int or a float, numpy's too; not a bool), else its type's name."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        return type(x).__name__
    return None


def check_joint_values(q: Any, what: str = "q", *, ndim: int = 1, finite: bool = True) -> np.ndarray:
    """Joint values as a float64 array of ``ndim`` dimensions (1: (dof,), one configuration; 2: (k, dof)).

    Only numbers are joint values: ints and floats (numpy's too), not bools, strings or bytes (``"0.1"``,
    ``b"0.1"``, ``True`` are refused, not converted), every one finite. Accepts a (nested) list or tuple, or a
    numeric numpy array (a bool, string or object array is refused). The message names the index and the type
    that came: ``q[2]: expected a number (int or float), got str '0.1'``. finite=False leaves NaN and inf to
    the caller (whose message names the joints).
    """
    if isinstance(q, np.ndarray):
        if q.dtype.kind not in "fiu":
            raise InvalidInput(f"{what}: expected an array of numbers, got {_describe(q)}")
        arr = np.asarray(q, dtype=np.float64)
        if arr.ndim != ndim:
            raise InvalidInput(f"{what}: expected {ndim} dimension(s) of joint values, got shape {arr.shape}")
    else:
        rows = [q] if ndim == 1 else q
        if not isinstance(rows, (list, tuple)) or (ndim == 2 and not all(isinstance(r, (list, tuple)) for r in rows)):
            shape = "a list of numbers" if ndim == 1 else "a list of lists of numbers"
            raise InvalidInput(f"{what}: expected {shape} (joint values), got {_describe(q)}")
        for c, row in enumerate(rows):
            for j, x in enumerate(row):
                bad = _joint_value_type(x)
                if bad is not None:
                    where = f"{what}[{j}]" if ndim == 1 else f"{what}[{c}][{j}]"
                    raise InvalidInput(f"{where}: expected a number (int or float), got {bad} {x!r}")
        if ndim == 2 and len({len(r) for r in rows}) > 1:
            raise InvalidInput(f"{what}: expected rows of equal length, got lengths {[len(r) for r in rows]}")
        try:
            arr = np.array(rows if ndim == 2 else q, dtype=np.float64).reshape((len(rows), -1) if ndim == 2 else (-1,))
        except OverflowError:  # an int beyond float64
            raise InvalidInput(f"{what}: expected finite numbers, got an integer beyond float64's range") from None
    ok = np.isfinite(arr)
    if finite and not ok.all():
        idx = tuple(int(i) for i in np.argwhere(~ok)[0])
        raise InvalidInput(f"{what}{''.join(f'[{i}]' for i in idx)}: expected a finite number, got {float(arr[idx])!r}")
    return arr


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
