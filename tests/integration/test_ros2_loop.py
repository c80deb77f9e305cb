"""The whole loop over ROS 2: `clearance ros2-sim` <-> `clearance ros2-control` <-> `clearance control` <->
`clearance serve`, every process real, on loopback; zenoh-ros2-sdk (ROBOTIS) as an independent ROS 2 peer that
sends the goal (PointStamped) and watches the driver's topics (JointState, Float64MultiArray).

The crane of the paper scene moves towards a goal half a metre to its side; then the controller is killed
(SIGKILL: no last word), and the bridge's watchdog must put zero velocity on the driver's topic once the
command stream is silent for --command-timeout-s; the simulated robot, which holds the last velocity as
ros2_control's JointGroupVelocityController does, comes to rest.
"""
from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh_ros2_sdk")

from ros2sdk import publish, sdk_peer  # noqa: E402

from clearance.controller.experiment.base.processes import Proc, free_port  # noqa: E402
from clearance.controller.law import solve_tcp_ik  # noqa: E402
from clearance.server.model.kinematics import DEFAULT_CRANE, tcp_position  # noqa: E402
from clearance.server.scene import scene_table  # noqa: E402

SCENE = "rosloop"
M = DEFAULT_CRANE
JOINTS = ("slew", "lift", "tilt", "telescope")
TIMEOUT_S = 0.05


class Stream:
    def __init__(self) -> None:
        self.items: list[tuple[float, object]] = []
        self.lock = threading.Lock()

    def __call__(self, msg) -> None:
        with self.lock:
            self.items.append((time.monotonic(), msg))

    def since(self, t0: float) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for t, m in self.items if t >= t0]


def wait_until(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "clearance.client.cli", *args]


@pytest.fixture
def loop(tmp_path):
    peer = sdk_peer()
    T = peer.types
    ep_srv, ep_ctl, ep_sim = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    a = math.radians(30)
    q0 = solve_tcp_ik(M, (2.5 * math.cos(a), 2.5 * math.sin(a), 1.0), (M.lower + M.upper) / 2)
    states, commands, status = Stream(), Stream(), Stream()
    subs = [peer.subscriber("/clearance/control_status", "diagnostic_msgs/msg/DiagnosticArray", status,
                            "itest_loop_status"),
            peer.subscriber("/joint_states", "sensor_msgs/msg/JointState", states, "itest_loop_monitor"),
            peer.subscriber("/forward_velocity_controller/commands", "std_msgs/msg/Float64MultiArray", commands,
                            "itest_loop_driver_monitor")]
    goal_pub = peer.publisher("/clearance/goal", "geometry_msgs/msg/PointStamped", "itest_loop_operator")
    procs = {
        "serve": Proc("serve", cli("serve", "--listen", ep_srv, "--scene-name", SCENE), tmp_path / "serve.log"),
        "sim": Proc("sim", cli("ros2-sim", "--listen", ep_sim, "--connect", peer.endpoint,
                               "--q0=" + ",".join(repr(float(x)) for x in q0)), tmp_path / "sim.log"),
        "control": Proc("control", cli("control", "--listen", ep_ctl, "--connect", ep_srv, "--scene-name", SCENE),
                        tmp_path / "control.log"),
        "bridge": Proc("bridge", cli("ros2-control", "--connect", ep_ctl, "--connect", ep_srv, "--scene-name", SCENE,
                                     "--ros-connect", ep_sim, "--ros-connect", peer.endpoint,
                                     "--command-timeout-s", str(TIMEOUT_S), "--stats-out",
                                     str(tmp_path / "bridge.json")), tmp_path / "bridge.log")}
    try:
        procs["serve"].start().wait_for_log("listening on", 60)
        for name in ("sim", "control", "bridge"):
            procs[name].start()
        procs["sim"].wait_for_log("; ready", 60)
        procs["bridge"].wait_for_log("; ready", 60)
        procs["control"].wait_for_log("clearance control: robot", 60)
        yield {"T": T, "q0": q0, "states": states, "commands": commands, "goal_pub": goal_pub, "procs": procs,
               "tmp": tmp_path, "status": status}
    finally:
        for p in procs.values():
            if p.proc is not None and p.proc.poll() is None:
                p.proc.send_signal(signal.SIGTERM)
        for p in procs.values():
            if p.proc is not None:
                try:
                    p.proc.wait(20)
                except Exception:
                    p.proc.kill()
        for e in (*subs, goal_pub):
            e.close()


def q_of(msg) -> np.ndarray:
    by = dict(zip(msg.name, np.asarray(msg.position, float)))
    return np.array([by[j] for j in JOINTS])


def start_moving(loop):
    """Send the goal over ROS 2 and wait until the TCP is half way to it; the goal (3,)."""
    T, states = loop["T"], loop["states"]
    wait_until(lambda: states.items, 20, "joint states from the simulated robot")
    goal = tcp_position(M, loop["q0"]) + [0.0, -0.5, 0.0]
    P, H, Time = T["geometry_msgs/msg/Point"], T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    t_ns = time.time_ns()
    msg = T["geometry_msgs/msg/PointStamped"](header=H(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                                       frame_id="world"), point=P(x=goal[0], y=goal[1], z=goal[2]))

    def moving():  # the controller's status through the bridge (DiagnosticArray): a one-shot goal put before the
        # controller's subscription reached the bridge's publisher is lost, so the operator sends it again
        for _, d in loop["status"].since(time.monotonic() - 0.3):
            if {kv.key: kv.value for kv in d.status[0].values}.get("state") in ("moving", "reached"):
                return True
        publish(loop["goal_pub"], msg)
        time.sleep(0.3)
        return False

    wait_until(moving, 30, "the controller moving to the goal (its status on ROS 2)")
    pairs = {f"{p['a']}:{p['b']}" for p in scene_table(None)["pairs"]}
    named = [v["nearest_pair"] for _, d in loop["status"].items
             if "nearest_pair" in (v := {kv.key: kv.value for kv in d.status[0].values})]
    assert all(n in pairs or n.startswith("#") for n in named), named
    print(f"nearest pairs in the status: {sorted(set(named))}")

    def error_m():
        return float(np.linalg.norm(tcp_position(M, q_of(states.items[-1][1])) - goal))

    try:
        wait_until(lambda: error_m() < 0.25, 30, "the TCP half way to the goal")  # moving: the loop is closed
    except AssertionError as exc:
        logs = {n: p.log()[-1500:] for n, p in loop["procs"].items()}
        raise AssertionError(f"{exc}: error {error_m():.3f} m; logs {logs}") from None
    assert [m for _, m in loop["commands"].since(time.monotonic() - 0.5) if np.any(m.data)], "no motion command"
    return goal


def assert_at_rest(loop):
    time.sleep(0.3)
    late = loop["states"].since(time.monotonic() - 0.1)
    assert late and all(not np.any(np.asarray(m.velocity)) for _, m in late), "the robot still moves"


def test_a_dead_controller_gives_zeros_on_the_drivers_topic_after_the_timeout(loop):
    commands = loop["commands"]
    start_moving(loop)
    ctl = loop["procs"]["control"].proc
    ctl.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    ctl.wait(10)
    first_zero = wait_until(lambda: [t for t, m in commands.since(t_kill) if not np.any(m.data)], 5, "zero commands")
    last_move = max([t for t, m in commands.items if np.any(m.data)])
    gap_s = first_zero[0] - last_move
    print(f"the last motion command to the first zero on the driver's topic: {1e3 * gap_s:.1f} ms "
          f"(--command-timeout-s {TIMEOUT_S})")
    assert TIMEOUT_S - 0.01 < gap_s < TIMEOUT_S + 0.05, f"zeros {1e3 * gap_s:.1f} ms after the last command"
    time.sleep(0.3)
    assert not any(np.any(m.data) for t, m in commands.since(first_zero[0]))
    assert len(commands.since(first_zero[0] + 0.01)) >= 10  # every period while silent (0.3 s: 30 periods)
    assert_at_rest(loop)


def test_a_dead_server_is_a_stop_that_reaches_the_driver_at_once(loop):
    """The server killed: the controller's trust rules stop (stop flag), the bridge sends zeros in that hop.
    Also measured: the hop's latency, the controller's command stamp to its arrival on the driver's topic."""
    import zenoh

    from clearance.proto import control as c
    from clearance.proto.config import TransportConfig, zenoh_config

    commands, ctl_cmds = loop["commands"], Stream()
    ep = loop["procs"]["control"].argv[loop["procs"]["control"].argv.index("--listen") + 1]
    session = zenoh.open(zenoh_config(TransportConfig.client(ep), role="client"))
    sub = session.declare_subscriber(c.crane_key(SCENE, "crane", c.COMMAND),
                                     lambda s: ctl_cmds(c.JointCommand.decode(s.payload.to_bytes())))
    try:
        start_moving(loop)
        t_moving = time.monotonic()
        time.sleep(0.5)
        loop["procs"]["serve"].proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        first_stop = wait_until(lambda: [(t, m) for t, m in ctl_cmds.since(t_kill) if m.stop], 5, "a stop")[0]
        time.sleep(0.3)
    finally:
        sub.undeclare()
        session.close()
    # the hop's latency over the motion commands: each matched to the driver's message by its values
    sent = {tuple(round(x, 12) for x in m.qdot): m.stamp_s for t, m in ctl_cmds.since(t_moving) if not m.stop}
    perm = list(range(4))
    lat = [t - sent[k] for t, m in commands.since(t_moving) if (k := tuple(round(float(m.data[i]), 12) for i in perm))
           in sent and any(k)]
    assert len(lat) >= 20
    p50, p99 = np.percentile(lat, [50, 99])
    print(f"controller command -> driver topic: p50 {1e3 * p50:.2f} ms, p99 {1e3 * p99:.2f} ms, max "
          f"{1e3 * max(lat):.2f} ms over {len(lat)} commands")
    after = commands.since(first_stop[1].stamp_s)  # (a motion command sent before the stop may still arrive)
    t_zero = next(t for t, m in after if not np.any(m.data))
    gap_s = t_zero - first_stop[1].stamp_s
    print(f"the controller's first stop command to the zero on the driver's topic: {1e3 * gap_s:.2f} ms")
    # (the figure includes this test process's own delivery at normal priority: 5-8 ms idle, up to ~30 ms on a
    # loaded 2-core machine; the bridge's reaction itself is immediate, tests/server/ros2/test_control_bridge.py)
    assert gap_s < 0.05, f"zero {1e3 * gap_s:.1f} ms after the stop"
    assert all(not np.any(m.data) for _, m in commands.since(t_zero)), "a motion command went out after the stop"
    assert "protective stop: no fresh distance answer" in loop["procs"]["control"].log()
    assert_at_rest(loop)
    bridge = loop["procs"]["bridge"].proc
    bridge.send_signal(signal.SIGTERM)
    assert bridge.wait(20) == 0
    stats = json.loads((loop["tmp"] / "bridge.json").read_text())
    print(f"the bridge's own hop (the controller's stamp -> the ROS put): p50 {1e3 * stats['hop_p50_s']:.2f} ms, "
          f"p99 {1e3 * stats['hop_p99_s']:.2f} ms, max {1e3 * stats['hop_max_s']:.2f} ms over {stats['hop_n']}")
    assert stats["stop_commands"] >= 1 and stats["hop_n"] >= 50
