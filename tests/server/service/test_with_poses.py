"""DistanceRequest ``with_poses``: the reply carries the poses the query used (the view draws the robot by them).

The answer is the same as without it (the hot path's, for a joint request), the
poses are exactly the server's forward kinematics of the joints (and the poses
given), and a request without it gets the same bytes as before: no ``poses``
key on the wire.
"""
from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from clearance.proto import codec
from clearance.proto.messages import DistanceReply, DistanceRequest
from clearance.server.engine import DistanceEngine
from clearance.server.service.handlers import Service

M, J = codec.MSGPACK, codec.JSON


@pytest.fixture(scope="module")
def paper():
    from clearance.server.scene import load_scene

    scene = load_scene(None)
    return scene, Service(DistanceEngine.of_scene(scene), scene_name="paper", scene=scene)


def _without_timings(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in ("compute_s", "server_s", "poses")}


def test_joint_requests_with_poses_answer_the_same_and_carry_the_forward_kinematics(paper):
    from clearance.server.bench.trajectories import scene_path_joints

    scene, svc = paper
    robot, Q = scene_path_joints(scene, 50, 3)
    for q in Q:
        plain = svc.distance_hot(DistanceRequest({}, robot, q).encode(), M, time.perf_counter())
        assert plain is not None and b"poses" not in plain  # the compiled path, as before
        rep = svc.handle("distance", "k", DistanceRequest({}, robot, q, with_poses=True).encode(), M)
        assert rep.ok, rep.payload
        d = msgpack.unpackb(rep.payload)
        assert msgpack.packb(_without_timings(d)) == msgpack.packb(_without_timings(msgpack.unpackb(plain)))
        want = scene.poses_from_joints(robot, q)
        got = DistanceReply.decode(rep.payload).pose_matrices()
        assert set(got) == set(want)
        for name, T in want.items():
            np.testing.assert_array_equal(got[name], T)


def test_given_poses_come_back_and_json_carries_them_too(paper):
    scene, svc = paper
    q = np.array([0.4, 0.3, -0.5, 0.2])
    poses = scene.poses_from_joints("crane", q)
    for fmt in (M, J):
        data = DistanceRequest(poses, pairs=(("grabber", "environment"),), with_poses=True).encode(fmt)
        rep = svc.handle("distance", "k", data, fmt)
        assert rep.ok, rep.payload
        r = DistanceReply.decode(rep.payload, fmt)
        assert [(p.a, p.b) for p in r.pairs] == [("grabber", "environment")]
        for name, T in poses.items():
            np.testing.assert_allclose(r.pose_matrices()[name], T, rtol=0, atol=1e-15)


def test_without_it_no_poses_travel_and_the_reply_says_none(paper):
    scene, svc = paper
    data = DistanceRequest({}, "crane", np.zeros(4), pairs=(("grabber", "environment"),)).encode()  # Python path
    assert svc.distance_hot(data, M, time.perf_counter()) is None
    rep = svc.handle("distance", "k", data, M)
    assert "poses" not in msgpack.unpackb(rep.payload)
    assert DistanceReply.decode(rep.payload).pose_matrices() == {}
    assert "with_poses" not in msgpack.unpackb(DistanceRequest({}, "crane", np.zeros(4)).encode())  # default: omitted


def test_a_bad_with_poses_is_refused_by_name(paper):
    scene, svc = paper
    data = msgpack.packb({"robot": "crane", "q": [0.0] * 4, "with_poses": "yes"})
    rep = svc.handle("distance", "k", data, M)
    assert not rep.ok and rep.code == "invalid_argument" and b"with_poses" in rep.payload
