"""`clearance ros2-sim` driven by zenoh-ros2-sdk (ROBOTIS) as ros2_control's clients would drive it, on loopback.

Oracle: the kinematics the commands imply (a held velocity integrates to q0 + v t; a one-point trajectory is reached
at its time_from_start and held), read from the JointStates it publishes.
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh_ros2_sdk")

from ros2sdk import publish, sdk_peer  # noqa: E402

JOINTS = ("tilt", "slew", "telescope", "lift")  # published in an order of its own
Q0 = (-1.0, 0.2, 0.3, 0.5)


class Sim:
    def __init__(self, log_path, *args):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "clearance.client.cli", "ros2-sim", "--connect",
                                      sdk_peer().endpoint, "--joint-names", ",".join(JOINTS),
                                      "--q0=" + ",".join(map(str, Q0)), *args],
                                     stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while "; ready" not in self.log():
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log()
            time.sleep(0.05)

    def log(self):
        return self.log_path.read_text(errors="replace")

    def stop(self):
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(20) == 0, self.log()
        self._log.close()


class Latest:
    def __init__(self):
        self.msgs = []
        self.lock = threading.Lock()

    def __call__(self, m):
        with self.lock:
            self.msgs.append((time.monotonic(), m))

    def q(self):
        with self.lock:
            t, m = self.msgs[-1]
        assert list(m.name) == list(JOINTS)
        return t, np.asarray(m.position, float)


def wait_until(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


@pytest.fixture
def peer():
    return sdk_peer()


def test_a_velocity_command_is_held_and_integrated_and_bad_ones_are_dropped(tmp_path, peer):
    states = Latest()
    sub = peer.subscriber("/itest/sim_v/joint_states", "sensor_msgs/msg/JointState", states, "itest_sim_v_monitor")
    pub = peer.publisher("/itest/sim_v/cmd", "std_msgs/msg/Float64MultiArray", "itest_sim_v_driver")
    sim = Sim(tmp_path / "sim.log", "--joint-topic", "/itest/sim_v/joint_states", "--command-topic", "/itest/sim_v/cmd")
    try:
        wait_until(lambda: states.msgs, 20, "joint states")
        _, q = states.q()
        assert q.tolist() == pytest.approx(Q0, abs=0)
        T = peer.types
        F = T["std_msgs/msg/Float64MultiArray"]
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        v = np.array([0.1, -0.05, 0.02, 0.0])  # in the published order; within every velocity_max
        for bad in (np.array([0.1, 0.1]), np.array([math.nan, 0.0, 0.0, 0.0])):
            publish(pub, F(layout=layout, data=bad))
        time.sleep(0.3)
        assert states.q()[1].tolist() == pytest.approx(Q0, abs=0)  # dropped: still where it started
        wait_until(lambda: sim.log().count("dropped") >= 1, 5, "the drop logged")
        publish(pub, F(layout=layout, data=v))
        wait_until(lambda: np.any(states.q()[1] != np.asarray(Q0)), 5, "motion")
        t0, q0 = states.q()
        time.sleep(0.5)
        t1, q1 = states.q()
        assert (q1 - q0).tolist() == pytest.approx((v * (t1 - t0)).tolist(), abs=0.02 * 0.1)  # held, integrated
        publish(pub, F(layout=layout, data=np.zeros(4)))
        time.sleep(0.2)
        _, qa = states.q()
        time.sleep(0.2)
        assert states.q()[1].tolist() == qa.tolist()  # zero: at rest
    finally:
        sim.stop()
        sub.close()
        pub.close()
    assert "expected 4 finite numbers" in sim.log()


def test_a_trajectory_point_is_reached_at_its_time_and_held(tmp_path, peer):
    states = Latest()
    sub = peer.subscriber("/itest/sim_t/joint_states", "sensor_msgs/msg/JointState", states, "itest_sim_t_monitor")
    pub = peer.publisher("/itest/sim_t/traj", "trajectory_msgs/msg/JointTrajectory", "itest_sim_t_driver")
    sim = Sim(tmp_path / "sim.log", "--command-type", "trajectory", "--joint-topic", "/itest/sim_t/joint_states",
              "--command-topic", "/itest/sim_t/traj")
    try:
        wait_until(lambda: states.msgs, 20, "joint states")
        T = peer.types
        Pt, Dur = T["trajectory_msgs/msg/JointTrajectoryPoint"], T["builtin_interfaces/msg/Duration"]
        H, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]

        def traj(names, positions, after_s):
            ns = int(after_s * 1e9)
            p = Pt(positions=np.asarray(positions, float), velocities=np.zeros(0), accelerations=np.zeros(0),
                   effort=np.zeros(0), time_from_start=Dur(sec=ns // 10**9, nanosec=ns % 10**9))
            return T["trajectory_msgs/msg/JointTrajectory"](header=H(stamp=Time(sec=0, nanosec=0), frame_id=""),
                                                            joint_names=list(names), points=[p])

        publish(pub, traj(("tilt", "slew", "boom", "lift"), (0.0,) * 4, 0.1))  # a joint it does not have
        time.sleep(0.3)
        assert states.q()[1].tolist() == pytest.approx(Q0, abs=0)
        # by name, in another order: slew 0.2 -> 0.25, lift 0.5 -> 0.45 in 0.5 s (within velocity_max 0.3 / 0.2)
        target = {"lift": 0.45, "slew": 0.25, "tilt": -1.0, "telescope": 0.3}
        t_sent = time.monotonic()
        publish(pub, traj(tuple(target), tuple(target.values()), 0.5))
        want = np.array([target[j] for j in JOINTS])
        wait_until(lambda: np.allclose(states.q()[1], want, atol=1e-9), 5, "the point reached")
        t_reached = states.q()[0]
        assert 0.4 < t_reached - t_sent < 0.7, f"reached {t_reached - t_sent:.3f} s after sending (0.5 s asked)"
        time.sleep(0.3)
        assert np.allclose(states.q()[1], want, atol=1e-9)  # held
    finally:
        sim.stop()
        sub.close()
        pub.close()
    assert "expected one point for the joints" in sim.log()
