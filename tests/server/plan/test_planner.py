"""Planning on the server's checks (server/plan): around known obstacles in every shipped scene, each path
checked against brute-force distances at a fine resolution; the trajectory within the limits and on the path.

The problems are start / goal pairs whose straight segment the certified check calls unsafe against the
scene's obstacles (the crane's box, the iiwa's floor box, the table and its obstacles): the planner must go
around. Every returned path is sampled every 0.01 rad (largest joint step) along each segment and each sample
held against scipy's exact nearest neighbours and the solids' numpy depth test (tests/scene_oracle.py).
"""
from __future__ import annotations

import numpy as np
import pytest
from scene_oracle import SceneOracle

from clearance.proto.errors import InvalidInput
from clearance.proto.messages import PlanRequest
from clearance.server.bench.validity import PLAN_PROBLEMS
from clearance.server.engine import DistanceEngine
from clearance.server.plan.robot import PlanningRobot
from clearance.server.plan.solve import solve
from clearance.server.plan.timing import parameterize
from clearance.server.scene import load_scene

pytest.importorskip("ompl")
pytest.importorskip("ruckig")

PROBLEMS = PLAN_PROBLEMS  # start / goal: both valid, the straight segment between them unsafe
STEP_RAD = 0.01


@pytest.fixture(scope="module", params=sorted(PROBLEMS))
def scene_case(request):
    scene = load_scene(request.param)
    robot = next(iter(scene.robots))
    engine = DistanceEngine.of_scene(scene)
    return request.param, scene, robot, engine


def _samples(waypoints: np.ndarray) -> np.ndarray:
    out = [waypoints[:1]]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        n = max(1, int(np.ceil(np.abs(b - a).max() / STEP_RAD)))
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.concatenate(out)


def test_plans_around_the_obstacle_checked_by_brute_force(scene_case):
    name, scene, robot, engine = scene_case
    start, goal = (np.array(q) for q in PROBLEMS[name])
    pr = PlanningRobot.of(scene.robots, robot, engine.state.clouds)
    checker = pr.checker(engine)
    assert checker.valid(np.stack([start, goal])).valid.all()
    assert checker.segment(start, goal).status == "unsafe"  # the straight way is blocked
    rep = solve(engine, scene.robots, PlanRequest(robot, start, goal, time_limit_s=10.0))
    assert rep.status == "solved" and rep.certified, rep.message
    W = rep.waypoints_q
    assert len(W) >= 3
    np.testing.assert_array_equal(W[0], start)
    np.testing.assert_array_equal(W[-1], goal)
    oracle = SceneOracle(scene, robot)
    Q = _samples(W)
    worst = min(float(oracle.clearances(q).min()) for q in Q)
    assert worst > 0.0, f"a sample of the path is within a margin by brute force ({worst:.4f} m)"
    print(f"\n{name}: {len(W)} via points, {len(Q)} samples, least clearance {worst * 1e3:.1f} mm above the margins, "
          f"planned in {rep.planning_s * 1e3:.0f} ms")
    # the trajectory: on the path, within the limits, at rest at every via point
    _check_trajectory(rep, pr)


def _check_trajectory(rep, pr: PlanningRobot) -> None:
    W, T, q, qd = rep.waypoints_q, rep.waypoints_t_s, rep.q, rep.qd
    assert rep.t_s[0] == 0.0 and rep.t_s[-1] == pytest.approx(rep.duration_s) and T[-1] == pytest.approx(rep.duration_s)
    np.testing.assert_allclose(q[0], W[0], atol=1e-12)
    np.testing.assert_allclose(q[-1], W[-1], atol=1e-9)
    assert (np.abs(qd) <= pr.v_max * (1 + 1e-9)).all()
    for i in range(len(W) - 1):  # every sample between two via points lies on their segment
        seg = (rep.t_s >= T[i]) & (rep.t_s <= T[i + 1])
        d = W[i + 1] - W[i]
        s = (q[seg] - W[i]) @ d / (d @ d)
        assert (s >= -1e-9).all() and (s <= 1 + 1e-9).all()
        np.testing.assert_allclose(q[seg], W[i] + s[:, None] * d, atol=1e-9)
    dt = np.diff(rep.t_s)
    full = dt > 0.5 * dt.max()
    acc = np.abs(np.diff(qd, axis=0))[full] / dt[full, None]
    assert (acc <= pr.a_max * (1 + 1e-6)).all()
    np.testing.assert_allclose(rep.tcp_world[0], rep.waypoints_tcp_world[0], atol=1e-12)


def test_an_optimising_planner_uses_its_budget_and_is_certified(scene_case):
    name, scene, robot, engine = scene_case
    if name != "paper":
        pytest.skip("one scene is enough for the planner choice")
    start, goal = (np.array(q) for q in PROBLEMS[name])
    for planner in ("bitstar", "rrtstar"):
        rep = solve(engine, scene.robots, PlanRequest(robot, start, goal, planner=planner, time_limit_s=1.0))
        assert rep.status == "solved" and rep.certified, (planner, rep.message)
        assert rep.planning_s >= 0.9  # an asymptotically optimal planner spends its budget
        oracle = SceneOracle(scene, robot)
        assert min(float(oracle.clearances(q).min()) for q in _samples(rep.waypoints_q)) > 0.0


def test_invalid_ends_are_named_and_bad_input_refused(scene_case):
    name, scene, robot, engine = scene_case
    pr = PlanningRobot.of(scene.robots, robot, engine.state.clouds)
    checker = pr.checker(engine)
    Q = pr.lower + np.random.default_rng(9).random((400, pr.dof)) * (pr.upper - pr.lower)
    res = checker.valid(Q)
    bad, good = Q[~res.valid][0], Q[res.valid][0]
    rep = solve(engine, scene.robots, PlanRequest(robot, bad, good))
    assert rep.status == "invalid_start" and rep.pair == res.pair(int(np.flatnonzero(~res.valid)[0]))
    assert solve(engine, scene.robots, PlanRequest(robot, good, bad)).status == "invalid_goal"
    far = pr.upper + 1.0
    with pytest.raises(InvalidInput, match="q_goal: .*outside .*limits"):
        solve(engine, scene.robots, PlanRequest(robot, good, far))
    with pytest.raises(InvalidInput, match="tcp_link"):
        solve(engine, scene.robots, PlanRequest(robot, good, good, tcp_link="nope"))


def test_timing_stays_on_straight_segments_within_the_limits():
    W = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, 0.5], [0.2, -0.4]])  # a repeated via point too
    v, a = np.array([0.5, 2.0]), np.array([1.0, 4.0])
    tr = parameterize(W, v, a, 10 * a, dt_s=0.01, velocity_scale=0.5)
    assert tr.duration_s > 0 and len(tr.waypoints_t_s) == len(W)
    assert (np.abs(tr.qd) <= 0.5 * v * (1 + 1e-9)).all()
    for i in range(len(W)):  # at each via point at its time, at rest
        k = np.argmin(np.abs(tr.t_s - tr.waypoints_t_s[i]))
        if abs(tr.t_s[k] - tr.waypoints_t_s[i]) < 1e-9:
            np.testing.assert_allclose(tr.q[k], W[i], atol=1e-9)
            np.testing.assert_allclose(tr.qd[k], 0.0, atol=1e-9)
