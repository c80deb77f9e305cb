"""`clearance ros2-sim`: a simulated robot behind ROS 2 (rmw_zenoh), as a ros2_control driver shows it.

It publishes ``sensor_msgs/msg/JointState`` (``--joint-topic``, ``--rate-hz``, names ``--joint-names`` or the scene
robot's, stamped with the wall clock) and takes the commands `clearance ros2-control` sends, as the two ros2_control
controllers it stands in for do:

- ``--command-type velocity``: ``std_msgs/msg/Float64MultiArray`` of joint velocities in the joint order, as
  JointGroupVelocityController: the last command is held until the next one (that controller has no timeout of its
  own: a bridge that stops sending leaves the robot moving, which is why the bridge sends zeros);
- ``--command-type trajectory``: one-point ``trajectory_msgs/msg/JointTrajectory`` (joints by name), as
  JointTrajectoryController: each point replaces the last, the joints move linearly from where they are to its
  positions, arriving ``time_from_start`` after receipt, and stay there.

The joints are kinematic (no dynamics, no contact): velocities clipped to each joint's ``velocity_max``, positions to
its limits. A command of the wrong length, with NaN, or naming other joints is dropped and logged once per cause.
"""
from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from typing import Any, Sequence

import numpy as np

from clearance.proto.config import TransportConfig, add_log_level_argument, add_transport_arguments, command_main
from clearance.proto.errors import InvalidInput
from clearance.proto.lifecycle import Lifecycle, configure_logging
from clearance.server.ros2 import messages as rmsg
from clearance.server.ros2.bridge import CauseLog, robot_model
from clearance.server.ros2.control_bridge import (
    COMMAND_TYPES,
    ROS_TYPE_OF,
    VELOCITY,
    add_graph_arguments,
    check_positive,
    default_command_topic,
)
from clearance.server.ros2.rmw import Ros2Node

log = logging.getLogger("clearance.server.ros2.sim")


class KinematicJoints:
    """Joint positions (the published order) driven by a held velocity or a point to reach; thread-safe.

    lower, upper, v_max : (n,) limits in the published order (rad, m; rad/s, m/s).
    """

    def __init__(self, q0: Sequence[float], lower: Any, upper: Any, v_max: Any) -> None:
        self.q = np.array(q0, dtype=np.float64)
        self.lower, self.upper, self.v_max = (np.asarray(x, dtype=np.float64) for x in (lower, upper, v_max))
        self.qdot = np.zeros_like(self.q)  # held velocity (velocity mode)
        self.target: tuple[np.ndarray, np.ndarray, float, float] | None = None  # (from, to, t0, t1): trajectory
        self.lock = threading.Lock()

    def velocity(self, qdot: np.ndarray) -> None:
        with self.lock:
            self.qdot, self.target = np.clip(qdot, -self.v_max, self.v_max), None

    def point(self, positions: np.ndarray, after_s: float, now_s: float) -> None:
        with self.lock:
            self.qdot = np.zeros_like(self.q)
            self.target = (self.q.copy(), np.clip(positions, self.lower, self.upper), now_s, now_s + max(after_s, 0.0))

    def step(self, dt_s: float, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance by dt_s; (q, qdot) now."""
        with self.lock:
            q_prev = self.q.copy()
            if self.target is None:
                self.q = np.clip(self.q + self.qdot * dt_s, self.lower, self.upper)
            else:
                q_from, q_to, t0, t1 = self.target
                s = 1.0 if t1 <= t0 else min(max((now_s - t0) / (t1 - t0), 0.0), 1.0)
                want = q_from + (q_to - q_from) * s
                step = np.clip(want - self.q, -self.v_max * dt_s, self.v_max * dt_s)
                self.q = self.q + step
            return self.q.copy(), (self.q - q_prev) / dt_s if dt_s > 0 else np.zeros_like(self.q)


class RobotSim(Lifecycle):
    """The `clearance ros2-sim` process: a ROS 2 node, the joints, a publishing thread."""

    process_name = "clearance ros2-sim"
    _log = log

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.should_exit = threading.Event()
        self.causes = CauseLog()
        self.session: Any = None
        self.node: Ros2Node | None = None
        self._thread: threading.Thread | None = None
        self.counts = {"states_out": 0, "commands_in": 0}

    def startup(self) -> None:
        import zenoh

        from clearance.proto.config import zenoh_config

        a = self.args
        configure_logging(a.log_level)
        check_positive(a.rate_hz, "--rate-hz")
        model = robot_model(a.scene, a.robot)
        table = {j["name"]: j for j in model.joint_table()}
        self.names = tuple(a.joint_names.split(",")) if a.joint_names else tuple(model.joint_names)
        if sorted(self.names) != sorted(model.joint_names):
            raise InvalidInput(f"--joint-names: expected each of the robot's joints once {list(model.joint_names)}, "
                               f"got {list(self.names)}")
        lo, hi = (np.array([table[n][k] for n in self.names], dtype=np.float64) for k in ("lower", "upper"))
        vmax = np.array([table[n]["velocity_max"] or np.inf for n in self.names], dtype=np.float64)
        q0 = (lo + hi) / 2 if a.q0 is None else np.array([float(x) for x in a.q0.split(",")])
        if q0.shape != lo.shape or not np.isfinite(q0).all():
            raise InvalidInput(f"--q0: expected {len(lo)} finite numbers (in the --joint-names order), got {a.q0!r}")
        self.joints = KinematicJoints(np.clip(q0, lo, hi), lo, hi, vmax)
        self.session = zenoh.open(zenoh_config(TransportConfig.from_args(a), role="client"))
        self.node = Ros2Node(self.session, node=a.node_name, namespace=a.ros_namespace, domain_id=a.domain_id,
                             style=a.key_style, distro=a.ros_distro)
        self.pub = self.node.publisher(a.joint_topic, rmsg.JOINT_STATE)
        self.node.subscription(a.command_topic, ROS_TYPE_OF[a.command_type], self._on_command, depth=1,
                               on_type_mismatch=lambda what: self.causes.report("type_hash", what))
        self._thread = threading.Thread(target=self._publish_loop, name="clearance-ros2-sim", daemon=True)
        self._thread.start()
        log.info("clearance ros2-sim: robot %r, joints %s at %s; %s on %s; %s -> %s at %g Hz; ready", a.robot,
                 ",".join(self.names), np.round(self.joints.q, 4).tolist(), ROS_TYPE_OF[a.command_type],
                 a.command_topic, rmsg.JOINT_STATE, a.joint_topic, a.rate_hz)

    def _on_command(self, raw: bytes, info: Any) -> None:
        a, now = self.args, time.monotonic()
        try:
            msg = self.node.decode(raw, ROS_TYPE_OF[a.command_type])
        except Exception as exc:
            return self.causes.report("cdr", f"{a.command_topic}: undecodable command ({exc})")
        try:
            if a.command_type == VELOCITY:
                self.joints.velocity(self._checked(np.asarray(msg.data, dtype=np.float64), "data"))
            else:
                names = list(msg.joint_names)
                if sorted(names) != sorted(self.names) or len(msg.points) != 1:
                    raise InvalidInput(f"JointTrajectory: expected one point for the joints {list(self.names)}, got "
                                       f"{len(msg.points)} point(s) for {names}")
                p = msg.points[0]
                pos = self._checked(np.asarray(p.positions, dtype=np.float64), "positions")
                by_name = dict(zip(names, pos.tolist()))
                after = p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
                self.joints.point(np.array([by_name[n] for n in self.names]), after, now)
        except InvalidInput as exc:
            return self.causes.report(str(exc).split(":", 1)[0], f"{a.command_topic}: {exc}")
        self.counts["commands_in"] += 1

    def _checked(self, v: np.ndarray, what: str) -> np.ndarray:
        if v.shape != (len(self.names),) or not np.isfinite(v).all():
            raise InvalidInput(f"{what}: expected {len(self.names)} finite numbers, got {v.tolist()}")
        return v

    def _publish_loop(self) -> None:
        T = self.node.types.types
        period = 1.0 / self.args.rate_hz
        last = next_t = time.monotonic()
        while not self.should_exit.is_set():
            next_t += period
            now = time.monotonic()
            q, qdot = self.joints.step(now - last, now)
            last = now
            self.pub.publish(T[rmsg.JOINT_STATE](header=rmsg.header(self.node.types, time.time_ns(), ""),
                                                 name=list(self.names), position=q, velocity=qdot, effort=np.zeros(0)))
            self.counts["states_out"] += 1
            self.should_exit.wait(max(0.0, next_t - time.monotonic()))

    def serve_forever(self) -> None:
        while not self.should_exit.wait(0.5):
            pass

    def shutdown(self) -> None:
        self.should_exit.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.node is not None:
            self.node.close()
        if self.session is not None:
            self.session.close()
        log.info("clearance ros2-sim: %s", json.dumps({**self.counts, "dropped_by_cause": self.causes.counts}))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="crane", help="the scene's robot simulated (its joints and limits)")
    parser.add_argument("--scene", default=None,
                        help="the scene file with the robot's model (default: the paper scene)")
    parser.add_argument("--joint-names", default=None, metavar="A,B,...",
                        help="the joints in the published (and velocity command) order (default: the model's)")
    parser.add_argument("--q0", default=None, metavar="Q,Q,...",
                        help="the start position in the --joint-names order (default: the middle of each range)")
    parser.add_argument("--joint-topic", default="/joint_states", help="sensor_msgs/msg/JointState out")
    parser.add_argument("--command-type", choices=COMMAND_TYPES, default=VELOCITY,
                        help="velocity: Float64MultiArray (a JointGroupVelocityController); trajectory: "
                             "JointTrajectory (a JointTrajectoryController)")
    parser.add_argument("--command-topic", default=None, help="the commands in (default: the ros2_control controller's "
                                                              "topic of the command type, as `clearance ros2-control`)")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="joint states published per second")
    add_graph_arguments(parser, node_default="clearance_robot_sim", separate_session=False)
    add_log_level_argument(parser)
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.command_topic is None:
        args.command_topic = default_command_topic(args.command_type)
    return RobotSim(args).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance ros2-sim", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
