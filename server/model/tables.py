"""Fields of TOML tables (scene files, robot tables): each read checks one field and names it when it is wrong.

``where`` is the path of the table (``robots.crane.joints[1]``; "" at the top
of a file), and every message starts with the field's full path, then says
what was expected and what came.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from clearance.proto.errors import InvalidInput


def path(where: str, key: str) -> str:
    """``where.key`` (or ``key`` at the top of a file)."""
    return f"{where}.{key}" if where else key


def check_keys(t: Mapping[str, Any], allowed: set[str], where: str) -> None:
    """No field beyond ``allowed``."""
    extra = sorted(set(t) - allowed)
    if extra:
        raise InvalidInput(f"{where or 'the file'}: unknown field(s) {extra}; allowed: {sorted(allowed)}")


def required(t: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in t:
        raise InvalidInput(f"{path(where, key)}: missing")
    return t[key]


def number(t: Mapping[str, Any], key: str, where: str, default: float | None = None, *, sign: str = "") -> float:
    """A finite number; ``sign`` ">= 0" or "> 0" bounds it. Missing: ``default`` (None: an error)."""
    if key not in t:
        if default is None:
            raise InvalidInput(f"{path(where, key)}: missing (expected a number)")
        return float(default)
    v = t[key]
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    ok = ok and not (sign == ">= 0" and v < 0) and not (sign == "> 0" and v <= 0)
    if not ok:
        raise InvalidInput(f"{path(where, key)}: expected a finite number{' ' + sign if sign else ''}, got {v!r}")
    return float(v)


def integer(t: Mapping[str, Any], key: str, where: str, default: int | None = None, *, minimum: int = 1) -> int:
    if key not in t:
        if default is None:
            raise InvalidInput(f"{path(where, key)}: missing (expected an integer >= {minimum})")
        return default
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise InvalidInput(f"{path(where, key)}: expected an integer >= {minimum}, got {v!r}")
    return v


def vector(t: Mapping[str, Any], key: str, where: str, n: int, default: Sequence[float] | None = None, *,
           sign: str = "", what: str = "") -> tuple[float, ...]:
    """n finite numbers (``what`` names them in the message, e.g. "[x, y, z] in metres")."""
    if key not in t:
        if default is None:
            raise InvalidInput(f"{path(where, key)}: missing (expected {what or f'{n} numbers'})")
        return tuple(float(x) for x in default)
    v = t[key]
    if not (isinstance(v, (list, tuple)) and len(v) == n):
        raise InvalidInput(f"{path(where, key)}: expected {what or f'a list of {n} numbers'}, got {v!r}")
    for x in v:
        try:
            number({key: x}, key, where, sign=sign)
        except InvalidInput:
            raise InvalidInput(f"{path(where, key)}: expected {n} finite numbers{' ' + sign if sign else ''}, "
                               f"got {v!r}") from None
    return tuple(float(x) for x in v)


def interval(t: Mapping[str, Any], key: str, where: str) -> tuple[float, float]:
    """[lower, upper], lower <= upper."""
    v = t[key]
    if not (isinstance(v, (list, tuple)) and len(v) == 2):
        raise InvalidInput(f"{path(where, key)}: expected [lower, upper], got {v!r}")
    lo, hi = vector(t, key, where, 2)
    if not lo <= hi:
        raise InvalidInput(f"{path(where, key)}: expected lower <= upper, got {v!r}")
    return lo, hi


def angle(t: Mapping[str, Any], base: str, where: str, default: float | None = None) -> float:
    """``<base>_rad`` or ``<base>_deg`` (at most one), as radians."""
    has_r, has_d = f"{base}_rad" in t, f"{base}_deg" in t
    if has_r and has_d:
        raise InvalidInput(f"{path(where, base + '_rad')}: give either {base}_rad or {base}_deg, not both")
    if has_d:
        return math.radians(number(t, f"{base}_deg", where))
    if has_r or default is None:
        return number(t, f"{base}_rad", where, default)
    return default
