"""`clearance sense-bench`: the self-filter of the 7-DOF arm and a 30 Hz depth camera through `clearance ros2`.

Three parts (``--part``, default all):

- ``filter``: the self-filter alone, in this process: a 640 x 480 depth frame of the iiwa_table scene (the arm in
  view, the table, the box, a floor; server/scan/depth_render.py) made world points (~300k), and 300k points
  uniform in a box around the arm (the worst case: all of them near it), classified against the arm's 11 pieces
  with and without the shadow test; p50 / p99 / max of ``--repeats`` runs.
- ``accuracy``: the arm moving (each joint a sine, peak joint speed 0.5, 1.0, 1.5 rad/s, joints out of step), the
  camera rendering at 30 Hz at the true pose, joint states at 100 Hz; each frame filtered ``--age-ms`` after its
  stamp (when it would be processed) posed at its stamp (interpolated, the bridge's way) and at the latest joint
  state then (the filter before). Leftovers: kept points within 1 cm of the arm's true surface at the frame's time;
  kept: the share of the points farther than padding + 1 cm from it that are kept.
- ``e2e``: processes on loopback: `clearance serve` (iiwa_table), `clearance ros2` (the depth topic, the arm's
  self-filter at each frame's stamp, a crop around the table, 3 cm spacing), a camera stand-in (this module,
  ``--camera-child``: 16UC1 640 x 480 frames at 30 Hz of the arm at rest, re-stamped as sent, CameraInfo, joint
  states at 100 Hz), and this process querying the arm's pairs at 100 Hz, in blocks without and with frames.
  Where SCHED_FIFO is permitted: the querier at 40, the server at 20, the bridge and the camera stand-in at
  ``--bridge-priority`` (10: the sensor pipeline below the distance server, above everything else; a bridge at
  the server's own priority holds a core a whole frame long while a query waits). Figures: frame stamp to swap
  (the bridge's counters), the bridge's CPU, the query p99 ratio (and each block's p99).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from clearance.proto.config import command_main
from clearance.proto.lifecycle import free_port, wait_for_log

CAMERA_EYE_M, CAMERA_TARGET_M = (1.9, 0.9, 1.1), (0.45, 0.0, 0.35)
WIDTH, HEIGHT, F_PX = 640, 480, 525.0
Q_BENCH_DEG = (0.0, 30.0, 0.0, -80.0, 0.0, 70.0, 0.0)
PAD_M = 0.03
CROP_BOX = "-0.5,-1.0,-0.1,1.2,1.0,1.6"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--part", choices=("all", "filter", "accuracy", "e2e"), default="all",
                        help="which benchmark to run (default all): the self-filter, its accuracy, or end to end")
    parser.add_argument("--repeats", type=int, default=50, help="runs of the filter part")
    parser.add_argument("--frames", type=int, default=60, help="frames of the accuracy part, per speed")
    parser.add_argument("--age-ms", type=float, default=30.0, help="a frame's age when it is filtered (accuracy)")
    parser.add_argument("--camera-hz", type=float, default=30.0, help="depth frames per second (e2e)")
    parser.add_argument("--block-s", type=float, default=6.0, help="one measuring block (e2e), seconds")
    parser.add_argument("--blocks", type=int, default=4, help="blocks of each kind (e2e), alternating")
    parser.add_argument("--query-hz", type=float, default=100.0, help="distance queries per second (e2e)")
    parser.add_argument("--width", type=int, default=WIDTH, help="the camera's pixels across (height: 3/4 of it)")
    parser.add_argument("--realtime", choices=("auto", "on", "off"), default="auto",
                        help="SCHED_FIFO for the server (20) and the querier (40) where permitted (e2e)")
    parser.add_argument("--bridge-priority", type=int, default=10,
                        help="with --realtime: the SCHED_FIFO priority of the bridge and the camera stand-in, below "
                             "the server's 20 (0: normal scheduling); without: they run as this process does")
    g = parser.add_argument_group("the camera stand-in (run by the bench itself)")
    g.add_argument("--camera-child", action="store_true", help=argparse.SUPPRESS)
    g.add_argument("--connect", default=None, help=argparse.SUPPRESS)


# ------------------------------------------------------------------ the scene
def scene_parts(width: int = WIDTH) -> tuple[Any, Any, Any, Any]:
    """(the arm (UrdfRobot), its SelfFilter, the DepthCamera with the static scene rendered, the Camera)."""
    import numpy as np

    from clearance.server.scan.depth_image import Camera
    from clearance.server.scan.depth_render import DepthCamera, Solid, look_at
    from clearance.server.scan.selffilter import BOX, CYLINDER, SelfFilter
    from clearance.server.scene import load_scene, resolve_scene_path

    arm = load_scene(resolve_scene_path("iiwa_table")).robots["iiwa"]
    h = width * 3 // 4
    f = F_PX * width / WIDTH
    cam = Camera(width, h, f, f, (width - 1) / 2, (h - 1) / 2, "camera_depth_optical_frame")
    dc = DepthCamera(cam, look_at(CAMERA_EYE_M, CAMERA_TARGET_M), noise_m=0.01)

    def at(x: float, y: float, z: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = (x, y, z)
        return T

    dc.static([Solid(BOX, (0.65, 0.8, 0.02), at(0.35, 0.0, -0.02)), Solid(BOX, (0.08, 0.10, 0.15), at(0.58, 0.0, 0.15)),
               Solid(CYLINDER, (0.03, 0.225, 0.0), at(0.85, -0.55, 0.225)),
               Solid(BOX, (4.0, 4.0, 0.01), at(0, 0, -0.76))])
    return arm, SelfFilter(arm, padding_m=PAD_M), dc, cam


def frame_points(dc: Any, sf: Any, q: Any, rng: Any) -> Any:
    """(n, 3) world points of one rendered frame of the arm at q."""
    import numpy as np

    from clearance.server.scan.depth_render import solids_of_pieces

    z = dc.render(solids_of_pieces(sf.pieces, sf.link_frames(np.asarray(q)[None])[0], sf.links), rng).reshape(-1)
    ok = np.isfinite(z)
    r = dc.camera.rays[ok]
    p = np.c_[r * z[ok, None], z[ok]]
    T = dc.T_world_camera
    return p @ T[:3, :3].T + T[:3, 3]


def _pcts(xs: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(xs) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
            "max_ms": round(float(a.max()), 3)}


# ------------------------------------------------------------------ parts
def filter_part(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    arm, sf, dc, cam = scene_parts(args.width)
    q = np.deg2rad(Q_BENCH_DEG)
    rng = np.random.default_rng(0)
    cases = {"depth_frame": frame_points(dc, sf, q, rng),
             "uniform_box": rng.uniform([-0.5, -1.0, -0.1], [1.2, 1.0, 1.4], (300_000, 3))}
    origin = dc.T_world_camera[:3, 3]
    out: dict[str, Any] = {"pieces": len(sf.pieces), "links": len(sf.links)}
    for name, pts in cases.items():
        for shadow in (False, True):
            sf.classify(pts, q, origin_world=origin if shadow else None)  # warm: the first call pages the tables in
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                sf.classify(pts, q, origin_world=origin if shadow else None)
                times.append(time.perf_counter() - t0)
            key = f"{name}_{'shadow' if shadow else 'contain'}"
            out[key] = {"points": len(pts), **_pcts(times), "contained": sf.last_counts[0],
                        "shadowed": sf.last_counts[1]}
    return out


def _motion(speed: float) -> tuple[Any, Any]:
    import numpy as np

    omega = 2.0
    amp = np.full(7, speed / omega)
    phase = np.arange(7) * 0.9
    q0 = np.deg2rad(Q_BENCH_DEG)
    return (lambda t: q0 + amp * np.sin(omega * np.asarray(t)[..., None] + phase)), amp


def accuracy_part(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from clearance.server.scan.joint_buffer import JointStateBuffer
    from clearance.server.scan.selffilter import SelfFilter

    arm, sf, dc, cam = scene_parts(args.width)
    near = SelfFilter(arm, padding_m=0.01)  # the true surface and 1 cm around it (exact primitives)
    far = SelfFilter(arm, padding_m=PAD_M + 0.01)  # beyond padding + 1 cm: the environment a filter must keep
    origin = dc.T_world_camera[:3, 3]
    age_s = args.age_ms * 1e-3
    out: dict[str, Any] = {"age_ms": args.age_ms, "padding_m": PAD_M, "frames": args.frames}
    for speed in (0.5, 1.0, 1.5):
        q_of, _ = _motion(speed)
        buf = JointStateBuffer(arm.joint_names, horizon_s=3600.0)  # every state added before the frames
        t_js = np.arange(0.0, args.frames / 30.0 + 1.0, 0.01)
        for t in t_js:
            buf.add(int(round(t * 1e9)), dict(zip(arm.joint_names, q_of(t).tolist())))
        rows = {"stamp": [0, 0, 0], "latest": [0, 0, 0]}  # leftovers, far kept, far total
        rng = np.random.default_rng(1)
        for k in range(args.frames):
            t_f = 0.5 + k / 30.0
            pts = frame_points(dc, sf, q_of(t_f), rng)
            on = near.classify(pts, q_of(t_f)) != 0
            env = far.classify(pts, q_of(t_f)) == 0
            latest_t = t_js[t_js <= t_f + age_s][-1]
            for how, q in (("stamp", buf.at(int(round(t_f * 1e9)))), ("latest", q_of(latest_t))):
                kept = sf.classify(pts, q, origin_world=origin) == 0
                rows[how][0] += int((kept & on).sum())
                rows[how][1] += int((kept & env).sum())
                rows[how][2] += int(env.sum())
        out[f"speed_{speed}_rad_s"] = {how: {"leftovers_within_1cm": r[0], "far_kept_share": round(r[1] / r[2], 5)}
                                      for how, r in rows.items()}
    return out


# ------------------------------------------------------------------ the camera stand-in (e2e)
def camera_frames(width: int, n: int) -> tuple[list[bytearray], Any, Any]:
    """(n serialised 16UC1 Images (stamp 0), the CameraInfo message, the arm) of the arm at rest, each its own noise."""
    import numpy as np

    from clearance.server.ros2.rmw import typestore
    from clearance.server.scan.depth_render import depth_u16, solids_of_pieces

    ts = typestore()
    T = ts.types
    arm, sf, dc, cam = scene_parts(width)
    rng = np.random.default_rng(0)
    solids = solids_of_pieces(sf.pieces, sf.link_frames(np.deg2rad(Q_BENCH_DEG)[None])[0], sf.links)
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=cam.frame_id)
    out = []
    for _ in range(n):
        mm = depth_u16(dc.render(solids, rng))
        msg = T["sensor_msgs/msg/Image"](header=hdr, height=cam.height, width=cam.width, encoding="16UC1",
                                         is_bigendian=0, step=cam.width * 2, data=np.frombuffer(mm.tobytes(), np.uint8))
        out.append(bytearray(ts.serialize_cdr(msg, "sensor_msgs/msg/Image")))
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = T["sensor_msgs/msg/CameraInfo"](
        header=hdr, height=cam.height, width=cam.width, distortion_model="plumb_bob", d=np.zeros(5),
        k=np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1.0]), r=np.eye(3).reshape(-1), p=np.zeros(12),
        binning_x=0, binning_y=0, roi=roi)
    return out, info, arm


def run_camera_child(args: argparse.Namespace) -> int:
    """Joint states at 100 Hz and CameraInfo at 1 Hz all along; depth frames at --camera-hz while stdin says "on"."""
    import numpy as np
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config
    from clearance.server.bench.ros2 import restamp
    from clearance.server.ros2.messages import header
    from clearance.server.ros2.rmw import Ros2Node

    frames, info, arm = camera_frames(args.width, 4)
    session = zenoh.open(zenoh_config(TransportConfig.client(args.connect)))
    node = Ros2Node(session, node="camera_stand_in")
    images = node.publisher("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image")
    infos = node.publisher("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo")
    joints = node.publisher("/joint_states", "sensor_msgs/msg/JointState")
    T = node.types.types
    on, stop = threading.Event(), threading.Event()

    def read_stdin() -> None:
        for line in sys.stdin:
            cmd = line.strip()
            if cmd in ("on", "off"):
                (on.set if cmd == "on" else on.clear)()
            elif cmd == "quit":
                break
        stop.set()

    threading.Thread(target=read_stdin, daemon=True).start()
    print(f"camera stand-in: {len(frames)} frames of {args.width} px, {len(frames[0])} bytes each; ready", flush=True)
    q = np.deg2rad(Q_BENCH_DEG)
    sent = 0
    next_joint = next_frame = next_info = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_joint:
            joints.publish(T["sensor_msgs/msg/JointState"](header=header(node.types, time.time_ns(), ""),
                                                           name=list(arm.joint_names), position=q, velocity=np.zeros(0),
                                                           effort=np.zeros(0)))
            next_joint += 0.01
        if now >= next_info:
            infos.publish(info)
            next_info += 1.0
        if on.is_set() and now >= next_frame:
            f = frames[sent % len(frames)]
            restamp(f, time.time_ns())
            images.publish_cdr(f)
            sent += 1
            next_frame = max(next_frame + 1.0 / args.camera_hz, now)
        elif not on.is_set():
            next_frame = now
        time.sleep(max(0.0, min(next_joint, next_frame if on.is_set() else next_joint) - time.monotonic()))
    print(f"camera stand-in: {sent} frames sent", flush=True)
    node.close()
    session.close()
    return 0


def _sched_preexec(priority: int) -> Any:
    """A child's preexec_fn: SCHED_FIFO at ``priority``, or normal scheduling for 0 (not this process's FIFO)."""
    def apply() -> None:
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return apply


def e2e_part(args: argparse.Namespace) -> dict[str, Any]:
    """The processes of the module docstring, blocks without and with frames; the figures."""
    import numpy as np

    from clearance.proto import keys
    from clearance.proto.config import TransportConfig
    from clearance.proto.lifecycle import realtime_permitted, realtime_preexec
    from clearance.proto.messages import DistanceReply, DistanceRequest
    from clearance.proto.rpc import Requester
    from clearance.server.bench.ros2 import _cpu_s, _pct
    from clearance.server.scan.depth_render import look_at
    from clearance.server.scene import resolve_scene_path

    rt = args.realtime != "off" and realtime_permitted()
    if args.realtime == "on" and not rt:
        raise RuntimeError("--realtime on: SCHED_FIFO is not permitted here")
    pipeline = _sched_preexec(args.bridge_priority) if rt else None
    scene, path = "sensebench", resolve_scene_path("iiwa_table")
    ep, ros_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    tmp = tempfile.mkdtemp(prefix="clearance-sense-bench-")
    logs = {k: os.path.join(tmp, f"{k}.log") for k in ("server", "bridge", "camera")}
    stats_path = os.path.join(tmp, "bridge.json")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    me = [sys.executable, "-m", "clearance.client.cli"]
    procs: dict[str, subprocess.Popen] = {}
    T = look_at(CAMERA_EYE_M, CAMERA_TARGET_M)
    from scipy.spatial.transform import Rotation

    pose = "camera_depth_optical_frame=" + ",".join(f"{v:.17g}" for v in [*T[:3, 3],
                                                                           *Rotation.from_matrix(T[:3, :3]).as_quat()])

    def start(name: str, cmd: list[str], **kw: Any) -> subprocess.Popen:
        with open(logs[name], "wb") as log:
            procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, **kw)
        return procs[name]

    lat: dict[str, list[float]] = {"idle": [], "frames": []}
    block_p99: dict[str, list[float]] = {"idle": [], "frames": []}
    cpu: dict[str, dict[str, float]] = {"idle": {}, "frames": {}}
    wall = {"idle": 0.0, "frames": 0.0}
    load = [os.getloadavg()[0]]
    try:
        start("server", [*me, "serve", "--listen", ep, "--scene-name", scene, "--scene", path],
              preexec_fn=realtime_preexec(20 if rt else None))
        wait_for_log(logs["server"], "listening on", procs["server"], 120.0)
        start("bridge", [*me, "ros2", "--connect", ep, "--scene-name", scene, "--ros-listen", ros_ep, "--scene", path,
                         "--robot", "iiwa", "--cloud-topic", "", "--depth-topic", "/camera/depth/image_rect_raw",
                         "--frame-pose", pose, "--no-crop", "--crop-box=" + CROP_BOX, "--pairs-like", "table",
                         "--self-padding-m", str(PAD_M), "--stats-out", stats_path], preexec_fn=pipeline)
        wait_for_log(logs["bridge"], "; ready", procs["bridge"], 120.0)
        cam = start("camera", [sys.executable, "-m", "clearance.server.bench.sense", "--camera-child",
                               "--connect", ros_ep, "--width", str(args.width), "--camera-hz", str(args.camera_hz)],
                    stdin=subprocess.PIPE, text=True, preexec_fn=pipeline)
        wait_for_log(logs["camera"], "; ready", cam, 300.0)
        if rt:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
        with Requester(transport=TransportConfig.client(ep), scene=scene, timeout_s=2.0) as c:
            c.wait_for_server(10.0)
            querier = c.declare_querier(keys.distance(scene))
            payload = DistanceRequest(poses={}, robot="iiwa", q=tuple(np.deg2rad(Q_BENCH_DEG).tolist())).encode()
            for _ in range(300):
                DistanceReply.decode(c.call(keys.distance(scene), payload, querier=querier))
            period, n_block = 1.0 / args.query_hz, round(args.block_s * args.query_hz)
            for k in range(2 * args.blocks):
                kind = "idle" if k % 2 == 0 else "frames"
                cam.stdin.write("on\n" if kind == "frames" else "off\n")
                cam.stdin.flush()
                time.sleep(2.0)
                c0 = {n: _cpu_s(p.pid) for n, p in procs.items()}
                w0 = time.monotonic()
                for i in range(n_block):
                    time.sleep(max(0.0, w0 + i * period - time.monotonic()))
                    t0 = time.perf_counter()
                    DistanceReply.decode(c.call(keys.distance(scene), payload, querier=querier))
                    lat[kind].append(time.perf_counter() - t0)
                wall[kind] += time.monotonic() - w0
                block_p99[kind].append(round(_pct(lat[kind][-n_block:], 99) * 1e3, 3))
                c1 = {n: _cpu_s(p.pid) for n, p in procs.items()}
                for n in c0:
                    cpu[kind][n] = cpu[kind].get(n, 0.0) + c1[n] - c0[n]
            querier.undeclare()
        load.append(os.getloadavg()[0])
        cam.stdin.write("quit\n")
        cam.stdin.flush()
        cam.wait(30)
    finally:
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        for name in ("camera", "bridge", "server"):
            p = procs.get(name)
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
    with open(stats_path) as f:
        bridge = json.load(f)
    out: dict[str, Any] = {"pixels": args.width * (args.width * 3 // 4), "camera_hz": args.camera_hz, "sched_fifo": rt,
                           "bridge_priority": args.bridge_priority if rt else None,
                           "load_average_1min_start_end": load}
    for kind in ("idle", "frames"):
        out[f"query_{kind}_p50_ms"] = _pct(lat[kind], 50) * 1e3
        out[f"query_{kind}_p99_ms"] = _pct(lat[kind], 99) * 1e3
        out[f"cpu_{kind}_percent"] = {n: round(100.0 * v / wall[kind], 1) for n, v in cpu[kind].items()}
        out[f"query_{kind}_p99_ms_per_block"] = block_p99[kind]
    out["p99_ratio"] = out["query_frames_p99_ms"] / out["query_idle_p99_ms"]
    for k in ("clouds_in", "clouds_swapped", "clouds_superseded", "clouds_dropped", "points_kept_last",
              "self_contained_last", "self_shadowed_last", "dropped_by_cause"):
        out[k] = bridge[k]
    for k in ("age_p50_s", "age_p99_s", "age_max_s", "process_p50_s", "process_p99_s", "filter_p50_s", "filter_p99_s"):
        out[k.replace("_s", "_ms")] = bridge[k] * 1e3 if bridge[k] is not None else math.nan
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)
    return out


def run(args: argparse.Namespace) -> int:
    if args.camera_child:
        return run_camera_child(args)
    out: dict[str, Any] = {"load_average_1min_at_start": os.getloadavg()[0]}
    for part, fn in (("filter", filter_part), ("accuracy", accuracy_part), ("e2e", e2e_part)):
        if args.part in ("all", part):
            out[part] = fn(args)
            print(json.dumps({part: out[part]}, indent=1), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance sense-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
