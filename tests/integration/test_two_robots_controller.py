"""The other arm as a moving obstacle over real Zenoh (server/scenes/two_iiwa.toml): the left arm's decision core
(controller.cycle.decide, its real law, trust, continuity and age rules) on the server's answers for its joints,
while the right arm's joint state is put on ``joint_state/right`` at 100 Hz, then no more: the left arm commands
while the state is fresh, and stops, naming the other robot's state, once it is older than the budget's bound."""
from __future__ import annotations

import math
import threading
import time

import numpy as np

from clearance.controller.budget import answer_age_bound_s
from clearance.controller.cell import cell_arm
from clearance.controller.continuity import Allowance
from clearance.controller.cycle import CycleConfig, CycleInputs, Memory, age_limits, decide
from clearance.controller.echo import Question
from clearance.controller.late_answer import LinkSphere, MotionBound
from clearance.controller.law import ControlLaw, arm_gains
from clearance.proto import control, keys
from clearance.proto.messages import JointState
from clearance.server.scene import resolve_scene_path, scene_table

SCENE = "two_iiwa"
Q_READY = np.radians([0.0, 30.0, 0.0, -80.0, 0.0, 70.0, 0.0])


def _publish(client, q, stop: threading.Event, sent: list) -> None:
    """The right arm's joint state at 100 Hz until ``stop``; ``sent`` gets each put's monotonic time."""
    key = keys.joint_state(SCENE, "right")
    while not stop.is_set():
        t = time.monotonic()
        client.session.put(key, JointState(np.asarray(q, float), t).encode())
        sent.append(t)
        stop.wait(0.01)


def test_the_left_arm_stops_once_the_right_arms_state_is_older_than_the_budget(daemon_factory, client_factory):
    path = resolve_scene_path(SCENE)
    d = daemon_factory("--scene", path, scene=SCENE)
    client = client_factory(d, timeout_s=10.0)
    objects = client.objects()
    arm = cell_arm(scene_table(path), "left", path, objects.pairs)
    assert any("right_" in a + b for a, b, _ in arm.pairs)  # the cross pairs are monitored
    kin = arm.setup.kin
    spheres = {arm.law_name(c.name): LinkSphere(np.asarray(c.centre_local_m), float(c.radius_m))
               for c in objects.clouds if c.name.startswith(arm.prefix) and c.radius_m is not None}
    motion = MotionBound(kin, spheres)
    law = ControlLaw(kin, arm_gains(arm.setup))
    bound = answer_age_bound_s(law.g.latency_s, 0.01, law.g.actuator_lag_s)
    # the left arm's own answers may be late on this shared machine (their rules are not the subject: loose here);
    # the other robot's state is held to the budget's bound, as the loop's default state limit is
    _, state_limit = age_limits(bound, None, True)
    cfg = CycleConfig(law=law, dof=kin.dof, period_s=0.01, on_time_s=0.2, on_time_age_s=0.2, late_answers=True,
                      state_limit_s=state_limit, max_answer_age_s=0.2, law_allowance_s=0.002, resume_after=2,
                      expected_pairs=arm.expected, motion_for=lambda v: motion, motion_latest=lambda: motion,
                      allowance=Allowance())
    client.distance(robot="left", q=Q_READY)  # the first answer (the Python path warms up) is not a cycle's

    stop, sent = threading.Event(), []
    pub = threading.Thread(target=_publish, args=(client, Q_READY, stop, sent), daemon=True)
    pub.start()
    time.sleep(0.2)
    memory, log, seq, t_end_pub = Memory(), [], 0, None
    t_start = time.monotonic()
    while time.monotonic() - t_start < 2.0:
        if t_end_pub is None and time.monotonic() - t_start > 1.2:
            stop.set()
            pub.join()
            t_end_pub = sent[-1]
        seq += 1
        stamp = time.monotonic()
        st = control.JointState(seq, stamp, stamp, tuple(Q_READY), (0.0,) * kin.dof)
        question = Question.of(seq, stamp, robot="left", q=Q_READY)
        try:
            reply, err = arm.reply(client.distance(robot="left", q=Q_READY, request_id=seq, state_stamp_s=stamp,
                                                   timeout_s=0.5)), None
        except Exception as exc:  # a ClientError: the cycle's own rule
            reply, err = None, exc
        rtt = time.monotonic() - stamp
        dec = decide(CycleInputs(st, stamp, None, reply, err, rtt, question), memory, cfg)
        memory = dec.memory
        log.append((time.monotonic(), dec.stop, dec.reason))
        time.sleep(max(0.0, 0.01 - (time.monotonic() - stamp)))
    stop.set()

    other = "the other robot's joint state is"
    before = [x for x in log if x[0] < t_end_pub]
    after = [x for x in log if x[0] > t_end_pub + bound + 0.3]
    assert before and after
    # while the state came at 100 Hz: commands (a put late by over 15 ms on a loaded machine is a stop for the
    # other robot's state: rare)
    assert sum(other in r for _, _, r in before) <= 0.1 * len(before), [r for _, s, r in before if s][:3]
    assert sum(not s for _, s, _ in before) >= 0.5 * len(before), [r for _, s, r in before if s][:5]
    # a stop for the other robot's state comes only once it can be older than the bound ...
    firsts = [t for t, s, r in log if s and other in r and t > t_end_pub]
    assert firsts and firsts[0] - t_end_pub > bound, (firsts[:1], t_end_pub, bound)
    # ... and within a few cycles of that; from then on every cycle stops, naming it
    assert firsts[0] - t_end_pub < bound + 0.3
    assert all(s and other in r for _, s, r in after), [r for _, _, r in after][:3]
    ages = [float(r.split(other)[1].split("ms")[0]) for _, _, r in after]
    assert all(a > bound * 1e3 for a in ages) and ages == sorted(ages)  # it grows
    assert math.isfinite(ages[-1])
