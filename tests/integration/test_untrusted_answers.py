"""Fail-open cases end to end: a lying server over real Zenoh.

The controller runs as a real process (`python -m clearance.controller.loop`);
this test is its world: it publishes joint states at 100 Hz and answers the
distance queries itself on the server's key, with answers it can make bad on
demand (NaN, a clear pair not proven far enough, a missing pair, a contact
without a direction, a NaN margin). Every bad answer must give a zero command
with the stop flag in that very cycle, and motion must resume only after two
good answers.
"""
from __future__ import annotations

import math
import sys
import threading
import time

import pytest
from helpers import paper_link_centre_world, paper_objects_reply, with_echo

from clearance.controller.experiment.demo import Proc, free_port
from clearance.controller.law import solve_tcp_ik
from clearance.proto import codec, control, keys
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position
from clearance.server.scene import scene_table

SCENE = "untrusted"
M = DEFAULT_CRANE


def _good_pairs(q):
    """Every monitored pair of the paper scene, far but within range (0.9 m away along +z, from the centre of
    its link); the crane's own pairs and the last one clear (beyond the 1 m range)."""
    out = []
    P = link_poses(M, q)
    links = set(P)
    for p in scene_table(None)["pairs"]:
        pa = paper_link_centre_world(P, p["a"])
        if p["b"] in links:
            out.append({"a": p["a"], "b": p["b"], "distance_m": math.inf, "lower_bound_m": 1.0,
                        "point_a_world": [math.nan] * 3, "point_b_world": [math.nan] * 3,
                        "direction_world": [0.0, 0.0, 0.0], "margin_m": float(p["margin_m"]), "within_margin": False})
            continue
        out.append({"a": p["a"], "b": p["b"], "distance_m": 0.9, "lower_bound_m": 0.9,
                    "point_a_world": pa.tolist(), "point_b_world": (pa - [0.0, 0.0, 0.9]).tolist(),
                    "direction_world": [0.0, 0.0, 1.0], "margin_m": float(p["margin_m"]), "within_margin": False})
    out[-1].update(distance_m=math.inf, lower_bound_m=1.0, point_a_world=[math.nan] * 3, point_b_world=[math.nan] * 3,
                   direction_world=[0.0, 0.0, 0.0])
    return out


def _spoil(pairs, kind, q):
    p = pairs[0]
    if kind == "nan_distance":
        p["distance_m"] = math.nan
    elif kind == "clear_not_far_enough":
        p.update(distance_m=math.inf, lower_bound_m=0.3, point_a_world=[math.nan] * 3, point_b_world=[math.nan] * 3,
                 direction_world=[0.0, 0.0, 0.0])
    elif kind == "missing_pair":
        pairs.pop(0)
    elif kind == "contact_without_direction":  # a contact with no direction, at a point on the grabber
        pa = paper_link_centre_world(link_poses(M, q), pairs[0]["a"]).tolist()
        pairs[0].update(distance_m=0.0, lower_bound_m=0.0, point_a_world=pa, point_b_world=pa,
                         direction_world=[0.0, 0.0, 0.0])
    elif kind == "nan_margin":
        p["margin_m"] = math.nan
    return pairs


KINDS = ("nan_distance", "clear_not_far_enough", "missing_pair", "contact_without_direction", "nan_margin")


@pytest.fixture
def world(tmp_path):
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config

    ep_test, ep_ctl = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    a = math.radians(30)
    start = (2.5 * math.cos(a), 2.5 * math.sin(a), 1.0)
    q = solve_tcp_ik(M, start, (M.lower + M.upper) / 2)
    session = zenoh.open(zenoh_config(TransportConfig(listen=(ep_test,), connect=()), role="server"))
    st = {"kind": None, "answers": [], "commands": [], "status": [], "stop": False}
    lock = threading.Lock()

    def on_query(query):
        with lock:
            kind = st["kind"]
            pairs = _good_pairs(q) if kind is None else _spoil(_good_pairs(q), kind, q)
            st["answers"].append((time.monotonic(), kind))
        reply = {"pairs": pairs, "scene_version": 1, "compute_s": 1e-5, "server_s": 2e-5, "method": "fast",
                 "min_distance_m": min(p["distance_m"] for p in pairs)}
        query.reply(query.key_expr, with_echo(reply, query.payload.to_bytes()), encoding=codec.MSGPACK)

    key = lambda leaf: control.crane_key(SCENE, "crane", leaf)  # noqa: E731
    objects = paper_objects_reply(SCENE)  # the links' extents: every answer's closest points are held to them
    decl = [session.declare_queryable(keys.distance(SCENE), on_query),
            session.declare_queryable(keys.objects(SCENE), lambda qy: qy.reply(qy.key_expr, objects,
                                                                             encoding=codec.MSGPACK)),
            session.declare_subscriber(key(control.COMMAND),
                                       lambda s: st["commands"].append((time.monotonic(), control.JointCommand.decode(
                                           s.payload.to_bytes())))),
            session.declare_subscriber(key(control.STATUS),
                                       lambda s: st["status"].append(control.Status.decode(s.payload.to_bytes())))]
    pub_state = session.declare_publisher(key(control.STATE))

    def publish_states():
        seq = 0
        while not st["stop"]:
            seq += 1
            pub_state.put(control.JointState(seq, seq * 0.01, time.monotonic(), tuple(q.tolist()), (0.0,) * 4).encode())
            time.sleep(0.01)

    th = threading.Thread(target=publish_states, daemon=True)
    th.start()
    goal = tcp_position(M, q) + [0.0, -0.5, 0.0]
    ctl = Proc("control", [sys.executable, "-m", "clearance.controller.loop", "--listen", ep_ctl, "--connect", ep_test,
                           "--scene-name", SCENE, "--goal", ",".join(repr(float(x)) for x in goal)],
               tmp_path / "control.log").start()
    try:
        yield st, lock, ctl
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


def test_every_untrusted_answer_is_a_protective_stop_in_that_cycle(world):
    st, lock, ctl = world
    moving = lambda: st["commands"] and not st["commands"][-1][1].stop and max(map(abs, st["commands"][-1][1].qdot)) > 0  # noqa: E731
    _wait(moving, 60, "the controller to move on good answers")
    for kind in KINDS:
        n0 = len(st["commands"])
        with lock:
            st["kind"] = kind
            t_bad = time.monotonic()
        time.sleep(0.3)
        with lock:
            st["kind"] = None
        cmds = st["commands"][n0:]
        bad_cmds = [c for t, c in cmds if t > t_bad + 0.015 and t < t_bad + 0.3]  # one cycle in flight may be good
        assert bad_cmds, kind
        # every command a stop: the stop ramp from the last good one to rest (controller.stopping), braking only
        qd = [[abs(x) for x in c.qdot] for c in bad_cmds]
        assert all(c.stop for c in bad_cmds) and all(all(y <= x + 1e-12 for x, y in zip(a, b)) for a, b in
                                                      zip(qd, qd[1:])), f"{kind}: moved on an untrusted answer"
        # the first stop went out within two periods of the first bad answer
        t_first_bad = next(t for t, k in st["answers"] if k == kind)
        t_stop = next(t for t, c in cmds if c.stop)
        assert t_stop - t_first_bad < 0.02, f"{kind}: stop {1e3 * (t_stop - t_first_bad):.1f} ms after the bad answer"
        _wait(moving, 5, f"the controller to resume after {kind}")
        # it resumed only after two good answers: the cycle right after the bad ones was still a stop
        after = [(t, c) for t, c in st["commands"][n0:] if t > t_bad + 0.3]
        assert after[0][1].stop, (kind, [(round(t - t_bad, 4), c.stop) for t, c in st["commands"][n0:]][-40:])
    # the reasons, from the log (a stop that begins) and the status (the reason in force, at least every 0.1 s): a
    # bad answer that comes while a stop already holds (a late state on a loaded machine) is not logged again
    said = ctl.log() + "\n".join(s.reason for s in st["status"])
    # a contact right after a far answer is refused as a jump no motion explains (controller.continuity), before
    # the law would find it has no direction
    for word in ("distance nan", "only proven beyond 0.3", "missing from the answer", "margin nan"):
        assert word in said, word
    assert "no direction" in said or "then at 0.0000 m" in said
    assert ctl.alive
