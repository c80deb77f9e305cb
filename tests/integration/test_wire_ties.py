"""Answers tied to their question and obstacle speeds per pair, over real Zenoh against a real `clearance serve`.

The echo of the request id and the joint state's stamp, the inputs' sha256 (as the client and the controller
compute it), each pair's obstacle_speed_m_s for a posed and an unposed moving cloud, the bounds listed in
objects, requests of an older client (no id: no echo); and a stand-in server that answers another question
(a replayed id, another stamp, other inputs, no echo), which the Client refuses as ReplyMismatch.
"""
from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from helpers import with_echo

from clearance.client.client import Client
from clearance.client.errors import ReplyMismatch
from clearance.controller.echo import Question, check_echo
from clearance.controller.trust import UntrustedDistance
from clearance.proto import codec, keys
from clearance.proto.config import TransportConfig
from clearance.proto.digest import inputs_sha256
from clearance.proto.messages import LIVE_SPEED_BOUND_M_S

pytestmark = pytest.mark.timeout(120)


def _box(centre, n=60, seed=0):
    return np.random.default_rng(seed).normal(scale=0.05, size=(n, 3)) + centre


def test_the_echo_and_the_digest_on_both_paths_and_for_an_older_client(daemon_factory, client_factory):
    d = daemon_factory()  # the shipped paper scene: the crane's joints on the compiled path
    c = client_factory(d)
    q = [0.3, 0.5, -0.6, 1.0]
    for i in range(5):
        stamp = time.monotonic()
        r = c.distance(robot="crane", q=q, state_stamp_s=stamp)  # the client's own ids: 1, 2, ...
        assert r.request_id == c._last_id and r.state_stamp_s == stamp
        assert r.inputs_sha256 == inputs_sha256("crane", q, {})
        check_echo(r, Question.of(r.request_id, stamp, robot="crane", q=q))
    r = c.distance(robot="crane", q=q, request_id=2**64 - 1, state_stamp_s=1.5)  # a controller's cycle number
    assert r.request_id == 2**64 - 1
    # the Python path (exact: the slow lane) ties its replies alike
    r = c.distance(robot="crane", q=q, request_id=9, state_stamp_s=0.5, exact=True, timeout_s=30.0)
    assert (r.request_id, r.state_stamp_s, r.inputs_sha256) == (9, 0.5, inputs_sha256("crane", q, {}))
    # JSON
    with Client.open(d.transport(), scene=d.scene, fmt=codec.JSON) as cj:
        r = cj.distance(robot="crane", q=q, request_id=77, state_stamp_s=2.0)
        assert (r.request_id, r.state_stamp_s) == (77, 2.0)
    # an older client: no id, no echo (raw, as an old peer sends it)
    (rep,) = list(c.session.get(keys.distance(d.scene), payload=msgpack.packb({"robot": "crane", "q": q}),
                                encoding=codec.MSGPACK, timeout=5.0))
    body = msgpack.unpackb(rep.ok.payload.to_bytes())
    assert not {"request_id", "state_stamp_s", "inputs_sha256"} & set(body)
    assert all("obstacle_speed_m_s" in p for p in body["pairs"])
    with Client.open(d.transport(), scene=d.scene, tie_replies=False) as old:
        assert old.distance(robot="crane", q=q).request_id is msgspec_unset()


def msgspec_unset():
    from msgspec import UNSET

    return UNSET


def test_speed_bounds_per_pair_for_posed_and_unposed_moving_clouds(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    c.put_cloud("arm", _box([0.0, 0.0, 0.0]), frame="arm")
    c.put_cloud("env", _box([0.0, 0.0, -0.5], seed=1), pairs=[("arm", "env", 0.1)])  # a survey: static
    # a tracked object the requester poses, and a person seen by a sensor (a world cloud, not posed)
    c.put_cloud("tracked", _box([0.0, 0.0, 0.0], seed=2), frame="tracked", pairs=[("arm", "tracked", 0.1)],
                speed_bound_m_s=0.5)
    info = c.put_cloud("person", _box([0.3, 0.0, 0.0], seed=3), pairs=[("arm", "person", 0.1)], speed_bound_m_s=0.15)
    assert info.speed_bound_m_s == 0.15
    T = np.eye(4)
    T[2, 3] = 0.05
    poses = {"arm": np.eye(4), "tracked": T}
    r = c.distance(poses)  # the compiled path
    speeds = {(p.a, p.b): p.obstacle_speed_m_s for p in r.pairs}
    assert speeds == {("arm", "env"): 0.0, ("arm", "tracked"): 0.0, ("arm", "person"): 0.15}
    r = c.distance({**poses, "person": np.eye(4)})  # the person posed by the request: its motion is ours
    assert {(p.a, p.b): p.obstacle_speed_m_s for p in r.pairs}[("arm", "person")] == 0.0
    # the person's cloud replaced without a declaration: it changed, so it may again (the live default)
    c.put_cloud("person", _box([0.35, 0.0, 0.0], seed=4))
    r = c.distance(poses)
    assert {(p.a, p.b): p.obstacle_speed_m_s for p in r.pairs}[("arm", "person")] == LIVE_SPEED_BOUND_M_S
    bounds = {x.name: x.speed_bound_m_s for x in c.objects().clouds}
    assert bounds == {"arm": 0.0, "env": 0.0, "tracked": 0.5, "person": LIVE_SPEED_BOUND_M_S}
    b = c.distance_batch(poses_batch={"arm": np.stack([np.eye(4)] * 3)}, poses={"tracked": T})
    assert dict(zip(b.pairs, b.obstacle_speed_m_s))[("arm", "person")] == LIVE_SPEED_BOUND_M_S


@pytest.fixture
def liar(tmp_path):
    """A stand-in server on the distance key whose answers can be made to answer another question."""
    import zenoh

    from clearance.controller.experiment.demo import free_port
    from clearance.proto.config import zenoh_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(TransportConfig(listen=(ep,), connect=()), role="server"))
    st = {"kind": None, "last": None}
    pair = {"a": "arm", "b": "env", "distance_m": 0.3, "lower_bound_m": 0.3, "point_a_world": [0.0, 0.0, 0.3],
            "point_b_world": [0.0, 0.0, 0.0], "direction_world": [0.0, 0.0, 1.0], "margin_m": 0.1,
            "within_margin": False, "obstacle_speed_m_s": 0.0}
    reply = {"pairs": [pair], "scene_version": 1, "compute_s": 1e-5, "server_s": 2e-5, "method": "fast",
             "min_distance_m": 0.3}

    def on_query(query):
        data = query.payload.to_bytes()
        good = with_echo(reply, data)
        kind = st["kind"]
        out = good
        if kind == "replay" and st["last"] is not None:
            out = st["last"]
        elif kind in ("id", "stamp", "inputs", "none"):
            body = msgpack.unpackb(good)
            if kind == "id":
                body["request_id"] += 1
            elif kind == "stamp":
                body["state_stamp_s"] += 0.01
            elif kind == "inputs":
                body["inputs_sha256"] = "0" * 64
            else:
                for k in ("request_id", "state_stamp_s", "inputs_sha256"):
                    body.pop(k)
            out = msgpack.packb(body)
        st["last"] = good
        query.reply(query.key_expr, out, encoding=codec.MSGPACK)

    q = session.declare_queryable(keys.distance("liar"), on_query)
    try:
        yield st, ep
    finally:
        q.undeclare()
        session.close()


@pytest.mark.parametrize("kind, why", [("replay", "request_id"), ("id", "request_id"), ("stamp", "state_stamp_s"),
                                       ("inputs", "inputs_sha256"), ("none", "no request_id echoed")])
def test_a_reply_to_another_question_is_a_reply_mismatch(liar, kind, why):
    st, ep = liar
    with Client.open(TransportConfig.client(ep), scene="liar", timeout_s=2.0) as c:
        deadline = time.monotonic() + 10.0
        while True:  # the connection comes up asynchronously
            try:
                c.distance({"arm": np.eye(4)}, state_stamp_s=1.0)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        st["kind"] = kind
        with pytest.raises(ReplyMismatch, match=why):
            c.distance({"arm": np.eye(4)}, state_stamp_s=2.0)
        # the controller's own check refuses it as well, from the question it asked
        st["kind"] = kind
        rep = _decoded(c, 5, 3.0)
        with pytest.raises(UntrustedDistance):
            check_echo(rep, Question.of(5, 3.0, poses={"arm": np.eye(4)}))
        st["kind"] = None
        c.distance({"arm": np.eye(4)}, state_stamp_s=4.0)  # answered right again: accepted


def _decoded(c, request_id, stamp):
    """The raw reply to a request with this id and stamp, decoded without the Client's check."""
    from clearance.proto.messages import DistanceReply, DistanceRequest

    req = DistanceRequest({"arm": np.eye(4)}, request_id=request_id, state_stamp_s=stamp)
    return DistanceReply.decode(c._call(keys.distance(c.scene), req.encode(), 2.0))


def test_serve_live_reports_its_cloud_at_the_declared_bound(tmp_path):
    from integration.conftest import Daemon

    class Live(Daemon):
        command = ("-m", "clearance.client.cli", "serve-live")

    d = Live(tmp_path / "live.log", "--live-worker", "thread", "--live-speed-bound-m-s", "0.9").start(60.0)
    try:
        with Client.open(d.transport(), scene=d.scene) as c:
            c.wait_for_server(20.0)
            assert {x.name: x.speed_bound_m_s for x in c.objects().clouds}["environment"] == 0.9
            r = c.distance(robot="crane", q=[0.3, 0.5, -0.6, 1.0])
            speeds = {(p.a, p.b): p.obstacle_speed_m_s for p in r.pairs}
            assert all(v == (0.9 if b == "environment" else 0.0) for (a, b), v in speeds.items())
            assert any(b == "environment" for _, b in speeds)
    finally:
        d.stop()
