"""`clearance ros2-control` between the controller's Zenoh keys and zenoh-ros2-sdk (ROBOTIS), on loopback.

The SDK is the ROS 2 side (an rmw_zenoh implementation no one here wrote): the robot's joint-state publisher, a
goal publisher and the driver's command subscriber (ros2_control's topics and types). This test process is the
controller's side of the keys (proto/control.py): it reads the state and the goal the bridge puts, and puts commands,
status and telemetry as `clearance control` does. Two bridges run: one for a velocity-controlled driver whose joint
order differs from the model's, one for a position-controlled (trajectory) driver.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh_ros2_sdk")
import zenoh  # noqa: E402

from integration.conftest import free_port  # noqa: E402
from ros2sdk import publish, sdk_peer  # noqa: E402

from clearance.proto import control as c  # noqa: E402
from clearance.proto.config import TransportConfig, zenoh_config  # noqa: E402

MODEL = ("slew", "lift", "tilt", "telescope")  # the paper crane's joints, the controller's order
DRIVER_V = ("telescope", "slew", "tilt", "lift")  # the velocity driver's order
DRIVER_T = ("lift", "slew", "telescope", "tilt")  # the trajectory driver's order
Q = (0.1, 0.25, -1.0, 0.3)  # model order
JS, PS = "sensor_msgs/msg/JointState", "geometry_msgs/msg/PointStamped"
F64, JT = "std_msgs/msg/Float64MultiArray", "trajectory_msgs/msg/JointTrajectory"
DA = "diagnostic_msgs/msg/DiagnosticArray"
TS, JJ = "geometry_msgs/msg/TwistStamped", "control_msgs/msg/JointJog"
LEAD_S = 0.05


def wait_until(cond, timeout_s=20.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


class Bridge:
    def __init__(self, log_path: Path, ctl_endpoint: str, scene_name: str, *args: str) -> None:
        self.log_path, self.stats_path = log_path, log_path.with_suffix(".json")
        cmd = [sys.executable, "-m", "clearance.client.cli", "ros2-control", "--connect", ctl_endpoint,
               "--ros-connect", sdk_peer().endpoint, "--scene-name", scene_name, "--robot", "crane",
               "--realtime", "off", "--stats-out", str(self.stats_path), *args]
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        wait_until(lambda: "; ready" in self.log() or self.proc.poll() is not None, 60, "the bridge")
        assert self.proc.poll() is None, self.log()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> dict:
        self.proc.terminate()
        rc = self.proc.wait(20)
        self._log.close()
        assert rc == 0, self.log()
        return json.loads(self.stats_path.read_text())


class Stream:
    """What a subscriber received, with receipt times (time.monotonic())."""

    def __init__(self) -> None:
        self.items: list[tuple[float, object]] = []
        self.lock = threading.Lock()

    def __call__(self, msg) -> None:
        with self.lock:
            self.items.append((time.monotonic(), msg))

    def since(self, t0: float) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for t, m in self.items if t >= t0]


class Controller:
    """The controller's side of one scene's keys on a Zenoh session of this process."""

    def __init__(self, session, scene: str) -> None:
        key = lambda leaf: c.crane_key(scene, "crane", leaf)  # noqa: E731
        self.states, self.goals, self.twists, self.jogs = Stream(), Stream(), Stream(), Stream()
        self.pub_cmd, self.pub_status, self.pub_tel = (session.declare_publisher(key(x))
                                                       for x in (c.COMMAND, c.STATUS, c.TELEMETRY))
        self.subs = [
            session.declare_subscriber(key(c.STATE), lambda s: self.states(c.JointState.decode(s.payload.to_bytes()))),
            session.declare_subscriber(key(c.GOAL), lambda s: self.goals(c.Goal.decode(s.payload.to_bytes()))),
            session.declare_subscriber(key(c.TWIST), lambda s: self.twists(c.Twist.decode(s.payload.to_bytes()))),
            session.declare_subscriber(key(c.JOG), lambda s: self.jogs(c.Jog.decode(s.payload.to_bytes())))]
        self.seq = 0

    def command(self, qdot, stop=False) -> float:
        self.seq += 1
        self.pub_cmd.put(c.JointCommand(self.seq, time.monotonic(), tuple(qdot), stop).encode())
        return time.monotonic()

    def stream(self, qdot, duration_s: float, period_s: float = 0.01, stop=False) -> float:
        """Commands every period for duration_s; the time of the last."""
        end = time.monotonic() + duration_s
        t = time.monotonic()
        while time.monotonic() < end:
            t = self.command(qdot, stop)
            time.sleep(period_s)
        return t


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2ctl")
    peer = sdk_peer()
    T = peer.types
    ctl_ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(TransportConfig.server(ctl_ep), role="server"))
    ctl_v, ctl_t = Controller(session, "itestctl"), Controller(session, "itestctl2")
    cmd_v, cmd_t, status = Stream(), Stream(), Stream()
    sdk = [peer.subscriber("/itest/ctl/velocity", F64, cmd_v, "itest_vel_driver"),
           peer.subscriber("/itest/ctl/trajectory", JT, cmd_t, "itest_traj_driver"),
           peer.subscriber("/itest/ctl/status", DA, status, "itest_ctl_monitor")]
    js_pub = peer.publisher("/itest/ctl/joint_states", JS, "itest_ctl_joints")
    goal_pub = peer.publisher("/itest/ctl/goal", PS, "itest_ctl_goal")
    twist_pub = peer.publisher("/itest/ctl/twist", TS, "itest_ctl_joystick")
    jog_pub = peer.publisher("/itest/ctl/jog", JJ, "itest_ctl_jog")
    common = ("--joint-topic", "/itest/ctl/joint_states", "--goal-topic", "/itest/ctl/goal")
    bv = Bridge(tmp / "velocity.log", ctl_ep, "itestctl", *common, "--command-topic", "/itest/ctl/velocity",
                "--twist-topic", "/itest/ctl/twist", "--jog-topic", "/itest/ctl/jog",
                "--status-topic", "/itest/ctl/status", "--joint-names", ",".join(DRIVER_V),
                "--command-timeout-s", "0.3")
    bt = Bridge(tmp / "trajectory.log", ctl_ep, "itestctl2", *common, "--command-type", "trajectory",
                "--command-topic", "/itest/ctl/trajectory", "--status-topic", "/itest/ctl/status2",
                "--joint-names", ",".join(DRIVER_T), "--trajectory-lead-s", str(LEAD_S),
                "--command-timeout-s", "0.3", "--twist-topic", "", "--jog-topic", "")
    world = dict(T=T, ctl_v=ctl_v, ctl_t=ctl_t, cmd_v=cmd_v, cmd_t=cmd_t, status=status, js_pub=js_pub,
                 goal_pub=goal_pub, twist_pub=twist_pub, jog_pub=jog_pub, bv=bv, bt=bt)
    stop = threading.Event()

    def joints():  # the robot's joint-state publisher, 50 Hz, names in an order of its own plus another robot's
        while not stop.wait(0.02):
            publish(js_pub, joint_state(T, ("tilt", "gripper", "telescope", "slew", "lift"),
                                        (Q[2], 0.5, Q[3], Q[0], Q[1])))

    world["joints_on"] = threading.Thread(target=joints, daemon=True)
    world["joints_on"].start()
    wait_until(lambda: ctl_v.states.items and ctl_t.states.items, 30, "joint states through both bridges")
    yield world
    stop.set()
    world["joints_on"].join(5)
    for e in (*sdk, js_pub, goal_pub, twist_pub, jog_pub):
        e.close()
    for b in (bv, bt):
        if b.proc.poll() is None:
            b.proc.kill()
    session.close()


def header(T, frame_id="", t_ns=None):
    t_ns = time.time_ns() if t_ns is None else t_ns
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                    frame_id=frame_id)


def joint_state(T, names, position, velocity=()):
    return T[JS](header=header(T), name=list(names), position=np.asarray(position, float),
                 velocity=np.asarray(velocity, float), effort=np.zeros(0))


def test_joint_states_reach_the_controller_by_name_in_its_order(loop):
    t0 = time.monotonic()
    wait_until(lambda: len(loop["ctl_v"].states.since(t0)) >= 5, 10, "states")
    for t, st in loop["ctl_v"].states.since(t0):
        assert st.q == pytest.approx(Q, abs=0)
        assert st.qdot == (0.0,) * 4
        assert 0.0 <= t - st.stamp_s < 0.5  # dated at the header stamp: as old as the transit, never newer


def test_commands_go_out_in_the_drivers_joint_order_on_its_topic_and_type(loop):
    qdot = (0.1, 0.2, 0.3, 0.4)  # model order
    t0 = time.monotonic()
    loop["ctl_v"].stream(qdot, 0.3)
    got = [m for _, m in loop["cmd_v"].since(t0) if np.any(m.data)]
    assert len(got) >= 10
    for m in got:
        assert list(m.data) == [0.4, 0.1, 0.3, 0.2]  # telescope, slew, tilt, lift


def test_a_stop_flag_goes_out_as_zeros_at_once_and_every_period_while_stopped(loop):
    ctl = loop["ctl_v"]
    ctl.stream((0.1, 0.2, 0.3, 0.4), 0.2)
    t_stop = ctl.command((0.1, 0.2, 0.3, 0.4), stop=True)  # the stop flag rules over the velocities it carries
    first = wait_until(lambda: loop["cmd_v"].since(t_stop), 2, "the stop's command")
    t_first, m = first[0]
    assert not np.any(m.data) and len(m.data) == 4
    assert t_first - t_stop < 0.1, "the zero came after the stop, not at once"  # the timeout is 0.3 s here
    time.sleep(0.25)  # no further commands, still inside the 0.3 s timeout: the watchdog repeats the stop
    after = loop["cmd_v"].since(t_stop)
    assert all(not np.any(x.data) for _, x in after)
    assert len(after) >= 8, f"{len(after)} zero commands in 0.25 s (period 0.01 s)"


def test_a_silent_controller_gives_zeros_after_the_timeout(loop):
    ctl = loop["ctl_v"]
    t_last = ctl.stream((0.1, 0.2, 0.3, 0.4), 0.2)
    time.sleep(0.6)
    after = loop["cmd_v"].since(t_last)
    zeros = [t for t, m in after if not np.any(m.data)]
    moving = [t for t, m in after if np.any(m.data)]
    assert zeros, "no zero command after the controller went silent"
    gap = zeros[0] - t_last
    assert 0.3 <= gap < 0.45, f"first zero {gap:.3f} s after the last command (timeout 0.3 s)"
    assert not moving or max(moving) < zeros[0]
    assert len(zeros) >= 10  # every period while silent
    ctl.stream((0.1, 0.2, 0.3, 0.4), 0.1)  # commands again: forwarded again
    assert np.any(loop["cmd_v"].items[-1][1].data)


def test_trajectory_points_lead_the_measured_position_and_a_stop_holds_it(loop):
    ctl = loop["ctl_t"]
    qdot = (0.1, -0.2, 0.3, 0.05)
    t0 = time.monotonic()
    ctl.stream(qdot, 0.2)
    moving = [m for _, m in loop["cmd_t"].since(t0) if np.any(m.points[0].velocities)]
    assert len(moving) >= 5
    perm = [MODEL.index(j) for j in DRIVER_T]
    for m in moving:
        assert list(m.joint_names) == list(DRIVER_T) and len(m.points) == 1
        p = m.points[0]
        assert list(p.velocities) == [qdot[i] for i in perm]
        assert list(p.positions) == pytest.approx([Q[i] + qdot[i] * LEAD_S for i in perm], abs=1e-12)
        assert p.time_from_start.sec == 0 and p.time_from_start.nanosec == int(LEAD_S * 1e9)
    t_stop = ctl.command(qdot, stop=True)
    held = wait_until(lambda: loop["cmd_t"].since(t_stop), 2, "the hold")
    time.sleep(0.1)
    held = loop["cmd_t"].since(t_stop)
    assert held[0][0] - t_stop < 0.1 and len(held) >= 3
    for _, m in held:
        assert list(m.points[0].positions) == [Q[i] for i in perm] and not np.any(m.points[0].velocities)


def test_a_goal_point_becomes_the_controllers_goal(loop):
    T = loop["T"]
    t0 = time.monotonic()
    P = T["geometry_msgs/msg/Point"]
    publish(loop["goal_pub"], T[PS](header=header(T, "world"), point=P(x=3.0, y=-0.5, z=1.25)))
    goals = wait_until(lambda: loop["ctl_v"].goals.since(t0), 5, "the goal")
    assert goals[0][1].p_world == (3.0, -0.5, 1.25) and goals[0][1].mode == c.MODE_AVOID


def twist_stamped(T, linear, angular=(0.0, 0.0, 0.0), frame_id="world", t_ns=None):
    V = T["geometry_msgs/msg/Vector3"]
    return T[TS](header=header(T, frame_id, t_ns), twist=T["geometry_msgs/msg/Twist"](
        linear=V(x=linear[0], y=linear[1], z=linear[2]), angular=V(x=angular[0], y=angular[1], z=angular[2])))


def joint_jog(T, names, velocities, displacements=()):
    return T[JJ](header=header(T), joint_names=list(names), displacements=np.asarray(displacements, float),
                 velocities=np.asarray(velocities, float), duration=0.0)


def test_servo_twists_and_joint_jogs_become_the_controllers_twist_and_jog(loop):
    """TwistStamped and JointJog (MoveIt Servo's types) from the SDK: the controller's Twist / Jog, dated by the
    header stamp (as old as the transit, never newer), a jog by its joint's name."""
    T, ctl = loop["T"], loop["ctl_v"]
    t0 = time.monotonic()
    publish(loop["twist_pub"], twist_stamped(T, (0.1, -0.05, 0.02), (0.0, 0.0, 0.3)))
    got = wait_until(lambda: ctl.twists.since(t0), 5, "the twist")
    t_rx, tw = got[0]
    assert tw.linear_m_s == (0.1, -0.05, 0.02) and tw.angular_rad_s == (0.0, 0.0, 0.3)
    assert tw.frame == "world" and tw.mode == "" and 0.0 <= t_rx - tw.stamp_s < 0.5
    publish(loop["twist_pub"], twist_stamped(T, (0.0, 0.1, 0.0), frame_id=""))  # empty frame_id: the world
    wait_until(lambda: len(ctl.twists.since(t0)) >= 2, 5, "the second twist")
    t_old = time.time_ns() - 200_000_000
    publish(loop["twist_pub"], twist_stamped(T, (0.0, 0.2, 0.0), t_ns=t_old))  # 0.2 s old: its age goes along
    t_rx, tw = wait_until(lambda: ctl.twists.since(t0)[2:], 5, "the old twist")[0]
    assert 0.2 <= t_rx - tw.stamp_s < 0.5
    publish(loop["jog_pub"], joint_jog(T, ["telescope"], [0.05]))
    t_rx, jog = wait_until(lambda: ctl.jogs.since(t0), 5, "the jog")[0]
    assert jog.joint == "telescope" and jog.velocity == 0.05 and 0.0 <= t_rx - jog.stamp_s < 0.5


def test_bad_teleoperation_messages_are_dropped_and_logged_once(loop):
    T, ctl = loop["T"], loop["ctl_v"]
    t0 = time.monotonic()
    for _ in range(3):
        publish(loop["twist_pub"], twist_stamped(T, (math.nan, 0.0, 0.0)))
        publish(loop["twist_pub"], twist_stamped(T, (0.1, 0.0, 0.0), frame_id="tool0"))
        publish(loop["jog_pub"], joint_jog(T, ["elbow"], [0.1]))  # the crane has no such joint
        publish(loop["jog_pub"], joint_jog(T, ["slew", "lift"], [0.1, 0.1]))  # one joint at a time
        publish(loop["jog_pub"], joint_jog(T, ["slew"], [], [0.1]))  # a displacement, not a velocity
        publish(loop["jog_pub"], joint_jog(T, ["slew"], [math.inf]))
        time.sleep(0.05)
    time.sleep(0.3)
    assert not ctl.twists.since(t0) and not ctl.jogs.since(t0)
    log = loop["bv"].log()
    for cause in ("twist_invalid", "twist_frame", "jog_joint", "jog_shape", "jog_invalid"):
        assert log.count(f"({cause};") == 1, (cause, log)
    assert loop["bv"].proc.poll() is None


def test_status_and_the_nearest_pair_go_out_as_diagnostics(loop):
    ctl = loop["ctl_v"]
    row = [math.nan] * len(c.TELEMETRY_FIELDS)
    ctl.pub_tel.put(c.Telemetry(seq=1, leg="", mode=c.MODE_AVOID, row=tuple(row), q=Q, qdot_cmd=(0.0,) * 4,
                                distances_m=(math.inf, 0.42, 0.9)).encode())
    time.sleep(0.1)
    t0 = time.monotonic()
    ctl.pub_status.put(c.Status(stamp_s=time.monotonic(), state=c.PROTECTIVE_STOP, reason="no answer from the server",
                                protective_stops=3).encode())
    got = wait_until(lambda: loop["status"].since(t0), 5, "the status")
    st = got[0][1].status[0]
    values = {kv.key: kv.value for kv in st.values}
    assert st.level == 2 and st.name == "clearance control: crane"  # ERROR
    assert values["state"] == "protective_stop" and values["reason"] == "no answer from the server"
    assert values["protective_stops"] == "3"
    assert values["nearest_pair"] == "#1" and float(values["nearest_distance_m"]) == pytest.approx(0.42)


def test_bad_messages_are_dropped_logged_once_and_the_node_survives(loop):
    T, pub, ctl = loop["T"], loop["js_pub"], loop["ctl_v"]
    P = T["geometry_msgs/msg/Point"]
    bad = [joint_state(T, ("slew", "lift", "tilt"), (0.0, 0.0, 0.0)),  # a joint missing
           joint_state(T, ("slew", "lift", "tilt", "telescope"), (9.0, math.nan, 0.0, 0.0)),  # NaN
           joint_state(T, ("slew", "lift", "tilt", "telescope"), (9.0, 0.0, 0.0, 0.0), (0.0, math.inf, 0.0, 0.0)),
           joint_state(T, ("slew", "slew", "lift", "tilt", "telescope"), (9.0, 9.0, 0.0, 0.0, 0.0))]  # twice
    t0 = time.monotonic()
    for _ in range(3):
        for m in bad:
            publish(pub, m)
        publish(loop["goal_pub"], T[PS](header=header(T, "camera"), point=P(x=1.0, y=0.0, z=0.0)))
        publish(loop["goal_pub"], T[PS](header=header(T, ""), point=P(x=math.nan, y=0.0, z=0.0)))
        time.sleep(0.05)
    ctl.command((0.1, 0.2, 0.3))  # the controller's command of the wrong length: zeros instead
    time.sleep(0.3)
    assert all(st.q == pytest.approx(Q, abs=0) for _, st in ctl.states.since(t0))  # no bad state got through
    assert len(ctl.states.since(time.monotonic() - 0.1)) >= 2  # and the good ones still do
    assert not ctl.goals.since(t0)
    log = loop["bv"].log()
    for cause in ("joint_state_missing", "joint_state_nonfinite", "joint_state_duplicate", "goal_frame", "goal_invalid",
                  "command_length"):
        assert log.count(f"({cause};") == 1, (cause, log)
    assert loop["bv"].proc.poll() is None


def test_the_bridges_stop_cleanly_with_their_counts(loop):
    stats = loop["bv"].stop()
    assert stats["dropped_by_cause"]["joint_state_missing"] == 3
    assert stats["dropped_by_cause"]["joint_state_nonfinite"] == 6
    assert stats["stop_commands"] >= 1 and stats["timeouts"] >= 1 and stats["goals_in"] >= 1
    assert stats["twists_in"] >= 3 and stats["jogs_in"] >= 1
    assert stats["dropped_by_cause"]["jog_shape"] == 6 and stats["dropped_by_cause"]["twist_frame"] == 3
    stats = loop["bt"].stop()
    assert stats["commands_out"] >= 5 and stats["safe_out"] >= 3
