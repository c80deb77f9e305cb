"""Every message survives encode -> decode in msgpack and JSON; decoders refuse bad fields by name."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from helpers import random_pose
from hypothesis import given, settings
from hypothesis import strategies as st

from clearance.proto import codec, keys
from clearance.proto.errors import DecodeError, InvalidInput
from clearance.proto.messages import (
    CloudInfo,
    CloudReply,
    CloudRequest,
    DistanceReply,
    DistanceRequest,
    Empty,
    ErrorReply,
    GeneratedPair,
    JointInfo,
    MotionCheckReply,
    MotionCheckRequest,
    ObjectsReply,
    Pair,
    PairResult,
    RobotInfo,
    StatsReply,
    pose_from_wire,
    quat_xyzw_to_matrix,
)

FMTS = [codec.MSGPACK, codec.JSON]


def _rt(msg, fmt):
    return type(msg).decode(msg.encode(fmt), fmt)


def _pair_result(clear=False):
    if clear:
        nan3 = np.full(3, np.nan)
        return PairResult("boom", "env", math.inf, 1.25, nan3, nan3, np.zeros(3), 0.1, False)
    return PairResult("boom", "env", 0.05, 0.05, np.array([1.0, 2, 3]), np.array([1.0, 2, 3.05]),
                      np.array([0.0, 0, -1]), 0.1, True)


@pytest.mark.parametrize("fmt", FMTS)
def test_distance_request_roundtrip(fmt):
    rng = np.random.default_rng(0)
    T = random_pose(rng)
    m = DistanceRequest({"boom": T, "jib": np.eye(4)}, None, None, (("boom", "env"),), 0.2, True, "brute")
    got = _rt(m, fmt)
    assert set(got.poses) == {"boom", "jib"}
    np.testing.assert_array_equal(got.poses["boom"].T, T)
    np.testing.assert_array_equal(got.pose_matrices()["jib"], np.eye(4))
    assert (got.pairs, got.margin_m, got.exact, got.method) == ((("boom", "env"),), 0.2, True, "brute")
    m2 = DistanceRequest({}, "crane", (0.1, -0.2, 0.3))
    got2 = _rt(m2, fmt)
    assert (got2.robot, got2.pairs, got2.margin_m, got2.exact, got2.method) == ("crane", None, None, False, None)
    assert got2.q.tolist() == [0.1, -0.2, 0.3] and got2.q.dtype == np.float64
    # q as a map joint name -> value, kept as one (the server orders it by the robot's joints)
    got3 = _rt(DistanceRequest({}, "iiwa", {"joint_2": 0.5, "joint_1": -1}), fmt)
    assert got3.q == {"joint_2": 0.5, "joint_1": -1.0} and all(type(v) is float for v in got3.q.values())


def test_q_as_an_array_map_is_a_vector_not_a_name_map():
    data = msgpack.packb({"robot": "r", "q": codec.array_to_wire(np.arange(3.0), codec.MSGPACK)})
    got = DistanceRequest.decode(data, codec.MSGPACK).q
    assert isinstance(got, np.ndarray) and got.tolist() == [0.0, 1.0, 2.0]


@pytest.mark.parametrize("fmt", FMTS)
@pytest.mark.parametrize("clear", [False, True])
def test_distance_reply_roundtrip(fmt, clear):
    p = _pair_result(clear)
    m = DistanceReply((p, _pair_result()), 7, 1e-4, 2e-4, "fast")
    got = _rt(m, fmt)
    assert (got.scene_version, got.compute_s, got.method, got.server_s) == (7, 1e-4, "fast", 2e-4)
    g = got.pairs[0]
    assert (g.a, g.b, g.margin_m, g.within_margin) == ("boom", "env", 0.1, p.within_margin)
    assert g.distance_m == p.distance_m  # inf survives JSON as null
    np.testing.assert_array_equal(g.point_a_world, p.point_a_world)  # NaN == NaN here
    np.testing.assert_array_equal(g.direction_world, p.direction_world)
    assert got.min_distance_m == 0.05
    assert got.pair("boom", "env") is g


def test_reply_from_table_is_the_reply_of_its_pairs():
    """The server's compact constructor (from the engine's table) writes the same bytes as the reply of its pairs."""
    p, c = _pair_result(), _pair_result(True)
    table = np.array([[x.distance_m, x.lower_bound_m, *x.point_a_world, *x.point_b_world, *x.direction_world] for x in (p, c)])
    specs = [Pair(p.a, p.b, p.margin_m), Pair(c.a, c.b, c.margin_m)]
    got = DistanceReply.from_table(specs, table, 3, 1e-4, "fast", 2e-4)
    ref = DistanceReply((p, c), 3, 1e-4, 2e-4, "fast")
    for fmt in FMTS:
        assert got.encode(fmt) == ref.encode(fmt)


@pytest.mark.parametrize("fmt", FMTS)
def test_cloud_messages_roundtrip(fmt):
    pts = np.random.default_rng(1).normal(size=(20, 3))
    m = CloudRequest("put", pts, "boom", (Pair("boom", "env", 0.2),))
    got = _rt(m, fmt)
    np.testing.assert_array_equal(got.points, pts)
    assert (got.op, got.frame, got.pairs) == ("put", "boom", (Pair("boom", "env", 0.2),))
    for op in ("delete", "get"):
        assert _rt(CloudRequest(op), fmt).op == op
    info = CloudInfo("boom", "boom", 20, 2, "ab" * 32)
    r = CloudReply("get", "boom", 5, info, pts)
    got = _rt(r, fmt)
    assert (got.op, got.name, got.scene_version, got.cloud) == ("get", "boom", 5, info)
    np.testing.assert_array_equal(got.points, pts)
    got = _rt(CloudReply("delete", "boom", 6), fmt)
    assert got.cloud is None and got.points is None


@pytest.mark.parametrize("fmt", FMTS)
def test_listing_messages_roundtrip(fmt):
    o = ObjectsReply("paper", 4, 1.0, "fast", (CloudInfo("env", "world", 5500, 1, "00" * 32),),
                     (Pair("boom", "env", 0.1),), (RobotInfo("crane", 5, ("boom", "jib")),), 1)
    assert _rt(o, fmt) == o
    # joints (limits null where there are none) and generated pairs with their reasons
    arm = RobotInfo("arm", 2, ("l1",), "urdf", (JointInfo("j1", "revolute", -1.0, 1.0, 2.0, None, 10.0),
                                               JointInfo("j2", "continuous")),
                    ("base", "l1"), (GeneratedPair("base", "l1", "self", False, "adjacent"),
                                     GeneratedPair("l1", "env", "environment", True)), "/x/arm.urdf")
    assert _rt(arm, fmt) == arm
    older = msgpack.packb({"name": "crane", "n_joints": 4, "clouds": ["boom"]})  # an older server: no joints, no pairs
    assert RobotInfo.decode(older) == RobotInfo("crane", 4, ("boom",))
    s = StatsReply(12.5, 4, {"distance": 10}, {"not_found": 1}, 10, 1e-4, 2e-4, 3e-4)
    assert _rt(s, fmt) == s
    s0 = _rt(StatsReply(0.1, 0, {}, {}, 0, math.nan, math.nan, math.nan), fmt)
    assert s0.window_n == 0 and math.isnan(s0.distance_p50_s)
    assert _rt(Empty(), fmt) == Empty()
    assert _rt(ErrorReply("not_found", "no cloud"), fmt) == ErrorReply("not_found", "no cloud")
    assert _rt(Pair("a", "b", 0.3), fmt) == Pair("a", "b", 0.3)


@pytest.mark.parametrize("fmt", FMTS)
def test_motion_check_messages_roundtrip(fmt):
    q0 = np.array([0.1, -0.2, 0.3, 0.4])
    req = _rt(MotionCheckRequest("crane", q0, {"slew": 1.0, "lift": 0.5}, (("grabber", "environment"),), 0.05, 0.01, 500),
              fmt)
    np.testing.assert_array_equal(req.q0, q0)
    assert req.q1 == {"slew": 1.0, "lift": 0.5} and req.pairs == (("grabber", "environment"),)
    assert (req.margin_m, req.resolution, req.max_evaluations) == (0.05, 0.01, 500)
    rep = _rt(MotionCheckReply("unsafe", 7, 42, (("grabber", "environment"),), 0.25, ("grabber", "environment"),
                               0.04, None, 0.001), fmt)
    assert (rep.status, rep.t_unsafe, rep.pair, rep.distance_m, rep.t_undecided) == \
        ("unsafe", 0.25, ("grabber", "environment"), 0.04, None)
    assert not rep.safe and rep.pairs == (("grabber", "environment"),)
    for bad, words in (({"robot": "crane", "q0": [0.0], "q1": [0.0], "resolution": 2.0}, "resolution"),
                       ({"robot": "crane", "q0": [0.0], "q1": [math.inf]}, "q1"),
                       ({"robot": "crane", "q0": {"slew": "x"}, "q1": [0.0]}, "q0"),
                       ({"robot": "crane", "q0": [0.0], "q1": [0.0], "max_evaluations": 10**6}, "max_evaluations")):
        with pytest.raises(InvalidInput, match=words):
            MotionCheckRequest.decode(codec.dumps(bad, fmt), fmt)


def test_array_wire_form_is_explicit():
    a = np.arange(6, dtype=np.float64).reshape(2, 3)
    w = codec.array_to_wire(a, codec.MSGPACK)
    assert w == {"dtype": "<f8", "shape": [2, 3], "data": a.tobytes()}
    assert codec.array_to_wire(a, codec.JSON) == a.tolist()
    f4 = {"dtype": "<f4", "shape": [1, 3], "data": np.ones(3, "<f4").tobytes()}
    assert codec.array_from_wire(f4, "x").dtype == np.float32


@given(st.lists(st.tuples(*[st.floats(-1e6, 1e6)] * 3), min_size=1, max_size=50))
@settings(max_examples=50, deadline=None)
def test_points_roundtrip_property(rows):
    pts = np.array(rows, dtype=np.float64)
    for fmt in FMTS:
        got = _rt(CloudRequest("put", pts), fmt)
        np.testing.assert_array_equal(got.points, pts)


def test_pose_forms():
    rng = np.random.default_rng(2)
    T = random_pose(rng)
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy is xyzw
    got = pose_from_wire({"quat_xyzw": q.tolist(), "t": T[:3, 3].tolist()}, "p")
    np.testing.assert_allclose(got, T, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix(np.array([0, 0, 0, 1.0])), np.eye(3))
    np.testing.assert_array_equal(pose_from_wire({"T": T.reshape(-1).tolist()}, "p"), T)
    with pytest.raises(InvalidInput, match="unit quaternion"):
        pose_from_wire({"quat_xyzw": [0, 0, 0, 2.0], "t": [0, 0, 0]}, "p")
    with pytest.raises(InvalidInput, match="'T'"):
        pose_from_wire({"R": 1}, "p")


@pytest.mark.parametrize(
    "payload, fmt, err, fragment",
    [
        (b"\xc1\xff\x00garbage", codec.MSGPACK, DecodeError, "undecodable"),
        (b"{not json", codec.JSON, DecodeError, "undecodable"),
        (b'{"poses": NaN}', codec.JSON, DecodeError, "NaN"),
        (msgpack.packb([1, 2]), codec.MSGPACK, DecodeError, "map"),
        (msgpack.packb({}), codec.MSGPACK, InvalidInput, "expected 'poses'"),
        (msgpack.packb({"poses": []}), codec.MSGPACK, InvalidInput, "expected a map"),
        (msgpack.packb({"poses": {"a": {"T": "x"}}}), codec.MSGPACK, InvalidInput, "poses[...].T"),
        (msgpack.packb({"poses": {"a": {"T": [1, 2]}}}), codec.MSGPACK, InvalidInput, "16 floats"),
        (msgpack.packb({"poses": {}, "exact": 1}), codec.MSGPACK, InvalidInput, "exact"),
        (msgpack.packb({"poses": {}, "margin_m": -1.0}), codec.MSGPACK, InvalidInput, "margin_m"),
        (msgpack.packb({"poses": {}, "pairs": [["a"]]}), codec.MSGPACK, InvalidInput, "pairs[0]"),
        (msgpack.packb({"poses": {"a/b": {"T": np.eye(4).ravel().tolist()}}}), codec.MSGPACK, InvalidInput, "object name"),
        (msgpack.packb({"poses": {}, "robot": "crane"}), codec.MSGPACK, InvalidInput, "'q'"),
        (msgpack.packb({"robot": "r", "q": 3}), codec.MSGPACK, InvalidInput, "q: expected a list of joint positions"),
        (msgpack.packb({"robot": "r", "q": ["a"]}), codec.MSGPACK, InvalidInput, "q[0]: expected a number (int or float), got str 'a'"),
        (msgpack.packb({"robot": "r", "q": {"j1": "x"}}), codec.MSGPACK, InvalidInput, "q: joint 'j1': expected a number (int or float), got str"),
        (msgpack.packb({"robot": "r", "q": {"j1": True}}), codec.MSGPACK, InvalidInput, "q: joint 'j1'"),
        (b'{"robot": "r", "q": {"j1": null}}', codec.JSON, InvalidInput, "q: joint 'j1'"),
        (msgpack.packb({"robot": "r", "q": {"": 1.0}}), codec.MSGPACK, InvalidInput, "q: expected joint names"),
        (msgpack.packb({"robot": "r", "q": [[1.0]]}), codec.MSGPACK, InvalidInput, "q[0]: expected a number (int or float), got list"),
        (msgpack.packb({"poses": {"a": {"T": {"dtype": "<f8", "shape": [4, 4], "data": b"123"}}}}), codec.MSGPACK,
         InvalidInput, "needs 128 bytes"),
        # a map key that is no string: the map is named (the payload itself at the top), not "`key` in `$`"
        (msgpack.packb({1: 2, "poses": {}}), codec.MSGPACK, InvalidInput,
         "payload: expected field names as the map's keys (a string), got an integer"),
        (msgpack.packb({"poses": {7: {"T": np.eye(4).ravel().tolist()}}}), codec.MSGPACK, InvalidInput,
         "poses: expected names as the map's keys (a string), got an integer"),
    ],
)
def test_distance_request_refusals(payload, fmt, err, fragment):
    with pytest.raises(err) as info:
        DistanceRequest.decode(payload, fmt)
    assert fragment in str(info.value)


@pytest.mark.parametrize(
    "body, fragment",
    [
        ({}, "missing field 'op'"),
        ({"op": "rename"}, "op: expected one of"),
        ({"op": "put"}, "missing field 'points'"),
        ({"op": "put", "points": [[0, 0, float("nan")]]}, "finite"),
        ({"op": "put", "points": [[0, 0]]}, "shape (n, 3)"),
        ({"op": "put", "points": [[0, 0, 0]], "frame": "a b"}, "frame"),
        ({"op": "put", "points": [[0, 0, 0]], "pairs": [{"a": "x"}]}, "missing field 'b'"),
    ],
)
def test_cloud_request_refusals(body, fragment):
    with pytest.raises(InvalidInput) as info:
        CloudRequest.decode(msgpack.packb(body), codec.MSGPACK)
    assert fragment in str(info.value)


def test_unknown_fields_are_ignored():
    d = msgpack.unpackb(DistanceRequest({"a": np.eye(4)}).encode())
    d["future_field"] = {"x": 1}
    assert set(DistanceRequest.decode(msgpack.packb(d)).poses) == {"a"}


def test_keys():
    assert keys.distance("paper") == "clearance/paper/v1/distance"
    assert keys.cloud("paper", "env") == "clearance/paper/v1/cloud/env"
    assert keys.cloud("paper") == "clearance/paper/v1/cloud/**"
    assert keys.cloud_name_from_key("clearance/paper/v1/cloud/env") == "env"
    assert keys.alive("paper") == "clearance/paper/v1/alive"
    with pytest.raises(InvalidInput):
        keys.prefix("a/b")
    with pytest.raises(InvalidInput):
        keys.cloud_name_from_key("clearance/paper/v1/cloud/*")


def test_encoding_detection():
    assert codec.format_of("application/json") == codec.JSON
    assert codec.format_of("application/msgpack") == codec.MSGPACK
    assert codec.format_of(None) == codec.MSGPACK
    assert codec.format_of("zenoh/bytes") == codec.MSGPACK
