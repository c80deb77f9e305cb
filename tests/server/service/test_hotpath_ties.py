"""The echo (request_id, state_stamp_s, inputs_sha256) and the per-pair obstacle speeds on the compiled hot
path, byte for byte as the Python path writes them (the oracle), and the digest as proto.digest defines it."""
from __future__ import annotations

import hashlib
import math
import struct
import time

import msgpack
import numpy as np
import pytest
from helpers import random_pose

from clearance.proto import codec
from clearance.proto.digest import inputs_bytes
from clearance.proto.messages import DistanceRequest
from clearance.server.engine import DistanceEngine, PairSpec
from clearance.server.service.handlers import Service

M = codec.MSGPACK


def _engine(n_links: int = 3, seed: int = 0) -> DistanceEngine:
    """n_links moving clouds each paired with two world clouds (one that moves, one static), a spare moving
    cloud no pair uses."""
    rng = np.random.default_rng(seed)
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("environment", np.c_[rng.uniform(-2, 2, (400, 2)), rng.uniform(-0.1, 0.1, 400)])
    e.put_cloud("person", rng.normal(size=(80, 3)) * 0.2 + [0.0, 0.0, 0.5])
    names = [f"link{i}" for i in range(n_links)]
    for n in names:
        e.put_cloud(n, rng.normal(size=(60, 3)) * 0.15, frame=n)
    e.put_cloud("spare", rng.normal(size=(10, 3)), frame="spare")
    pairs = [PairSpec(n, w, 0.05) for n in names for w in ("environment", "person")]
    e.set_pairs(pairs + [PairSpec(names[0], names[1], 0.02)])
    return e


def _service(e: DistanceEngine) -> Service:
    svc = Service(e, scene_name="t")
    svc.speeds.declare("person", 1.6)
    svc.speeds.declare("environment", 0.25)
    return svc


def _poses(rng, scale=0.6, spare=True):
    out = {f"link{i}": random_pose(rng, scale) for i in range(3)}
    if spare:
        out["spare"] = random_pose(rng, scale)
    return out


def _same(svc: Service, data: bytes) -> dict:
    got = svc.distance_hot(data, M, time.perf_counter())
    assert got is not None, "the hot path refused a request of the common shape"
    py = svc.handle("distance", "k", data, M)
    assert py.ok, py
    a, b = msgpack.unpackb(got), msgpack.unpackb(py.payload)
    for d in (a, b):
        d.pop("compute_s"), d.pop("server_s")
    assert msgpack.packb(a) == msgpack.packb(b)
    return a


def test_ids_stamps_and_speeds_are_byte_equal_to_the_python_path():
    e = _engine()
    svc = _service(e)
    rng = np.random.default_rng(1)
    ids = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63, 2**64 - 1]
    for k, rid in enumerate(ids + [int(x) for x in rng.integers(0, 2**63, 20)]):
        stamp = [None, 0.0, -1.5, 1e9 + 0.123, float(k)][k % 5]
        d = _same(svc, DistanceRequest(_poses(rng, spare=bool(k % 2)), request_id=rid, state_stamp_s=stamp).encode())
        assert d["request_id"] == rid and len(d["inputs_sha256"]) == 64
        assert ("state_stamp_s" in d) == (stamp is not None)
    # a stamp without an id: echoed, no digest; neither: the reply of before
    d = _same(svc, DistanceRequest(_poses(rng), state_stamp_s=3.25).encode())
    assert d["state_stamp_s"] == 3.25 and "request_id" not in d and "inputs_sha256" not in d
    d = _same(svc, DistanceRequest(_poses(rng)).encode())
    assert not {"request_id", "state_stamp_s", "inputs_sha256"} & set(d)


def test_each_pair_carries_the_speed_bounds_of_its_unposed_clouds():
    e = _engine()
    svc = _service(e)
    d = _same(svc, DistanceRequest(_poses(np.random.default_rng(2), 0.3)).encode())
    got = {(p["a"], p["b"]): p["obstacle_speed_m_s"] for p in d["pairs"]}
    want = {**{(f"link{i}", "environment"): 0.25 for i in range(3)}, **{(f"link{i}", "person"): 1.6 for i in range(3)},
            ("link0", "link1"): 0.0}  # both sides posed by the request: the requester's own motion
    assert got == want
    # the Python path with the world cloud posed by the request: that side counts 0 too
    req = DistanceRequest({**_poses(np.random.default_rng(2), 0.3), "person": np.eye(4)})
    rep = msgpack.unpackb(svc.handle("distance", "k", req.encode(), M).payload)
    got = {(p["a"], p["b"]): p["obstacle_speed_m_s"] for p in rep["pairs"]}
    assert got[("link0", "person")] == 0.0 and got[("link0", "environment")] == 0.25
    # a new speed table is a new plan: the next reply says the new bound
    svc.speeds.declare("person", 0.5)
    d = _same(svc, DistanceRequest(_poses(np.random.default_rng(2), 0.3)).encode())
    assert {p["obstacle_speed_m_s"] for p in d["pairs"] if p["b"] == "person"} == {0.5}


def test_keys_in_any_order_and_numbers_in_every_msgpack_form_are_answered_alike():
    e = _engine()
    svc = _service(e)
    rng = np.random.default_rng(3)
    base = msgpack.unpackb(DistanceRequest(_poses(rng)).encode())
    for stamp in (5, 0, 100, 2.5, np.float32(0.25).item()):
        for rid in (7, 300, 2**40):
            items = list({**base, "request_id": rid, "state_stamp_s": stamp}.items())
            rng.shuffle(items)
            data = msgpack.packb(dict(items), use_single_float=isinstance(stamp, float) and stamp == 0.25)
            d = _same(svc, data)
            assert d["request_id"] == rid and d["state_stamp_s"] == float(stamp)


@pytest.mark.parametrize("field, value, why", [
    ("request_id", -1, "request_id"), ("request_id", True, "request_id"),
    ("request_id", 1.0, "request_id"), ("request_id", "7", "request_id"),
    ("state_stamp_s", math.nan, "state_stamp_s"), ("state_stamp_s", math.inf, "state_stamp_s"),
    ("state_stamp_s", "now", "state_stamp_s"),
])
def test_bad_ids_and_stamps_fall_back_and_are_refused_naming_the_field(field, value, why):
    e = _engine()
    svc = _service(e)
    base = msgpack.unpackb(DistanceRequest(_poses(np.random.default_rng(4))).encode())
    data = msgpack.packb({**base, field: value})
    assert svc.distance_hot(data, M, time.perf_counter()) is None
    rep = svc.handle("distance", "k", data, M)
    assert not rep.ok and why in codec.loads(rep.payload, M)["message"], rep


def test_json_requests_are_echoed_and_ids_beyond_64_bits_refused():
    e = _engine()
    svc = _service(e)
    req = DistanceRequest(_poses(np.random.default_rng(5)), request_id=2**64 - 1, state_stamp_s=1.25)
    rep = svc.handle("distance", "k", req.encode(codec.JSON), codec.JSON)
    d = codec.loads(rep.payload, codec.JSON)
    assert d["request_id"] == 2**64 - 1 and d["state_stamp_s"] == 1.25 and len(d["inputs_sha256"]) == 64
    assert {p["b"]: p["obstacle_speed_m_s"] for p in d["pairs"] if p["a"] == "link0"} == \
        {"environment": 0.25, "person": 1.6, "link1": 0.0}
    big = req.encode(codec.JSON).replace(b"18446744073709551615", b"18446744073709551616")
    rep = svc.handle("distance", "k", big, codec.JSON)
    assert not rep.ok and "request_id" in codec.loads(rep.payload, codec.JSON)["message"]


def test_joint_requests_echo_and_digest_q_on_the_hot_path():
    from clearance.server.bench.trajectories import scene_path_joints
    from clearance.server.scene import load_scene

    scene = load_scene(None)
    e = DistanceEngine.of_scene(scene)
    svc = Service(e, scene_name="paper", scene=scene)
    svc.speeds.declare("environment", 1.6)
    robot, Q = scene_path_joints(scene, 60, 3)
    for i, q in enumerate(Q):
        d = _same(svc, DistanceRequest({}, robot, tuple(q), request_id=i, state_stamp_s=0.01 * i).encode())
        want = hashlib.sha256(b"robot\0crane\0q\0" + struct.pack("<I", len(q)) + np.asarray(q, "<f8").tobytes())
        assert d["inputs_sha256"] == want.hexdigest()
        speeds = {(p["a"], p["b"]): p["obstacle_speed_m_s"] for p in d["pairs"]}
        assert all(v == (1.6 if "environment" in k else 0.0) for k, v in speeds.items())


def test_mutated_requests_with_an_id_are_refused_or_answered_like_python():
    e = _engine(2)
    svc = _service(e)
    rng = np.random.default_rng(6)
    good = DistanceRequest({"link0": np.eye(4), "link1": random_pose(rng, 0.3)},
                           request_id=123456, state_stamp_s=42.5).encode()
    answered = 0
    for n in range(len(good)):
        assert svc.distance_hot(good[:n], M, time.perf_counter()) is None
    for _ in range(2000):
        b = bytearray(good)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 3))):
            b[i] = int(rng.integers(0, 256))
        data = bytes(b)
        got = svc.distance_hot(data, M, time.perf_counter())
        if got is None:
            continue
        answered += 1
        rep = svc.handle("distance", "k", data, M)
        assert rep.ok, f"hot path answered a request the Python path refuses: {rep}"
        a, c = msgpack.unpackb(got), msgpack.unpackb(rep.payload)
        for x in (a, c):
            x.pop("compute_s"), x.pop("server_s")
        assert msgpack.packb(a) == msgpack.packb(c)
    assert answered > 100


def test_the_digest_is_the_documented_bytes():
    """proto.digest's bytes, built here by hand from its docstring."""
    T1, T2 = random_pose(np.random.default_rng(7)), random_pose(np.random.default_rng(8))
    got = inputs_bytes("arm", [0.5, -1.0], {"b_link": T2, "a_link": T1})
    want = (b"robot\0arm\0" + b"q\0" + struct.pack("<I", 2) + struct.pack("<2d", 0.5, -1.0)
            + b"pose\0a_link\0" + T1.astype("<f8").tobytes() + b"pose\0b_link\0" + T2.astype("<f8").tobytes())
    assert got == want
    got = inputs_bytes(None, {"j2": 1.0, "j1": 2.0}, {})
    assert got == b"qmap\0" + struct.pack("<I", 2) + b"j1\0" + struct.pack("<d", 2.0) + b"j2\0" + struct.pack("<d", 1.0)
    assert inputs_bytes(None, None, {}) == b""
    # a quaternion pose is hashed as the matrix the server holds
    q = DistanceRequest.decode(msgpack.packb({"poses": {"a": {"quat_xyzw": [0.0, 0.0, math.sin(0.3), math.cos(0.3)],
                                                              "t": [1.0, 2.0, 3.0]}}, "request_id": 1}))
    from clearance.proto.digest import request_sha256
    assert request_sha256(q) == hashlib.sha256(inputs_bytes(None, None, {"a": q.poses["a"].T})).hexdigest()
