"""Consecutive distance answers must agree with what can have moved between them; else a protective stop.

The shortest distance between two point sets changes by no more than the
farthest any of their points moved (it is 1-Lipschitz in each set's motion,
whichever points are closest: a closest point that switches to another feature
makes no jump in the distance). So between two answers, for the joint states
stamped t0 and t1 = t0 + dt, a pair's distance can change by at most

    bound = delta_a + delta_b + obstacle + contact + tol_m

- delta_link: how far any point of a robot link lies between the link posed at
  the earlier answer's joints q0 and at the later one's q1:
  late_answer.MotionBound.displacement_m (the link's extent sphere under the
  two poses). The answers are tied to those joints (echo), and a distance is a
  function of the poses alone, so this holds whatever the plant did between
  them (a hydraulic joint that accelerates faster than the law's limit, a
  state stamped late); 0 for a side that is not a robot link;
- obstacle: 0 when both answers come from one scene version (every cloud the
  request does not pose is then the same, bit for bit); across a version
  change, for a pair whose obstacle_speed_m_s v is above 0 (a cloud that can
  move or be replaced), v (dt + cloud_period_s) + resample_m: the obstacle moved
  at most v between the two clouds' captures, which lie at most dt +
  cloud_period_s apart (a cloud is at most one update period old), and a
  replaced cloud samples the same surface anew, off by up to its point spacing
  (the closest-point switching reserve: only a re-sampling moves a distance
  without motion). A static pair (v = 0) has no reserve. A cross pair (a link of
  another robot, posed at that robot's latest state, whatever the scene version)
  takes at least v (dt + answer_s + max(age0, age1)): the other robot's two states
  lie that far apart at most (each answer computed within answer_s of its joint
  state's stamp, on a state age_i old by then), and the link is rigid (no
  re-sampling);
- contact: 0, unless one answer says penetrating (d <= 0) and the other not:
  then contact_m. A penetration is measured to the true surface of the other
  side's solid (the server's signed distance, -depth), a positive distance
  between the point samples, which stay up to their spacing apart where the
  true surfaces touch: across the sign the reading may step by that much;
- tol_m: float64 rounding of the two answers.

A clear pair is only known to be beyond the law's influence distance s for it:
its interval is [s, inf); a finite one is [d, d]. Two answers are consistent when
their intervals come within ``bound`` of each other; otherwise the newer one is
refused (UntrustedDistance): e.g. a pair at 0.15 m that reads clear one period
later, or one that jumps from clear to near faster than anything moves. A
genuine jump (a cloud replaced by one without the obstacle, a tool put on a
link) is refused once; the next answer is compared with this one, so the loop
resumes after its resume_after consistent answers.

The loop's core calls, per cycle, once the answer passed echo.check_echo and
trust.check_pairs (one line; ``motion`` the MotionBound of the answer's scene
version, ``self.continuity = Continuity(links=law.kin.links, seen_range_m=law.influence_m)``)::

    self.continuity.check(sample_of(reply.pairs, stamp_s=st.stamp_s, q=st.q, qdot=st.qdot,
                                    scene_version=reply.scene_version), motion)

and ``trust.check_sides(views, link_spheres_world(motion, st.q))`` for the sides' geometry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Collection, Iterable, Mapping

import numpy as np

from clearance.controller.trust import SeenRange, UntrustedDistance, seen_range_of, state_age_of

#: Rounding of two float64 answers of one server, metres.
TOL_M = 1e-6


@dataclass(frozen=True)
class Allowance:
    """What the bound allows beyond the robot's motion (module docstring).

    cloud_period_s : the longest a cloud that can move goes between updates (a 10 Hz sensor: 0.1 s).
    resample_m : how far a replaced cloud's sampling of a surface can differ from the last one's (its
        point spacing: serve-live's default 0.03 m). contact_m : how far two sampled surfaces can be apart
        where the true ones touch (the coarser sampling: link clouds 0.009 m, scene solids 0.015 m, scans
        0.03 m), the step a pair's reading may take across penetration. tol_m : rounding. answer_s : the
        longest from a joint state's stamp to the server's answer to it (the budget refuses answers older than
        its bound, 0.03 s by default), for the other robot's motion between two answers' cross pairs.
    """

    cloud_period_s: float = 0.1
    resample_m: float = 0.03
    contact_m: float = 0.03
    tol_m: float = TOL_M
    answer_s: float = 0.1

    def __post_init__(self) -> None:
        for f in ("cloud_period_s", "resample_m", "contact_m", "tol_m", "answer_s"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"Allowance.{f}: expected a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class AnswerSample:
    """One answer as the continuity check needs it.

    stamp_s : the joint state's stamp (s). q, qdot : (dof,) that state (rad / m, per s).
    scene_version : the reply's. pairs : (a, b) -> (distance_m (inf: clear), obstacle_speed_m_s).
    state_ages : the cross pairs' (a, b) -> obstacle_state_age_s (s); the other pairs have none.
    """

    stamp_s: float
    q: np.ndarray
    qdot: np.ndarray
    scene_version: int
    pairs: Mapping[tuple[str, str], tuple[float, float]]
    state_ages: Mapping[tuple[str, str], float] = field(default_factory=dict)


def sample_of(pairs: Iterable[Any], *, stamp_s: float, q: Any, qdot: Any, scene_version: int) -> AnswerSample:
    """The sample of a checked answer (trust.check_pairs passed): its pairs (a, b, distance_m,
    obstacle_speed_m_s; the reply's PairResults) at the joint state (stamp_s, q, qdot).
    UntrustedDistance when a pair's obstacle_speed_m_s is not a finite number >= 0."""
    out: dict[tuple[str, str], tuple[float, float]] = {}
    ages: dict[tuple[str, str], float] = {}
    for p in pairs:
        v = getattr(p, "obstacle_speed_m_s", math.nan)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0.0):
            raise UntrustedDistance(f"pair ({p.a}, {p.b}): obstacle speed bound {v!r} (expected a finite number "
                                    ">= 0, m/s)")
        out[(p.a, p.b)] = (float(p.distance_m), float(v))
        age = state_age_of(p, f"pair ({p.a}, {p.b})")
        if age is not None:
            ages[(p.a, p.b)] = age
    return AnswerSample(float(stamp_s), np.asarray(q, dtype=float), np.asarray(qdot, dtype=float), int(scene_version),
                        out, ages)


def change_bound_m(moved_a: float, moved_b: float, speed_m_s: float, dt_s: float, *, same_version: bool,
                   allowance: Allowance = Allowance(), across_contact: bool = False,
                   state_age_s: float | None = None) -> float:
    """How much a pair's distance may change between two answers dt_s apart (module docstring), metres.
    across_contact : one answer penetrating (d <= 0), the other not. state_age_s : a cross pair's, the older
    of the two answers' other-robot state ages (s); None for any other pair."""
    obstacle = 0.0
    if not same_version and speed_m_s > 0.0:
        obstacle = speed_m_s * (dt_s + allowance.cloud_period_s) + allowance.resample_m
    if state_age_s is not None:
        obstacle = max(obstacle, speed_m_s * (dt_s + allowance.answer_s + state_age_s))
    contact = allowance.contact_m if across_contact else 0.0
    return moved_a + moved_b + obstacle + contact + allowance.tol_m


def check_continuity(prev: AnswerSample, now: AnswerSample, *, motion: Any, links: Collection[str],
                     seen_range_m: SeenRange, allowance: Allowance = Allowance()) -> None:
    """UntrustedDistance when a pair of ``now`` is farther from its value in ``prev`` than can have moved.

    motion : how far each robot link lies between two joint vectors (``displacement_m(q0, q1)`` -> link ->
        metres: late_answer.MotionBound). links : the robot's link names (a side not among them is an
        obstacle). seen_range_m : what a clear pair is proven beyond (trust.SeenRange: the law's influence_m).
    Pairs in only one of the two answers are not compared."""
    dt = now.stamp_s - prev.stamp_s
    if not dt >= 0.0:
        raise UntrustedDistance(f"joint state stamped {now.stamp_s!r} s, before the last answer's {prev.stamp_s!r} s")
    moved = motion.displacement_m(prev.q, now.q)
    earlier = {frozenset(k): v for k, v in prev.pairs.items()}
    prev_ages = {frozenset(k): v for k, v in prev.state_ages.items()}
    same = now.scene_version == prev.scene_version
    for (a, b), (d1, v1) in now.pairs.items():
        got = earlier.get(frozenset((a, b)))
        if got is None:
            continue
        d0, v0 = got
        unknown = [n for n in (a, b) if n in links and n not in moved]
        if unknown:
            raise UntrustedDistance(f"pair ({a}, {b}): no extent known for {', '.join(unknown)} (continuity)")
        ages = [x for x in (prev_ages.get(frozenset((a, b))), now.state_ages.get((a, b))) if x is not None]
        bound = change_bound_m(moved.get(a, 0.0), moved.get(b, 0.0), max(v0, v1), dt, same_version=same,
                               allowance=allowance, across_contact=(d0 <= 0.0) != (d1 <= 0.0),
                               state_age_s=max(ages) if ages else None)
        s = seen_range_of(seen_range_m, a, b)
        lo0, hi0 = (s, math.inf) if math.isinf(d0) else (d0, d0)
        lo1, hi1 = (s, math.inf) if math.isinf(d1) else (d1, d1)
        if lo1 > hi0 + bound or lo0 > hi1 + bound:
            was = "clear" if math.isinf(d0) else f"at {d0:.4f} m"
            is_ = "clear" if math.isinf(d1) else f"at {d1:.4f} m"
            raise UntrustedDistance(f"pair ({a}, {b}) {was}, then {is_} {dt * 1e3:.1f} ms later: more than the "
                                    f"{bound:.4f} m the robot and the obstacle can have moved"
                                    + ("" if same else f" (scene version {prev.scene_version} -> {now.scene_version})"))


class Continuity:
    """The last answer seen and the check of the next against it (check_continuity).

    Every sample given to ``check`` becomes the baseline, refused or not: a genuine jump stops the robot
    once, not until the end of time. ``reset()`` forgets it (a new start: nothing to compare with).
    """

    def __init__(self, *, links: Collection[str], seen_range_m: SeenRange, allowance: Allowance = Allowance()) -> None:
        self.links, self.seen_range_m, self.allowance = links, seen_range_m, allowance
        self.last: AnswerSample | None = None

    def check(self, now: AnswerSample, motion: Any) -> None:
        prev, self.last = self.last, now
        if prev is not None:
            check_continuity(prev, now, motion=motion, links=self.links, seen_range_m=self.seen_range_m,
                             allowance=self.allowance)

    def reset(self) -> None:
        self.last = None


def link_spheres_world(motion: Any, q: Any) -> dict[str, tuple[np.ndarray, float]]:
    """link -> (centre (3,) world frame, radius m) of each link's extent sphere (a MotionBound's spheres, from
    the server's CloudInfo) at joints q: what trust.check_sides holds each pair's robot side to."""
    _, centres = motion.sphere_poses(q)
    return {link: (c, float(motion.spheres[link].radius_m)) for link, c in zip(motion.spheres, centres)}
