"""Late answers end to end: the controller process against a server over real Zenoh
that answers late on demand.

This test is the controller's world: it publishes joint states at 100 Hz (the
crane moving at half its joint speeds), answers ``objects`` with the link
spheres of the paper scene (as `clearance serve` does) and answers the
distance queries itself, after a delay it chooses:

- on time, the grabber 0.13 m from the obstacle (safety distance 0.10 m):
  the controller moves on them;
- 5.2 ms late (after the 5 ms of an on-time answer, within the 7 ms wait),
  the grabber 0.104 m away: it may have moved 7 mm or more since
  its poses (the states say half the joint speeds), more than the 4 mm it has
  to spare: a protective stop, saying so;
- as late, every pair 0.9 m away: used (the reserve is in the
  telemetry), the controller keeps moving;
- 12 ms late (beyond the 7 ms wait): no answer, a protective stop.
"""
from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
import pytest
from helpers import with_echo

from clearance.controller.experiment.demo import Proc, free_port
from clearance.controller.law import solve_tcp_ik
from clearance.proto import codec, control, keys
from clearance.proto.messages import CloudInfo, ObjectsReply
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position
from clearance.server.scene import load_scene, scene_table

pytestmark = pytest.mark.timeout(120)

SCENE = "late"
M = DEFAULT_CRANE
RESERVE_I = control.TELEMETRY_FIELDS.index("late_reserve_m")
AGE_I = control.TELEMETRY_FIELDS.index("answer_age_s")
LATE_S = 0.0052  # the answer's delay: past the 5 ms of an on-time answer, inside the 7 ms wait


def _pairs(q, near_m: float | None):
    """Every monitored pair 0.9 m away along +z; with ``near_m`` the grabber-environment pair that close."""
    out = []
    P = link_poses(M, q)
    clouds = load_scene(None).clouds
    for p in scene_table(None)["pairs"]:
        d = near_m if (near_m is not None and (p["a"], p["b"]) == ("grabber", "environment")) else 0.9
        # the closest point on the link: the centre of its cloud (inside the extent the controller checks)
        pts = clouds[p["a"]].points_local
        pa = P[p["a"]][:3, :3] @ ((pts.min(axis=0) + pts.max(axis=0)) / 2.0) + P[p["a"]][:3, 3]
        if d == 0.9:  # far: clear, proven beyond 0.9 m (as a server answers a pair beyond its range)
            out.append({"a": p["a"], "b": p["b"], "distance_m": math.inf, "lower_bound_m": d,
                        "point_a_world": [math.nan] * 3, "point_b_world": [math.nan] * 3,
                        "direction_world": [math.nan] * 3, "margin_m": float(p["margin_m"]), "within_margin": False})
            continue
        out.append({"a": p["a"], "b": p["b"], "distance_m": d, "lower_bound_m": d, "point_a_world": pa.tolist(),
                    "point_b_world": (pa - [0.0, 0.0, d]).tolist(), "direction_world": [0.0, 0.0, 1.0],
                    "margin_m": float(p["margin_m"]), "within_margin": False})
    return out


def _objects_reply() -> bytes:
    infos = []
    for name, c in load_scene(None).clouds.items():
        p = c.points_local
        centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
        radius = float(np.sqrt(((p - centre) ** 2).sum(axis=1).max()))
        infos.append(CloudInfo(name, c.frame, len(p), 1, "00" * 32, tuple(centre.tolist()), radius))
    return ObjectsReply(SCENE, 1, 1.0, "fast", tuple(infos)).encode()


@pytest.fixture
def world(tmp_path):
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config

    ep_test, ep_ctl = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    a = math.radians(30)
    q = solve_tcp_ik(M, (2.5 * math.cos(a), 2.5 * math.sin(a), 1.0), (M.lower + M.upper) / 2)
    qdot = tuple((0.5 * M.v_max).tolist())  # what the states report: the bound grows with it
    session = zenoh.open(zenoh_config(TransportConfig(listen=(ep_test,), connect=()), role="server"))
    st = {"delay_s": 0.0, "near_m": None, "commands": [], "status": [], "tel": [], "stop": False}
    objects = _objects_reply()

    replies = {}  # near_m -> the reply's map, made once (the answers are the same every cycle)
    for near in (None, 0.104, 0.13):
        pairs = _pairs(q, near)
        replies[near] = {"pairs": pairs, "scene_version": 1, "compute_s": 1e-5, "server_s": 2e-5,
                         "method": "fast", "min_distance_m": min(p["distance_m"] for p in pairs)}

    def on_distance(query):
        delay, near = st["delay_s"], st["near_m"]
        t_end = time.perf_counter() + delay
        data = with_echo(replies[near], query.payload.to_bytes())  # tied to its request, as a server's
        while time.perf_counter() < t_end:  # a precise delay (sleep alone overshoots by ~1 ms here)
            time.sleep(0.0002)
        query.reply(query.key_expr, data, encoding=codec.MSGPACK)

    def on_objects(query):
        query.reply(query.key_expr, objects, encoding=codec.MSGPACK)

    key = lambda leaf: control.crane_key(SCENE, "crane", leaf)  # noqa: E731
    decl = [session.declare_queryable(keys.distance(SCENE), on_distance),
            session.declare_queryable(keys.objects(SCENE), on_objects),
            session.declare_subscriber(key(control.COMMAND), lambda s: st["commands"].append(
                (time.monotonic(), control.JointCommand.decode(s.payload.to_bytes())))),
            session.declare_subscriber(key(control.STATUS), lambda s: st["status"].append(
                control.Status.decode(s.payload.to_bytes()))),
            session.declare_subscriber(key(control.TELEMETRY), lambda s: st["tel"].append(
                control.Telemetry.decode(s.payload.to_bytes())))]
    pub_state = session.declare_publisher(key(control.STATE))

    def publish_states():
        seq, t0 = 0, time.monotonic()
        while not st["stop"]:
            seq += 1
            pub_state.put(control.JointState(seq, seq * 0.01, time.monotonic(), tuple(q.tolist()), qdot).encode())
            time.sleep(max(0.0, t0 + seq * 0.01 - time.monotonic()))

    th = threading.Thread(target=publish_states, daemon=True)
    th.start()
    goal = tcp_position(M, q) + [0.0, -0.5, 0.0]
    ctl = Proc("control", [sys.executable, "-m", "clearance.controller.loop", "--listen", ep_ctl, "--connect", ep_test,
                           "--scene-name", SCENE, "--goal", ",".join(repr(float(x)) for x in goal)],
               tmp_path / "control.log").start()
    try:
        yield st, ctl
    finally:
        st["stop"] = True
        ctl.stop()
        th.join(2)
        for d in decl:
            d.undeclare()
        session.close()


def _wait(pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _phase(st, delay_s, near_m, seconds=0.8):
    """Set the answers, wait out the switch, return (commands, telemetry rows, status reasons) of the phase."""
    st["delay_s"], st["near_m"] = delay_s, near_m
    time.sleep(0.1)
    n_cmd, n_tel, n_st = len(st["commands"]), len(st["tel"]), len(st["status"])
    time.sleep(seconds)
    return (st["commands"][n_cmd:], st["tel"][n_tel:], [s.reason for s in st["status"][n_st:]])


def _moving(c) -> bool:
    return not c.stop and max(map(abs, c.qdot)) > 0.0


def test_a_late_answer_is_used_only_when_its_clearance_less_the_motion_since_stays_safe(world):
    st, ctl = world
    _wait(lambda: len(st["commands"]) > 5 and _moving(st["commands"][-1][1]), 60, "the controller to move")
    figures = []
    # on time, 30 mm to spare: moved on (an answer for an old state, late by its poses, still passes)
    cmds, tel, reasons = _phase(st, 0.0, 0.13)
    assert sum(_moving(c) for _, c in cmds) >= 0.7 * len(cmds) > 30, ("stopped on on-time answers", reasons)
    # late, 4 mm to spare: the grabber may have moved more than that: stops, saying why
    cmds, tel, reasons = _phase(st, LATE_S, 0.104)
    # every command a stop: the stop ramp from the last one to rest (controller.stopping), braking only
    qd = [np.abs(np.array(c.qdot)) for _, c in cmds]
    assert cmds and all(c.stop for _, c in cmds) and all(np.all(b <= a + 1e-12) for a, b in zip(qd, qd[1:])), \
        "moved on a late answer that proves nothing"
    assert any("may have closed since, is not beyond its safety distance" in r for r in reasons), reasons
    # late, every pair far: used, with the reserve taken off
    cmds, tel, reasons = _phase(st, LATE_S, None, seconds=1.2)
    late = [t for t in tel if t.row[RESERVE_I] > 0.0]
    assert len(late) >= 0.5 * len(tel) > 30, (len(late), len(tel), reasons[:3])
    assert sum(_moving(c) for _, c in cmds) >= 0.5 * len(cmds), reasons[:3]
    reserves = np.array([t.row[RESERVE_I] for t in late])
    ages = np.array([t.row[AGE_I] for t in late])
    assert np.all(reserves < 0.9 - 0.1) and np.all(ages <= 0.03)
    figures.append(f"late answers used: {len(late)} of {len(tel)} cycles, poses {1e3 * ages.min():.1f}-"
                   f"{1e3 * ages.max():.1f} ms old, reserve {1e3 * reserves.min():.1f}-{1e3 * reserves.max():.1f} mm")
    # 12 ms late, beyond the 7 ms wait: no answer at all
    cmds, tel, reasons = _phase(st, 0.012, None)
    assert cmds and all(c.stop for _, c in cmds[2:]), "moved without an answer"
    assert any("RequestTimeout" in r for r in reasons), reasons
    st["delay_s"] = 0.0
    _wait(lambda: _moving(st["commands"][-1][1]), 10, "the controller to resume on time")
    print("\n" + "; ".join(figures))
    assert ctl.alive
