"""`clearance ros2`: the collision server as a citizen of a ROS 2 graph over Zenoh (rmw_zenoh), no ROS installed.

In:
- ``sensor_msgs/msg/PointCloud2`` on ``--cloud-topic``: each message becomes the
  server's live layer ``--cloud`` (world frame). x, y, z of any
  layout (pointcloud2.py), NaN points dropped, placed in the world by
  ``--frame-pose FRAME=...`` (frame_id -> T_world_frame) or, for a sensor on
  the robot, by ``--frame-link FRAME=LINK:...`` (the link posed at the frame's
  stamp, per time block: scan/mounts.py), cropped, the robot's
  own points removed at the cloud's stamp (per time block when the points carry
  their own times: Ouster ``t``, Velodyne ``time``), downsampled to ``--spacing-m``,
  and put to the server (an atomic replace: queries see the old cloud or the
  new one). Only the newest message waits: one that arrives while the last is
  still being processed replaces the waiting one (counted as superseded).
- ``sensor_msgs/msg/Image`` depth (16UC1 mm, 32FC1 m) on ``--depth-topic`` with
  its ``sensor_msgs/msg/CameraInfo`` (``--camera-info-topic``): the same, as
  the layer ``--depth-cloud`` (depth_image.py: the pinhole model of K).
- ``sensor_msgs/msg/JointState`` on ``--joint-topic``: the robot's joints by
  name (several publishers of subsets are merged), buffered (``--joint-buffer-s``);
  they pose the robot's clouds for the monitoring and its self-filter at each
  frame's stamp (scan/sensing.py). A frame the buffer cannot pose (older than the
  buffer, newer than its newest state) is dropped and logged once, or put
  unfiltered with ``--unfiltered-ok``.

Out, at ``--rate-hz``: the server's answer for the robot at the latest joint
state, as ``visualization_msgs/msg/MarkerArray`` (``--markers-topic``) and
``diagnostic_msgs/msg/DiagnosticArray`` (``--distances-topic``); see messages.py.

A bad message (a PointCloud2 without x / y / z, an inconsistent row_step,
truncated data, an unknown frame_id, undecodable CDR, a JointState without the
robot's joints ...) is dropped and logged once per cause, saying what was
wrong; the server keeps the previous environment. The bridge talks to the
server through proto.rpc like any client; the ROS side is rmw.py.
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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clearance.proto.checks import check_speed
from clearance.proto.config import (
    TransportConfig,
    add_log_level_argument,
    add_transport_arguments,
    command_main,
    zenoh_config,
)
from clearance.proto.errors import ClearanceError, InvalidInput, RequestError
from clearance.proto.lifecycle import Lifecycle, configure_logging
from clearance.proto.messages import LIVE_SPEED_BOUND_M_S
from clearance.server.ros2 import messages as rmsg
from clearance.server.ros2.rmw import STYLES, Ros2Node, SampleInfo
from clearance.server.scan.joint_buffer import AHEAD_S, HORIZON_S, MAX_GAP_S, JointStateBuffer, StampOutOfRange

log = logging.getLogger("clearance.server.ros2")

#: Environment ages (stamp to swap) and timings kept for the percentiles.
WINDOW = 10_000


@dataclass
class CauseLog:
    """Bad input logged once per cause (with what was wrong), then only counted."""

    counts: dict[str, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def report(self, cause: str, message: str) -> None:
        with self.lock:
            n = self.counts.get(cause, 0) + 1
            self.counts[cause] = n
        if n == 1:
            log.warning("%s: dropped (%s; further ones of this cause are counted, not logged)", message, cause)

    def note(self, cause: str, message: str) -> None:
        """Counted like report, logged once, for something that was not dropped."""
        with self.lock:
            n = self.counts.get(cause, 0) + 1
            self.counts[cause] = n
        if n == 1:
            log.warning("%s (%s; further ones of this cause are counted, not logged)", message, cause)


@dataclass
class BridgeStats:
    clouds_in: int = 0
    clouds_superseded: int = 0
    clouds_swapped: int = 0
    clouds_dropped: int = 0
    points_in: int = 0
    points_nonfinite: int = 0
    points_kept_last: int = 0
    joint_states_in: int = 0
    depth_in: int = 0
    frames_unfiltered: int = 0
    self_contained_last: int = 0
    self_shadowed_last: int = 0
    ticks: int = 0
    ticks_answered: int = 0
    ages_s: deque = field(default_factory=lambda: deque(maxlen=WINDOW))  # stamp -> swap acknowledged
    process_s: deque = field(default_factory=lambda: deque(maxlen=WINDOW))  # receipt -> swap acknowledged
    query_s: deque = field(default_factory=lambda: deque(maxlen=WINDOW))
    filter_s: deque = field(default_factory=lambda: deque(maxlen=WINDOW))  # the self-filter of one frame

    def summary(self, causes: dict[str, int]) -> dict[str, Any]:
        def pct(xs: deque, p: float) -> float | None:
            return float(np.percentile(np.asarray(xs), p)) if xs else None

        out: dict[str, Any] = {k: v for k, v in self.__dict__.items() if isinstance(v, int)}
        for name, xs in (("age", self.ages_s), ("process", self.process_s), ("query", self.query_s),
                         ("filter", self.filter_s)):
            for p in (50, 90, 99):
                out[f"{name}_p{p}_s"] = pct(xs, p)
            out[f"{name}_max_s"] = max(xs) if xs else None
            out[f"{name}_n"] = len(xs)
        out["dropped_by_cause"] = dict(causes)
        return out


class JointStates:
    """The robot's joint positions merged from every JointState by name: the latest (by receipt) and their history
    (a JointStateBuffer, by stamp); thread-safe. An unstamped state (stamp 0) is dated at its receipt."""

    def __init__(self, joints: tuple[str, ...], rename: dict[str, str], *, continuous: tuple[str, ...] = (),
                 horizon_s: float = HORIZON_S, ahead_s: float = AHEAD_S, max_gap_s: float = MAX_GAP_S) -> None:
        self.map = rmsg.JointMap(joints, rename)
        self.buffer = JointStateBuffer(joints, continuous=continuous, horizon_s=horizon_s, ahead_s=ahead_s,
                                       max_gap_s=max_gap_s)
        self._pos: dict[str, tuple[float, float, int]] = {}  # joint -> (position, monotonic receipt, stamp ns)
        self._lock = threading.Condition()
        self.unstamped = 0

    def update(self, msg: Any) -> list[str]:
        """Merge a JointState; the robot's joints still never seen. InvalidInput for a malformed message."""
        names = [self.map.rename.get(n, n) for n in msg.name]
        pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
        if len(pos) != len(names):
            raise InvalidInput(f"JointState: expected one position per name, got {len(names)} names and "
                               f"{len(pos)} positions")
        now = time.monotonic()
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        mine = {n: float(p) for n, p in zip(names, pos.tolist()) if n in self.map.joints}
        bad = {n: p for n, p in mine.items() if not math.isfinite(p)}
        if bad:
            raise InvalidInput(f"JointState: expected finite positions, got {bad}")
        if stamp == 0:
            stamp = time.time_ns()
            self.unstamped += 1
        self.buffer.add(stamp, mine)
        with self._lock:
            for n, p in mine.items():
                self._pos[n] = (p, now, stamp)
            self._lock.notify_all()
            return [j for j in self.map.joints if j not in self._pos]

    def latest(self, max_age_s: float) -> tuple[np.ndarray, int] | None:
        """(q (dof,), the oldest joint's stamp ns) when every joint came within max_age_s; else None."""
        with self._lock:
            if len(self._pos) < len(self.map.joints):
                return None
            vals = [self._pos[j] for j in self.map.joints]
        if time.monotonic() - min(v[1] for v in vals) > max_age_s:
            return None
        return np.array([v[0] for v in vals]), min(v[2] for v in vals)

    def wait_for(self, stamp_ns: int, timeout_s: float) -> bool:
        """Wait up to timeout_s until every joint has a state at or after stamp_ns; whether one came."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                newest = self.buffer.newest_ns()
                if newest is not None and newest >= stamp_ns:
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or not self._lock.wait(left):
                    newest = self.buffer.newest_ns()
                    return newest is not None and newest >= stamp_ns


class Bridge(Lifecycle):
    """The `clearance ros2` process: a Requester to the server, a ROS 2 node on Zenoh, two worker threads."""

    process_name = "clearance ros2"
    _log = log

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.should_exit = threading.Event()
        self.causes = CauseLog()
        self.stats = BridgeStats()
        self.requester: Any = None
        self._ros_session: Any = None
        self.node: Ros2Node | None = None
        self._threads: list[threading.Thread] = []
        self._latest: dict[str, tuple[bytes, SampleInfo]] = {}  # source ("cloud", "depth") -> the newest message
        self._latest_lock = threading.Lock()
        self._cloud_ready = threading.Event()
        self.joints: JointStates | None = None
        self.model: Any = None
        self.self_filter: Any = None
        self.stamped: Any = None  # scan/sensing.StampedFilter: the self-filter at each frame's stamp
        self.camera: Any = None  # scan/depth_image.Camera of the latest good CameraInfo
        self.specs: list[tuple[str, str, float]] = []

    # -------------------------------------------------------------- start-up
    def startup(self) -> None:
        from clearance.proto import keys
        from clearance.proto.messages import Empty, ObjectsReply
        from clearance.proto.rpc import Requester
        from clearance.server.scan.cloudproc import NO_CROP
        from clearance.server.scan.pointcloud2 import FrameTable
        from clearance.server.scan.upload import crop_from_args, spacing_from_args

        a = self.args
        configure_logging(a.log_level)
        if a.nice:
            os.nice(a.nice)
        self.frames = FrameTable.parse(a.frame_pose or (), world_frame=a.world_frame)
        self.crop = crop_from_args(a, default_area=True)
        self.region = (self.crop or NO_CROP).region()  # the depth images' crop, applied as they are placed
        self.spacing_m = spacing_from_args(a)
        if a.depth_topic and a.cloud_topic and a.depth_cloud == a.cloud:
            raise InvalidInput(f"--depth-cloud {a.depth_cloud!r}: the depth camera's layer needs a name of its own "
                               "(the point clouds go to --cloud)")
        self.speed_bound_m_s = check_speed(a.speed_bound_m_s, "--speed-bound-m-s")  # every layer's, put with it
        if not (math.isfinite(a.rate_hz) and a.rate_hz > 0):
            raise InvalidInput(f"--rate-hz: expected a number > 0, got {a.rate_hz}")
        self.requester = Requester(transport=TransportConfig.from_args(a), scene=a.scene_name or "paper",
                                   timeout_s=a.timeout_s)
        self.requester.wait_for_server(a.wait_s)
        objs = ObjectsReply.decode(self.requester.call(keys.objects(self.requester.scene), Empty().encode()))
        self.specs = [(p.a, p.b, p.margin_m) for p in objs.pairs]
        self.put_pairs = {layer: live_pairs(layer, a.pair, a.pairs_like, objs) for layer in (a.cloud, a.depth_cloud)}
        if a.robot:
            self._load_robot(objs)
        self.mounts = self._mounts()
        self.node = Ros2Node(self._ros_side(), node=a.node_name, namespace=a.ros_namespace, domain_id=a.domain_id,
                             style=a.key_style, distro=a.ros_distro)
        self._declare()
        for target, name in ((self._ingest_loop, "clearance-ros2-ingest"), (self._monitor_loop, "clearance-ros2-monitor")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info("clearance ros2: node %s%s (%s, domain %d) bridging to scene %r: %s -> cloud %r; %s; %s at %g Hz; ready",
                 self.node.namespace.rstrip("/") + "/", self.node.node, a.key_style, a.domain_id, self.requester.scene,
                 a.cloud_topic or "(no cloud topic)", a.cloud, a.joint_topic or "(no joint topic)",
                 f"{a.markers_topic} + {a.distances_topic}", a.rate_hz)

    def _load_robot(self, objs: Any) -> None:
        from clearance.server.scan.selffilter import SelfFilter, default_padding_m
        from clearance.server.scan.sensing import StampedFilter

        a = self.args
        self.model = robot_model(a.scene, a.robot)
        served = {r.name: r for r in objs.robots}
        if a.robot not in served:
            raise InvalidInput(f"--robot {a.robot!r}: the server holds no such robot; it has {sorted(served)}")
        if served[a.robot].n_joints != self.model.dof:
            raise InvalidInput(f"--robot {a.robot!r}: the scene file's model has {self.model.dof} joints, the "
                               f"server's {served[a.robot].n_joints}: give the server's scene file with --scene")
        rename = dict(_pairs_of(a.joint_name, "--joint-name", "ROS_NAME=MODEL_JOINT"))
        continuous = tuple(j["name"] for j in self.model.joint_table() if j["type"] == "continuous")
        self.joints = JointStates(tuple(self.model.joint_names), rename, continuous=continuous,
                                  horizon_s=a.joint_buffer_s, ahead_s=a.joint_ahead_s, max_gap_s=a.joint_gap_s)
        if a.no_self_filter:
            return
        pads = {k: float(v) for k, v in _pairs_of(a.link_padding, "--link-padding", "LINK=METRES")}
        pad = default_padding_m(self.model) if a.self_padding_m is None else a.self_padding_m
        self.self_filter = SelfFilter(self.model, padding_m=pad, link_padding_m=pads,
                                      shadow_padding_m=a.shadow_padding_m)
        self.stamped = StampedFilter(self.self_filter, self.joints.buffer, shadow=not a.no_shadow,
                                     block_s=a.time_block_s)
        log.info("self-filter of robot %r: %d pieces of %d links, padding %g m%s, shadow test %s, at each frame's %s",
                 a.robot, len(self.self_filter.pieces), len(self.self_filter.links), pad,
                 f" ({len(pads)} links their own)" if pads else "", "off" if a.no_shadow else "on",
                 "stamp" if a.filter_at == "stamp" else "latest joint state")

    def _mounts(self) -> Any:
        """The --frame-link frames (scan/mounts.py LinkFrames; none without them)."""
        from clearance.server.scan.mounts import LinkFrames

        a = self.args
        if a.frame_link and self.model is None:
            raise InvalidInput("--frame-link needs --robot (the robot whose link carries the frame)")
        if not a.frame_link:
            return {}
        mounts = LinkFrames.parse(self.model, a.frame_link, taken=(*self.frames.poses, a.world_frame))
        for fl in mounts.frames.values():
            log.info("frame %r on link %r of robot %r: placed by the link at each frame's %s", fl.frame_id, fl.link,
                     a.robot, "stamp" if a.filter_at == "stamp" else "latest joint state")
        return mounts

    def _ros_side(self) -> Any:
        """The Zenoh session of the ROS graph: its own when a --ros-* transport flag is given, else the server's."""
        import zenoh

        a = self.args
        if not (a.ros_connect or a.ros_listen or a.ros_mode or a.ros_config):
            return self.requester.session
        from_file = a.ros_config is not None
        tc = TransportConfig(mode=a.ros_mode, config_file=a.ros_config,
                             listen=tuple(a.ros_listen) if a.ros_listen else (None if from_file else ()),
                             connect=tuple(a.ros_connect) if a.ros_connect else (None if from_file else ()))
        self._ros_session = zenoh.open(zenoh_config(tc, role="client"))
        return self._ros_session

    def _declare(self) -> None:
        a, node = self.args, self.node
        mismatch = lambda what: self.causes.report("type_hash", what)  # noqa: E731
        if a.cloud_topic:
            # Best effort, depth 1: the newest cloud is all the bridge uses (and it matches any publisher).
            node.subscription(a.cloud_topic, rmsg.POINTCLOUD2, lambda raw, info: self._on_frame("cloud", raw, info),
                              reliable=False, depth=1, on_type_mismatch=mismatch)
        if a.depth_topic:
            node.subscription(a.depth_topic, rmsg.IMAGE, lambda raw, info: self._on_frame("depth", raw, info),
                              reliable=False, depth=1, on_type_mismatch=mismatch)
            node.subscription(self.camera_info_topic, rmsg.CAMERA_INFO, self._on_camera_info, reliable=False, depth=1,
                              on_type_mismatch=mismatch)
        if a.joint_topic:
            if self.joints is None:
                raise InvalidInput("--joint-topic needs --robot (whose joints it carries); give --joint-topic '' for none")
            node.subscription(a.joint_topic, rmsg.JOINT_STATE, self._on_joints, on_type_mismatch=mismatch)
        self.markers = node.publisher(a.markers_topic, rmsg.MARKER_ARRAY)
        self.distances = node.publisher(a.distances_topic, rmsg.DIAGNOSTIC_ARRAY)

    # -------------------------------------------------------------- input
    @property
    def camera_info_topic(self) -> str:
        """--camera-info-topic, or camera_info beside the depth image (ROS's convention: one namespace per camera)."""
        a = self.args
        return a.camera_info_topic or a.depth_topic.rsplit("/", 1)[0] + "/camera_info"

    def _on_frame(self, source: str, raw: bytes, info: SampleInfo) -> None:
        with self._latest_lock:
            if source in self._latest:
                self.stats.clouds_superseded += 1
            self._latest[source] = (raw, info)
            self.stats.clouds_in += 1
        self._cloud_ready.set()

    def _on_camera_info(self, raw: bytes, info: SampleInfo) -> None:
        from clearance.server.scan.depth_image import Camera, DepthImageError

        topic = self.camera_info_topic
        try:
            cam = Camera.from_info(self.node.decode(raw, rmsg.CAMERA_INFO))
        except DepthImageError as exc:
            self.camera = None  # a camera whose model went bad: its images are refused until a good one comes
            self.causes.report(exc.cause, f"{topic}: {exc}")
            return
        except Exception as exc:
            self.camera = None
            self.causes.report("camera_info_cdr", f"{topic}: not a decodable CameraInfo ({type(exc).__name__}: {exc})")
            return
        if self.camera is None or not self.camera.same_as(cam):
            self.camera = cam

    def _on_joints(self, raw: bytes, info: SampleInfo) -> None:
        try:
            msg = self.node.decode(raw, rmsg.JOINT_STATE)
        except Exception as exc:
            self.causes.report("joint_state_cdr", f"{self.args.joint_topic}: not a decodable JointState ({type(exc).__name__}: {exc})")
            return
        try:
            missing = self.joints.update(msg)
        except InvalidInput as exc:
            self.causes.report("joint_state", f"{self.args.joint_topic}: {exc}")
            return
        self.stats.joint_states_in += 1
        if missing and self.stats.joint_states_in > 10:
            self.causes.report("joint_state_incomplete", f"{self.args.joint_topic}: expected the joints "
                               f"{list(self.joints.map.joints)}, never got {missing} (got {list(msg.name)})")

    def _ingest_loop(self) -> None:
        while not self.should_exit.is_set():
            if not self._cloud_ready.wait(0.2):
                continue
            with self._latest_lock:
                items, self._latest = self._latest, {}
                self._cloud_ready.clear()
            for source, item in items.items():
                try:
                    self.ingest(*item) if source == "cloud" else self.ingest_depth(*item)
                except Exception:  # a bug: say so, keep serving the previous environment
                    self.stats.clouds_dropped += 1
                    log.exception("clearance ros2: a %s frame failed", source)

    def ingest(self, raw: bytes, info: SampleInfo) -> bool:
        """Decode, place, process and put one PointCloud2; False when it was dropped (its cause logged)."""
        from clearance.server.scan.pointcloud2 import CloudMessageError, stamp_ns, time_field_of, timed_points_world
        from clearance.server.scan.sensing import SensorFrame

        a = self.args
        try:
            msg = self.node.decode(raw, rmsg.POINTCLOUD2)
        except Exception as exc:
            return self._drop("cdr", f"{a.cloud_topic}: not a decodable PointCloud2 ({len(raw)} bytes; "
                                     f"{type(exc).__name__}: {exc})")
        if str(msg.header.frame_id) in self.mounts:
            return self._ingest_mounted(msg, info)
        try:
            pts, n_bad, t_rel = timed_points_world(msg, self.frames, time_field_of(msg, a.point_time_field))
            T = self.frames.T_world(str(msg.header.frame_id))
        except CloudMessageError as exc:
            return self._drop(exc.cause, f"{a.cloud_topic}: {exc}")
        frame = SensorFrame(pts, stamp_ns(msg), T[:3, 3].copy(), t_rel, n_bad)
        return self._put_layer(a.cloud_topic, a.cloud, frame, info)

    def _ingest_mounted(self, msg: Any, info: SampleInfo) -> bool:
        """A PointCloud2 in a frame on a robot link: posed at its stamp (per time block), placed by the link at those
        joint states (each block by its own, its origin for the shadow test), then processed as any."""
        from clearance.server.scan.pointcloud2 import (
            CloudMessageError,
            check_extent,
            stamp_ns,
            time_field_of,
            timed_columns,
        )
        from clearance.server.scan.sensing import SensorFrame, place_mounted

        a = self.args
        frame_id = str(msg.header.frame_id)
        try:
            cols, n_bad, t_rel = timed_columns(msg, time_field_of(msg, a.point_time_field))
        except CloudMessageError as exc:
            return self._drop(exc.cause, f"{a.cloud_topic}: {exc}")
        local = SensorFrame(np.empty((len(cols[0]), 0)), stamp_ns(msg), None, t_rel, n_bad)
        posed = self._mount_pose(a.cloud_topic, frame_id, local)
        if posed is None:
            return False
        T = self.mounts.T_world(frame_id, posed[0])
        pts = place_mounted(cols, T, posed[1])
        try:
            check_extent(pts)
        except CloudMessageError as exc:
            return self._drop(exc.cause, f"{a.cloud_topic}: {exc}")
        origin = T[0, :3, 3].copy() if posed[1] is None else T[:, :3, 3].copy()
        frame = SensorFrame(pts, local.stamp_ns, origin, t_rel, n_bad, 0, posed)
        return self._put_layer(a.cloud_topic, a.cloud, frame, info)

    def _mount_pose(self, topic: str, frame_id: str, frame: Any) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The joint states that place a frame on a robot link (at its stamp, per time block); None when the buffer
        cannot pose it: dropped and logged, whatever --unfiltered-ok says (a frame its link cannot place has no
        place in the world)."""
        from clearance.server.scan.joint_buffer import StampOutOfRange

        try:
            return self._pose(frame)
        except StampOutOfRange as exc:
            link = self.mounts.frames[frame_id.lstrip("/")].link
            self._drop(f"mount_{exc.cause}", f"{topic}: frame {frame_id!r} on link {link!r} cannot be placed: the "
                                             f"robot cannot be posed at the frame's stamp ({exc})")
            return None

    def ingest_depth(self, raw: bytes, info: SampleInfo) -> bool:
        """Decode one depth Image, make it world points through the CameraInfo, cropped as they are placed (one pass
        in C), self-filter, space and put it. A camera on a robot link is placed by the link at the image's stamp."""
        from clearance.proto.checks import MAX_COORD_M
        from clearance.server.scan.depth_image import DepthImageError, depth_points_world
        from clearance.server.scan.pointcloud2 import CloudMessageError, stamp_ns
        from clearance.server.scan.sensing import SensorFrame

        a = self.args
        try:
            msg = self.node.decode(raw, rmsg.IMAGE)
        except Exception as exc:
            return self._drop("image_cdr", f"{a.depth_topic}: not a decodable Image ({len(raw)} bytes; "
                                           f"{type(exc).__name__}: {exc})")
        self.stats.depth_in += 1
        cam = self.camera
        if cam is None:
            return self._drop("no_camera_info", f"{a.depth_topic}: no usable CameraInfo on {self.camera_info_topic} "
                                                "yet: the image cannot be made points")
        frame_id, stamp, posed = str(msg.header.frame_id) or cam.frame_id, stamp_ns(msg), None
        try:
            if frame_id in self.mounts:
                posed = self._mount_pose(a.depth_topic, frame_id, SensorFrame(np.empty((0, 3)), stamp))
                if posed is None:
                    return False
                T = self.mounts.T_world(frame_id, posed[0])[0]
            else:
                T = self.frames.T_world(frame_id)
            got = depth_points_world(msg, cam, T, self.region)
        except (DepthImageError, CloudMessageError) as exc:
            return self._drop(exc.cause, f"{a.depth_topic}: {str(exc).replace('PointCloud2: ', 'Image: ')}")
        if got.extent_m > MAX_COORD_M:
            return self._drop("coordinates", f"{a.depth_topic}: Image: expected coordinates within +-{MAX_COORD_M:g} m "
                                             f"of the world origin, got |{got.extent_m:.6g}| m")
        frame = SensorFrame(got.points_world, stamp, T[:3, 3].copy(), None, got.no_return, got.outside, posed)
        return self._put_layer(a.depth_topic, a.depth_cloud, frame, info, cropped=True)

    def _pose(self, frame: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """The joint states to filter a frame at: at its stamp (waiting up to --joint-wait-s for the state after
        it), or the latest with --filter-at latest; StampOutOfRange when there are none."""
        from clearance.server.scan.sensing import joint_states_of

        a = self.args
        if a.filter_at == "latest":
            got = self.joints.latest(a.joint_timeout_s)
            if got is None:
                raise StampOutOfRange("no_joint_state", f"no joint state younger than {a.joint_timeout_s:g} s")
            return got[0][None, :], None
        block_ns = max(int(a.time_block_s * 1e9), 1)
        try:
            return joint_states_of(self.joints.buffer, frame, block_ns)
        except StampOutOfRange as exc:
            end = frame.stamp_ns + (int(frame.t_rel_ns.max()) if frame.t_rel_ns is not None else 0)
            if exc.cause not in ("too_new", "no_joint_state") or not self.joints.wait_for(end, a.joint_wait_s):
                raise
        return joint_states_of(self.joints.buffer, frame, block_ns)

    def _process(self, topic: str, frame: Any, crop: Any) -> Any:
        """sensing.process with the robot's filter; None when the frame is dropped (its cause logged)."""
        from clearance.server.scan.sensing import process

        a = self.args
        try:
            return process(frame, crop=crop, spacing_m=self.spacing_m, stamped=self.stamped, pose=self._pose)
        except StampOutOfRange as exc:
            if not a.unfiltered_ok:
                self._drop(f"stamp_{exc.cause}", f"{topic}: the robot cannot be posed at the frame's stamp ({exc}); "
                                                 "put no frame its own points may be in (--unfiltered-ok puts it)")
                return None
            self.causes.note(f"unfiltered_{exc.cause}", f"{topic}: put unfiltered (--unfiltered-ok): the robot cannot "
                                                        f"be posed at the frame's stamp ({exc})")
            self.stats.frames_unfiltered += 1
            return process(frame, crop=crop, spacing_m=self.spacing_m)

    def _put_layer(self, topic: str, layer: str, frame: Any, info: SampleInfo, *, cropped: bool = False) -> bool:
        """Process a frame (cropped: already) and put it as its layer; False when it was dropped (its cause logged)."""
        from clearance.server.scan.upload import put_cloud

        st = self.stats
        st.points_in += len(frame.points_world) + frame.n_dropped + frame.n_outside
        st.points_nonfinite += frame.n_dropped
        res = self._process(topic, frame, None if cropped else self.crop)
        if res is None:
            return False
        if res.Q is not None:
            st.filter_s.append(res.filter_s)
            st.self_contained_last, st.self_shadowed_last = res.n_contained, res.n_shadowed
        kept = res.points_world
        if not len(kept):
            return self._drop("empty_after_crop", f"{topic}: no points left after the crop and the "
                                                  f"self-filter (of {res.n_in}): the layer is kept as it was")
        try:
            put_cloud(self.requester, layer, kept, frame="world", pairs=self.put_pairs[layer],
                      speed_bound_m_s=self.speed_bound_m_s)
        except (RequestError, ClearanceError) as exc:
            return self._drop("server", f"{topic}: the server refused the cloud ({type(exc).__name__}: {exc})")
        done_ns = time.time_ns()
        st.clouds_swapped += 1
        st.points_kept_last = len(kept)
        st.ages_s.append((done_ns - frame.stamp_ns) * 1e-9)
        st.process_s.append((done_ns - info.received_ns) * 1e-9)
        return True

    def _drop(self, cause: str, message: str) -> bool:
        self.stats.clouds_dropped += 1
        self.causes.report(cause, message)
        return False

    # -------------------------------------------------------------- output
    def _monitor_loop(self) -> None:
        period = 1.0 / self.args.rate_hz
        next_t = time.monotonic()
        while not self.should_exit.is_set():
            next_t += period
            now = time.monotonic()
            if next_t < now:  # fell behind: no burst
                next_t = now + period
            try:
                self.tick()
            except Exception:
                log.exception("clearance ros2: a monitoring tick failed")
            self.should_exit.wait(max(0.0, next_t - time.monotonic()))

    def tick(self) -> None:
        """One distance answer of the server, published as markers and diagnostics."""
        from clearance.proto import keys
        from clearance.proto.messages import DistanceReply, DistanceRequest

        a, types = self.args, self.node.types
        self.stats.ticks += 1
        now_ns = time.time_ns()
        if self.joints is not None:
            got = self.joints.latest(a.joint_timeout_s)
            if got is None:
                self._publish_none(now_ns, rmsg.STALE, f"no joint state of robot {a.robot!r} within "
                                                       f"{a.joint_timeout_s:g} s on {a.joint_topic}")
                return
            q, stamp = got
            req = DistanceRequest(poses={}, robot=a.robot, q=tuple(q.tolist()))
        else:
            stamp, req = now_ns, DistanceRequest(poses={})
        t0 = time.perf_counter()
        try:
            reply = DistanceReply.decode(self.requester.call(keys.distance(self.requester.scene), req.encode(),
                                                             timeout_s=a.query_timeout_s))
        except (RequestError, ClearanceError) as exc:
            self.causes.report(f"query:{type(exc).__name__}", f"distance query: {exc}")
            self._publish_none(now_ns, rmsg.ERROR, f"no answer from the server: {type(exc).__name__}: {exc}")
            return
        self.stats.query_s.append(time.perf_counter() - t0)
        self.stats.ticks_answered += 1
        pairs = list(reply.pairs)
        self.specs = [(p.a, p.b, p.margin_m) for p in pairs]
        t_ns = stamp if stamp > 0 else now_ns
        self.markers.publish(rmsg.marker_array(types, pairs, len(pairs), t_ns, a.world_frame,
                                               lifetime_s=a.marker_lifetime_s))
        self.distances.publish(rmsg.diagnostic_array(types, self.specs, pairs, t_ns, scene=self.requester.scene,
                                                     scene_version=reply.scene_version))

    def _publish_none(self, t_ns: int, level: int, message: str) -> None:
        types = self.node.types
        self.markers.publish(rmsg.marker_array(types, None, len(self.specs), t_ns, self.args.world_frame))
        self.distances.publish(rmsg.diagnostic_array(types, self.specs, None, t_ns, scene=self.requester.scene,
                                                     level=level, message=message))

    # -------------------------------------------------------------- running
    def serve_forever(self) -> None:
        while not self.should_exit.wait(0.5):
            pass

    def shutdown(self) -> None:
        self.should_exit.set()
        for t in self._threads:
            t.join(timeout=10.0)
        if self.node is not None:
            self.node.close()
        for s in (self._ros_session,):
            if s is not None:
                s.close()
        if self.requester is not None:
            self.requester.close()
        summary = self.stats.summary(self.causes.counts)
        if self.node is not None:
            log.info("clearance ros2: %s", json.dumps({k: v for k, v in summary.items() if not k.endswith("_n")}))
        if self.args.stats_out:
            with open(self.args.stats_out, "w") as f:
                json.dump(summary, f, indent=1)


# ------------------------------------------------------------------ helpers
def robot_model(scene: str | None, name: str) -> Any:
    """The model of robot ``name`` of a scene file (a path or a shipped scene's name; None: the paper scene): a
    CraneModel, or the UrdfRobot of a URDF robot (the scene built: its link geometry and kinematics)."""
    from collections.abc import Mapping

    from clearance.server.scene import load_scene, resolve_scene_path, robot_from_scene, scene_table

    path = None if scene is None else resolve_scene_path(scene)
    table = scene_table(path)
    entry = table.get("robots", {}).get(name)
    if isinstance(entry, Mapping) and "urdf" in entry:
        return load_scene(path).robots[name]
    return robot_from_scene(table, name)


def _pairs_of(items: list[str] | None, flag: str, form: str) -> list[tuple[str, str]]:
    out = []
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InvalidInput(f"{flag}: expected {form}, got {item!r}")
        out.append((key, value))
    return out


def live_pairs(layer: str, pair_flags: list[str] | None, like: list[str] | None,
               objs: Any) -> list[tuple[str, str, float]]:
    """The pairs put with a live layer: --pair OTHER:MARGIN_M, and every monitored pair of each --pairs-like cloud
    (a static map's: the layer is monitored against what the map is, at the same margins)."""
    from clearance.server.scan.upload import parse_pairs

    out = {other: (layer, other, m) for _, other, m in parse_pairs(pair_flags, layer)}
    names = sorted(c.name for c in objs.clouds)
    for src in like or ():
        if src not in names:
            raise InvalidInput(f"--pairs-like {src!r}: the server has no such cloud; it has {', '.join(names)}")
        for p in objs.pairs:
            if src in (p.a, p.b):
                other = p.b if p.a == src else p.a
                if other != layer:
                    out.setdefault(other, (layer, other, p.margin_m))
    return list(out.values())


# ------------------------------------------------------------------ the command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clearance.server.scan.sensing import BLOCK_S
    from clearance.server.scan.upload import add_processing_arguments

    t = parser.add_argument_group("ROS 2 topics")
    t.add_argument("--cloud-topic", default="/points", help="sensor_msgs/msg/PointCloud2 in ('' for none)")
    t.add_argument("--joint-topic", default="/joint_states", help="sensor_msgs/msg/JointState in ('' for none)")
    t.add_argument("--depth-topic", default="", help="sensor_msgs/msg/Image depth in, 16UC1 or 32FC1 ('' for none)")
    t.add_argument("--camera-info-topic", default=None,
                   help="sensor_msgs/msg/CameraInfo of the depth images (default: camera_info beside --depth-topic)")
    t.add_argument("--markers-topic", default="/clearance/markers", help="visualization_msgs/msg/MarkerArray out")
    t.add_argument("--distances-topic", default="/clearance/distances", help="diagnostic_msgs/msg/DiagnosticArray out")
    r = parser.add_argument_group("ROS 2 graph (rmw_zenoh)")
    r.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID") or 0),
                   help="ROS_DOMAIN_ID, the first chunk of every key (default: $ROS_DOMAIN_ID or 0)")
    r.add_argument("--key-style", choices=STYLES, default="rmw_zenoh",
                   help="rmw_zenoh: ROS 2 nodes on rmw_zenoh_cpp (keys, liveliness, attachments); "
                        "ros2dds: through zenoh-bridge-ros2dds (key = topic name)")
    r.add_argument("--ros-distro", choices=("jazzy", "kilted"), default="kilted",
                   help="message definitions (type hashes) of this distribution")
    r.add_argument("--node-name", default="clearance", help="the node's name in `ros2 node list`")
    r.add_argument("--ros-namespace", default="/", help="the node's namespace (relative topics resolve in it)")
    r.add_argument("--ros-mode", choices=("peer", "client"), default=None,
                   help="a separate Zenoh session for the ROS graph, in this mode (default: the server's session)")
    r.add_argument("--ros-connect", action="append", metavar="ENDPOINT", default=None,
                   help="the ROS graph's session connects here (e.g. rmw_zenohd's tcp/HOST:7447); repeatable")
    r.add_argument("--ros-listen", action="append", metavar="ENDPOINT", default=None,
                   help="the ROS graph's session listens here; repeatable")
    r.add_argument("--ros-config", metavar="FILE", default=None, help="Zenoh JSON5 config of the ROS graph's session")
    c = parser.add_argument_group("the environment cloud")
    c.add_argument("--cloud", default="environment", help="the server's cloud the point clouds replace (their layer)")
    c.add_argument("--depth-cloud", default="camera", help="the server's cloud the depth images replace (their layer)")
    c.add_argument("--pair", action="append", metavar="OTHER:MARGIN_M",
                   help="monitor (LAYER, OTHER) with this margin (put with each layer); repeatable")
    c.add_argument("--pairs-like", action="append", metavar="CLOUD", default=None,
                   help="monitor each layer against what the server's CLOUD (a static map) is, at its margins; "
                        "repeatable")
    c.add_argument("--speed-bound-m-s", type=float, default=LIVE_SPEED_BOUND_M_S, metavar="M_S",
                   help="how fast the sensed obstacles can move, m/s, put with every layer (point clouds and depth "
                        f"images): the server reports it per pair (default {LIVE_SPEED_BOUND_M_S:g}, ISO 13855's "
                        "walking speed)")
    c.add_argument("--frame-pose", action="append", metavar="FRAME=x,y,z[,qx,qy,qz,qw]", default=None,
                   help="T_world_FRAME of a frame_id the clouds come in (metres; quaternion scalar last); repeatable")
    c.add_argument("--frame-link", action="append", metavar="FRAME=LINK:x,y,z[,qx,qy,qz,qw]", default=None,
                   help="a frame_id fixed to a link of --robot (a wrist camera): T_LINK_FRAME; the frame is placed by "
                        "the link at each frame's stamp; repeatable")
    c.add_argument("--world-frame", default="world", help="the frame_id of the world (no pose needed; the markers' frame)")
    add_processing_arguments(parser, default_area=True)
    rb = parser.add_argument_group("the robot")
    rb.add_argument("--robot", default="crane", help="the server's robot the joint states pose ('' for none)")
    rb.add_argument("--scene", default=None, help="the scene file with the robot's model (default: the shipped paper scene)")
    rb.add_argument("--joint-name", action="append", metavar="ROS_NAME=MODEL_JOINT", default=None,
                    help="a JointState name that differs from the model's joint name; repeatable")
    rb.add_argument("--joint-timeout-s", type=float, default=0.5,
                    help="joint states older than this are stale (no distances; the latest-state self-filter)")
    rb.add_argument("--no-self-filter", action="store_true", help="keep the robot's own points in the cloud")
    rb.add_argument("--self-padding-m", type=float, default=None,
                    help="padding of the self-filter's link pieces (default 0.1 m for a DH crane, 0.03 m for a URDF "
                         "robot)")
    rb.add_argument("--link-padding", action="append", metavar="LINK=METRES", default=None,
                    help="a link's own padding; repeatable")
    rb.add_argument("--shadow-padding-m", type=float, default=None,
                    help="padding of the shadow test (default 0.01 m)")
    rb.add_argument("--no-shadow", action="store_true",
                    help="no shadow test (points seen through the robot from the frame's origin are kept)")
    rb.add_argument("--filter-at", choices=("stamp", "latest"), default="stamp",
                    help="pose the self-filter at each frame's stamp (default) or at the latest joint state")
    rb.add_argument("--joint-buffer-s", type=float, default=HORIZON_S, help="joint-state history kept, seconds (>= 1)")
    rb.add_argument("--joint-ahead-s", type=float, default=AHEAD_S,
                    help="a frame at most this far past the newest joint state gets it (held)")
    rb.add_argument("--joint-wait-s", type=float, default=0.1,
                    help="wait this long for the joint state after a frame's stamp before giving up on it")
    rb.add_argument("--joint-gap-s", type=float, default=MAX_GAP_S,
                    help="two joint states farther apart than this are not interpolated between")
    rb.add_argument("--unfiltered-ok", action="store_true",
                    help="put a frame the buffer cannot pose unfiltered (default: dropped, logged once)")
    rb.add_argument("--point-time-field", default="auto",
                    help="the PointCloud2 field of each point's time (auto: t, time or timestamp; '' for none)")
    rb.add_argument("--time-block-s", type=float, default=BLOCK_S,
                    help="per-point times are posed in blocks of this many seconds")
    o = parser.add_argument_group("monitoring")
    o.add_argument("--rate-hz", type=float, default=10.0, help="distance answers published per second")
    o.add_argument("--marker-lifetime-s", type=float, default=0.5, help="markers vanish this long after the last tick")
    o.add_argument("--query-timeout-s", type=float, default=0.5, help="a distance query's timeout")
    parser.add_argument("--timeout-s", type=float, default=10.0, help="timeout of a cloud put")
    parser.add_argument("--wait-s", type=float, default=30.0, help="wait this long for the server at start")
    parser.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by this much")
    parser.add_argument("--stats-out", metavar="FILE", default=None, help="write the counters and percentiles here at exit")
    add_log_level_argument(parser)
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if not args.robot:
        args.robot = None
        args.joint_topic = ""
    return Bridge(args).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance ros2", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
