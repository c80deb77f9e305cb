"""`clearance ros2-control`: the controller's Zenoh topics as ROS 2 topics (rmw_zenoh), for a ros2_control driver.

`clearance control` keeps its own keys (proto/control.py, ``clearance/<scene>/v1/crane/<robot>/<leaf>``); this
process maps them to and from a ROS 2 graph, as a node of its own:

In (ROS 2 -> controller):
- ``sensor_msgs/msg/JointState`` on ``--joint-topic``: the robot's joints picked by name (any order, other robots'
  joints ignored; ``--joint-name ROS=MODEL`` renames) into the controller's joint order, put as its ``state``. The
  state's age is the header stamp's (a stamp of 0 counts from receipt): the controller's own trust rule stops on a
  joint state that is too old. A message without every joint, with a NaN / inf position or velocity, or with names
  twice is dropped and logged once per cause.
- ``geometry_msgs/msg/PointStamped`` on ``--goal-topic``: the TCP goal in ``--world-frame`` (frame_id that or
  empty), put as the controller's ``goal`` (mode ``--goal-mode``).
- teleoperation, MoveIt Servo's message types (so a joystick pipeline made for Servo plugs in):
  ``geometry_msgs/msg/TwistStamped`` on ``--twist-topic`` (in ``--world-frame``, or empty), put as the controller's
  ``twist`` (linear m/s, angular rad/s); ``control_msgs/msg/JointJog`` on ``--jog-topic``, one joint by its ROS
  name with one velocity (rad/s, m/s; ``--joint-name`` renames), put as its ``jog``. Both dated by their header
  stamp as the joint states are (the controller's ``--command-timeout-s`` counts from it), in ``--teleop-mode``.
  A NaN, another frame, a jog naming a joint the robot has not, or more than one joint, or displacements
  instead of velocities: dropped and logged once per cause (the controller holds the robot when its command
  goes stale).

Out (controller -> ROS 2):
- the controller's ``command``, on ``--command-topic``, as ``std_msgs/msg/Float64MultiArray`` of joint velocities
  (``--command-type velocity``: ros2_control's JointGroupVelocityController) or as a one-point
  ``trajectory_msgs/msg/JointTrajectory`` (``--command-type trajectory``: a position-controlled arm's
  JointTrajectoryController): positions q + q̇ · lead, velocities q̇, time_from_start lead (``--trajectory-lead-s``),
  q the latest joint state. In the driver's joint order: ``--joint-names`` (default the model's).
- the controller's ``status`` as ``diagnostic_msgs/msg/DiagnosticArray`` on ``--status-topic`` (state, stop
  reason, the nearest pair from its telemetry).

The bridge is a safety hop too: a protective stop (the command's ``stop`` flag) goes out at once as zero velocity
(or a hold of the position measured when the stop began), and again every ``--period-s`` while it lasts; a command
stream silent for more than ``--command-timeout-s`` (or that never came) gives the same, every period, until
commands come again. A command the driver cannot take (wrong length, for trajectory no fresh joint state) is
never sent as it is: the bridge sends the zero / hold instead.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import threading
import time
from collections import deque
from typing import Any, Sequence

import numpy as np

from clearance.proto.config import TransportConfig, add_log_level_argument, add_transport_arguments, command_main
from clearance.proto.errors import InvalidInput
from clearance.proto.lifecycle import Lifecycle, add_realtime_argument, configure_logging
from clearance.server.ros2 import messages as rmsg
from clearance.server.ros2.bridge import CauseLog, robot_model
from clearance.server.ros2.rmw import STYLES, Ros2Node

log = logging.getLogger("clearance.server.ros2.control")

VELOCITY, TRAJECTORY = "velocity", "trajectory"
#: What a command with the stop flag becomes: zero velocity / a hold at once, or the controller's own stop ramp
#: (its stop-flagged commands, forwarded while each only brakes: no joint faster than, or reversing from, the last).
STOP_ZERO, STOP_RAMP = "zero", "ramp"
COMMAND_TYPES = (VELOCITY, TRAJECTORY)
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
JOINT_JOG = "control_msgs/msg/JointJog"
#: control_msgs/msg/JointJog (ros-controls/control_msgs), not among rosbags' core ROS 2 types: registered from this.
JOINT_JOG_MSG = """std_msgs/Header header
string[] joint_names
float64[] displacements
float64[] velocities
float64 duration
"""
ROS_TYPE_OF = {VELOCITY: FLOAT64_MULTI_ARRAY, TRAJECTORY: JOINT_TRAJECTORY}
#: Controller states -> DiagnosticStatus levels (a stop is an ERROR, a detour a WARN).
STATE_LEVELS = {"idle": rmsg.OK, "moving": rmsg.OK, "reached": rmsg.OK, "stalled": rmsg.WARN,
                "escaping": rmsg.WARN, "evading": rmsg.WARN, "protective_stop": rmsg.ERROR}


class JointOrder:
    """The model's joint vector (the controller's order) and the driver's: names and the permutation between them.

    model_joints : the model's joint names, the controller's order. driver_joints : the ROS names of the driver's
    joints in its order (a permutation of the model's joints after ``rename``; None: the model's order and names).
    rename : ROS joint name -> model joint name.
    """

    def __init__(self, model_joints: Sequence[str], driver_joints: Sequence[str] | None = None,
                 rename: dict[str, str] | None = None) -> None:
        self.map = rmsg.JointMap(model_joints, rename)
        self.model_joints = tuple(model_joints)
        back = {m: r for r, m in self.map.rename.items()}
        self.driver_joints = tuple(driver_joints) if driver_joints else tuple(back.get(j, j) for j in model_joints)
        as_model = [self.map.rename.get(n, n) for n in self.driver_joints]
        if sorted(as_model) != sorted(self.model_joints) or len(set(as_model)) != len(as_model):
            raise InvalidInput(f"--joint-names: expected each of the robot's joints once (ROS names; "
                               f"model joints {list(self.model_joints)}), got {list(self.driver_joints)}")
        self.model_index = {j: i for i, j in enumerate(self.model_joints)}
        self.to_driver_index = np.array([self.model_index[n] for n in as_model])

    def state(self, names: Sequence[str], position: Any, velocity: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(q, qdot) in the model's order from a JointState's fields; InvalidInput (cause in .cause) if unusable."""
        names = [self.map.rename.get(n, n) for n in names]
        pos = np.asarray(position, dtype=np.float64).reshape(-1)
        vel = np.asarray(velocity, dtype=np.float64).reshape(-1)
        if len(pos) != len(names) or len(vel) not in (0, len(names)):
            raise _bad("shape", f"JointState: expected one position (and none or one velocity) per name, got "
                                f"{len(names)} names, {len(pos)} positions, {len(vel)} velocities")
        if len(set(names)) != len(names):
            raise _bad("duplicate", f"JointState: expected each name once, got {list(names)}")
        where = {n: i for i, n in enumerate(names)}
        missing = [j for j in self.model_joints if j not in where]
        if missing:
            raise _bad("missing", f"JointState: expected every joint of the robot {list(self.model_joints)}, "
                                  f"missing {missing} (got {list(names)})")
        idx = np.array([where[j] for j in self.model_joints])
        q, qdot = pos[idx], (vel[idx] if len(vel) else np.zeros(len(idx)))
        if not (np.isfinite(q).all() and np.isfinite(qdot).all()):
            raise _bad("nonfinite", f"JointState: expected finite positions and velocities, got q {q.tolist()}, "
                                    f"qdot {qdot.tolist()}")
        return tuple(q.tolist()), tuple(qdot.tolist())

    def to_driver(self, v_model: Sequence[float]) -> list[float]:
        """A model-order vector in the driver's joint order."""
        return [float(v_model[i]) for i in self.to_driver_index]


def _bad(cause: str, message: str) -> InvalidInput:
    exc = InvalidInput(message)
    exc.cause = cause  # type: ignore[attr-defined]
    return exc


def _duration(types: Any, seconds: float) -> Any:
    ns = int(round(seconds * 1e9))
    return types.types["builtin_interfaces/msg/Duration"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def velocity_message(types: Any, qdot_driver: Sequence[float]) -> Any:
    """std_msgs/msg/Float64MultiArray of joint velocities (no layout: JointGroupVelocityController reads data)."""
    T = types.types
    return T[FLOAT64_MULTI_ARRAY](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                  data=np.asarray(qdot_driver, dtype=np.float64))


def trajectory_message(types: Any, joint_names: Sequence[str], positions: Sequence[float],
                       velocities: Sequence[float], lead_s: float, t_ns: int) -> Any:
    """A one-point trajectory_msgs/msg/JointTrajectory (stamp 0: JointTrajectoryController starts it at once)."""
    T = types.types
    point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.asarray(positions, dtype=np.float64), velocities=np.asarray(velocities, dtype=np.float64),
        accelerations=np.zeros(0), effort=np.zeros(0), time_from_start=_duration(types, lead_s))
    del t_ns  # a stamped header would make the controller wait for (or skip) a start time: stamp zero
    return T[JOINT_TRAJECTORY](header=rmsg.header(types, 0, ""), joint_names=list(joint_names), points=[point])


def status_message(types: Any, status: Any, robot: str, nearest: tuple[str, float] | None, t_ns: int) -> Any:
    """diagnostic_msgs/msg/DiagnosticArray with one status, ``clearance control: <robot>``, of a control.Status."""
    T = types.types
    KV = T["diagnostic_msgs/msg/KeyValue"]
    level = STATE_LEVELS.get(status.state, rmsg.WARN)
    text = status.state + (f": {status.reason}" if status.reason else "")
    values = [("state", status.state), ("reason", status.reason), ("leg", status.leg), ("mode", status.mode),
              ("error_m", f"{status.error_m:.6f}"), ("cycles", str(status.cycles)),
              ("deadline_misses", str(status.deadline_misses)), ("protective_stops", str(status.protective_stops)),
              ("evading_pair", status.evading_pair), ("time_to_contact_s", f"{status.time_to_contact_s:g}")]
    if nearest is not None:
        values += [("nearest_pair", nearest[0]), ("nearest_distance_m", f"{nearest[1]:.6f}")]
    st = T["diagnostic_msgs/msg/DiagnosticStatus"](level=level, name=f"clearance control: {robot}", message=text,
                                                   hardware_id=robot, values=[KV(key=k, value=v) for k, v in values])
    return T[rmsg.DIAGNOSTIC_ARRAY](header=rmsg.header(types, t_ns, ""), status=[st])


class CommandGate:
    """What goes to the driver: the controller's commands while they come and say go; zero / hold otherwise.

    Thread-safe: commands arrive on Zenoh's thread, the watchdog ticks on its own. ``send(kind, message)`` puts
    a ROS message. Times are time.monotonic() seconds.
    """

    def __init__(self, order: JointOrder, types: Any, send: Any, *, command_type: str, timeout_s: float,
                 lead_s: float, joint_timeout_s: float, causes: CauseLog, stop_command: str = STOP_ZERO) -> None:
        self.order, self.types, self.send = order, types, send
        self.stop_command = stop_command
        self.last_out = np.zeros(len(order.model_joints))  # the velocities last sent (model order; 0 after a safe)
        self.command_type, self.timeout_s, self.lead_s = command_type, timeout_s, lead_s
        self.joint_timeout_s, self.causes = joint_timeout_s, causes
        self.lock = threading.Lock()
        self.started_s = time.monotonic()
        self.last_command_s: float | None = None
        self.stopped = False  # the last command's stop flag
        self.q: tuple[float, ...] | None = None  # the latest joint state (model order) and its receipt
        self.q_at_s = -math.inf
        self.hold_q: tuple[float, ...] | None = None  # set while holding (trajectory): the position held
        self.counts = {"commands_in": 0, "commands_out": 0, "safe_out": 0, "stop_commands": 0, "timeouts": 0}
        self.silent = False

    def joint_state(self, q: tuple[float, ...], now_s: float) -> None:
        with self.lock:
            self.q, self.q_at_s = q, now_s

    def command(self, qdot: Sequence[float], stop: bool, now_s: float) -> None:
        """A controller command: forwarded, or (stop, wrong length, no joint state to place it) zero / hold."""
        with self.lock:
            self.counts["commands_in"] += 1
            self.last_command_s, self.stopped = now_s, bool(stop)
            if self.silent:
                self.silent = False
                log.info("ros2-control: commands arrive again: forwarded")
            if len(qdot) != len(self.order.model_joints) and not stop:
                self.causes.report("command_length", f"command: expected {len(self.order.model_joints)} joint "
                                                     f"velocities, got {len(qdot)}: zero / hold sent instead")
                return self._safe(now_s)
            if stop:
                self.counts["stop_commands"] += 1
                if not (self.stop_command == STOP_RAMP and self._braking(qdot)):
                    return self._safe(now_s)
            self._forward(qdot, now_s)

    def _braking(self, qdot: Sequence[float]) -> bool:
        """A stop ramp's step: every joint as fast as the last command sent or slower, in the same sense."""
        v = np.asarray(qdot, dtype=np.float64)
        if v.shape != self.last_out.shape or not np.isfinite(v).all():
            return False
        return bool(np.all((np.abs(v) <= np.abs(self.last_out) + 1e-12) & (v * self.last_out >= 0.0)))

    def tick(self, now_s: float) -> None:
        """The watchdog: zero / hold while stopped, or while the commands are silent beyond the timeout."""
        with self.lock:
            since = now_s - (self.last_command_s if self.last_command_s is not None else self.started_s)
            if since > self.timeout_s:
                if not self.silent:
                    self.silent = True
                    self.counts["timeouts"] += 1
                    log.warning("ros2-control: no command for %.3f s (> --command-timeout-s %g): zero / hold sent "
                                "every period until commands come", since, self.timeout_s)
                self._safe(now_s)
            elif self.stopped and not np.any(self.last_out):
                self._safe(now_s)  # (a stop ramp forwarded with --stop-command ramp is the controller's to send)

    def _forward(self, qdot: Sequence[float], now_s: float) -> None:
        v = self.order.to_driver(qdot)
        self.last_out = np.asarray(qdot, dtype=np.float64)
        if self.command_type == VELOCITY:
            self.hold_q = None
            self.counts["commands_out"] += 1
            return self.send(velocity_message(self.types, v))
        if self.q is None or now_s - self.q_at_s > self.joint_timeout_s:
            self.causes.report("no_joint_state", "trajectory command: no joint state within --joint-timeout-s to "
                                                 "place it: hold sent instead")
            return self._safe(now_s)
        self.hold_q = None
        q = self.order.to_driver(self.q)
        pos = [qi + vi * self.lead_s for qi, vi in zip(q, v)]
        self.counts["commands_out"] += 1
        self.send(trajectory_message(self.types, self.order.driver_joints, pos, v, self.lead_s, time.time_ns()))

    def _safe(self, now_s: float) -> None:
        """Zero velocity, or a hold of the position measured when the hold began (nothing to hold: nothing sent)."""
        n = len(self.order.model_joints)
        self.last_out = np.zeros(n)
        if self.command_type == VELOCITY:
            self.counts["safe_out"] += 1
            return self.send(velocity_message(self.types, [0.0] * n))
        if self.hold_q is None:
            if self.q is None:
                self.causes.note("hold_unknown", "hold: no joint state yet, no position to hold: nothing sent")
                return
            self.hold_q = tuple(self.order.to_driver(self.q))
        self.counts["safe_out"] += 1
        self.send(trajectory_message(self.types, self.order.driver_joints, self.hold_q, [0.0] * n, self.lead_s,
                                     time.time_ns()))


def scene_name_of(args: argparse.Namespace) -> str:
    """The key prefix's scene name: --scene-name, else the scene file's own name (the controller's rule)."""
    from clearance.server.scene import resolve_scene_path, scene_table

    if args.scene_name:
        return args.scene_name
    if not args.scene:
        return "paper"
    name = scene_table(resolve_scene_path(args.scene)).get("name")
    return name if isinstance(name, str) and name else "paper"


class ControlBridge(Lifecycle):
    """The `clearance ros2-control` process: a Zenoh session to the controller, a ROS 2 node, a watchdog thread."""

    process_name = "clearance ros2-control"
    _log = log

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = self.config = args  # (config.realtime: Lifecycle's --realtime)
        self.should_exit = threading.Event()
        self.causes = CauseLog()
        self.session: Any = None
        self._ros_session: Any = None
        self.node: Ros2Node | None = None
        self.gate: CommandGate | None = None
        self._declared: list[Any] = []
        self._thread: threading.Thread | None = None
        self._send_lock = threading.Lock()
        self.seq = 0
        self.pair_names: list[str] | None = None
        self._relearn = threading.Event()  # the pair names are to be asked of the server
        self._relearn.set()
        self.nearest: tuple[str, float] | None = None
        self.counts = {"joint_states_in": 0, "goals_in": 0, "status_in": 0, "twists_in": 0, "jogs_in": 0}
        self.hop_s: deque = deque(maxlen=10_000)  # controller command stamp -> its ROS message put, seconds

    def startup(self) -> None:
        import zenoh

        from clearance.proto.config import zenoh_config

        a = self.args
        configure_logging(a.log_level)
        check_positive(a.command_timeout_s, "--command-timeout-s")
        check_positive(a.period_s, "--period-s")
        check_positive(a.trajectory_lead_s, "--trajectory-lead-s")
        model = robot_model(a.scene, a.robot)
        rename = dict(_renames(a.joint_name))
        self.order = JointOrder(tuple(model.joint_names), a.joint_names.split(",") if a.joint_names else None, rename)
        self.scene_name = scene_name_of(a)
        self.session = zenoh.open(zenoh_config(TransportConfig.from_args(a), role="client"))
        self.node = Ros2Node(self._ros_side(), node=a.node_name, namespace=a.ros_namespace, domain_id=a.domain_id,
                             style=a.key_style, distro=a.ros_distro)
        self.gate = CommandGate(self.order, self.node.types, self._send, command_type=a.command_type,
                                timeout_s=a.command_timeout_s, lead_s=a.trajectory_lead_s,
                                joint_timeout_s=a.joint_timeout_s, causes=self.causes, stop_command=a.stop_command)
        self._declare()
        self._thread = threading.Thread(target=self._watchdog, name="clearance-ros2-control-watchdog", daemon=True)
        self._thread.start()
        threading.Thread(target=self._learn_pairs, name="clearance-ros2-control-pairs", daemon=True).start()
        log.info("clearance ros2-control: node %s%s (%s, domain %d) for robot %r of scene %r: %s -> state; %s -> "
                 "goal; command -> %s (%s, joints %s); status -> %s; timeout %g s; %s; ready",
                 self.node.namespace.rstrip("/") + "/", self.node.node, a.key_style, a.domain_id, a.robot,
                 self.scene_name, a.joint_topic, a.goal_topic, a.command_topic, ROS_TYPE_OF[a.command_type],
                 ",".join(self.order.driver_joints), a.status_topic, a.command_timeout_s, self.realtime_words())

    def _ros_side(self) -> Any:
        """The ROS graph's Zenoh session: its own when a --ros-* transport flag is given, else the controller's."""
        import zenoh

        from clearance.proto.config import zenoh_config

        a = self.args
        if not (a.ros_connect or a.ros_listen or a.ros_mode or a.ros_config):
            return self.session
        from_file = a.ros_config is not None
        tc = TransportConfig(mode=a.ros_mode, config_file=a.ros_config,
                             listen=tuple(a.ros_listen) if a.ros_listen else (None if from_file else ()),
                             connect=tuple(a.ros_connect) if a.ros_connect else (None if from_file else ()))
        self._ros_session = zenoh.open(zenoh_config(tc, role="client"))
        return self._ros_session

    def _key(self, leaf: str) -> str:
        from clearance.proto import control

        return control.crane_key(self.scene_name, self.args.robot, leaf)

    def _declare(self) -> None:
        from clearance.proto import control as c

        a, node = self.args, self.node
        mismatch = lambda what: self.causes.report("type_hash", what)  # noqa: E731
        self.pub_state = self.session.declare_publisher(self._key(c.STATE))
        self.pub_goal = self.session.declare_publisher(self._key(c.GOAL))
        self.pub_twist = self.session.declare_publisher(self._key(c.TWIST))
        self.pub_jog = self.session.declare_publisher(self._key(c.JOG))
        self._declared += [self.pub_state, self.pub_goal, self.pub_twist, self.pub_jog]
        for leaf, cb in ((c.COMMAND, self._on_command), (c.STATUS, self._on_status), (c.TELEMETRY, self._on_telemetry)):
            self._declared.append(self.session.declare_subscriber(self._key(leaf), cb))
        self.cmd_pub = node.publisher(a.command_topic, ROS_TYPE_OF[a.command_type], depth=1)
        self.status_pub = node.publisher(a.status_topic, rmsg.DIAGNOSTIC_ARRAY)
        node.subscription(a.joint_topic, rmsg.JOINT_STATE, self._on_joint_state, on_type_mismatch=mismatch)
        if a.goal_topic:
            node.subscription(a.goal_topic, POINT_STAMPED, self._on_goal, on_type_mismatch=mismatch)
        if a.twist_topic:
            node.subscription(a.twist_topic, TWIST_STAMPED, self._on_twist, on_type_mismatch=mismatch)
        if a.jog_topic:
            register_joint_jog(node.types)
            node.subscription(a.jog_topic, JOINT_JOG, self._on_jog, on_type_mismatch=mismatch)

    def _send(self, msg: Any) -> None:
        with self._send_lock:
            self.cmd_pub.publish(msg)

    # -------------------------------------------------------------- in
    def _on_joint_state(self, raw: bytes, info: Any) -> None:
        from clearance.proto import control as c

        now_mono, now_ns = time.monotonic(), time.time_ns()
        try:
            msg = self.node.decode(raw, rmsg.JOINT_STATE)
        except Exception as exc:
            return self.causes.report("joint_state_cdr", f"{self.args.joint_topic}: undecodable JointState ({exc})")
        try:
            q, qdot = self.order.state(msg.name, msg.position, msg.velocity)
        except InvalidInput as exc:
            return self.causes.report(f"joint_state_{getattr(exc, 'cause', 'bad')}", f"{self.args.joint_topic}: {exc}")
        stamp_ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        age_s = 0.0
        if self.args.state_stamp == "header" and stamp_ns > 0:
            age_s = max(0.0, (now_ns - stamp_ns) * 1e-9)  # a stamp from the future (clock skew) counts as new
        self.counts["joint_states_in"] += 1
        self.seq += 1
        self.gate.joint_state(q, now_mono)
        state = c.JointState(seq=self.seq, t_s=(stamp_ns or now_ns) * 1e-9, stamp_s=now_mono - age_s, q=q, qdot=qdot)
        self.pub_state.put(state.encode())

    def _on_goal(self, raw: bytes, info: Any) -> None:
        from clearance.proto import control as c

        a = self.args
        try:
            msg = self.node.decode(raw, POINT_STAMPED)
        except Exception as exc:
            return self.causes.report("goal_cdr", f"{a.goal_topic}: undecodable PointStamped ({exc})")
        if msg.header.frame_id not in ("", a.world_frame):
            return self.causes.report("goal_frame", f"{a.goal_topic}: expected a goal in frame {a.world_frame!r} "
                                                    f"(or ''), got frame_id {msg.header.frame_id!r}")
        try:
            goal = c.Goal(p_world=(float(msg.point.x), float(msg.point.y), float(msg.point.z)), mode=a.goal_mode,
                          leg=a.goal_leg)
        except InvalidInput as exc:
            return self.causes.report("goal_invalid", f"{a.goal_topic}: {exc}")
        self.counts["goals_in"] += 1
        self.pub_goal.put(goal.encode())

    def _stamp_s(self, hdr: Any, now_mono: float, now_ns: int) -> float:
        """A ROS header's stamp on this machine's monotonic clock (as the joint states': 0 counts from receipt)."""
        stamp_ns = int(hdr.stamp.sec) * 1_000_000_000 + int(hdr.stamp.nanosec)
        if self.args.state_stamp != "header" or stamp_ns <= 0:
            return now_mono
        return now_mono - max(0.0, (now_ns - stamp_ns) * 1e-9)

    def _on_twist(self, raw: bytes, info: Any) -> None:
        from clearance.proto import control as c

        a, now_mono, now_ns = self.args, time.monotonic(), time.time_ns()
        try:
            msg = self.node.decode(raw, TWIST_STAMPED)
        except Exception as exc:
            return self.causes.report("twist_cdr", f"{a.twist_topic}: undecodable TwistStamped ({exc})")
        if msg.header.frame_id not in ("", a.world_frame):
            return self.causes.report("twist_frame", f"{a.twist_topic}: expected a twist in frame {a.world_frame!r} "
                                                     f"(or ''), got frame_id {msg.header.frame_id!r}")
        lin, ang = msg.twist.linear, msg.twist.angular
        try:
            twist = c.Twist(self._stamp_s(msg.header, now_mono, now_ns), (float(lin.x), float(lin.y), float(lin.z)),
                            (float(ang.x), float(ang.y), float(ang.z)), mode=a.teleop_mode, leg=a.goal_leg)
        except InvalidInput as exc:
            return self.causes.report("twist_invalid", f"{a.twist_topic}: {exc}")
        self.counts["twists_in"] += 1
        self.pub_twist.put(twist.encode())

    def _on_jog(self, raw: bytes, info: Any) -> None:
        from clearance.proto import control as c

        a, now_mono, now_ns = self.args, time.monotonic(), time.time_ns()
        try:
            msg = self.node.decode(raw, JOINT_JOG)
        except Exception as exc:
            return self.causes.report("jog_cdr", f"{a.jog_topic}: undecodable JointJog ({exc})")
        names, v = list(msg.joint_names), list(msg.velocities)
        if len(names) != 1 or len(v) != 1:
            return self.causes.report("jog_shape", f"{a.jog_topic}: expected one joint with one velocity, got joints "
                                                   f"{names} and velocities {v} (displacements are not taken)")
        joint = self.order.map.rename.get(names[0], names[0])
        if joint not in self.order.model_joints:
            return self.causes.report("jog_joint", f"{a.jog_topic}: expected a joint of "
                                                   f"{list(self.order.driver_joints)}, got {names[0]!r}")
        try:
            jog = c.Jog(self._stamp_s(msg.header, now_mono, now_ns), joint, float(v[0]), mode=a.teleop_mode,
                        leg=a.goal_leg)
        except InvalidInput as exc:
            return self.causes.report("jog_invalid", f"{a.jog_topic}: {exc}")
        self.counts["jogs_in"] += 1
        self.pub_jog.put(jog.encode())

    def _on_command(self, sample: Any) -> None:
        from clearance.proto import control as c

        now = time.monotonic()
        try:
            cmd = c.JointCommand.decode(sample.payload.to_bytes())
        except Exception as exc:
            self.causes.report("command_decode", f"controller command: undecodable ({exc}): zero / hold sent")
            return self.gate.command((), True, now)
        self.gate.command(cmd.qdot, cmd.stop, now)
        self.hop_s.append(time.monotonic() - cmd.stamp_s)  # the controller's send to this put (one clock: one host)

    def _on_status(self, sample: Any) -> None:
        from clearance.proto import control as c

        try:
            st = c.Status.decode(sample.payload.to_bytes())
        except Exception as exc:
            return self.causes.report("status_decode", f"controller status: undecodable ({exc})")
        self.counts["status_in"] += 1
        self.status_pub.publish(status_message(self.node.types, st, self.args.robot, self.nearest, time.time_ns()))

    def _on_telemetry(self, sample: Any) -> None:
        """The nearest monitored pair of the cycle (the controller's distances, in the server's pair order)."""
        from clearance.proto import control as c

        try:
            tel = c.Telemetry.decode(sample.payload.to_bytes())
        except Exception as exc:
            return self.causes.report("telemetry_decode", f"controller telemetry: undecodable ({exc})")
        d = np.asarray(tel.distances_m, dtype=np.float64)
        if not len(d) or not np.isfinite(d).any():
            self.nearest = None
            return
        i = int(np.nanargmin(np.where(np.isfinite(d), d, np.inf)))
        names = self.pair_names
        if names is None or len(names) != len(d):  # not known yet, or the server's pairs changed: learn them again
            self._relearn.set()
            names = None
        self.nearest = (names[i] if names is not None else f"#{i}", float(d[i]))

    def _learn_pairs(self) -> None:
        """The server's monitored pairs, in its order (the order of the controller's distances): at start and
        whenever the telemetry's distances stop matching them."""
        from clearance.proto import keys
        from clearance.proto.messages import Empty, ObjectsReply
        from clearance.proto.rpc import Requester

        req = Requester(self.session, scene=self.scene_name, timeout_s=2.0)
        while not self.should_exit.is_set():
            if not self._relearn.wait(0.5):
                continue
            try:
                objs = ObjectsReply.decode(req.call(keys.objects(self.scene_name), Empty().encode()))
                self.pair_names = [f"{p.a}:{p.b}" for p in objs.pairs]
                self._relearn.clear()
            except Exception as exc:
                log.debug("ros2-control: the server's pairs: %s", exc)
            self.should_exit.wait(2.0)  # at most one objects request every 2 s

    # -------------------------------------------------------------- running
    def _watchdog(self) -> None:
        period = self.args.period_s
        next_t = time.monotonic()
        while not self.should_exit.is_set():
            next_t += period
            now = time.monotonic()
            if next_t < now:
                next_t = now + period
            try:
                self.gate.tick(now)
            except Exception:
                log.exception("clearance ros2-control: a watchdog tick failed")
            self.should_exit.wait(max(0.0, next_t - time.monotonic()))

    def serve_forever(self) -> None:
        while not self.should_exit.wait(0.5):
            pass

    def shutdown(self) -> None:
        self.should_exit.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._safe_last()
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        if self.node is not None:
            self.node.close()
        for s in (self._ros_session, self.session):
            if s is not None:
                s.close()
        hop = np.asarray(self.hop_s)
        summary = {**self.counts, **(self.gate.counts if self.gate else {}), "dropped_by_cause": self.causes.counts,
                   **{f"hop_p{p}_s": (float(np.percentile(hop, p)) if len(hop) else None) for p in (50, 99)},
                   "hop_max_s": float(hop.max()) if len(hop) else None, "hop_n": len(hop)}
        log.info("clearance ros2-control: %s", json.dumps(summary))
        if self.args.stats_out:
            with open(self.args.stats_out, "w") as f:
                json.dump(summary, f, indent=1)

    def _safe_last(self) -> None:
        """A last zero / hold on the way out: the driver must not keep the last velocity of a bridge that left."""
        try:
            with self.gate.lock:
                self.gate._safe(time.monotonic())
        except Exception as exc:
            log.debug("last zero / hold: %s", exc)


# ------------------------------------------------------------------ helpers
def register_joint_jog(types: Any) -> None:
    """control_msgs/msg/JointJog into a rosbags typestore (its CDR and RIHS01 hash from the definition)."""
    if JOINT_JOG in types.fielddefs:
        return
    from rosbags.typesys import get_types_from_msg

    types.register(get_types_from_msg(JOINT_JOG_MSG, JOINT_JOG))


def check_positive(v: float, flag: str) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise InvalidInput(f"{flag}: expected a number > 0, got {v}")


def _renames(items: list[str] | None) -> list[tuple[str, str]]:
    out = []
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise InvalidInput(f"--joint-name: expected ROS_NAME=MODEL_JOINT, got {item!r}")
        out.append((key, value))
    return out


# ------------------------------------------------------------------ the command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clearance.proto.control import MODE_AVOID, MODES

    t = parser.add_argument_group("ROS 2 topics")
    t.add_argument("--joint-topic", default="/joint_states", help="sensor_msgs/msg/JointState in (the robot's joints)")
    t.add_argument("--goal-topic", default="/clearance/goal",
                   help="geometry_msgs/msg/PointStamped TCP goals in ('' for none)")
    t.add_argument("--twist-topic", default="/servo_node/delta_twist_cmds",
                   help="geometry_msgs/msg/TwistStamped teleoperation in (Servo's topic; '' for none)")
    t.add_argument("--jog-topic", default="/servo_node/delta_joint_cmds",
                   help="control_msgs/msg/JointJog teleoperation in, one joint (Servo's topic; '' for none)")
    t.add_argument("--command-topic", default=None,
                   help="the driver's command topic (default /forward_velocity_controller/commands for velocity, "
                        "/joint_trajectory_controller/joint_trajectory for trajectory)")
    t.add_argument("--status-topic", default="/clearance/control_status",
                   help="diagnostic_msgs/msg/DiagnosticArray of the controller's status out")
    d = parser.add_argument_group("the driver")
    d.add_argument("--command-type", choices=COMMAND_TYPES, default=VELOCITY,
                   help="velocity: std_msgs/msg/Float64MultiArray (JointGroupVelocityController); trajectory: "
                        "one-point trajectory_msgs/msg/JointTrajectory (JointTrajectoryController, position-controlled "
                        "arms)")
    d.add_argument("--joint-names", default=None, metavar="A,B,...",
                   help="the driver's joints in its order, ROS names (default: the scene robot's joints in order)")
    d.add_argument("--joint-name", action="append", metavar="ROS_NAME=MODEL_JOINT", default=None,
                   help="a ROS joint name that differs from the model's joint name; repeatable")
    d.add_argument("--command-timeout-s", type=float, default=0.05,
                   help="no controller command for this long: zero velocity / hold every period (default 0.05 s)")
    d.add_argument("--stop-command", choices=(STOP_ZERO, STOP_RAMP), default=STOP_ZERO,
                   help="a protective stop: zero velocity / hold at once (zero), or the controller's stop ramp "
                        "forwarded while it only brakes, zero / hold otherwise and at its end (ramp)")
    d.add_argument("--period-s", type=float, default=0.01,
                   help="the watchdog's period: zero / hold re-sent this often while stopped or silent (default 0.01)")
    d.add_argument("--trajectory-lead-s", type=float, default=0.05,
                   help="trajectory: the point's time_from_start; positions q + qdot * lead (default 0.05 s)")
    d.add_argument("--joint-timeout-s", type=float, default=0.1,
                   help="trajectory: a joint state older than this cannot place a command (hold sent instead)")
    d.add_argument("--state-stamp", choices=("header", "receipt"), default="header",
                   help="the joint state's age for the controller: from its header stamp (0: receipt) or receipt")
    g = parser.add_argument_group("the controller")
    g.add_argument("--robot", default="crane", help="the controller's robot (its keys and its joint names)")
    g.add_argument("--scene", default=None, help="the scene file with the robot's model (default: the paper scene)")
    g.add_argument("--world-frame", default="world", help="the goals' frame_id (empty is taken as it too)")
    g.add_argument("--goal-mode", choices=MODES, default=MODE_AVOID, help="the mode of the goals put to the controller")
    g.add_argument("--goal-leg", default="ros2", help="the leg label of the goals and teleoperation (echoed in status)")
    g.add_argument("--teleop-mode", choices=("",) + tuple(MODES), default="",
                   help="the law of the twists and jogs put to the controller ('': the controller's --law)")
    add_graph_arguments(parser, node_default="clearance_control")
    parser.add_argument("--stats-out", metavar="FILE", default=None, help="write the counters here at exit")
    add_realtime_argument(parser)
    add_log_level_argument(parser)
    add_transport_arguments(parser)


def add_graph_arguments(parser: argparse.ArgumentParser, *, node_default: str, separate_session: bool = True) -> None:
    """The ROS 2 graph's flags: domain, key style, distribution, node name and namespace; with separate_session the
    --ros-* transport flags of a session of its own (else the process's one session is the graph's)."""
    r = parser.add_argument_group("ROS 2 graph (rmw_zenoh)")
    r.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID") or 0),
                   help="ROS_DOMAIN_ID, the first chunk of every key (default: $ROS_DOMAIN_ID or 0)")
    r.add_argument("--key-style", choices=STYLES, default="rmw_zenoh",
                   help="rmw_zenoh: ROS 2 nodes on rmw_zenoh_cpp; ros2dds: through zenoh-bridge-ros2dds")
    r.add_argument("--ros-distro", choices=("jazzy", "kilted"), default="kilted",
                   help="message definitions (type hashes) of this distribution")
    r.add_argument("--node-name", default=node_default, help="the node's name in `ros2 node list`")
    r.add_argument("--ros-namespace", default="/", help="the node's namespace (relative topics resolve in it)")
    if not separate_session:
        return
    r.add_argument("--ros-mode", choices=("peer", "client"), default=None,
                   help="a separate Zenoh session for the ROS graph, in this mode (default: the controller's session)")
    r.add_argument("--ros-connect", action="append", metavar="ENDPOINT", default=None,
                   help="the ROS graph's session connects here (e.g. rmw_zenohd's tcp/HOST:7447); repeatable")
    r.add_argument("--ros-listen", action="append", metavar="ENDPOINT", default=None,
                   help="the ROS graph's session listens here; repeatable")
    r.add_argument("--ros-config", metavar="FILE", default=None, help="Zenoh JSON5 config of the ROS graph's session")


def default_command_topic(command_type: str) -> str:
    """The command topic of the ros2_control controller of a command type, under its usual name."""
    return ("/forward_velocity_controller/commands" if command_type == VELOCITY
            else "/joint_trajectory_controller/joint_trajectory")


def run(args: argparse.Namespace) -> int:
    if args.command_topic is None:
        args.command_topic = default_command_topic(args.command_type)
    return ControlBridge(args).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance ros2-control", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
