"""`clearance scan-bench`: scan pipeline throughput, 1M-point downsample + index, query latency during live updates.

Three parts, one table (``--json FILE`` writes the figures):

1. Pipeline: a simulated sweep's raw lines (ray casting timed apart) through
   crop, self-filter and downsampling, line by line; points per second in.
2. A 1M-point cloud (the paper's floor and box, finer grid, 2 mm noise):
   downsampling to 3 cm, then ``methods.fast.build_tree`` of the result.
3. Zenoh round trip of the paper's distance query (robot joints, all pairs,
   100 Hz) against `clearance serve-live` in a subprocess: blocks with no
   updates alternate with blocks during which a `clearance scan --stream`
   subprocess streams lines at 25 Hz and the server swaps the environment in
   once per second. p50 / p99 of each, and their ratio (target p99 <= 1.2x).

``--las-points N`` is a mode of its own: a synthetic N-point site survey
(LAS 1.4, UTM coordinates, scale 1 mm, classes) is written, then read and
downsampled to 3 cm in a fresh process streamed in chunks (laspy's chunk
iterator -> pointfiles -> cloudproc.process_chunks), and, as the baseline in
the same run, in another fresh process whole (laspy.read, then downsample):
points per second and peak memory (VmHWM) of each.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from typing import Any

from clearance.proto.config import command_main
from clearance.proto.lifecycle import free_port, wait_for_log


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--block-s", type=float, default=6.0, help="length of one measuring block, seconds")
    parser.add_argument("--blocks", type=int, default=3, help="blocks of each kind (no updates / updates), alternating")
    parser.add_argument("--rate-hz", type=float, default=100.0, help="query rate (default 100: the controller's)")
    parser.add_argument("--worker", choices=("process", "thread"), default="process",
                        help="the server's live processing: a child process (default) or a thread")
    parser.add_argument("--skip-zenoh", action="store_true", help="parts 1 and 2 only")
    parser.add_argument("--points", type=int, default=1_000_000, help="size of the big cloud (default 1M)")
    g = parser.add_argument_group("LAS mode")
    g.add_argument("--las-points", type=int, default=None, metavar="N",
                   help="instead: read and downsample an N-point LAS survey, streamed and whole (e.g. 10000000)")
    g.add_argument("--las-file", default=None, metavar="FILE",
                   help="with --las-points: use this LAS / LAZ file instead of writing one (--las-points ignored)")
    g.add_argument("--las-chunk-points", type=int, default=1_000_000, help="points per chunk (default 1M)")
    g.add_argument("--las-spacing-m", type=float, default=0.03, help="downsampling spacing (default 0.03)")
    g.add_argument("--las-no-baseline", action="store_true", help="skip the whole-file baseline")


def _pct(xs: list[float], p: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs), p)) if xs else math.nan


# ------------------------------------------------------------------ part 1
def bench_pipeline() -> dict[str, Any]:
    from clearance.server.model.kinematics import DEFAULT_CRANE
    from clearance.server.scan.cloudproc import Crop, ScanPipeline, SelfFilter
    from clearance.server.scan.scanner import (
        SimulatedScanner,
        simulated_environment_cloud,
    )

    sc = SimulatedScanner(seed=0)
    t0 = time.perf_counter()
    lines = list(sc.sweep())
    cast_s = time.perf_counter() - t0
    out: dict[str, Any] = {"lines": len(lines), "beams": len(lines) * sc.params.n_beams, "cast_line_by_line_s": cast_s}
    t0 = time.perf_counter()
    sc.sweep_points()
    out["cast_batched_s"] = time.perf_counter() - t0
    sf = SelfFilter(DEFAULT_CRANE)
    for label, batch in (("batched", 4096), ("per_line", 1)):
        best = math.inf
        for _ in range(3):
            pipe = ScanPipeline(sc.params, Crop(), sf, 0.03, batch_points=batch)
            t0 = time.perf_counter()
            for ln in lines:
                pipe.add_line(ln)
            cloud = pipe.cloud()
            best = min(best, time.perf_counter() - t0)
        out[f"pipeline_{label}_s"] = best
        out[f"pipeline_{label}_points_per_s"] = out["beams"] / best
        out[f"pipeline_{label}_kept"] = len(cloud)
    out["echoes"] = pipe.stats.echoes
    out["cropped"] = pipe.stats.cropped
    t0 = time.perf_counter()
    env = simulated_environment_cloud(None, 0)
    out["simulated_environment_cloud_s"] = time.perf_counter() - t0
    out["simulated_environment_points"] = len(env)
    return out


# ------------------------------------------------------------------ part 2
def bench_big(n: int) -> dict[str, Any]:
    import numpy as np

    from clearance.server.bench.trajectories import scaled_environment
    from clearance.server.engine.methods.fast import build_tree
    from clearance.server.scan.cloudproc import downsample

    pts = scaled_environment(n)
    pts = pts + np.random.default_rng(0).normal(0.0, 0.002, pts.shape)
    t0 = time.perf_counter()
    kept = downsample(pts, 0.03)
    ds = time.perf_counter() - t0
    t0 = time.perf_counter()
    build_tree(np.ascontiguousarray(kept))
    tree = time.perf_counter() - t0
    t0 = time.perf_counter()
    build_tree(np.ascontiguousarray(pts))
    tree_raw = time.perf_counter() - t0
    return {"big_points": len(pts), "big_kept": len(kept), "big_downsample_s": ds, "big_tree_s": tree,
            "big_downsample_and_tree_s": ds + tree, "big_tree_of_raw_s": tree_raw}


# ------------------------------------------------------------------ part 3


def bench_live(block_s: float, blocks: int, rate_hz: float, worker: str = "process") -> dict[str, Any]:
    import tempfile

    import numpy as np

    from clearance.proto import keys
    from clearance.proto.config import TransportConfig
    from clearance.proto.messages import DistanceReply, DistanceRequest
    from clearance.proto.rpc import Requester

    ep = f"tcp/127.0.0.1:{free_port()}"
    scene = "scanbench"
    tmp = tempfile.mkdtemp(prefix="clearance-scan-bench-")
    log_path = os.path.join(tmp, "server.log")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "wb") as log:
        srv = subprocess.Popen([sys.executable, "-m", "clearance.server.service.live_env", "--listen", ep, "--scene-name", scene,
                                "--live-rate-hz", "1", "--live-worker", worker], stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        wait_for_log(log_path, "listening on", srv, 60.0)
        q = np.array([math.radians(10.0), 0.25, -1.0, 0.3])  # the grabber near the box front
        with Requester(transport=TransportConfig.client(ep), scene=scene, timeout_s=2.0) as c:
            c.wait_for_server(10.0)
            querier = c.declare_querier(keys.distance(scene))
            payload = DistanceRequest({}, "crane", tuple(q.tolist())).encode()

            def distance() -> DistanceReply:
                return DistanceReply.decode(c.call(keys.distance(scene), payload, querier=querier))

            for _ in range(200):  # warm up
                distance()
            lat: dict[str, list[float]] = {"static": [], "updating": []}
            versions: dict[str, set[int]] = {"static": set(), "updating": set()}
            period = 1.0 / rate_hz
            for k in range(2 * blocks):
                kind = "static" if k % 2 == 0 else "updating"
                streamer = None
                if kind == "updating":
                    streamer = subprocess.Popen(
                        [sys.executable, "-m", "clearance.server.scan.sweep", "--simulate", "--stream", "environment", "--realtime",
                         "--sweeps", "1000", "--connect", ep, "--scene-name", scene, "--spacing-m", "0.03"],
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
                    time.sleep(2.5)  # its start-up (imports, session) is not part of the measurement
                t_next = time.monotonic()
                t_end = t_next + block_s
                while t_next < t_end:
                    time.sleep(max(0.0, t_next - time.monotonic()))
                    t0 = time.perf_counter()
                    r = distance()
                    lat[kind].append(time.perf_counter() - t0)
                    versions[kind].add(r.scene_version)
                    t_next += period
                if streamer is not None:
                    streamer.terminate()
                    streamer.wait(10)
                    time.sleep(2.0)  # the last rebuild, then quiet
            querier.undeclare()
    finally:
        srv.terminate()
        try:
            srv.wait(15)
        except subprocess.TimeoutExpired:
            srv.kill()
    out: dict[str, Any] = {}
    for kind in ("static", "updating"):
        out[f"query_{kind}_n"] = len(lat[kind])
        out[f"query_{kind}_p50_ms"] = _pct(lat[kind], 50) * 1e3
        out[f"query_{kind}_p99_ms"] = _pct(lat[kind], 99) * 1e3
        out[f"query_{kind}_max_ms"] = max(lat[kind]) * 1e3 if lat[kind] else math.nan
        out[f"query_{kind}_versions_seen"] = len(versions[kind])
    out["p99_ratio"] = out["query_updating_p99_ms"] / out["query_static_p99_ms"]
    out["p50_ratio"] = out["query_updating_p50_ms"] / out["query_static_p50_ms"]
    return out


# ------------------------------------------------------------------ LAS mode
#: The synthetic survey's origin in UTM (zone 35N-like easting, northing; height), metres.
SITE_UTM_M = (389_500.0, 6_700_100.0, 112.0)


def write_site_las(path: str, n_points: int, *, seed: int = 0, chunk_points: int = 1_000_000) -> dict[str, Any]:
    """A synthetic terrestrial survey of a 20 x 20 m crane site as LAS 1.4 (point format 6), written in chunks.

    Ground (class 2, a gentle slope, 5 mm noise; 60 % of the points), two
    buildings (class 6: walls and roofs, 30 %) and vegetation (class 5: blobs
    around ten stems, 10 %), in UTM coordinates about SITE_UTM_M; scale 1 mm,
    header offset at SITE_UTM_M. Points in random order across the site.
    """
    import laspy
    import numpy as np

    rng = np.random.default_rng(seed)
    e0, n0, h0 = SITE_UTM_M
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array(SITE_UTM_M)
    buildings = [((-8.0, 3.0), (6.0, 4.0, 5.0)), ((4.0, -7.0), (5.0, 5.0, 7.0))]  # (x0, y0), (dx, dy, h)
    stems = rng.uniform(-9.0, 9.0, (10, 2))
    t0 = time.perf_counter()
    with laspy.open(path, mode="w", header=header) as w:
        left = n_points
        while left > 0:
            m = min(chunk_points, left)
            left -= m
            kind = rng.choice(3, size=m, p=(0.6, 0.3, 0.1))
            xyz = np.empty((m, 3))
            cls = np.empty(m, dtype=np.uint8)
            g = kind == 0
            k = int(g.sum())
            xyz[g, :2] = rng.uniform(-10.0, 10.0, (k, 2))
            xyz[g, 2] = 0.02 * xyz[g, 0] + rng.normal(0.0, 0.005, k)
            cls[g] = 2
            b = np.flatnonzero(kind == 1)
            which = rng.integers(0, len(buildings), len(b))
            for i, ((x0, y0), (dx, dy, hgt)) in enumerate(buildings):
                idx = b[which == i]
                u = rng.uniform(0.0, 1.0, (len(idx), 3))
                face = rng.integers(0, 5, len(idx))  # 4 walls, the roof
                px = np.where(face == 0, 0.0, np.where(face == 1, dx, u[:, 0] * dx))
                py = np.where(face == 2, 0.0, np.where(face == 3, dy, u[:, 1] * dy))
                px = np.where(face >= 2, u[:, 0] * dx, px)
                py = np.where(face < 2, u[:, 1] * dy, py)
                pz = np.where(face == 4, hgt, u[:, 2] * hgt)
                xyz[idx] = np.column_stack([x0 + px, y0 + py, pz])
            cls[b] = 6
            v = np.flatnonzero(kind == 2)
            s = stems[rng.integers(0, len(stems), len(v))]
            xyz[v] = np.column_stack([s, rng.uniform(2.0, 5.0, len(v))]) + rng.normal(0.0, 0.6, (len(v), 3))
            cls[v] = 5
            rec = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            rec.x, rec.y, rec.z = xyz[:, 0] + e0, xyz[:, 1] + n0, xyz[:, 2] + h0
            rec.classification = cls
            w.write_points(rec)
    return {"las_write_s": time.perf_counter() - t0, "las_bytes": os.path.getsize(path)}


def _vm_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def _las_child(path: str, mode: str, spacing_m: float, chunk_points: int, out: Any) -> None:
    """In a fresh process: read ``path`` and downsample it, streamed or whole; figures into the queue ``out``."""
    import laspy  # noqa: F401  (imported before the baseline RSS is taken, in both modes)
    import numpy as np
    from scipy.spatial import cKDTree

    from clearance.server.scan.cloudproc import downsample, process_chunks
    from clearance.server.scan.pointfiles import open_points

    base_kib = _vm_kib("VmRSS")
    t0 = time.perf_counter()
    if mode == "stream":
        with open_points(path, origin="auto", chunk_points=chunk_points) as s:
            kept = process_chunks(s, spacing_m=spacing_m)
        n = s.n_points
    else:  # the baseline: the whole file at once, laspy's scaled float64 coordinates
        las = laspy.read(path)
        o = np.array([round((las.header.mins[i] + las.header.maxs[i]) / 2) for i in range(2)] + [math.floor(las.header.mins[2])])
        pts = np.column_stack([np.asarray(las.x) - o[0], np.asarray(las.y) - o[1], np.asarray(las.z) - o[2]])
        n = len(pts)
        del las
        kept = downsample(pts, spacing_m)
    dt = time.perf_counter() - t0
    peak_kib = _vm_kib("VmHWM")
    d, _ = cKDTree(kept).query(kept, k=2)
    out.put({"mode": mode, "points": int(n), "kept": len(kept), "s": dt, "points_per_s": n / dt,
             "base_rss_mib": base_kib / 1024, "peak_rss_mib": peak_kib / 1024,
             "peak_over_base_mib": (peak_kib - base_kib) / 1024, "min_spacing_m": float(d[:, 1].min())})


def bench_las(args: argparse.Namespace) -> dict[str, Any]:
    import multiprocessing as mp
    import tempfile

    res: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="clearance-las-") as tmp:
        path = args.las_file
        if path is None:
            path = os.path.join(tmp, "site.las")
            res.update(write_site_las(path, args.las_points, chunk_points=args.las_chunk_points))
        ctx = mp.get_context("spawn")
        for mode in ("stream",) + (() if args.las_no_baseline else ("whole",)):
            q = ctx.Queue()
            proc = ctx.Process(target=_las_child, args=(path, mode, args.las_spacing_m, args.las_chunk_points, q))
            proc.start()
            got = q.get(timeout=3600)
            proc.join()
            res[mode] = got
    return res


def run_las(args: argparse.Namespace) -> int:
    res = bench_las(args)
    if "las_write_s" in res:
        print(f"wrote a {args.las_points}-point LAS 1.4 ({res['las_bytes'] / 2**20:.0f} MiB) in {res['las_write_s']:.1f} s")
    for mode in ("stream", "whole"):
        if mode not in res:
            continue
        r = res[mode]
        label = f"streamed, {args.las_chunk_points} points a chunk" if mode == "stream" else "whole file (laspy.read; baseline)"
        print(f"{label}: {r['points']} points -> {r['kept']} at {args.las_spacing_m} m in {r['s']:.2f} s "
              f"({r['points_per_s'] / 1e6:.2f} M points/s); peak RSS {r['peak_rss_mib']:.0f} MiB "
              f"({r['peak_over_base_mib']:.0f} MiB over the {r['base_rss_mib']:.0f} MiB after imports); "
              f"min spacing kept {r['min_spacing_m'] * 1e3:.2f} mm")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


# ------------------------------------------------------------------ CLI
def run(args: argparse.Namespace) -> int:
    if args.las_points is not None or args.las_file is not None:
        return run_las(args)
    res: dict[str, Any] = {}
    res.update(bench_pipeline())
    res.update(bench_big(args.points))
    if not args.skip_zenoh:
        res.update(bench_live(args.block_s, args.blocks, args.rate_hz, args.worker))
        res["live_worker"] = args.worker
    rows = [
        ("simulated sweep", f"{res['lines']} lines x 761 beams = {res['beams']} rays; cast {res['cast_batched_s']:.3f} s "
                            f"batched, {res['cast_line_by_line_s']:.3f} s line by line"),
        ("pipeline, batched 4096", f"{res['pipeline_batched_points_per_s'] / 1e6:.2f} M points/s in "
                                   f"({res['pipeline_batched_s'] * 1e3:.1f} ms per sweep; {res['echoes']} echoes, "
                                   f"{res['cropped']} in the crop, {res['pipeline_batched_kept']} kept)"),
        ("pipeline, per line", f"{res['pipeline_per_line_points_per_s'] / 1e6:.2f} M points/s in "
                               f"({res['pipeline_per_line_s'] * 1e3:.1f} ms per sweep, {res['pipeline_per_line_kept']} kept)"),
        ("simulated_environment_cloud", f"{res['simulated_environment_cloud_s']:.3f} s, {res['simulated_environment_points']} points"),
        (f"{res['big_points']} points", f"downsample 3 cm {res['big_downsample_s']:.3f} s -> {res['big_kept']} points, "
                                        f"build_tree {res['big_tree_s'] * 1e3:.1f} ms (raw 1M: {res['big_tree_of_raw_s']:.3f} s)"),
    ]
    if not args.skip_zenoh:
        for kind in ("static", "updating"):
            rows.append((f"query round trip, {'no updates' if kind == 'static' else 'env swapped 1/s (' + args.worker + ')'}",
                         f"p50 {res[f'query_{kind}_p50_ms']:.3f} ms, p99 {res[f'query_{kind}_p99_ms']:.3f} ms, "
                         f"max {res[f'query_{kind}_max_ms']:.2f} ms (n {res[f'query_{kind}_n']}, "
                         f"{res[f'query_{kind}_versions_seen']} scene versions)"))
        rows.append(("p99 ratio (target <= 1.2)", f"{res['p99_ratio']:.2f} (p50 ratio {res['p50_ratio']:.2f})"))
    w = max(len(a) for a, _ in rows)
    for a, b in rows:
        print(f"{a.ljust(w)}  {b}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance scan-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
