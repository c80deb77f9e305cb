"""Which distance answers the controller may act on: every pair checked before the law sees it.

The server's reply is validated at the controller's boundary (the parser lets
through what the wire allows: NaN is a valid msgpack float). A pair that cannot
be trusted raises ``UntrustedDistance``; the loop turns it into a protective
stop, exactly like a missing or late answer (README "Fail-safe"):

- distance NaN, negative, or not a number;
- a clear pair (distance inf) whose proven lower bound is NaN or below the
  law's influence distance for that pair (``seen_range_m``: one number for every
  pair, or a function of the pair, the law's ``influence_m``: a self pair's may be
  shorter): the server cannot see as far as the law must;
- a finite distance without finite closest points, or whose direction is not a
  unit vector (a zero direction is allowed only at contact, distance 0: the law
  then keeps the pair's last direction, and stops when it never saw one);
- closest points that disagree with the distance and direction
  (|point_a - point_b - d n| > 1e-5 m);
- a margin (the pair's safety distance) that is NaN, inf or negative, or not
  the controller's own for that pair;
- a monitored pair missing from the answer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence, Union

import numpy as np

#: Tolerances of the consistency checks (the server computes in float64).
UNIT_TOL = 1e-6
POINT_TOL_M = 1e-5
#: A pair's margin as the server echoes it against the controller's (both read from one scene file).
MARGIN_TOL_M = 1e-9


#: How far a clear pair must be proven clear, metres: one number for every pair, or pair (a, b) -> metres.
SeenRange = Union[float, Callable[[str, str], float]]


def seen_range_of(seen_range_m: SeenRange, a: Any, b: Any) -> float:
    """The distance pair (a, b) must be proven beyond when clear (``seen_range_m`` called, or the number)."""
    return float(seen_range_m(a, b)) if callable(seen_range_m) else float(seen_range_m)


class ProtectiveStop(Exception):
    """The law cannot give a safe command this cycle: the loop commands zero with the stop flag."""


class UntrustedDistance(ProtectiveStop, ValueError):
    """A distance answer the controller must not act on; ``str()`` says which pair and why."""


class NoSafeCommand(ProtectiveStop):
    """No command satisfies the safety constraints (e.g. a pair below its safety distance that cannot recede)."""


@dataclass(frozen=True)
class PairView:
    """One checked pair, as the law uses it (world frame, metres).

    n : (3,) unit direction from point_b to point_a, or None at contact (distance 0
    with a zero direction). point_a, point_b : (3,) (NaN when clear).
    margin_m : the pair's safety distance from the scene (the server echoes it).
    obstacle_speed_m_s : a bound on how fast the distance can shrink from motion the request did not
    pose (a moving obstacle, a live layer), m/s >= 0; 0 for static clouds and older servers.
    """

    a: str
    b: str
    distance_m: float
    point_a: np.ndarray
    point_b: np.ndarray
    n: np.ndarray | None
    margin_m: float
    obstacle_speed_m_s: float = 0.0

    @property
    def key(self) -> tuple[str, str]:
        return (self.a, self.b)

    @property
    def clear(self) -> bool:
        return math.isinf(self.distance_m)


def _number(x: Any) -> float:
    """A real number as float; anything else (a string, None, a bool) as NaN: refused."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        return math.nan
    return float(x)


def check_pair(pr: Any, *, seen_range_m: SeenRange) -> PairView:
    """Validate one pair result (duck-typed: a, b, distance_m, lower_bound_m, point_a_world,
    point_b_world, direction_world, margin_m); UntrustedDistance says what is wrong.
    seen_range_m : the law's influence distance, for every pair or per pair (SeenRange)."""
    name = f"pair ({getattr(pr, 'a', '?')}, {getattr(pr, 'b', '?')})"
    d = _number(getattr(pr, "distance_m", None))
    if math.isnan(d) or d < 0.0:
        raise UntrustedDistance(f"{name}: distance {getattr(pr, 'distance_m', None)!r} (expected a number >= 0 or inf)")
    margin = _number(getattr(pr, "margin_m", None))
    if not (math.isfinite(margin) and margin >= 0.0):
        raise UntrustedDistance(f"{name}: margin {getattr(pr, 'margin_m', None)!r} (expected a finite number >= 0)")
    v_raw = getattr(pr, "obstacle_speed_m_s", 0.0)
    v_obs = 0.0 if v_raw is None else _number(v_raw)
    if not (math.isfinite(v_obs) and v_obs >= 0.0):
        raise UntrustedDistance(f"{name}: obstacle_speed_m_s {v_raw!r} (expected a finite number >= 0, m/s)")
    if math.isinf(d):
        lb = _number(getattr(pr, "lower_bound_m", None))
        seen = seen_range_of(seen_range_m, getattr(pr, "a", None), getattr(pr, "b", None))
        if not lb >= seen:  # also NaN
            raise UntrustedDistance(f"{name}: clear, but only proven beyond {lb!r} m, less than the law's "
                                    f"influence distance {seen} m for this pair")
        nan3 = np.full(3, math.nan)
        return PairView(pr.a, pr.b, d, nan3, nan3, None, margin, v_obs)
    try:
        pa = np.asarray(pr.point_a_world, dtype=float).reshape(3)
        pb = np.asarray(pr.point_b_world, dtype=float).reshape(3)
        n = np.asarray(pr.direction_world, dtype=float).reshape(3)
    except (TypeError, ValueError, AttributeError):
        raise UntrustedDistance(f"{name}: closest points / direction are not (3,) vectors") from None
    pa_l, pb_l, n_l = pa.tolist(), pb.tolist(), n.tolist()
    if not all(math.isfinite(v) for v in pa_l + pb_l + n_l):
        raise UntrustedDistance(f"{name}: distance {d} m with non-finite closest points or direction")
    nn = math.sqrt(n_l[0] ** 2 + n_l[1] ** 2 + n_l[2] ** 2)
    if nn == 0.0 and d == 0.0:
        unit = None  # touching: no direction in the answer
    elif abs(nn - 1.0) <= UNIT_TOL:
        unit = n / nn
    else:
        raise UntrustedDistance(f"{name}: direction of length {nn:.6g} at distance {d} m (expected a unit vector)")
    dn = n if unit is None else unit
    err = max(abs(pa_l[k] - pb_l[k] - d * float(dn[k])) for k in range(3))
    if err > POINT_TOL_M:
        raise UntrustedDistance(f"{name}: closest points {pa_l}, {pb_l} disagree with distance {d} m along {n_l} "
                                f"(off by {err:.3g} m)")
    return PairView(pr.a, pr.b, d, pa, pb, unit, margin, v_obs)


def check_pairs(pairs: Iterable[Any], *, seen_range_m: SeenRange,
                expected: Sequence[tuple[str, str]] | Mapping[tuple[str, str], float] | None = None) -> list[PairView]:
    """Every pair of an answer checked (check_pair; a PairView is already checked); with
    ``expected`` (the controller's monitored pairs, either order), a monitored pair missing
    from the answer is untrusted too, and with their margins (a map pair -> safety distance,
    metres) a pair the server answers at another margin: the two models disagree, and the
    controller's is the one its budget was made for."""
    out = [pr if type(pr) is PairView else check_pair(pr, seen_range_m=seen_range_m) for pr in pairs]
    if expected:
        have = {frozenset(p.key): p for p in out}
        missing = [f"({a}, {b})" for a, b in expected if frozenset((a, b)) not in have]
        if missing:
            raise UntrustedDistance(f"monitored pair(s) missing from the answer: {', '.join(missing)}")
        if isinstance(expected, Mapping):
            for (a, b), margin in expected.items():
                got = have[frozenset((a, b))].margin_m
                if abs(got - margin) > MARGIN_TOL_M:
                    raise UntrustedDistance(f"pair ({a}, {b}): the server's margin {got} m is not the controller's "
                                            f"{margin} m (the server's model of the scene differs)")
    return out


def short_ranges(objects: Any, pairs: Iterable[tuple[str, str]], seen_range_m: SeenRange) -> list[str]:
    """The pairs of ``pairs`` (the controller's monitored ones) that a server computes less far than the law
    must see them: its ``objects`` reply's range for the pair (``ObjectsReply.range_of``: the pair's own, else the
    server's range_m) below ``seen_range_m`` for it. Each as "(a, b): range r m < influence distance i m"; empty
    when all are covered. Every answer of such a server would be a protective stop (check_pair): a controller
    refuses it at start instead."""
    out = []
    for a, b in pairs:
        have, need = float(objects.range_of(a, b)), seen_range_of(seen_range_m, a, b)
        if not have >= need:
            out.append(f"({a}, {b}): range {have} m < influence distance {need} m")
    return out
