"""Planning and validity over real Zenoh: ``.../plan`` (Client.plan), ``.../distance_batch`` with ``validity``
(Client.validity_batch) and ``.../motion_check`` with ``validity``, on a real `clearance serve` of the paper
scene; the plan's path held against brute force (scipy's exact nearest neighbours on the scene's clouds)."""
from __future__ import annotations

import numpy as np
import pytest
from scene_oracle import SceneOracle

from clearance.client.errors import ServerError
from clearance.proto import codec
from clearance.server.bench.trajectories import random_configurations
from clearance.server.model.kinematics import DEFAULT_CRANE
from clearance.server.scene import load_scene

pytest.importorskip("ompl")
pytestmark = pytest.mark.timeout(120)

START = [-0.8905, 0.0415, -0.9778, 0.5129]  # the box lies across the straight segment between these
GOAL = [2.6057, 0.6667, -1.7766, 0.7438]


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_a_plan_over_zenoh_goes_around_the_box(daemon_factory, client_factory, fmt):
    d = daemon_factory()
    c = client_factory(d, fmt=fmt)
    assert c.motion_check("crane", START, GOAL).status == "unsafe"
    r = c.plan("crane", START, GOAL, time_limit_s=5.0)
    assert r.status == "solved" and r.certified, r.message
    assert r.joint_names == DEFAULT_CRANE.joint_names and r.tcp_link == "telescope"
    W = r.waypoints_q
    np.testing.assert_allclose(W[0], START)
    np.testing.assert_allclose(W[-1], GOAL)
    assert r.waypoints_t_s.shape == (len(W),) and r.waypoints_tcp_world.shape == (len(W), 3)
    assert r.q.shape == r.qd.shape == (len(r.t_s), 4) and r.tcp_world.shape == (len(r.t_s), 3)
    for a, b in zip(W[:-1], W[1:]):  # the server's own check agrees on every segment
        assert c.motion_check("crane", a, b).status == "safe"
    scene = load_scene(None)
    oracle = SceneOracle(scene, "crane")
    for a, b in zip(W[:-1], W[1:]):
        n = int(np.ceil(np.abs(b - a).max() / 0.01))
        for s in np.linspace(0.0, 1.0, n + 1):
            assert oracle.clearances(a + s * (b - a)).min() > 0.0
    assert d.alive


def test_validity_batches_and_segments_over_zenoh(daemon_factory, client_factory):
    d = daemon_factory()
    c = client_factory(d)
    Q = random_configurations(DEFAULT_CRANE, 60, seed=4)
    v = c.validity_batch("crane", Q)
    b = c.distance_batch(robot="crane", q=Q)
    np.testing.assert_array_equal(v.valid, ~b.within_margin.any(axis=1))
    assert v.pairs == b.pairs and 0 < v.valid.sum() < len(Q)
    for k in np.flatnonzero(~v.valid):  # the pair named is within its margin there
        assert b.within_margin[k, v.pair_index[k]]
    # a validity segment answers the same safe / not safe as the full check
    for i in range(0, 20, 2):
        full, first = c.motion_check("crane", Q[i], Q[i + 1]), c.motion_check("crane", Q[i], Q[i + 1], validity=True)
        assert (full.status == "safe") == (first.status == "safe")


def test_validity_replies_carry_each_pairs_obstacle_speed(daemon_factory, client_factory):
    """The verdicts hold for the clouds as they are: a validity batch and a validity segment (posed in C) say how
    fast each pair's unposed clouds may move, as a distance batch does; a world cloud replaced without a declared
    bound is read as live (LIVE_SPEED_BOUND_M_S), the robot's own pairs stay at 0."""
    from clearance.proto.messages import LIVE_SPEED_BOUND_M_S

    d = daemon_factory()
    c = client_factory(d)
    Q = random_configurations(DEFAULT_CRANE, 8, seed=5)
    assert set(c.validity_batch("crane", Q).obstacle_speed_m_s) == {0.0}  # the scene's survey: static
    _, pts = c.get_cloud("environment")
    c.put_cloud("environment", pts)  # no bound declared: a live layer's
    want = {p: LIVE_SPEED_BOUND_M_S if "environment" in p else 0.0 for p in c.distance_batch(robot="crane", q=Q).pairs}
    assert LIVE_SPEED_BOUND_M_S in want.values() and 0.0 in want.values()
    v = c.validity_batch("crane", Q)
    assert dict(zip(v.pairs, v.obstacle_speed_m_s)) == want
    m = c.motion_check("crane", Q[0], Q[1], validity=True)
    assert dict(zip(m.pairs, m.obstacle_speed_m_s)) == {p: want[p] for p in m.pairs}
    assert d.alive


def test_bad_plans_and_validity_batches_name_the_field(daemon_factory, client_factory):
    d = daemon_factory()
    c = client_factory(d)
    with pytest.raises(ServerError, match="q_goal: joint 'slew' = 9.0 is outside its limits"):
        c.plan("crane", START, [9.0, 0.0, 0.0, 0.5])
    with pytest.raises(ServerError, match="no robot model named 'arm'"):
        c.plan("arm", START, GOAL)
    with pytest.raises(ServerError, match="planner: expected one of"):
        c._call(f"clearance/{d.scene}/v1/plan", codec.encode(
            {"robot": "crane", "q_start": START, "q_goal": GOAL, "planner": "prm"}, codec.MSGPACK), 5.0)
    bad = c.plan("crane", [0.0, 0.0, 0.0, 0.0], GOAL)
    assert bad.status in ("invalid_start", "solved")  # the crane at zero may be clear or not: named if not
    if bad.status == "invalid_start":
        assert bad.pair is not None and "within its margin" in bad.message
    with pytest.raises(ServerError, match="q\\[0\\]: joint 'slew' = 9.0 is outside its limits"):
        c.validity_batch("crane", [[9.0, 0.0, 0.0, 0.5]])
    assert d.alive
