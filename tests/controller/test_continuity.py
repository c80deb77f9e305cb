"""Consecutive answers against what can have moved (controller.continuity), on the paper crane with true geometry.

The truth is the exact point-set distance of the scene's clouds posed by the crane model (scipy's cKDTree: an
implementation we did not write), the motion a joint path within the crane's speed and acceleration limits.
True answers must always pass; every answer off by more than the bound must be refused.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from clearance.controller.continuity import (
    Allowance,
    AnswerSample,
    Continuity,
    change_bound_m,
    check_continuity,
    link_spheres_world,
    sample_of,
)
from clearance.controller.late_answer import LinkSphere, MotionBound
from clearance.controller.law import Gains, pair_influence_m
from clearance.controller.robot import as_kinematics
from clearance.controller.trust import PairView, UntrustedDistance, check_sides
from clearance.proto.messages import PairResult
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.scene import load_scene

M = DEFAULT_CRANE
KIN = as_kinematics(M)
RANGE_M = 1.0  # the paper scene's: farther apart a pair is clear
INFLUENCE = lambda a, b: pair_influence_m(Gains(), KIN.links, a, b)  # noqa: E731
DT = 0.01


@pytest.fixture(scope="module")
def world():
    """The paper scene's clouds, their link spheres (as the server reports them), the monitored pairs."""
    sc = load_scene(None)
    spheres, pts = {}, {}
    for name, c in sc.clouds.items():
        pts[name] = (c.points_local, c.frame)
        if c.robot is not None:
            p = c.points_local
            centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
            spheres[name] = LinkSphere(centre, float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())))
    trees = {n: cKDTree(p) for n, (p, frame) in pts.items() if frame == "world"}  # static: built once
    return sc, MotionBound(KIN, spheres), (pts, trees), [(p.a, p.b) for p in sc.pairs]


def _posed(pts, name, poses, shift=None):
    p, frame = pts[name]
    if frame == "world":
        return p if shift is None else p + shift
    T = poses[name]
    return p @ T[:3, :3].T + T[:3, 3]


def _truth(world, q, shift=None):
    """(a, b) -> true distance (inf beyond the range), and (a, b) -> (point_a, point_b)."""
    _, _, (pts, trees), pairs = world
    poses = link_poses(M, q)
    out, points = {}, {}
    for a, b in pairs:
        A, B = _posed(pts, a, poses, shift if a == "environment" else None), \
            _posed(pts, b, poses, shift if b == "environment" else None)
        tree = trees[b] if b in trees else cKDTree(B)
        # a shifted world cloud: A moves back instead; beyond the range: inf (clear)
        d, j = tree.query(A if b not in trees or shift is None else A - shift, distance_upper_bound=RANGE_M)
        i = int(np.argmin(d))
        out[(a, b)] = float(d[i])
        if math.isfinite(d[i]):
            points[(a, b)] = (A[i], B[j[i]])
    return out, points


def _sample(dists, q, qdot, t, version=1, speed=0.0):
    z = np.zeros(3)
    prs = [PairResult(a, b, d, d, z, z, z, 0.1, False, speed) for (a, b), d in dists.items()]
    return sample_of(prs, stamp_s=t, q=q, qdot=qdot, scene_version=version)


def _motion(rng, q0, qdot0, dt, steps=20):
    """The end of a joint path from (q0, qdot0) over dt within a_max, v_max and the limits (bang-bang mostly)."""
    q, v = q0.copy(), qdot0.copy()
    a = rng.choice([-1.0, 1.0], size=M.dof) * M.a_max
    for _ in range(steps):
        v = np.clip(v + a * dt / steps, -M.v_max, M.v_max)
        q = np.clip(q + v * dt / steps, M.lower, M.upper)
    return q


def _random_state(rng):
    q0 = rng.uniform(M.lower, M.upper)
    qdot0 = rng.uniform(-1.0, 1.0, M.dof) * M.v_max
    return q0, qdot0


def test_true_answers_of_one_scene_version_always_pass(world):
    _, mb, _, _ = world
    rng = np.random.default_rng(23)
    worst = 0.0
    for _ in range(80):
        q0, qdot0 = _random_state(rng)
        dt = float(rng.choice([DT, 2 * DT, 0.0]))
        q1 = _motion(rng, q0, qdot0, dt)
        d0, _ = _truth(world, q0)
        d1, _ = _truth(world, q1)
        check_continuity(_sample(d0, q0, qdot0, 5.0), _sample(d1, q1, qdot0, 5.0 + dt), motion=mb, links=KIN.links,
                         seen_range_m=INFLUENCE)
        moved = mb.displacement_m(q0, q1)
        for (a, b), v in d0.items():
            if math.isfinite(v) and math.isfinite(d1[(a, b)]):
                bound = change_bound_m(moved.get(a, 0.0), moved.get(b, 0.0), 0.0, dt, same_version=True)
                worst = max(worst, abs(d1[(a, b)] - v) / bound)
    assert 0.0 < worst <= 1.0  # the bound holds, and the true changes came near it (not vacuous)


def test_an_answer_off_by_more_than_the_bound_is_refused_either_way(world):
    _, mb, _, _ = world
    rng = np.random.default_rng(5)
    refused = 0
    for _ in range(30):
        q0, qdot0 = _random_state(rng)
        q1 = _motion(rng, q0, qdot0, DT)
        d0, _ = _truth(world, q0)
        d1, _ = _truth(world, q1)
        moved = mb.displacement_m(q0, q1)
        for key, v in d0.items():
            if not math.isfinite(v):
                continue
            bound = change_bound_m(moved.get(key[0], 0.0), moved.get(key[1], 0.0), 0.0, DT, same_version=True)
            for off in (bound + 1e-4, -(bound + 1e-4)):
                if v + off < 0.0:
                    continue
                bad = {**d1, key: v + off}
                with pytest.raises(UntrustedDistance, match=rf"pair \({key[0]}, {key[1]}\).*more than the"):
                    check_continuity(_sample(d0, q0, qdot0, 1.0), _sample(bad, q1, qdot0, 1.0 + DT), motion=mb,
                                     links=KIN.links, seen_range_m=INFLUENCE)
                refused += 1
    assert refused > 100


def test_a_pair_at_0_15_m_that_reads_clear_one_period_later_is_refused_and_the_reverse(world):
    _, mb, _, pairs = world
    q0 = (M.lower + M.upper) / 2
    qdot0 = 0.5 * M.v_max
    near = {p: math.inf for p in pairs}
    near[("grabber", "environment")] = 0.15
    clear = {p: math.inf for p in pairs}
    for first, then in ((near, clear), (clear, near)):
        with pytest.raises(UntrustedDistance, match=r"pair \(grabber, environment\)"):
            check_continuity(_sample(first, q0, qdot0, 0.0), _sample(then, q0, qdot0, DT), motion=mb,
                             links=KIN.links, seen_range_m=INFLUENCE)
    # at joints far from the first the robot can have come from beyond the influence distance: no refusal
    q1 = q0 + 0.5 * (M.upper - q0)
    check_continuity(_sample(clear, q0, qdot0, 0.0), _sample(near, q1, qdot0, 1.0), motion=mb, links=KIN.links,
                     seen_range_m=INFLUENCE)
    # at the same joints, one scene version, later or not: nothing moved, the reading cannot change
    with pytest.raises(UntrustedDistance, match=r"pair \(grabber, environment\)"):
        check_continuity(_sample(clear, q0, qdot0, 0.0), _sample(near, q0, qdot0, 1.0), motion=mb,
                         links=KIN.links, seen_range_m=INFLUENCE)


def test_an_obstacle_cloud_replaced_within_its_speed_bound_passes_beyond_it_is_refused(world):
    """Across a scene version the obstacle may have moved v (dt + cloud period) (+ the re-sampling reserve)."""
    _, mb, _, _ = world
    rng = np.random.default_rng(8)
    allow = Allowance(cloud_period_s=0.1, resample_m=0.0)
    v = 0.5
    checked = refused = 0
    for _ in range(40):
        q0, qdot0 = _random_state(rng)
        q1 = _motion(rng, q0, qdot0, DT)
        d0, pts0 = _truth(world, q0)
        key = ("grabber", "environment")
        if not d0[key] < 0.6:
            continue
        pa, pb = pts0[key]  # finite: d0 < 0.6
        n = (pa - pb) / np.linalg.norm(pa - pb)  # from the obstacle towards the grabber
        step = v * (DT + allow.cloud_period_s)
        d_ok, _ = _truth(world, q1, shift=step * n)  # the box came as near as its bound allows
        check_continuity(_sample(d0, q0, qdot0, 0.0, 1, v), _sample(d_ok, q1, qdot0, DT, 2, v), motion=mb,
                         links=KIN.links, seen_range_m=INFLUENCE, allowance=allow)
        moved = mb.displacement_m(q0, q1)
        # beyond every bound: the closest pair alone comes >= far - moved nearer, more than moved + step
        far = step + 2 * moved["grabber"] + 2e-3
        if d0[key] - far < 0.0:
            continue
        d_bad, _ = _truth(world, q1, shift=far * n)
        with pytest.raises(UntrustedDistance, match=r"scene version 1 -> 2"):
            check_continuity(_sample(d0, q0, qdot0, 0.0, 1, v), _sample(d_bad, q1, qdot0, DT, 2, v), motion=mb,
                             links=KIN.links, seen_range_m=INFLUENCE, allowance=allow)
        refused += 1
        # the same jump within one scene version: the obstacle's cloud cannot have changed at all (the pair came
        # >= step - moved nearer, more than the robot's moved allows)
        if step > 2 * moved["grabber"] + 1e-3:
            with pytest.raises(UntrustedDistance):
                check_continuity(_sample(d0, q0, qdot0, 0.0, 1, v), _sample(d_ok, q1, qdot0, DT, 1, v), motion=mb,
                                 links=KIN.links, seen_range_m=INFLUENCE, allowance=allow)
            checked += 1
    assert checked >= 5 and refused >= 5


def test_stamps_that_go_back_a_missing_extent_and_a_bad_speed_are_refused(world):
    _, mb, _, pairs = world
    q = (M.lower + M.upper) / 2
    d = {p: 0.5 for p in pairs}
    with pytest.raises(UntrustedDistance, match="before the last answer"):
        check_continuity(_sample(d, q, q * 0, 2.0), _sample(d, q, q * 0, 1.0), motion=mb, links=KIN.links,
                         seen_range_m=INFLUENCE)
    small = MotionBound(KIN, {k: v for k, v in mb.spheres.items() if k != "grabber"})
    with pytest.raises(UntrustedDistance, match="no extent known for grabber"):
        check_continuity(_sample(d, q, q * 0, 1.0), _sample(d, q, q * 0, 1.01), motion=small, links=KIN.links,
                         seen_range_m=INFLUENCE)
    for bad in (math.nan, -0.1, math.inf, "1", None):
        pr = SimpleNamespace(a="grabber", b="environment", distance_m=0.3, obstacle_speed_m_s=bad)
        with pytest.raises(UntrustedDistance, match="obstacle speed bound"):
            sample_of([pr], stamp_s=0.0, q=q, qdot=q * 0, scene_version=1)


def test_the_baseline_follows_every_answer_so_a_genuine_jump_stops_once(world):
    _, mb, _, pairs = world
    q = (M.lower + M.upper) / 2
    c = Continuity(links=KIN.links, seen_range_m=INFLUENCE)
    near = {p: math.inf for p in pairs}
    near[("grabber", "environment")] = 0.15
    clear = {p: math.inf for p in pairs}
    c.check(_sample(near, q, q * 0, 0.0), mb)  # nothing to compare with
    with pytest.raises(UntrustedDistance):
        c.check(_sample(clear, q, q * 0, DT), mb)
    c.check(_sample(clear, q, q * 0, 2 * DT), mb)  # compared with the refused one: consistent
    assert c.last.stamp_s == 2 * DT
    c.reset()
    c.check(_sample(near, q, q * 0, 3 * DT), mb)  # after a reset: nothing to compare with


def test_pairs_new_in_an_answer_are_not_compared_and_order_does_not_matter(world):
    _, mb, _, _ = world
    q = (M.lower + M.upper) / 2
    a = AnswerSample(0.0, q, q * 0, 1, {("grabber", "environment"): (0.2, 0.0)})
    b = AnswerSample(DT, q, q * 0, 1, {("environment", "grabber"): (0.2, 0.0), ("grabber", "box"): (0.01, 0.0)})
    check_continuity(a, b, motion=mb, links=KIN.links, seen_range_m=INFLUENCE)
    b2 = AnswerSample(DT, q, q * 0, 1, {("environment", "grabber"): (0.3, 0.0)})
    with pytest.raises(UntrustedDistance):
        check_continuity(a, b2, motion=mb, links=KIN.links, seen_range_m=INFLUENCE)


def test_true_closest_points_lie_in_their_link_spheres_and_swapped_ones_are_refused(world):
    """check_sides: the server's extent spheres posed at the request's joints hold every true closest point
    on a link; a pair whose points are swapped (names kept) puts the obstacle's point on the link's side."""
    _, mb, _, _ = world
    rng = np.random.default_rng(11)
    swapped_refused = checked = 0
    for _ in range(200):
        q, _ = _random_state(rng)
        d, pts = _truth(world, q)
        spheres = link_spheres_world(mb, q)
        views = []
        for (a, b), v in d.items():
            if not math.isfinite(v):
                continue
            pa, pb = pts[(a, b)]
            dist = float(np.linalg.norm(pa - pb))
            n = (pa - pb) / dist if dist > 0 else None
            views.append(PairView(a, b, dist, pa, pb, n, 0.1))
        check_sides(views, spheres)  # the truth always passes
        for v in views:
            if v.a not in spheres or v.b in spheres:
                continue
            swapped = PairView(v.a, v.b, v.distance_m, v.point_b, v.point_a, None if v.n is None else -v.n, 0.1)
            c, r = spheres[v.a]
            checked += 1
            if np.linalg.norm(v.point_b - c) > r + 1e-6:
                with pytest.raises(UntrustedDistance, match=f"closest point on {v.a}"):
                    check_sides([swapped], spheres)
                swapped_refused += 1
            else:
                check_sides([swapped], spheres)  # inside the sphere: the geometry cannot tell; the order check does
    assert checked > 60 and swapped_refused > checked // 2


def test_a_reading_across_penetration_may_step_by_the_sampling():
    """A penetration is measured to the true solid surface, a positive distance between point samples: across the
    sign a pair may step by Allowance.contact_m more than the motion (the arm demo's conventional legs stepped
    2.7 mm -> -1.7 mm in a period); on one side of it, no more than the motion."""
    from clearance.controller.continuity import Allowance, change_bound_m

    a = Allowance()
    assert change_bound_m(0.001, 0.0, 0.0, 0.01, same_version=True, allowance=a, across_contact=True) == \
        pytest.approx(0.001 + a.contact_m + a.tol_m)
    assert change_bound_m(0.001, 0.0, 0.0, 0.01, same_version=True, allowance=a) == pytest.approx(0.001 + a.tol_m)


def test_a_link_s_displacement_bounds_every_point_of_its_cloud_and_comes_near_it(world):
    """MotionBound.displacement_m against the link clouds' own points posed at both joint vectors (brute force)."""
    _, mb, (pts, _), _ = world
    rng = np.random.default_rng(41)
    worst = 0.0
    for _ in range(200):
        q0 = rng.uniform(M.lower, M.upper)
        q1 = np.clip(q0 + rng.normal(scale=rng.choice([0.002, 0.05, 0.5]), size=M.dof), M.lower, M.upper)
        P0, P1 = link_poses(M, q0), link_poses(M, q1)
        bound = mb.displacement_m(q0, q1)
        for link in mb.spheres:
            moved = float(np.max(np.linalg.norm(_posed(pts, link, P1) - _posed(pts, link, P0), axis=1)))
            assert moved <= bound[link] + 1e-9, (link, moved, bound[link])
            if bound[link] > 1e-6:
                worst = max(worst, moved / bound[link])
    assert worst > 0.8  # not vacuous: the sphere bound is near the farthest point's motion


def test_true_answers_pass_when_the_plant_moves_faster_than_the_law_s_limits(world):
    """A hydraulic joint accelerating beyond a_max, a state stamped late: the poses decide, not the speeds."""
    _, mb, _, _ = world
    rng = np.random.default_rng(7)
    for _ in range(40):
        q0, _ = _random_state(rng)
        q1 = np.clip(q0 + 3.0 * M.v_max * DT * rng.choice([-1.0, 1.0], size=M.dof), M.lower, M.upper)
        d0, _ = _truth(world, q0)
        d1, _ = _truth(world, q1)
        # the state said "at rest": a speed-based bound would allow nothing beyond a_max dt^2 / 2
        check_continuity(_sample(d0, q0, np.zeros(M.dof), 2.0), _sample(d1, q1, np.zeros(M.dof), 2.0 + DT),
                         motion=mb, links=KIN.links, seen_range_m=INFLUENCE)  # raises if refused
