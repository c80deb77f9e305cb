"""Late answers: the bound on how far a link can have moved since an answer's poses
holds over random configurations, speeds, accelerations and ages; a late answer is used only when its
distances, less that bound, stay beyond the safety distances; the age bound is the budget's."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.budget import answer_age_bound_s
from clearance.controller.late_answer import LinkSphere, MotionBound, joint_travel_bound, late_views
from clearance.controller.law import Gains
from clearance.controller.robot import as_kinematics
from clearance.controller.trust import PairView, UntrustedDistance
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.scene import load_scene

M = DEFAULT_CRANE
KIN = as_kinematics(M)


@pytest.fixture(scope="module")
def clouds():
    """The paper scene's link clouds (points in their link frames) and their spheres, as the server
    reports them (centre: the middle of the bounding box; radius: to the farthest point)."""
    sc = load_scene(None)
    pts, spheres = {}, {}
    for name, c in sc.clouds.items():
        if c.robot is None:
            continue
        p = c.points_local
        centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
        pts[name] = p
        spheres[name] = LinkSphere(centre, float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())))
    return pts, spheres


def _random_motion(rng, q0, qdot0, age_s, steps=60):
    """A joint path from (q0, qdot0) over age_s the plant allows: piecewise-constant accelerations
    within a_max (bang-bang mostly: the worst case), speeds clipped to v_max, positions to the limits.
    Returns (steps + 1, dof) positions."""
    dt = age_s / steps
    q, v = q0.copy(), qdot0.copy()
    out = [q.copy()]
    sign = rng.choice([-1.0, 1.0], size=M.dof)
    for k in range(steps):
        if rng.random() < 0.1:
            sign = rng.choice([-1.0, 1.0], size=M.dof)
        a = sign * M.a_max * np.where(rng.random(M.dof) < 0.8, 1.0, rng.random(M.dof))
        v = np.clip(v + a * dt, -M.v_max, M.v_max)
        q = np.clip(q + v * dt, M.lower, M.upper)
        out.append(q.copy())
    return np.array(out)


def test_no_point_of_a_link_moves_farther_than_the_bound(clouds):
    pts, spheres = clouds
    mb = MotionBound(KIN, spheres)
    rng = np.random.default_rng(17)
    worst_ratio = 0.0
    for _ in range(300):
        q0 = M.lower + rng.random(M.dof) * (M.upper - M.lower)
        qdot0 = rng.uniform(-1.0, 1.0, M.dof) * M.v_max * rng.choice([0.0, 0.3, 1.0])
        age = rng.uniform(0.0, 0.03)
        bound = mb.per_link(q0, qdot0, age)
        path = _random_motion(rng, q0, qdot0, age)
        P0 = link_poses(M, q0)
        for link, p in pts.items():
            sel = p[rng.choice(len(p), 200, replace=False)]
            x0 = sel @ P0[link][:3, :3].T + P0[link][:3, 3]
            moved = 0.0
            for q in path[1:]:
                T = link_poses(M, q)[link]
                moved = max(moved, float(np.linalg.norm(sel @ T[:3, :3].T + T[:3, 3] - x0, axis=1).max()))
            assert moved <= bound[link] + 1e-12, (link, moved, bound[link], q0, qdot0, age)
            if moved > 1e-4:
                worst_ratio = max(worst_ratio, moved / bound[link])
    # not vacuous: some paths come close to the bound (bang-bang accelerations from speed)
    assert worst_ratio > 0.3, worst_ratio


def test_joint_travel_is_speed_plus_acceleration_capped_at_v_max():
    v_max, a_max = np.array([0.3, 0.2]), np.array([0.6, 0.5])
    np.testing.assert_allclose(joint_travel_bound(np.array([0.0, -0.1]), v_max, a_max, 0.02),
                               [0.5 * 0.6 * 0.02 ** 2, 0.1 * 0.02 + 0.5 * 0.5 * 0.02 ** 2])
    np.testing.assert_allclose(joint_travel_bound(np.array([0.3, 0.2]), v_max, a_max, 0.02), v_max * 0.02)
    assert not np.any(joint_travel_bound(np.zeros(2), v_max, a_max, 0.0))


def _view(a, d, margin=0.1, b="environment"):
    pa = np.array([2.0, 0.0, 1.0])
    n = np.array([1.0, 0.0, 0.0])
    if math.isinf(d):
        nan3 = np.full(3, math.nan)
        return PairView(a, b, d, nan3, nan3, None, margin)
    return PairView(a, b, d, pa, pa - d * n, n, margin)


def test_a_late_answer_is_used_only_while_it_proves_every_pair_beyond_its_safety_distance():
    moved = {"grabber": 0.03, "boom": 0.01, "jib": 0.02, "telescope": 0.02, "column": 0.0}
    links = KIN.links
    views = [_view("grabber", 0.2), _view("boom", math.inf), _view("grabber", 0.3, margin=0.05, b="boom")]
    out, worst = late_views(views, moved, links=links, seen_range_m=0.6, what="late answer")
    assert [v.distance_m for v in out] == pytest.approx([0.17, math.inf, 0.26])  # a robot-robot pair: both links
    assert worst == pytest.approx(0.04)
    with pytest.raises(UntrustedDistance, match=r"pair \(grabber, environment\) at 0.125 m, less 0.030 m"):
        late_views([_view("grabber", 0.125)], moved, links=links, seen_range_m=0.6, what="late answer")
    with pytest.raises(UntrustedDistance, match="clear, less"):  # a clear pair is proven only beyond rho_0
        late_views([_view("boom", math.inf)], {"boom": 0.55}, links=links, seen_range_m=0.6, what="late")
    with pytest.raises(UntrustedDistance, match="no extent known for jib"):
        late_views([_view("jib", 0.5)], {"grabber": 0.0}, links=links, seen_range_m=0.6, what="late")
    with pytest.raises(UntrustedDistance, match="no extent known for boom"):
        late_views([_view("grabber", 0.5, b="boom")], {"grabber": 0.0}, links=links, seen_range_m=0.6, what="late")


def test_the_loop_accepts_no_answer_older_than_the_budget_covers():
    g = Gains()
    # tau = answer age + period + valve lag: the 50 ms budget leaves 30 ms for the answer
    assert answer_age_bound_s(g.latency_s, 0.01, g.actuator_lag_s) == pytest.approx(0.03)
    with pytest.raises(ValueError, match="leaves no time"):
        answer_age_bound_s(0.02, 0.01, 0.01)


def test_the_bound_grows_with_speed_and_age_and_is_zero_at_rest_now(clouds):
    _, spheres = clouds
    mb = MotionBound(KIN, spheres)
    q0 = (M.lower + M.upper) / 2
    assert all(v == 0.0 for v in mb.per_link(q0, np.zeros(4), 0.0).values())
    slow = mb.per_link(q0, 0.2 * M.v_max, 0.01)
    fast = mb.per_link(q0, M.v_max, 0.01)
    older = mb.per_link(q0, 0.2 * M.v_max, 0.02)
    for link in ("grabber", "boom", "jib", "telescope"):
        assert 0.0 < slow[link] < fast[link] and slow[link] < older[link]
    assert slow["base"] == pytest.approx(0.0, abs=1e-3)  # nothing moves the base (second-order slack only)


def test_a_moving_obstacle_may_have_come_on_at_its_bound_since_the_answer():
    """v_obs x age off a late answer's pair on top of the robot's own motion; a static pair loses only the
    robot's; a clear pair of a moving cloud is proven less far by as much."""
    from dataclasses import replace

    moved = {"grabber": 0.01}
    moving = replace(_view("grabber", 0.2), obstacle_speed_m_s=1.6)  # a live layer's default bound
    out, worst = late_views([moving, _view("grabber", 0.3)], moved, links=KIN.links, seen_range_m=0.6,
                            what="late answer", age_s=0.025)
    assert [v.distance_m for v in out] == pytest.approx([0.2 - 0.01 - 0.04, 0.3 - 0.01])
    assert worst == pytest.approx(0.05)
    with pytest.raises(UntrustedDistance, match=r"less 0.050 m it may have closed since"):
        late_views([replace(_view("grabber", 0.14), obstacle_speed_m_s=1.6)], moved, links=KIN.links,
                   seen_range_m=0.6, what="late answer", age_s=0.025)
    clear = replace(_view("grabber", math.inf), obstacle_speed_m_s=1.6)
    with pytest.raises(UntrustedDistance, match="clear, less"):
        late_views([clear], moved, links=KIN.links, seen_range_m=0.6, what="late answer", age_s=0.4)
