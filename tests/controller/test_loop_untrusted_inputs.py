"""The control loop (controller/loop.py, Controller.serve_forever) on the 7-DOF arm against joint
states and answers it must not act on: each is a protective stop, none kills the loop.

The loop runs for real (its timing, the trust checks, the late-answer rule, the law); only its
transport is replaced: the joint state is set as the state subscriber would set it, the
distance answer comes from a function, and what it publishes lands in lists. The same defects
over real processes and Zenoh: tests/integration/test_arm_failsafe.py, test_untrusted_answers.py.
"""
from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.arm_scene import cloud_poses, load_arm, resolve_scene
from clearance.controller.late_answer import LinkSphere, MotionBound
from clearance.controller.law import ControlLaw, Gains
from clearance.controller.loop import ControlConfig, Controller, CycleLog
from clearance.proto import control
from clearance.server.scene import scene_table

SCENE = resolve_scene("iiwa_table")
SETUP = load_arm(scene_table(SCENE), "iiwa", SCENE)
Q0 = np.radians([0.0, 30.0, 0.0, -80.0, 0.0, 70.0, 0.0])
CYCLES = 30


class _Publisher:
    def __init__(self) -> None:
        self.msgs: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.msgs.append(payload)


class _Extents:
    """No answer here is late: the late-answer rule's extents of the answer's version stay unknown (it would
    stop); the consistency checks get the newest known, a sphere of 0.5 m about every link's origin (the
    answers are all clear: nothing of theirs lies on a link)."""

    motion = MotionBound(SETUP.kin, {link: LinkSphere(np.zeros(3), 0.5) for link in SETUP.kin.links})

    def motion_for(self, version: int) -> None:
        return None

    def latest(self) -> MotionBound:
        return self.motion


def _clear(a: str, b: str, m: float) -> SimpleNamespace:
    nan3 = np.full(3, np.nan)
    return SimpleNamespace(a=a, b=b, distance_m=math.inf, lower_bound_m=0.3, point_a_world=nan3,
                           point_b_world=nan3, direction_world=np.zeros(3), margin_m=m, obstacle_speed_m_s=0.0)


def _answer(margin_of=lambda a, b, m: m, extra=()) -> SimpleNamespace:
    return SimpleNamespace(pairs=[_clear(a, b, margin_of(a, b, m)) for a, b, m in SETUP.pairs] + list(extra),
                           scene_version=1)


def _run(stamp, answer=_answer, q=Q0) -> dict:
    """CYCLES periods of the loop; the joint state re-set every 10 ms with ``stamp()``."""
    ctl = Controller(ControlConfig(robot="iiwa"))
    ctl._np, ctl._c = np, control
    ctl.model = SETUP.kin
    ctl.law = ControlLaw(SETUP.kin, Gains(**SETUP.gains))
    ctl.expected_pairs = {(a, b): m for a, b, m in SETUP.pairs}
    ctl.max_answer_age_s = 0.03
    ctl.extents = _Extents()
    ctl.pub_cmd, ctl.pub_status, ctl.pub_tel = _Publisher(), _Publisher(), _Publisher()
    ctl.log = CycleLog(control.TELEMETRY_FIELDS, SETUP.kin.dof)
    ctl._goal_pending = control.Goal((0.5, -0.2, 0.4), "avoid", "t")

    def ask(st, seq):  # (no question: the echo is the subject of test_untrusted_answers, over real processes)
        cloud_poses(SETUP, st.q, SETUP.link_clouds_names)  # what the real request computes before it is sent
        return None, answer()

    ctl._ask = ask
    seq = [0]

    def feed() -> None:
        while not ctl.should_exit.is_set():
            seq[0] += 1
            ctl._state = control.JointState(seq[0], 0.0, stamp(), tuple(q), tuple(np.zeros(len(q))))
            time.sleep(0.01)

    threading.Thread(target=feed, daemon=True).start()
    time.sleep(0.03)
    threading.Timer(CYCLES * 0.01, ctl.should_exit.set).start()
    died = None
    try:
        ctl.serve_forever()
    except Exception as exc:  # the loop must never die of its input
        died = f"{type(exc).__name__}: {exc}"
    ctl.should_exit.set()
    cmds = [control.JointCommand.decode(m) for m in ctl.pub_cmd.msgs]
    return {"died": died, "cycles": len(cmds), "stops": ctl.protective_stops,
            "moving": sum(1 for m in cmds if not m.stop and max(abs(x) for x in m.qdot) > 0.0)}


def test_a_fresh_state_and_a_clear_answer_move_the_arm():
    r = _run(time.monotonic)
    assert r["died"] is None and r["moving"] >= CYCLES // 2 and r["stops"] == 0, r


@pytest.mark.parametrize("case, stamp", [
    ("stale, a true stamp", lambda t=time.monotonic(): t - 1.0),
    ("a NaN stamp", lambda: math.nan),
    ("a stamp an hour ahead of this clock (another machine's, a wall clock)", lambda t=time.monotonic(): t + 3600.0),
])
def test_a_joint_state_that_is_not_fresh_by_this_clock_stops(case, stamp):
    r = _run(stamp)
    assert r["died"] is None and r["moving"] == 0 and r["stops"] >= 1, (case, r)


@pytest.mark.parametrize("case, kw", [
    ("a joint state of 6 joints for the 7-DOF arm", {"q": Q0[:6]}),
    ("an answer with a pair naming no link of the arm", {"answer": lambda: _answer(extra=[
        SimpleNamespace(a="payload", b="table", distance_m=0.1, lower_bound_m=0.1,
                        point_a_world=np.array([0.5, 0.0, 0.1]), point_b_world=np.array([0.5, 0.0, 0.0]),
                        direction_world=np.array([0.0, 0.0, 1.0]), margin_m=0.05, obstacle_speed_m_s=0.0)])}),
    ("an answer at another margin than the scene's", {"answer": lambda: _answer(margin_of=lambda a, b, m: 0.0)}),
])
def test_input_the_loop_cannot_use_is_a_stop_not_its_end(case, kw):
    r = _run(time.monotonic, **kw)
    assert r["died"] is None and r["moving"] == 0 and r["stops"] >= 1, (case, r)
