"""Speed bounds of clouds (server.service.speeds) through the service: declared or by the rule, listed in
objects, kept by the store across a restart, and reported per pair in distance, batch and motion-check replies."""
from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest

from clearance.proto import codec, keys
from clearance.proto.messages import (
    LIVE_SPEED_BOUND_M_S,
    CloudReply,
    CloudRequest,
    DistanceBatchReply,
    DistanceBatchRequest,
    DistanceReply,
    DistanceRequest,
    MotionCheckReply,
    MotionCheckRequest,
    ObjectsReply,
    Pair,
)
from clearance.server.engine import DistanceEngine
from clearance.server.scene import load_scene
from clearance.server.service.handlers import Service
from clearance.server.service.speeds import SpeedBounds
from clearance.server.service.store import CloudStore

M = codec.MSGPACK


def _put(svc, name, pts, frame="world", pairs=(), speed=None):
    rep = svc.handle("cloud", keys.cloud("paper", name), CloudRequest("put", pts, frame, pairs, speed).encode(), M)
    assert rep.ok, rep
    return CloudReply.decode(rep.payload).cloud


def _bounds(svc):
    return {c.name: c.speed_bound_m_s for c in ObjectsReply.decode(svc.handle("objects", "k", b"", M).payload).clouds}


@pytest.fixture(scope="module")
def paper():
    return load_scene(None)


def _service(scene, store=None):
    svc = Service(DistanceEngine.of_scene(scene), scene_name="paper", scene=scene, store=store)
    svc.restore()
    return svc


def test_the_rule_declared_new_replaced_deleted_and_put_again(paper):
    svc = _service(paper)
    pts = np.random.default_rng(0).normal(size=(50, 3)) + [2.0, 0.0, 1.0]
    b = _bounds(svc)
    assert b["environment"] == 0.0 and b["grabber"] == 0.0  # as the scene made them
    assert _put(svc, "survey", pts).speed_bound_m_s == 0.0  # a new cloud: static until it changes
    assert _put(svc, "survey", pts + 0.01).speed_bound_m_s == LIVE_SPEED_BOUND_M_S  # it changed: it may again
    assert _put(svc, "survey", pts, speed=0.0).speed_bound_m_s == 0.0  # a declared bound wins
    assert _put(svc, "box", pts, speed=0.15).speed_bound_m_s == 0.15
    assert _put(svc, "box", pts).speed_bound_m_s == LIVE_SPEED_BOUND_M_S  # max(0.15, the live default)
    assert _put(svc, "fast", pts, speed=3.0).speed_bound_m_s == 3.0
    assert _put(svc, "fast", pts).speed_bound_m_s == 3.0  # max(3.0, 1.6): never lowered without a declaration
    assert _put(svc, "environment", pts).speed_bound_m_s == LIVE_SPEED_BOUND_M_S  # a scene cloud replaced
    svc.handle("cloud", keys.cloud("paper", "survey"), CloudRequest("delete").encode(), M)
    assert _put(svc, "survey", pts).speed_bound_m_s == LIVE_SPEED_BOUND_M_S  # a name held before: a change
    # a cloud in a robot link's frame is posed by the joints: its motion is the requester's (0 unless declared)
    assert _put(svc, "load", pts, frame="crane.grabber").speed_bound_m_s == 0.0
    assert _put(svc, "load", pts, frame="crane.grabber").speed_bound_m_s == 0.0
    assert _bounds(svc) == {**b, "survey": 1.6, "box": 1.6, "fast": 3.0, "environment": 1.6, "load": 0.0}


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf, "fast", True])
def test_a_bad_declared_bound_is_refused_naming_the_field(paper, bad):
    svc = _service(paper)
    data = codec.dumps({"op": "put", "points": [[0.0, 0.0, 0.0]], "speed_bound_m_s": bad}, M)
    rep = svc.handle("cloud", keys.cloud("paper", "x"), data, M)
    assert not rep.ok and "speed_bound_m_s" in codec.loads(rep.payload, M)["message"]
    assert "x" not in svc.engine.state.clouds


def test_the_store_keeps_each_bound_across_a_restart_and_older_files_take_the_rule(paper, tmp_path):
    store = CloudStore(tmp_path)
    svc = _service(paper, store)
    pts = np.random.default_rng(1).normal(size=(30, 3))
    _put(svc, "box", pts, speed=0.4)
    _put(svc, "survey", pts)
    _put(svc, "environment", pts + [2.0, 0.0, 0.0])  # a scene cloud replaced: the live default
    again = _service(paper, CloudStore(tmp_path))
    b = _bounds(again)
    assert (b["box"], b["survey"], b["environment"]) == (0.4, 0.0, LIVE_SPEED_BOUND_M_S)
    # a file written before the field existed: a restored scene cloud has changed, a new one has not
    for name in ("environment", "survey"):
        rec = CloudStore(tmp_path)._read(CloudStore(tmp_path).path(name))
        CloudStore(tmp_path).put(type(rec)(rec.name, rec.frame, rec.points_local, rec.pairs))
    b = _bounds(_service(paper, CloudStore(tmp_path)))
    assert (b["survey"], b["environment"]) == (0.0, LIVE_SPEED_BOUND_M_S)


def test_distance_batch_and_motion_check_replies_carry_the_bounds_per_pair(paper):
    svc = _service(paper)
    svc.speeds.declare("environment", 0.8)
    box = np.random.default_rng(2).normal(scale=0.1, size=(40, 3)) + [2.2, 0.8, 1.0]
    _put(svc, "box", box, pairs=(Pair("grabber", "box", 0.1),), speed=0.15)
    model = paper.robots["crane"]
    q = (model.lower + model.upper) / 2
    want = {("grabber", "environment"): 0.8, ("boom", "environment"): 0.8, ("jib", "environment"): 0.8,
            ("telescope", "environment"): 0.8, ("grabber", "column"): 0.0, ("grabber", "boom"): 0.0,
            ("grabber", "box"): 0.15}
    rep = DistanceReply.decode(svc.handle("distance", "k", DistanceRequest(robot="crane", q=q).encode(), M).payload)
    assert {(p.a, p.b): p.obstacle_speed_m_s for p in rep.pairs} == want
    batch = DistanceBatchRequest(robot="crane", q=np.stack([q, q + 0.01]))
    rep = DistanceBatchReply.decode(svc.handle("distance_batch", "k", batch.encode(), M).payload)
    assert dict(zip(rep.pairs, rep.obstacle_speed_m_s)) == want
    mc = MotionCheckRequest("crane", q, q + 0.01)
    rep = MotionCheckReply.decode(svc.handle("motion_check", "k", mc.encode(), M).payload)
    assert dict(zip(rep.pairs, rep.obstacle_speed_m_s)) == {p: want[p] for p in rep.pairs} and rep.pairs
    # the box posed by the request (a world cloud may be): its side counts 0
    poses = {"box": np.eye(4)}
    rep = DistanceReply.decode(svc.handle("distance", "k", DistanceRequest(poses, robot="crane", q=q).encode(),
                                          M).payload)
    assert {(p.a, p.b): p.obstacle_speed_m_s for p in rep.pairs}[("grabber", "box")] == 0.0


def test_a_query_during_a_put_is_told_the_larger_bound():
    """Between before_put and the swap either snapshot may answer: the table holds max(old, new) meanwhile."""
    sb = SpeedBounds({"env"})
    sb.declare("env", 1.6)
    new = sb.bound_of_put("env", "world", 0.2)
    sb.before_put("env", new)
    assert sb.of("env") == 1.6
    t = sb.table
    sb.after_put("env", new)
    assert sb.of("env") == 0.2 and sb.table is not t and t["env"] == 1.6  # a request keeps the table it read


def test_scene_files_declare_bounds_and_bad_ones_name_the_field(tmp_path):
    scene = tmp_path / "s.toml"
    body = textwrap.dedent("""
        name = "s"
        [clouds.wall]
        file = "wall.npy"
        speed_bound_m_s = {v}
        [clouds.floor]
        file = "wall.npy"
    """)
    np.save(tmp_path / "wall.npy", np.random.default_rng(3).normal(size=(20, 3)))
    scene.write_text(body.format(v="0.3"))
    sc = load_scene(scene)
    assert sc.clouds["wall"].speed_bound_m_s == 0.3 and sc.clouds["floor"].speed_bound_m_s is None
    b = _bounds(Service(DistanceEngine.of_scene(sc), scene_name="s", scene=sc))
    assert b == {"wall": 0.3, "floor": 0.0}
    for bad in ("-1.0", "inf", '"fast"'):
        scene.write_text(body.format(v=bad))
        with pytest.raises(Exception, match=r"clouds\.wall\.speed_bound_m_s"):
            load_scene(scene)
