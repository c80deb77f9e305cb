"""The wire protocol's rules, over real Zenoh, as a client written from the README alone would meet them.

Raw ``zenoh`` + msgpack where the rule is about bytes on the wire (a peer in
another language), the Client where it is about typed answers; brute force
checks every distance.
"""
from __future__ import annotations

import importlib.resources
import time

import msgpack
import numpy as np
import pytest
import zenoh
from integration.zutil import arm_points, env_points, pose_z, upload_basic
from scipy.spatial.distance import cdist

from clearance.client.errors import ServerError
from clearance.proto import codec, keys

pytestmark = pytest.mark.timeout(120)


def _raw(session, key: str, payload: bytes, **kw) -> list:
    return list(session.get(key, payload=payload, timeout=5, **kw))


def _brute(T: np.ndarray) -> float:
    a = arm_points() @ T[:3, :3].T + T[:3, 3]
    return float(cdist(a, env_points()).min())


def test_a_pair_is_unordered_and_answered_in_the_order_asked(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)  # monitored: (arm, env)
    T = pose_z(0.12)
    fwd = c.distance({"arm": T}, pairs=[("arm", "env")]).pairs[0]
    rev = c.distance({"arm": T}, pairs=[("env", "arm")]).pairs[0]
    assert (fwd.a, fwd.b, rev.a, rev.b) == ("arm", "env", "env", "arm")
    assert rev.distance_m == fwd.distance_m == pytest.approx(_brute(T), abs=1e-12)
    np.testing.assert_array_equal(rev.point_a_world, fwd.point_b_world)  # env's point first now
    np.testing.assert_array_equal(rev.point_b_world, fwd.point_a_world)
    np.testing.assert_allclose(rev.direction_world, -fwd.direction_world)  # from b (arm) to a (env)
    assert rev.direction_world @ (rev.point_a_world - rev.point_b_world) > 0
    # the typed reply finds a pair in either order too
    r = c.distance({"arm": T})
    np.testing.assert_array_equal(r.pair("env", "arm").point_a_world, r.pair("arm", "env").point_b_world)
    # a put naming the pair the other way round replaces the monitored one, adds no mirror
    c.put_cloud("env", env_points(), pairs=[("env", "arm", 0.3)])
    pairs = [(p.a, p.b, p.margin_m) for p in c.objects().pairs]
    assert pairs == [("arm", "env", 0.3)]
    with pytest.raises(ServerError) as info:
        c.distance({"arm": T}, pairs=[("env", "ghost")])
    assert info.value.code == "not_found" and "either order" in info.value.message


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_an_empty_payload_is_the_empty_map_on_every_key(daemon_factory, client_factory, fmt):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    prefix = keys.prefix(d.scene)
    expect = {"distance": ("invalid_argument", "expected 'poses'"), "cloud/env": ("invalid_argument", "missing field 'op'"),
              "objects": None, "stats": None}
    for leaf, want in expect.items():
        for payload in (b"", codec.EMPTY[fmt]):  # no bytes, and the empty map itself: the same answer
            (rep,) = _raw(c.session, f"{prefix}/{leaf}", payload, encoding=fmt)
            if want is None:
                assert rep.ok is not None, leaf
                assert isinstance(codec.loads(rep.ok.payload.to_bytes(), fmt), dict)
            else:
                body = codec.loads(rep.err.payload.to_bytes(), fmt)
                assert (body["code"], want[1] in body["message"]) == (want[0], True), (leaf, body)


def test_a_bad_cloud_name_is_told_not_silent(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    prefix = keys.prefix(d.scene)
    for name in ("a/b", "x/y/z", "*", "-bad"):
        (rep,) = _raw(c.session, f"{prefix}/cloud/{name}", msgpack.packb({"op": "get"}))
        body = codec.loads(rep.err.payload.to_bytes(), codec.MSGPACK)
        assert body["code"] == "invalid_argument" and "cloud name" in body["message"], (name, body)
    assert c.get_cloud("env")[0].n_points == len(env_points())  # and the good names still work


def test_a_pose_for_a_cloud_the_server_does_not_hold_is_refused(daemon_factory, client_factory):
    """Decided: not_found, every time -- a controller whose model disagrees with the server's must stop."""
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    c.put_cloud("tool", arm_points(50, seed=3), frame="tool", pairs=[("tool", "env", 0.1)])
    c.distance({"arm": pose_z(0.3), "tool": pose_z(0.5)})
    c.delete_cloud("tool")
    with pytest.raises(ServerError) as info:
        c.distance({"arm": pose_z(0.3), "tool": pose_z(0.5)})
    assert info.value.code == "not_found" and "tool" in info.value.message
    assert c.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m == pytest.approx(_brute(pose_z(0.3)))


@pytest.mark.parametrize("config", ["peer.json5", "client.json5"])
def test_the_shipped_session_configs_reach_the_server(daemon_factory, client_factory, config):
    """README "Opening a session": the JSON5 files any zenoh binding can load, the endpoint edited."""
    d = daemon_factory("--empty")
    upload_basic(client_factory(d))
    ref = importlib.resources.files("clearance.server.ops").joinpath("configs", "session", config)
    with importlib.resources.as_file(ref) as path:
        cfg = zenoh.Config.from_file(str(path))
    cfg.insert_json5("connect/endpoints", f'["{d.endpoint}"]')
    with zenoh.open(cfg) as s:
        deadline = time.monotonic() + 10
        while True:
            reps = _raw(s, keys.objects(d.scene), b"")
            if reps or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        objects = msgpack.unpackb(reps[0].ok.payload.to_bytes())
        assert {x["name"] for x in objects["clouds"]} == {"env", "arm"}
        req = {"poses": {"arm": {"T": pose_z(0.12).ravel().tolist()}}}  # nested lists: what a peer writes by hand
        (rep,) = _raw(s, keys.distance(d.scene), msgpack.packb(req), encoding="application/msgpack")
        got = msgpack.unpackb(rep.ok.payload.to_bytes())
        assert got["pairs"][0]["distance_m"] == pytest.approx(_brute(pose_z(0.12)), abs=1e-12)
