"""Two arms in one server over real Zenoh (server/scenes/two_iiwa.toml): cross-robot pairs at the other arm's
latest state, equal to brute force over both posed clouds; the state's age; joint_state puts; bad input."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from clearance.proto import keys
from clearance.proto.messages import JointState
from clearance.server.scene import load_scene, resolve_scene_path

SCENE_NAME = "two_iiwa"


@pytest.fixture(scope="module")
def scene():
    return load_scene(resolve_scene_path(SCENE_NAME))


@pytest.fixture
def server(daemon_factory, client_factory):
    d = daemon_factory("--scene", resolve_scene_path(SCENE_NAME), scene=SCENE_NAME)
    # not a latency test: a first query on a loaded machine (the Python path's first poses of both arms) may take
    # longer than the client's default wait
    return d, client_factory(d, timeout_s=10.0)


def _random_q(tree, rng):
    """Random joints about a lean over the table towards the other arm (uniform ones rarely meet within range)."""
    lo, hi = tree.sampling_bounds()
    lean = np.radians([0.0, 70.0, 0.0, -30.0, 0.0, 30.0, 0.0])
    return np.clip(lean + rng.uniform(-0.4, 0.4, size=tree.dof), lo, hi)


def _brute(scene, a, b, qs):
    """min over all points of both posed clouds (numpy), each cloud posed by its robot's joints qs[robot]."""
    pts = []
    for name in (a, b):
        c = scene.clouds[name]
        T = scene.poses_from_joints(c.robot, qs[c.robot])[name]
        pts.append(c.points_local @ T[:3, :3].T + T[:3, 3])
    d2 = ((pts[0][:, None, :] - pts[1][None, :, :]) ** 2).sum(-1)
    return math.sqrt(float(d2.min()))


def _put_state(client, robot, q, stamp_s=None):
    client.session.put(keys.joint_state(SCENE_NAME, robot), JointState(np.asarray(q, float), stamp_s).encode())


def _wait_for_state(client, robot_q, other, timeout_s=5.0):
    """Until a request for robot_q's robot answers its cross pairs with a state of ``other``."""
    deadline = time.monotonic() + timeout_s
    while True:
        rep = client.distance(robot=robot_q[0], q=robot_q[1])
        cross = [p for p in rep.pairs if p.obstacle_state_age_s is not None and not isinstance(
            p.obstacle_state_age_s, type(None)) and (other + "_") in (p.a + p.b)]
        if cross and all(math.isfinite(p.obstacle_state_age_s) for p in cross):
            return rep
        assert time.monotonic() < deadline, "the joint state did not arrive"
        time.sleep(0.05)


def test_cross_pairs_equal_brute_force_at_both_states(server, scene):
    d, client = server
    objs = client.objects()
    cross = [g for r in objs.robots if r.name == "left" for g in r.generated_pairs if g.kind == "cross"]
    assert any(g.monitored for g in cross) and any(not g.monitored for g in cross)
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(4):
        qs = {r: _random_q(scene.robots[r].tree, rng) for r in ("left", "right")}
        client.distance(robot="right", q=qs["right"])  # the right arm's own request: its state
        rep = client.distance(robot="left", q=qs["left"])
        for p in rep.pairs:
            if not ("right_" in p.a + p.b and "left_" in p.a + p.b):
                continue
            assert math.isfinite(p.obstacle_state_age_s) and p.obstacle_state_age_s >= 0.0
            other = p.b if p.b.startswith("right_") else p.a
            fixed = scene.robots["right"].tree.is_fixed_to_base(scene.clouds[other].link)
            assert (p.obstacle_speed_m_s == 0.0) if fixed else (p.obstacle_speed_m_s > 0.0)
            true = _brute(scene, p.a, p.b, qs)
            rng_m = dict(((x.a, x.b), x.range_m) for x in objs.pair_ranges).get((p.a, p.b), objs.range_m)
            if true < 0.02:  # the clouds interpenetrate: the engine reports a penetration depth (<= 0) or less
                assert p.distance_m <= true + 1e-9
            elif true <= rng_m:
                assert p.distance_m == pytest.approx(true, abs=1e-9)
                checked += 1
            else:
                assert p.clear or p.distance_m == pytest.approx(true, abs=1e-9)
    assert checked > 0


def test_no_state_is_never_clear_then_joint_state_poses_the_other_arm(server, scene):
    d, client = server
    q0 = np.zeros(7)
    rep = client.distance(robot="left", q=q0)
    cross = [p for p in rep.pairs if "right_" in p.a + p.b]
    assert cross and all(p.obstacle_state_age_s == math.inf and p.distance_m == 0.0 and p.within_margin
                         and not p.clear and np.isnan(p.point_a_world).all() for p in cross)
    # the right arm leans over the table towards the left one: its state arrives as a joint_state put
    q_lean = np.radians([0.0, 80.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    _put_state(client, "right", q_lean, stamp_s=12.5)
    rep = _wait_for_state(client, ("left", np.radians([0.0, 80.0, 0.0, 0.0, 0.0, 0.0, 0.0])), "right")
    qs = {"left": np.radians([0.0, 80.0, 0.0, 0.0, 0.0, 0.0, 0.0]), "right": q_lean}
    tool = rep.pair("left_iiwa_tool", "right_iiwa_tool")
    true = _brute(scene, "left_iiwa_tool", "right_iiwa_tool", qs)
    assert tool.clear if true > 0.3 else tool.distance_m == pytest.approx(true, abs=1e-9)
    # a new state moves the server-side pose: the right arm upright again
    def cross_distances():
        r = client.distance(robot="left", q=qs["left"])
        return r, tuple(p.distance_m for p in r.pairs if "right_" in p.a + p.b)

    before = cross_distances()[1]
    _put_state(client, "right", q0)
    deadline = time.monotonic() + 5.0
    while (got := cross_distances())[1] == before:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    for p in got[0].pairs:
        if "right_" in p.a + p.b:
            true = _brute(scene, p.a, p.b, {"left": qs["left"], "right": q0})
            assert p.clear if true > 0.3 else p.distance_m == pytest.approx(true, abs=1e-9)


def test_an_old_state_raises_the_age(server):
    d, client = server
    client.distance(robot="right", q=np.zeros(7))
    a1 = max(p.obstacle_state_age_s for p in client.distance(robot="left", q=np.zeros(7)).pairs
             if "right_" in p.a + p.b)
    time.sleep(0.5)
    a2 = max(p.obstacle_state_age_s for p in client.distance(robot="left", q=np.zeros(7)).pairs
             if "right_" in p.a + p.b)
    assert a2 >= a1 + 0.5


def test_bad_joint_states_are_refused_and_the_server_survives(server):
    from clearance.client.errors import ServerError

    d, client = server
    with pytest.raises(ServerError, match="robot"):
        client.distance(robot="nobody", q=np.zeros(7))
    with pytest.raises(ServerError, match="7"):
        client.distance(robot="left", q=np.zeros(6))
    client.session.put(keys.joint_state(SCENE_NAME, "nobody"), JointState(np.zeros(7)).encode())
    client.session.put(keys.joint_state(SCENE_NAME, "right"), JointState(np.zeros(5)).encode())
    client.session.put(keys.joint_state(SCENE_NAME, "right"), b"\x93\x01\x02")  # not a map
    import msgspec

    client.session.put(keys.joint_state(SCENE_NAME, "right"), msgspec.msgpack.encode({"q": [float("nan")] * 7}))
    client.session.put(keys.joint_state(SCENE_NAME, "right"), msgspec.msgpack.encode({"q": [0.0] * 7, "version": 2}))
    deadline = time.monotonic() + 5.0
    while d.log().count("-> error") < 7:  # the two refused requests, the five refused puts
        assert time.monotonic() < deadline, d.log()
        time.sleep(0.05)
    log = d.log()
    assert "nobody" in log and "version 2" in log and "finite" in log
    rep = client.distance(robot="left", q=np.zeros(7))  # still serving; the right arm still has no state
    assert d.alive and all(p.obstacle_state_age_s == math.inf for p in rep.pairs if "right_" in p.a + p.b)
