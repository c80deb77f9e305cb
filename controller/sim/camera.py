"""`clearance camera-sim`: a simulated depth camera beside a simulated arm, a person walking by, over rmw_zenoh.

The true scene, rendered at ``--rate-hz`` (30) as ``--width`` x 3/4 of it pixels
(640 x 480), 1 cm depth noise (server/scan/depth_render.py: rays cast against
exact solids): the scene file's world solids (the table, the box, the post), a
floor, the arm's collision primitives at the simulator's joint state (the
``state`` topic of `clearance sim`, clearance.proto.control), and a person
walking into the arm's workspace and out (controller/sim/person.py, seeded).
Each frame is what the camera saw at the instant of the newest joint state: the
arm at that q, the person where they were then, stamped with that instant (the
state's monotonic stamp on the wall clock, as ROS stamps are).

Out, on the ROS 2 graph (rmw_zenoh, as `clearance ros2` consumes it):
``sensor_msgs/msg/Image`` 16UC1 millimetres on ``--depth-topic`` with its
``sensor_msgs/msg/CameraInfo`` beside it (every frame), and, with
``--joint-topic``, each simulator state again as ``sensor_msgs/msg/JointState``
(the same stamp convention), so the bridge self-filters the frames at their
stamps. Nothing of the person reaches the server but these frames.

``--truth-out FILE``: one JSON line per frame: its stamp, the person's time and
place, the true signed distance person-to-arm (python-fcl on the exact shapes)
and the link it is to (over every link, and over the links a joint moves), the
joints, and (at most 5 times a second) how many pixels show the person and the
arm: the ground truth of a report's panel.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clearance.proto.config import TransportConfig, add_transport_arguments, command_main, env, zenoh_config
from clearance.proto.lifecycle import Lifecycle, configure_logging

log = logging.getLogger("clearance.controller.sim.camera")

EYE_M, TARGET_M = (2.4, 1.6, 1.4), (0.3, -0.3, -0.1)
F_PX_AT_640 = 525.0  # a Kinect-class depth camera: 62 degrees across
#: The truth record counts the person's and the arm's pixels at most this often (two more casts a frame).
PIXELS_HZ = 5.0


@dataclass(frozen=True)
class CameraSimConfig:
    """What `clearance camera-sim` is told (see add_arguments for each field's meaning)."""

    scene_path: str | None = None
    scene_name: str = "paper"
    robot: str = "iiwa"
    width: int = 640
    rate_hz: float = 30.0
    noise_m: float = 0.01
    eye_m: tuple[float, float, float] = EYE_M
    target_m: tuple[float, float, float] = TARGET_M
    floor_z_m: float = -0.76
    seed: int = 0
    person_t0_unix_s: float | None = None
    person_delay_s: float = 2.0
    depth_topic: str = "/camera/depth/image_rect_raw"
    camera_info_topic: str | None = None
    joint_topic: str = "/joint_states"
    frame_id: str = "camera_depth_optical_frame"
    truth_out: str | None = None
    transport: TransportConfig = field(default_factory=TransportConfig)
    ros_transport: TransportConfig | None = None


class CameraScene:
    """The camera's true scene: static solids, the arm's pieces (posed per frame), the person.

    setup : controller.arm_scene.ArmSetup. person : controller.sim.person.Person.
    """

    def __init__(self, setup: Any, person: Any, cfg: CameraSimConfig) -> None:
        from clearance.server.model.urdf import load_urdf
        from clearance.server.scan.depth_image import Camera
        from clearance.server.scan.depth_render import DepthCamera, look_at
        from clearance.server.scan.selffilter import urdf_pieces

        self.setup, self.person = setup, person
        self.pieces = urdf_pieces(load_urdf(setup.urdf_path, package_paths=setup.package_paths))
        h, f = cfg.width * 3 // 4, F_PX_AT_640 * cfg.width / 640
        self.camera = Camera(cfg.width, h, f, f, (cfg.width - 1) / 2, (h - 1) / 2, cfg.frame_id)
        self.depth = DepthCamera(self.camera, look_at(cfg.eye_m, cfg.target_m), noise_m=cfg.noise_m)
        self.depth.static(static_solids(setup, cfg.floor_z_m))

    def arm_solids(self, q: Any) -> list[Any]:
        from clearance.server.scan.depth_render import Solid

        P = self.setup.kin.link_poses(q)
        return [Solid(p.kind, p.dims, P[p.link] @ p.T_link_piece) for p in self.pieces]

    def render(self, t_s: float, q: Any, rng: np.random.Generator) -> np.ndarray:
        """(h, w) float32 depth, metres, NaN for no return: the scene at person time t_s, the arm at q."""
        return self.depth.render(self.arm_solids(q) + self.person.solids(t_s), rng)

    def pixels(self, t_s: float, q: Any) -> tuple[int, int]:
        """(pixels showing the person, pixels showing the arm), noise-free."""
        static = self.depth.static_depth
        arm = self.depth.cast(self.arm_solids(q))
        person = self.depth.cast(self.person.solids(t_s))
        near = np.minimum(static, np.minimum(arm, person))
        return int(np.count_nonzero(np.isfinite(person) & (person <= near))), \
            int(np.count_nonzero(np.isfinite(arm) & (arm <= near) & (arm < person)))


def static_solids(setup: Any, floor_z_m: float) -> list[Any]:
    """The scene's world solids (boxes, upright cylinders) and a floor at floor_z_m, as depth_render Solids."""
    from clearance.server.scan.depth_render import Solid
    from clearance.server.scan.selffilter import BOX, CYLINDER

    out = []
    for solids in setup.world.values():
        for s in solids:
            if s.kind == "box":
                out.append(Solid(BOX, tuple(0.5 * float(x) for x in s.size_m), s.T_world_solid))
            else:
                out.append(Solid(CYLINDER, (float(s.radius_m), 0.5 * float(s.height_m), 0.0), s.T_world_solid))
    floor = np.eye(4)
    floor[:3, 3] = (0.0, 0.0, floor_z_m - 0.005)
    return [*out, Solid(BOX, (6.0, 6.0, 0.005), floor)]


class CameraSim(Lifecycle):
    """The camera process: the simulator's state in, frames (and joint states) out on the ROS 2 graph."""

    process_name = "clearance camera-sim"
    _log = log

    def __init__(self, config: CameraSimConfig) -> None:
        self.config = config
        self.should_exit = threading.Event()
        self.session: Any = None
        self.ros_session: Any = None
        self.node: Any = None
        self._sub: Any = None
        self._state: tuple[np.ndarray, int] | None = None  # (q, wall-clock ns of the state)
        self._lock = threading.Lock()
        self.frames = 0
        self.stale = 0
        self._truth_file: Any = None

    def startup(self) -> None:
        from clearance.controller.arm_scene import load_arm, resolve_scene
        from clearance.controller.sim.person import PersonTruth, walk_in_and_out
        from clearance.server.scene import scene_table

        cfg = self.config
        path = resolve_scene(cfg.scene_path or "iiwa_table")
        self.setup = load_arm(scene_table(path), cfg.robot, path, with_self_pairs=False)
        # the person's clock: given, or set by the first frame (--person-delay-s after it)
        self.person_t0_ns = None if cfg.person_t0_unix_s is None else int(round(cfg.person_t0_unix_s * 1e9))
        self.person = walk_in_and_out(np.random.default_rng(cfg.seed))
        self.scene = CameraScene(self.setup, self.person, cfg)
        self.truth = PersonTruth(self.setup, self.person) if cfg.truth_out else None
        if cfg.truth_out:
            self._truth_file = open(cfg.truth_out, "w")
        self._open_sessions()
        self._declare()
        log.info("clearance camera-sim: %d x %d at %g Hz of robot %r, person %s at %.2f m/s (seed %d); frame %s",
                 self.scene.camera.width, self.scene.camera.height, cfg.rate_hz, cfg.robot,
                 np.round(self.person.waypoints_xy_m, 2).tolist(), self.person.speed_m_s, cfg.seed, self.frame_pose())

    def frame_pose(self) -> str:
        """The camera's pose as `clearance ros2 --frame-pose` takes it."""
        from scipy.spatial.transform import Rotation

        T = self.scene.depth.T_world_camera
        xyzq = [*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()]
        return f"{self.config.frame_id}=" + ",".join(f"{v:.17g}" for v in xyzq)

    def _open_sessions(self) -> None:
        import zenoh

        from clearance.proto.session import open_session

        cfg = self.config
        self.session = open_session(cfg.transport, role="client")
        self.ros_session = self.session
        if cfg.ros_transport is not None:
            self.ros_session = zenoh.open(zenoh_config(cfg.ros_transport, role="client"))

    def _declare(self) -> None:
        from clearance.proto import control
        from clearance.server.ros2 import messages as rmsg
        from clearance.server.ros2.rmw import Ros2Node

        cfg = self.config
        self.node = Ros2Node(self.ros_session, node="camera_sim")
        self.images = self.node.publisher(cfg.depth_topic, rmsg.IMAGE)
        info_topic = cfg.camera_info_topic or cfg.depth_topic.rsplit("/", 1)[0] + "/camera_info"
        self.infos = self.node.publisher(info_topic, rmsg.CAMERA_INFO)
        self.joints = self.node.publisher(cfg.joint_topic, rmsg.JOINT_STATE) if cfg.joint_topic else None
        self._wall_minus_mono_ns = time.time_ns() - time.monotonic_ns()
        key = control.crane_key(cfg.scene_name, cfg.robot, control.STATE)
        self._sub = self.session.declare_subscriber(key, self._on_state)

    def _on_state(self, sample: Any) -> None:
        from clearance.proto import control
        from clearance.server.ros2.messages import header

        try:
            st = control.JointState.decode(sample.payload.to_bytes())
        except Exception as exc:  # a bad state is dropped: the frames keep the last good one
            log.warning("clearance camera-sim: dropped a bad state: %s", exc)
            return
        t_ns = int(round(st.stamp_s * 1e9)) + self._wall_minus_mono_ns
        q = np.asarray(st.q, dtype=np.float64)
        with self._lock:
            self._state = (q, t_ns)
        if self.joints is not None:
            T = self.node.types.types
            self.joints.publish(T["sensor_msgs/msg/JointState"](
                header=header(self.node.types, t_ns, ""), name=list(self.setup.kin.joint_names), position=q,
                velocity=np.asarray(st.qdot, dtype=np.float64), effort=np.zeros(0)))

    def serve_forever(self) -> None:
        period = 1.0 / self.config.rate_hz
        rng = np.random.default_rng(self.config.seed + 1)
        next_t = time.monotonic()
        last_ns = None
        log.info("clearance camera-sim: waiting for the simulator's state")
        while not self.should_exit.is_set():
            with self._lock:
                state = self._state
            if state is not None and state[1] != last_ns:  # a frame is the scene at a state's instant: a new one
                last_ns = state[1]
                if self.person_t0_ns is None:
                    self.person_t0_ns = last_ns + int(round(self.config.person_delay_s * 1e9))
                    log.info("clearance camera-sim: first frame; the person starts walking at t0 %.6f unix s",
                             self.person_t0_ns * 1e-9)
                self.publish_frame(*state, rng)
            elif state is not None:
                self.stale += 1  # no state since the last frame (the simulator stalled): no frame
            next_t = max(next_t + period, time.monotonic())
            self.should_exit.wait(max(0.0, next_t - time.monotonic()))

    def publish_frame(self, q: np.ndarray, t_ns: int, rng: np.random.Generator) -> None:
        """Render the scene at the state's instant t_ns (the arm at q) and publish it with its CameraInfo."""
        from clearance.server.ros2.messages import header
        from clearance.server.scan.depth_render import depth_u16

        cam, T = self.scene.camera, self.node.types.types
        t_s = (t_ns - self.person_t0_ns) * 1e-9
        mm = depth_u16(self.scene.render(t_s, q, rng))
        hdr = header(self.node.types, t_ns, cam.frame_id)
        self.images.publish(T["sensor_msgs/msg/Image"](header=hdr, height=cam.height, width=cam.width, encoding="16UC1",
                                                       is_bigendian=0, step=cam.width * 2,
                                                       data=np.frombuffer(mm.tobytes(), np.uint8)))
        self.infos.publish(camera_info(T, hdr, cam))
        self.frames += 1
        if self.truth is not None:
            self._record(t_ns, t_s, q)

    def _record(self, t_ns: int, t_s: float, q: np.ndarray) -> None:
        d = self.truth.distances(t_s, q)
        k, m = int(np.argmin(d)), int(np.argmin(np.where(self.truth.moving, d, np.inf)))
        rec = {"stamp_ns": t_ns, "t_s": round(t_s, 6), "person_xy_m": np.round(self.person.xy(t_s), 6).tolist(),
               "distance_m": round(float(d[k]), 6), "link": self.truth.links[k],
               "moving_distance_m": round(float(d[m]), 6), "moving_link": self.truth.links[m],
               "q": np.round(q, 9).tolist()}
        every = max(1, round(self.config.rate_hz / PIXELS_HZ))
        if (self.frames - 1) % every == 0:  # the first frame and every ``every``-th after it
            rec["person_pixels"], rec["arm_pixels"] = self.scene.pixels(t_s, q)
        self._truth_file.write(json.dumps(rec) + "\n")
        self._truth_file.flush()

    def shutdown(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
        if self.node is not None:
            self.node.close()
        if self.ros_session is not None and self.ros_session is not self.session:
            self.ros_session.close()
        if self.session is not None:
            self.session.close()
        if self._truth_file is not None:
            self._truth_file.close()

    def stop_summary(self) -> str:
        return f" after {self.frames} frames ({self.stale} ticks without a new state)"


def camera_info(T: dict, hdr: Any, cam: Any) -> Any:
    """The sensor_msgs/msg/CameraInfo of a pinhole Camera (no distortion: a rectified depth image)."""
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](
        header=hdr, height=cam.height, width=cam.width, distortion_model="plumb_bob", d=np.zeros(5),
        k=np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1.0]), r=np.eye(3).reshape(-1),
        p=np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0, roi=roi)


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", metavar="SCENE_FILE", default=env("scene"),
                        help="scene TOML or a shipped scene's name (default iiwa_table): its solids and its arm")
    parser.add_argument("--robot", default="iiwa", help="the URDF arm of the scene the simulator runs (default iiwa)")
    parser.add_argument("--width", type=int, default=640, help="pixels across (height 3/4 of it; default 640)")
    parser.add_argument("--rate-hz", type=float, default=30.0, help="frames per second (default 30)")
    parser.add_argument("--noise-m", type=float, default=0.01, help="depth noise, standard deviation (default 0.01 m)")
    parser.add_argument("--camera-eye", default=",".join(map(str, EYE_M)), help="the camera's position x,y,z (m)")
    parser.add_argument("--camera-target", default=",".join(map(str, TARGET_M)), help="where it looks, x,y,z (m)")
    parser.add_argument("--floor-z-m", type=float, default=-0.76, help="the floor's height (default -0.76: the table's "
                                                                        "top at 0)")
    parser.add_argument("--seed", type=int, default=0, help="the person's path and speed, the depth noise")
    parser.add_argument("--person-t0-unix-s", type=float, default=None,
                        help="when the person starts walking, seconds since the epoch (default: --person-delay-s on)")
    parser.add_argument("--person-delay-s", type=float, default=2.0,
                        help="the person starts this long after the first frame (default 2 s)")
    parser.add_argument("--depth-topic", default="/camera/depth/image_rect_raw", help="sensor_msgs/msg/Image out")
    parser.add_argument("--camera-info-topic", default=None, help="CameraInfo out (default camera_info beside it)")
    parser.add_argument("--joint-topic", default="/joint_states",
                        help="the simulator's states again as sensor_msgs/msg/JointState ('' for none)")
    parser.add_argument("--frame-id", default="camera_depth_optical_frame", help="the images' frame_id")
    parser.add_argument("--truth-out", metavar="FILE", default=None, help="one JSON line of ground truth per frame")
    parser.add_argument("--ros-connect", action="append", metavar="ENDPOINT", default=None,
                        help="a separate session for the ROS graph connects here (default: the same session)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="the log's level (default INFO)")
    add_transport_arguments(parser)


def config_from_args(args: argparse.Namespace) -> CameraSimConfig:
    from clearance.controller.arm_scene import default_scene_name
    from clearance.proto.config import floats_arg
    from clearance.proto.errors import InvalidInput

    if args.width < 8 or not (math.isfinite(args.rate_hz) and args.rate_hz > 0) or not args.noise_m >= 0:
        raise InvalidInput(f"expected --width >= 8, --rate-hz > 0, --noise-m >= 0; got {args.width}, {args.rate_hz}, "
                           f"{args.noise_m}")
    ros = None if not args.ros_connect else TransportConfig(connect=tuple(args.ros_connect), listen=())
    return CameraSimConfig(
        scene_path=args.scene, scene_name=args.scene_name or default_scene_name(args.scene or "iiwa_table"),
        robot=args.robot, width=args.width, rate_hz=args.rate_hz, noise_m=args.noise_m,
        eye_m=tuple(floats_arg(args.camera_eye, 3, "--camera-eye")),
        target_m=tuple(floats_arg(args.camera_target, 3, "--camera-target")), floor_z_m=args.floor_z_m,
        seed=args.seed, person_t0_unix_s=args.person_t0_unix_s, person_delay_s=args.person_delay_s,
        depth_topic=args.depth_topic, camera_info_topic=args.camera_info_topic, joint_topic=args.joint_topic,
        frame_id=args.frame_id, truth_out=args.truth_out, transport=TransportConfig.from_args(args), ros_transport=ros)


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    return CameraSim(config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance camera-sim", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
