"""Fail-safe of the 7-DOF arm with real processes: a killed server, a killed controller, a goal out of reach.

`clearance serve` (the arm scene's world clouds, the link clouds put as the demo
puts them), `clearance sim --robot iiwa` and `clearance control --robot iiwa`
on loopback; the test listens to the joint states and the controller's
telemetry and status over Zenoh. The arm's drives stop on the path they were
moving along (a path-maintaining stop, controller.sim.arm_joints).
"""
from __future__ import annotations

import math
import signal
import sys
import time

import numpy as np
import pytest

from clearance.controller.arm_scene import link_clouds, load_arm, resolve_scene
from clearance.controller.experiment.arm_demo import check_server_model, plan_of
from clearance.controller.experiment.demo import Proc, free_port
from clearance.proto import control
from clearance.server.scene import scene_table

PERIOD_S = 0.01


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture
def rig(tmp_path):
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config

    path = resolve_scene("iiwa_table")
    table = scene_table(path)
    setup = load_arm(table, "iiwa", path)
    plan = plan_of(setup, table)
    ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "sim", "control", "test")}
    py = sys.executable
    common = ["--scene", path, "--scene-name", setup.scene_name, "--robot", "iiwa"]
    procs = {
        "server": Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", ep["server"], "--scene",
                                  setup.scene_path, "--scene-name", setup.scene_name],
                       tmp_path / "server.log"),
        "sim": Proc("sim", [py, "-m", "clearance.controller.sim.simulator", "--listen", ep["sim"], "--connect", ep["server"],
                            "--connect", ep["test"], *common, "--no-truth", "--q0", ",".join(repr(x) for x in plan.q_start)],
                    tmp_path / "sim.log"),
        "control": Proc("control", [py, "-m", "clearance.controller.loop", "--listen", ep["control"], "--connect",
                                    ep["server"], "--connect", ep["sim"], "--connect", ep["test"], *common],
                        tmp_path / "control.log"),
    }
    states, tel, status = [], [], []
    session = None
    try:
        procs["server"].start().wait_for_log("listening on", 60)
        check_server_model(setup, ep["server"], link_clouds(setup))
        procs["sim"].start()
        procs["control"].start()
        session = zenoh.open(zenoh_config(TransportConfig(listen=(ep["test"],), connect=(ep["server"],)), role="client"))
        key = lambda leaf: control.crane_key(setup.scene_name, "iiwa", leaf)  # noqa: E731
        subs = [session.declare_subscriber(key(control.STATE),
                                           lambda s: states.append(control.JointState.decode(s.payload.to_bytes()))),
                session.declare_subscriber(key(control.TELEMETRY),
                                           lambda s: tel.append(control.Telemetry.decode(s.payload.to_bytes()))),
                session.declare_subscriber(key(control.STATUS),
                                           lambda s: status.append(control.Status.decode(s.payload.to_bytes())))]
        pub_goal = session.declare_publisher(key(control.GOAL))
        fresh_i = control.TELEMETRY_FIELDS.index("fresh")
        _wait(lambda: len(tel) > 30 and tel[-1].row[fresh_i] == 1.0, 90, "the controller's fresh answers")
        yield {"procs": procs, "states": states, "tel": tel, "status": status, "goal": pub_goal, "plan": plan}
        for s in subs:
            s.undeclare()
    finally:
        for p in procs.values():
            p.stop()
        if session is not None:
            session.close()


def _moving(states) -> bool:
    return bool(states) and max(abs(v) for v in states[-1].qdot) > 0.05


def test_a_killed_server_stops_the_arm_on_its_path_and_keeps_it_there(rig):
    states, tel, procs, plan = rig["states"], rig["tel"], rig["procs"], rig["plan"]
    rig["goal"].put(control.Goal(plan.goal, "avoid", "failsafe").encode())
    _wait(lambda: _moving(states), 30, "the arm to move")
    time.sleep(0.5)
    t_kill = time.monotonic()
    procs["server"].proc.send_signal(signal.SIGKILL)
    procs["server"].proc.wait()
    time.sleep(1.0)
    fresh_i, code_i = control.TELEMETRY_FIELDS.index("fresh"), control.TELEMETRY_FIELDS.index("state_code")
    after = [t for t in tel if t.row[0] >= t_kill - PERIOD_S]
    first_miss = next(t for t in after if t.row[fresh_i] == 0.0)
    t_cycle = first_miss.row[0]
    assert t_cycle - t_kill < 0.1
    prev = None
    for t in after:
        if t.row[0] >= t_cycle:  # every later cycle: a protective stop, its command the stop ramp (braking only)
            assert t.row[code_i] == control.STATE_CODES[control.PROTECTIVE_STOP]
            cmd = np.abs(np.array(t.qdot_cmd))
            assert prev is None or np.all(cmd <= prev + 1e-12)
            prev = cmd
    assert prev is not None and not np.any(prev)
    moving = [s for s in states if t_kill - 0.2 < s.stamp_s < t_cycle]
    v0 = np.array(moving[-1].qdot)
    rest = [s.rest_since_stamp_s for s in states if s.stamp_s > t_cycle and not math.isnan(s.rest_since_stamp_s)]
    assert rest, "the arm never came to rest"
    # a controlled stop at the drives' acceleration limits: within the slowest joint's v / a_max (+ a period)
    a_max = np.array([3.0, 3.0, 3.0, 3.0, 4.0, 4.0, 4.0])
    assert rest[0] - t_cycle <= float(np.max(np.abs(v0) / a_max)) + 3 * PERIOD_S
    # on its path: the joint velocity kept its direction while it slowed down
    stopping = [np.array(s.qdot) for s in states if t_cycle + 2 * PERIOD_S < s.stamp_s < rest[0] and any(s.qdot)]
    for v in stopping:
        assert float(v @ v0) / (np.linalg.norm(v) * np.linalg.norm(v0)) > 0.999
    later = [s for s in states if s.stamp_s > rest[0] + PERIOD_S]
    assert later and all(s.qdot == (0.0,) * 7 for s in later)
    np.testing.assert_array_equal(np.array(later[0].q), np.array(later[-1].q))
    assert procs["control"].alive and procs["sim"].alive


def test_a_killed_controller_trips_the_simulator_watchdog(rig):
    states, procs, plan = rig["states"], rig["procs"], rig["plan"]
    rig["goal"].put(control.Goal(plan.goal, "avoid", "watchdog").encode())
    _wait(lambda: _moving(states), 30, "the arm to move")
    time.sleep(0.3)
    t_kill = time.monotonic()
    procs["control"].proc.send_signal(signal.SIGKILL)
    procs["control"].proc.wait()
    _wait(lambda: states[-1].watchdog and not any(states[-1].qdot), 5, "the watchdog to stop the arm")
    tripped = next(s for s in states if s.stamp_s > t_kill and s.watchdog)
    assert tripped.stamp_s - t_kill < 0.1 + 3 * PERIOD_S  # 100 ms without a command (the last one may be older)
    rest = next(s.rest_since_stamp_s for s in states if s.stamp_s > t_kill and not math.isnan(s.rest_since_stamp_s))
    assert rest - t_kill < 0.1 + 0.25  # the watchdog, then the stop at the drives' limits


def test_a_goal_out_of_reach_is_refused_and_the_arm_stays(rig):
    states, status = rig["states"], rig["status"]
    q_before = np.array(states[-1].q)
    rig["goal"].put(control.Goal((1.8, 0.0, 0.3), "avoid", "far").encode())
    _wait(lambda: any(s.leg == "far" and "goal refused" in s.reason for s in status), 10, "the refusal in the status")
    st = next(s for s in status if s.leg == "far" and "goal refused" in s.reason)
    assert "outside the workspace of robot 'iiwa'" in st.reason and "its reach is 1.046 m" in st.reason
    assert st.state == control.IDLE
    time.sleep(0.5)
    assert not any(states[-1].qdot)
    np.testing.assert_allclose(np.array(states[-1].q), q_before, atol=1e-9)
    assert "goal refused" in rig["procs"]["control"].log()
