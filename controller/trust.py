"""Which distance answers the controller may act on: every pair checked before the law sees it.

The server's reply is validated at the controller's boundary (the parser lets
through what the wire allows: NaN is a valid msgpack float). A pair that cannot
be trusted raises ``UntrustedDistance``; the loop turns it into a protective
stop, exactly like a missing or late answer (README "Fail-safe"):

- distance NaN, -inf, or not a number (a negative distance is a penetration: the
  server's signed distance, -depth, when points of one side lie inside the
  other's closed solid; it must carry a unit direction out of the contact and
  closest points that agree with it, like any finite distance);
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
- a cross pair (a link of another robot, posed at that robot's latest state)
  whose state age is NaN, negative or inf (the other robot has no state yet); how
  old a state may be is the cycle's rule (controller.cycle.check_obstacle_states);
- a monitored pair missing from the answer;
- in an answer checked against the monitored pairs, a pair answered twice (in
  either order): a near copy and a clear copy of one pair must not let the clear
  one pass for it;
- a monitored pair answered in the other order: the server answers every pair in
  the order its scene lists it, which is the controller's (both read one scene
  file), so (b, a) for (a, b) is names swapped over geometry that may not be;
- with the robot's links given, a pair that is not monitored and names none of
  them (outside the request: the law has no use for it and would misread it);
- (``check_sides``) a closest point of a robot link outside that link's extent
  sphere (the server's CloudInfo centre and radius, posed at the request's
  joints): the point is not on that link, whatever the names say.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Collection, Iterable, Mapping, Sequence, Union

import msgspec
import numpy as np

#: Tolerances of the consistency checks (the server computes in float64).
UNIT_TOL = 1e-6
POINT_TOL_M = 1e-5
#: A pair's margin as the server echoes it against the controller's (both read from one scene file).
MARGIN_TOL_M = 1e-9
#: The points of every clear pair's view: one read-only array, not three allocations a pair a cycle.
_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False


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
    obstacle_state_age_s : a cross pair's: the age of the other robot's state its link was posed at (s, on the
    server's clock when it answered), finite >= 0; None for every other pair.
    """

    a: str
    b: str
    distance_m: float
    point_a: np.ndarray
    point_b: np.ndarray
    n: np.ndarray | None
    margin_m: float
    obstacle_speed_m_s: float = 0.0
    obstacle_state_age_s: float | None = None

    @classmethod
    def of(cls, a: str, b: str, distance_m: float, point_a: np.ndarray, point_b: np.ndarray, n: np.ndarray | None,
           margin_m: float, obstacle_speed_m_s: float = 0.0, obstacle_state_age_s: float | None = None
           ) -> "PairView":
        """The same as the constructor, without the frozen dataclass's per-field ``object.__setattr__`` (a view
        is made per pair per cycle: ~5 us each that way); for the checks' own, already validated, fields."""
        v = object.__new__(cls)
        v.__dict__.update(a=a, b=b, distance_m=distance_m, point_a=point_a, point_b=point_b, n=n, margin_m=margin_m,
                          obstacle_speed_m_s=obstacle_speed_m_s, obstacle_state_age_s=obstacle_state_age_s)
        return v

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


def state_age_of(pr: Any, name: str) -> float | None:
    """A cross pair's ``obstacle_state_age_s`` (s) checked, or None for a pair without one (the field absent, None,
    or msgspec's UNSET: not a cross pair). UntrustedDistance when it is not a finite number >= 0: inf is a cross
    pair whose other robot has no state yet (not computed), NaN or negative no age at all."""
    raw = getattr(pr, "obstacle_state_age_s", None)
    if raw is None or raw is msgspec.UNSET:
        return None
    age = _number(raw)
    if age == math.inf:
        raise UntrustedDistance(f"{name}: the other robot has no joint state yet (obstacle_state_age_s inf): "
                                "the pair is not computed")
    if not (math.isfinite(age) and age >= 0.0):
        raise UntrustedDistance(f"{name}: obstacle_state_age_s {raw!r} (expected a finite number >= 0, s)")
    return age


def check_pair(pr: Any, *, seen_range_m: SeenRange) -> PairView:
    """Validate one pair result (duck-typed: a, b, distance_m, lower_bound_m, point_a_world,
    point_b_world, direction_world, margin_m); UntrustedDistance says what is wrong.
    seen_range_m : the law's influence distance, for every pair or per pair (SeenRange)."""
    name = f"pair ({getattr(pr, 'a', '?')}, {getattr(pr, 'b', '?')})"
    d = _number(getattr(pr, "distance_m", None))
    if math.isnan(d) or d == -math.inf:
        raise UntrustedDistance(f"{name}: distance {getattr(pr, 'distance_m', None)!r} (expected a finite number, "
                                "negative when penetrating, or inf when clear)")
    margin = _number(getattr(pr, "margin_m", None))
    if not (math.isfinite(margin) and margin >= 0.0):
        raise UntrustedDistance(f"{name}: margin {getattr(pr, 'margin_m', None)!r} (expected a finite number >= 0)")
    v_raw = getattr(pr, "obstacle_speed_m_s", 0.0)
    v_obs = 0.0 if v_raw is None else _number(v_raw)
    if not (math.isfinite(v_obs) and v_obs >= 0.0):
        raise UntrustedDistance(f"{name}: obstacle_speed_m_s {v_raw!r} (expected a finite number >= 0, m/s)")
    age = state_age_of(pr, name)
    if math.isinf(d):
        lb = _number(getattr(pr, "lower_bound_m", None))
        seen = seen_range_of(seen_range_m, getattr(pr, "a", None), getattr(pr, "b", None))
        if not lb >= seen:  # also NaN
            raise UntrustedDistance(f"{name}: clear, but only proven beyond {lb!r} m, less than the law's "
                                    f"influence distance {seen} m for this pair")
        return PairView.of(pr.a, pr.b, d, _NAN3, _NAN3, None, margin, v_obs, age)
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
    return PairView.of(pr.a, pr.b, d, pa, pb, unit, margin, v_obs, age)


def check_pairs(pairs: Iterable[Any], *, seen_range_m: SeenRange,
                expected: Sequence[tuple[str, str]] | Mapping[tuple[str, str], float] | None = None,
                links: Collection[str] | None = None) -> list[PairView]:
    """Every pair of an answer checked (check_pair; a PairView is already checked). With
    ``expected`` (the controller's monitored pairs, in the scene's order: a server's answer),
    a pair answered twice (in either order) is untrusted, a monitored pair missing from the
    answer too, and one answered in the other order (names swapped: module docstring), and with their margins (a
    map pair -> safety distance, metres) a pair the server answers at another margin: the two
    models disagree, and the controller's is the one its budget was made for. With ``links``
    (the robot's link names) as well, a pair outside ``expected`` must name one of them (a
    cloud put at run time with its pairs, e.g. a sensor's, is such a pair)."""
    out = [pr if type(pr) is PairView else check_pair(pr, seen_range_m=seen_range_m) for pr in pairs]
    if expected:
        have: dict[frozenset, PairView] = {}
        for p in out:
            key = frozenset(p.key)
            if key in have:
                raise UntrustedDistance(f"pair ({p.a}, {p.b}) answered twice (as ({have[key].a}, {have[key].b}) "
                                        "too): which one is the answer?")
            have[key] = p
        _check_expected(have, expected, links)
    return out


def _check_expected(have: Mapping[frozenset, PairView],
                    expected: Sequence[tuple[str, str]] | Mapping[tuple[str, str], float],
                    links: Collection[str] | None) -> None:
    """The answer's pairs (unordered key -> view) against the monitored ones (check_pairs)."""
    missing = [f"({a}, {b})" for a, b in expected if frozenset((a, b)) not in have]
    if missing:
        raise UntrustedDistance(f"monitored pair(s) missing from the answer: {', '.join(missing)}")
    for a, b in expected:
        got = have[frozenset((a, b))]
        if got.key != (a, b):
            raise UntrustedDistance(f"pair ({a}, {b}) answered as ({got.a}, {got.b}): the server answers in the "
                                    "scene's order, so its names are swapped (over geometry that may not be)")
    if isinstance(expected, Mapping):
        for (a, b), margin in expected.items():
            got_m = have[frozenset((a, b))].margin_m
            if abs(got_m - margin) > MARGIN_TOL_M:
                raise UntrustedDistance(f"pair ({a}, {b}): the server's margin {got_m} m is not the controller's "
                                        f"{margin} m (the server's model of the scene differs)")
    if links is not None:
        monitored = {frozenset(k) for k in expected}
        for key, v in have.items():
            if key not in monitored and v.a not in links and v.b not in links:
                raise UntrustedDistance(f"pair ({v.a}, {v.b}) is not monitored and names none of the robot's links: "
                                        "outside the request")


#: Slack of the extent-sphere check, metres: float64 forward kinematics on two machines.
SPHERE_TOL_M = 1e-6


def check_sides(views: Iterable[PairView], spheres_world: Mapping[str, tuple[np.ndarray, float]]) -> None:
    """UntrustedDistance when a pair's closest point on a robot link lies outside that link's extent sphere.

    spheres_world : link name -> (centre (3,) world frame, radius m) at the joints the request was made at
        (the server's CloudInfo centre_local_m / radius_m posed by the controller's kinematics:
        ``continuity.link_spheres_world``). Sides without a sphere, and clear pairs, are not checked.
    A swapped answer (names of one pair, points of the other side) fails here wherever the two sides' spheres
    do not overlap at the point; ``check_pairs`` holds the names' order."""
    for v in views:
        if math.isinf(v.distance_m):
            continue
        for side, point in ((v.a, v.point_a), (v.b, v.point_b)):
            sp = spheres_world.get(side)
            if sp is None:
                continue
            off = float(np.linalg.norm(np.asarray(point, dtype=float) - sp[0]))
            if not off <= sp[1] + SPHERE_TOL_M:
                raise UntrustedDistance(f"pair ({v.a}, {v.b}): its closest point on {side} is {off:.4f} m from the "
                                        f"link's centre, outside its extent (radius {sp[1]:.4f} m): not on {side}")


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
