"""`clearance ros2-bench`: an Ouster-class PointCloud2 (300k points, 10 Hz) through `clearance ros2`, against the query latency.

Processes, on loopback, as they would run beside a robot:

- `clearance serve` (the paper scene);
- `clearance ros2`, its ROS 2 session listening for the LiDAR, the server's
  session connected to the server (crop: the paper's working area; 3 cm spacing;
  the crane's self-filter at the streamed joint state; markers at 10 Hz);
- a LiDAR stand-in (this module, ``--lidar-child``): an rmw_zenoh node that
  publishes ``sensor_msgs/msg/JointState`` at 100 Hz all along and, while told
  so on its stdin, ``sensor_msgs/msg/PointCloud2`` at ``--cloud-hz``: 128
  rings x 2344 columns (300,032 points), the layout of ouster_ros's point
  (x, y, z float32, intensity, t, reflectivity, ring, ambient, range; point_step
  48: 14.4 MB a message), cast once against the paper's floor, box and crane
  from a sensor 2 m up beside the slew axis, no returns NaN (is_dense false),
  range noise 1 cm drawn per frame. The stand-in serialises ``--frames``
  frames with rosbags at start and re-stamps them in place when it sends one
  (bytes 4-11 of the CDR: header.stamp; checked against rosbags' reading at
  start), so that its own CPU stays off the figure;
- this process: distance queries at ``--query-hz`` (the controller's 100 Hz,
  the robot's joints), blocks without clouds alternating with blocks with.

Figures: query latency p50 / p99 / max per kind of block and the p99 ratio
(target <= 1.2), the age of the environment (the cloud's stamp to the
server's acknowledgement of the swap: the bridge's own counters), the
clouds ingested per second, and each process's CPU share during the blocks.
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

#: The LiDAR's mount (world frame): 2 m up, 0.5 m beside the slew axis, looking along +x.
LIDAR_XYZ_M = (0.0, 0.5, 2.0)
LIDAR_FRAME = "os_sensor"
#: The crane's pose for the bench: the grabber in front of the box (as scan-bench).
BENCH_Q = (math.radians(10.0), 0.25, -1.0, 0.3)
JOINTS = ("slew", "lift", "tilt", "telescope")
#: ouster_ros's PointOS layout: name -> (offset, PointField datatype, numpy format).
OUSTER_FIELDS = (("x", 0, 7, "<f4"), ("y", 4, 7, "<f4"), ("z", 8, 7, "<f4"), ("intensity", 16, 7, "<f4"),
                 ("t", 20, 6, "<u4"), ("reflectivity", 24, 4, "<u2"), ("ring", 26, 4, "<u2"),
                 ("ambient", 28, 4, "<u2"), ("range", 32, 6, "<u4"))
POINT_STEP = 48


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--rings", type=int, default=128, help="LiDAR rings (the cloud's height)")
    parser.add_argument("--columns", type=int, default=2344, help="LiDAR columns (width; 128 x 2344 = 300,032 points)")
    parser.add_argument("--cloud-hz", type=float, default=10.0, help="point clouds per second")
    parser.add_argument("--frames", type=int, default=8, help="distinct frames (noise draws) the stand-in cycles through")
    parser.add_argument("--block-s", type=float, default=6.0, help="length of one measuring block, seconds")
    parser.add_argument("--blocks", type=int, default=6,
                        help="blocks of each kind (no clouds / clouds), alternating (short and many: the machine's "
                             "own noise falls on both kinds alike)")
    parser.add_argument("--query-hz", type=float, default=100.0, help="distance queries per second")
    parser.add_argument("--bridge-nice", type=int, default=0, help="the bridge's `--nice`")
    parser.add_argument("--pin", action="store_true",
                        help="CPU affinity: the server and this process on core 0, the bridge and the LiDAR on core 1")
    parser.add_argument("--realtime", choices=("auto", "on", "off"), default="auto",
                        help="SCHED_FIFO for the server (20) and this process, the querier (40), as the demo runs "
                             "the server and the controller; the bridge and the LiDAR stay at normal priority "
                             "(auto: where permitted)")
    parser.add_argument("--keep", action="store_true", help="keep the logs' folder (printed)")
    g = parser.add_argument_group("the LiDAR stand-in (run by the bench itself)")
    g.add_argument("--lidar-child", action="store_true", help=argparse.SUPPRESS)
    g.add_argument("--connect", default=None, help=argparse.SUPPRESS)


# ------------------------------------------------------------------ the LiDAR stand-in
def lidar_ranges(rings: int, columns: int) -> tuple[Any, Any]:
    """(dirs (rings, columns, 3) unit rays in the sensor frame, t (rings, columns) first-hit range, inf = none)."""
    import numpy as np

    from clearance.server.scan.scanner import SimWorld

    elev = np.radians(np.linspace(-22.5, 22.5, rings))[::-1]  # ring 0 looks up, as Ouster's
    azim = np.linspace(0.0, 2 * np.pi, columns, endpoint=False)
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    dirs = np.stack([ce * np.cos(azim)[None, :], ce * np.sin(azim)[None, :], np.broadcast_to(se, (rings, columns))], axis=-1)
    world = SimWorld(crane_q=BENCH_Q)
    t, _ = world.caster(np.asarray(BENCH_Q)).cast(np.asarray(LIDAR_XYZ_M), dirs.reshape(-1, 3))  # sensor frame = world axes
    t = t.reshape(rings, columns)
    t[t > 100.0] = np.inf  # the sensor's range
    return dirs, t


def lidar_frames(rings: int, columns: int, n_frames: int, seed: int = 0) -> list[bytes]:
    """``n_frames`` serialised PointCloud2 messages (CDR, by rosbags), stamp zero, each with its own range noise."""
    import numpy as np

    from clearance.server.ros2.rmw import typestore

    ts = typestore()
    T = ts.types
    dirs, t = lidar_ranges(rings, columns)
    rng = np.random.default_rng(seed)
    dt = np.dtype({"names": [f[0] for f in OUSTER_FIELDS], "formats": [f[3] for f in OUSTER_FIELDS],
                   "offsets": [f[1] for f in OUSTER_FIELDS], "itemsize": POINT_STEP})
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d, _ in OUSTER_FIELDS]
    out = []
    for _ in range(n_frames):
        r = t + rng.normal(0.0, 0.01, t.shape)
        with np.errstate(invalid="ignore"):
            p = dirs * r[..., None]  # no return: inf (or inf * 0 = NaN), replaced by NaN below
        rec = np.zeros(rings * columns, dtype=dt)
        with np.errstate(invalid="ignore"):
            for k, c in enumerate("xyz"):
                rec[c] = np.where(np.isfinite(r), p[..., k], np.nan).reshape(-1)
        rec["ring"] = np.repeat(np.arange(rings), columns)
        rec["range"] = np.where(np.isfinite(r), r * 1000.0, 0).reshape(-1).astype(np.uint32)
        msg = T["sensor_msgs/msg/PointCloud2"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=LIDAR_FRAME),
            height=rings, width=columns, fields=fields, is_bigendian=False, point_step=POINT_STEP,
            row_step=POINT_STEP * columns, data=np.frombuffer(rec.tobytes(), dtype=np.uint8), is_dense=False)
        out.append(bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")))
    return out


def restamp(cdr: bytearray, t_ns: int) -> None:
    """header.stamp of a serialised message, in place: after the 4-byte encapsulation, int32 sec and uint32 nanosec (LE)."""
    cdr[4:12] = int(t_ns // 1_000_000_000).to_bytes(4, "little", signed=True) + int(t_ns % 1_000_000_000).to_bytes(4, "little")


def run_lidar_child(args: argparse.Namespace) -> int:
    """Joint states at 100 Hz; point clouds at --cloud-hz while stdin last said "on"; "quit" ends."""
    import numpy as np
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config
    from clearance.server.ros2.messages import header
    from clearance.server.ros2.rmw import Ros2Node

    frames = [bytearray(f) for f in lidar_frames(args.rings, args.columns, args.frames)]
    node_session = zenoh.open(zenoh_config(TransportConfig.client(args.connect)))
    node = Ros2Node(node_session, node="lidar_stand_in")
    check = bytearray(frames[0])
    restamp(check, 1_234_567_890_987_654_321)
    st = node.decode(bytes(check), "sensor_msgs/msg/PointCloud2").header.stamp
    assert (st.sec, st.nanosec) == (1_234_567_890, 987_654_321), "restamp does not write header.stamp"
    clouds = node.publisher("/points", "sensor_msgs/msg/PointCloud2")
    joints = node.publisher("/joint_states", "sensor_msgs/msg/JointState")
    T = node.types.types
    on = threading.Event()
    stop = threading.Event()

    def read_stdin() -> None:
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "on":
                on.set()
            elif cmd == "off":
                on.clear()
            elif cmd == "quit":
                break
        stop.set()

    threading.Thread(target=read_stdin, daemon=True).start()
    print(f"lidar stand-in: {len(frames)} frames of {args.rings} x {args.columns} points, "
          f"{len(frames[0])} bytes each; ready", flush=True)
    sent = 0
    next_joint = next_cloud = time.monotonic()
    q = np.asarray(BENCH_Q)
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_joint:
            joints.publish(T["sensor_msgs/msg/JointState"](header=header(node.types, time.time_ns(), ""), name=list(JOINTS),
                                                           position=q, velocity=np.zeros(0), effort=np.zeros(0)))
            next_joint += 0.01
        if on.is_set() and now >= next_cloud:
            f = frames[sent % len(frames)]
            restamp(f, time.time_ns())
            clouds.publish_cdr(f)
            sent += 1
            next_cloud = max(next_cloud + 1.0 / args.cloud_hz, now)
        elif not on.is_set():
            next_cloud = now
        time.sleep(max(0.0, min(next_joint, next_cloud if on.is_set() else next_joint) - time.monotonic()))
    print(f"lidar stand-in: {sent} clouds sent", flush=True)
    node.close()
    node_session.close()
    return 0


# ------------------------------------------------------------------ the bench


def _pin(pid: int, core: int) -> None:
    """Every thread of a process onto one core (sched_setaffinity is per thread)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        os.sched_setaffinity(int(tid), {core})


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def _pct(xs: list[float], p: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs), p)) if xs else math.nan


def bench(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from clearance.proto import keys
    from clearance.proto.config import TransportConfig
    from clearance.proto.lifecycle import realtime_permitted, realtime_preexec
    from clearance.proto.messages import DistanceReply, DistanceRequest
    from clearance.proto.rpc import Requester

    rt = args.realtime != "off" and realtime_permitted()
    if args.realtime == "on" and not rt:
        raise RuntimeError("--realtime on: SCHED_FIFO is not permitted here")
    scene = "ros2bench"
    ep, ros_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    tmp = tempfile.mkdtemp(prefix="clearance-ros2-bench-")
    logs = {k: os.path.join(tmp, f"{k}.log") for k in ("server", "bridge", "lidar")}
    stats_path = os.path.join(tmp, "bridge.json")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    me = [sys.executable, "-m", "clearance.client.cli"]
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, cmd: list[str], **kw: Any) -> subprocess.Popen:
        with open(logs[name], "wb") as log:
            procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, **kw)
        return procs[name]

    lat: dict[str, list[float]] = {"idle": [], "clouds": []}
    versions: dict[str, set[int]] = {"idle": set(), "clouds": set()}
    cpu: dict[str, dict[str, float]] = {"idle": {}, "clouds": {}}
    wall: dict[str, float] = {"idle": 0.0, "clouds": 0.0}
    block_p99: dict[str, list[float]] = {"idle": [], "clouds": []}
    load = [os.getloadavg()[0]]
    try:
        start("server", [*me, "serve", "--listen", ep, "--scene-name", scene], preexec_fn=realtime_preexec(20 if rt else None))
        wait_for_log(logs["server"], "listening on", procs["server"], 60.0)
        start("bridge", [*me, "ros2", "--connect", ep, "--scene-name", scene, "--ros-listen", ros_ep,
                         "--frame-pose", f"{LIDAR_FRAME}={','.join(str(v) for v in LIDAR_XYZ_M)}",
                         "--nice", str(args.bridge_nice), "--stats-out", stats_path])
        wait_for_log(logs["bridge"], "; ready", procs["bridge"], 60.0)
        lidar = start("lidar", [sys.executable, "-m", "clearance.server.bench.ros2", "--lidar-child", "--connect", ros_ep,
                                "--rings", str(args.rings), "--columns", str(args.columns), "--cloud-hz", str(args.cloud_hz),
                                "--frames", str(args.frames)], stdin=subprocess.PIPE, text=True)
        wait_for_log(logs["lidar"], "; ready", lidar, 300.0)
        if args.pin:
            for name, core in (("server", 0), ("bridge", 1), ("lidar", 1)):
                _pin(procs[name].pid, core)
            os.sched_setaffinity(0, {0})
        q = np.asarray(BENCH_Q)
        if rt:  # before the session opens: Zenoh's threads inherit the policy
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
        with Requester(transport=TransportConfig.client(ep), scene=scene, timeout_s=2.0) as c:
            c.wait_for_server(10.0)
            querier = c.declare_querier(keys.distance(scene))
            payload = DistanceRequest(poses={}, robot="crane", q=tuple(q.tolist())).encode()

            def distance() -> DistanceReply:
                return DistanceReply.decode(c.call(keys.distance(scene), payload, querier=querier))

            for _ in range(300):  # warm up
                distance()
            period = 1.0 / args.query_hz
            n_block = round(args.block_s * args.query_hz)  # queries per block
            for k in range(2 * args.blocks):
                kind = "idle" if k % 2 == 0 else "clouds"
                lidar.stdin.write("on\n" if kind == "clouds" else "off\n")
                lidar.stdin.flush()
                time.sleep(2.0)  # the stream (or its end) settles: the first swaps, the last one
                c0 = {n: _cpu_s(p.pid) for n, p in procs.items()} | {"bench": time.process_time()}
                w0 = time.monotonic()
                # a count of queries, each at its own absolute time w0 + i period: a float sum of periods
                # compared against an end time runs one query more or less depending on rounding
                for i in range(n_block):
                    time.sleep(max(0.0, w0 + i * period - time.monotonic()))
                    t0 = time.perf_counter()
                    r = distance()
                    lat[kind].append(time.perf_counter() - t0)
                    versions[kind].add(r.scene_version)
                wall[kind] += time.monotonic() - w0
                block_p99[kind].append(round(_pct(lat[kind][-n_block:], 99) * 1e3, 3))
                c1 = {n: _cpu_s(p.pid) for n, p in procs.items()} | {"bench": time.process_time()}
                for n in c0:
                    cpu[kind][n] = cpu[kind].get(n, 0.0) + c1[n] - c0[n]
            querier.undeclare()
        load.append(os.getloadavg()[0])
        lidar.stdin.write("quit\n")
        lidar.stdin.flush()
        lidar.wait(30)
    finally:
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        for name in ("lidar", "bridge", "server"):
            p = procs.get(name)
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
    with open(stats_path) as f:
        bridge = json.load(f)
    out: dict[str, Any] = {"points_per_cloud": args.rings * args.columns, "cloud_hz": args.cloud_hz,
                           "bytes_per_cloud": args.rings * args.columns * POINT_STEP, "logs": tmp}
    for kind in ("idle", "clouds"):
        xs = lat[kind]
        out[f"query_{kind}_n"] = len(xs)
        out[f"query_{kind}_p50_ms"] = _pct(xs, 50) * 1e3
        out[f"query_{kind}_p99_ms"] = _pct(xs, 99) * 1e3
        out[f"query_{kind}_max_ms"] = max(xs) * 1e3 if xs else math.nan
        out[f"query_{kind}_versions_seen"] = len(versions[kind])
        out[f"cpu_{kind}_percent"] = {n: round(100.0 * v / wall[kind], 1) for n, v in cpu[kind].items()}
        out[f"query_{kind}_p99_ms_per_block"] = block_p99[kind]
    out["p99_ratio"] = out["query_clouds_p99_ms"] / out["query_idle_p99_ms"]
    out["load_average_1min_start_end"] = load
    out["pinned"] = bool(args.pin)
    out["sched_fifo"] = rt
    out["p50_ratio"] = out["query_clouds_p50_ms"] / out["query_idle_p50_ms"]
    out["clouds_in"], out["clouds_swapped"] = bridge["clouds_in"], bridge["clouds_swapped"]
    out["clouds_superseded"], out["clouds_dropped"] = bridge["clouds_superseded"], bridge["clouds_dropped"]
    out["swaps_per_s_during_clouds"] = len(versions["clouds"]) / wall["clouds"] if wall["clouds"] else math.nan
    for k in ("age_p50_s", "age_p99_s", "age_max_s", "process_p50_s", "process_p99_s"):
        out[k.replace("_s", "_ms")] = bridge[k] * 1e3 if bridge[k] is not None else math.nan
    out["points_kept_last"] = bridge["points_kept_last"]
    out["dropped_by_cause"] = bridge["dropped_by_cause"]
    if not args.keep:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        out.pop("logs")
    return out


def run(args: argparse.Namespace) -> int:
    if args.lidar_child:
        return run_lidar_child(args)
    out = bench(args)
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance ros2-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
