"""Batch queries over real Zenoh: k configurations in one request equal k single queries (and brute force)."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from integration.zutil import arm_points, env_points, pose_z, upload_basic
from scipy.spatial.distance import cdist

from clearance.client.errors import ServerError
from clearance.proto import codec, keys
from clearance.server.bench.trajectories import random_configurations
from clearance.server.model.kinematics import DEFAULT_CRANE

pytestmark = pytest.mark.timeout(120)


def test_a_batch_of_joint_vectors_equals_single_queries(daemon_factory, client_factory):
    d = daemon_factory()  # the paper scene: the crane and its 6 pairs
    c = client_factory(d)
    Q = random_configurations(DEFAULT_CRANE, 40, seed=3)
    b = c.distance_batch(robot="crane", q=Q, points=True)
    assert b.distance_m.shape == (40, 6) and b.point_a_world.shape == (40, 6, 3)
    names = list(b.pairs)
    assert names == [(p.a, p.b) for p in c.objects().pairs]
    for i, q in enumerate(Q):
        r = c.distance(robot="crane", q=q)
        for j, (a, bb) in enumerate(names):
            p = r.pair(a, bb)
            assert b.distance_m[i, j] == p.distance_m
            if not p.clear:
                np.testing.assert_array_equal(b.point_a_world[i, j], p.point_a_world)
                np.testing.assert_array_equal(b.direction_world[i, j], p.direction_world)
        assert b.min_distance_m[i] == r.min_distance_m
    np.testing.assert_array_equal(b.within_margin, b.distance_m <= np.asarray(b.margin_m))


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_a_batch_of_poses_is_brute_force_exact(daemon_factory, client_factory, fmt):
    d = daemon_factory("--empty")
    c = client_factory(d, fmt=fmt)
    upload_basic(c)  # arm vs env, margin 0.2
    zs = np.array([0.05, 0.12, 0.3, 0.9, 2.5])  # the last: beyond the 1 m range, clear (inf; null in JSON)
    T = np.stack([pose_z(z) for z in zs])
    b = c.distance_batch(poses_batch={"arm": T})
    want = [cdist(arm_points() + [0, 0, z], env_points()).min() for z in zs]
    np.testing.assert_allclose(b.distance_m[:4, 0], want[:4], atol=1e-12)
    assert b.distance_m[4, 0] == np.inf and b.lower_bound_m[4, 0] >= 1.0
    # the pair named the other way round, and only up to the margin (a planner's question)
    r = c.distance_batch(poses_batch={"arm": T}, pairs=[("env", "arm")], range_m=0.2)
    assert r.pairs == (("env", "arm"),)
    np.testing.assert_array_equal(r.distance_m[:, 0] <= 0.2, np.array(want) <= 0.2)


def test_bad_batches_name_the_field_and_the_shapes(daemon_factory, client_factory):
    d = daemon_factory("--empty", "--max-payload-mib", "1")
    c = client_factory(d)
    upload_basic(c)
    key = keys.distance_batch(d.scene)
    T3 = codec.array_to_wire(np.stack([pose_z(0.3)] * 3), codec.MSGPACK)
    cases = [
        ({"poses_batch": {"arm": T3}, "robot": "crane", "q": np.zeros((4, 4)).tolist()}, "invalid_argument", "one batch size k"),
        ({"poses_batch": {"arm": codec.array_to_wire(np.zeros((0, 4, 4)), codec.MSGPACK)}}, "invalid_argument", "k >= 1"),
        ({"poses_batch": {"arm": codec.array_to_wire(np.zeros((3, 3, 4)), codec.MSGPACK)}}, "invalid_argument", "(k, 4, 4), got (3, 3, 4)"),
        ({"q": [[0.0] * 4]}, "invalid_argument", "needs 'robot'"),
        ({}, "invalid_argument", "got neither"),
        ({"poses_batch": {"ghost": T3}}, "not_found", "ghost"),
        ({"poses_batch": {"arm": codec.array_to_wire(np.stack([pose_z(0.3), 2 * np.eye(4)]), codec.MSGPACK)}},
         "invalid_argument", "poses['arm'][1]"),
        ({"poses_batch": {"arm": codec.array_to_wire(np.broadcast_to(np.eye(4), (30000, 4, 4)).copy(), codec.MSGPACK)}},
         "payload_too_large", "at most"),
        # a small request whose (k, m) reply would not fit: 16 pairs x 1000 configurations with points
        ({"poses_batch": {"arm": codec.array_to_wire(np.broadcast_to(np.eye(4), (1000, 4, 4)).copy(), codec.MSGPACK)},
          "points": True}, "invalid_argument", "split the batch"),
    ]
    for i in range(15):  # 15 more pairs of the arm, against small world clouds
        c.put_cloud(f"w{i}", env_points(20, seed=10 + i) + [0, 0, 0.5 + i], pairs=[("arm", f"w{i}", 0.1)])
    for body, code, fragment in cases:
        (rep,) = list(c.session.get(key, payload=msgpack.packb(body, use_bin_type=True), timeout=10))
        err = codec.loads(rep.err.payload.to_bytes(), codec.MSGPACK)
        assert err["code"] == code and fragment in err["message"], (body.keys(), err)
    with pytest.raises(ServerError):
        c.distance_batch(robot="nobody", q=np.zeros((2, 4)))
    assert c.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m > 0  # still serving
