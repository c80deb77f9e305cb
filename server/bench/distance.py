"""`clearance bench`: time every distance method on a scene (the paper's by default), and the default's scaling.

All methods answer the same queries in the same run: the scene's collision
pairs at reproducible configurations of its robot along a smooth random
trajectory (as a 100 Hz controller sends them: near and far pairs, touching
ones too; a URDF robot's path keeps it above the floor and out of contact).
Brute force is the oracle for the distance error. ``--e2e`` instead measures
the round trip through a real server over Zenoh (see bench/e2e.py).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from typing import Any

import numpy as np

from clearance.server.bench.trajectories import scaled_environment, scene_trajectory, trajectory
from clearance.server.engine import DistanceEngine

#: Methods in the order the table shows them.
BENCH_METHODS = ("paper", "fast", "fcl", "brute")
SCALING_SIZES = (5_500, 55_000, 550_000, 1_000_000)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--queries", type=int, default=2000, help="queries per method (default 2000)")
    p.add_argument("--oracle-queries", type=int, default=150, help="queries checked against brute force (default 150)")
    p.add_argument("--seed", type=int, default=7, help="random seed of the trajectory (default 7)")
    p.add_argument("--scene", default=None, help="scene file (default: the shipped paper scene)")
    p.add_argument("--no-scaling", action="store_true", help="skip the environment-size scaling run")
    p.add_argument("--scaling-queries", type=int, default=500, help="queries per environment size (default 500)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--e2e", action="store_true", help="measure the round trip through a server over Zenoh instead")
    p.add_argument("--robot", action="append", metavar="NAME",
                   help="also bench a real-CAD arm from pybullet_data (iiwa, panda, xarm6), or a many-link robot of "
                        "example-robot-data as `clearance serve --urdf` serves it (talos, baxter); repeatable; the [bench] extra")
    p.add_argument("--many-link-oracle-queries", type=int, default=10,
                   help="queries of a many-link robot checked against brute force (default 10: seconds each)")
    p.add_argument("--many-link-coal-queries", type=int, default=200,
                   help="queries of a many-link robot timed with coal (default 200)")
    p.add_argument("--arm-queries", type=int, default=2000, help="queries per method and view of an arm (default 2000)")
    p.add_argument("--threads", type=int, default=2, help="also time the fast method with this many kernel threads (default 2)")
    p.add_argument("--batch", action="store_true",
                   help="batch queries instead: configurations per second of one query_batch call (the scene, --robot arms)")
    p.add_argument("--batch-size", type=int, default=20000, help="configurations per batch (default 20000)")
    p.add_argument("--motion", action="store_true",
                   help="certified motion checks instead: random segments of the scene's robot and the --robot arms")
    p.add_argument("--segments", type=int, default=200, help="segments per robot with --motion (default 200)")
    p.add_argument("--only-robots", action="store_true", help="skip the crane scene's tables (with --robot)")
    from clearance.server.bench import e2e

    e2e.add_e2e_arguments(p)


def machine() -> dict[str, Any]:
    """What the figures came from."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def _stats_ms(samples_s: list[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {
        "mean_ms": float(a.mean()),
        "std_ms": float(a.std()),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "n": int(a.size),
    }


def _time_method(engine, poses_list, method: str, *, cold: bool = False) -> tuple[list[float], list]:
    times, results = [], []
    for poses in poses_list[:5]:  # warm up caches and lazily built indexes
        engine.query(poses, method=method)
    for poses in poses_list:
        if cold:
            engine.forget_warm_starts()
        t0 = time.perf_counter()
        r = engine.query(poses, method=method)
        times.append(time.perf_counter() - t0)
        results.append(r)
    return times, results


def _errors(results, oracle) -> dict[str, Any]:
    """Distance error against brute force over pairs within their margin / the range."""
    err_margin = err_range = 0.0
    missed = within_margin = within_range = 0
    for r, o in zip(results, oracle):
        for row, orow, spec in zip(r.table, o.table, o.specs):
            true_d = orow[0]
            if not math.isfinite(true_d):
                continue
            within_range += 1
            if math.isinf(row[0]):
                missed += 1
                continue
            e = abs(row[0] - true_d)
            err_range = max(err_range, e)
            if true_d <= spec.margin_m:
                within_margin += 1
                err_margin = max(err_margin, e)
    return {
        "max_error_within_margin_m": err_margin,
        "max_error_within_range_m": err_range,
        "pairs_within_margin": within_margin,
        "pairs_within_range": within_range,
        "missed_within_range": missed,
    }


def run_methods(scene, n_queries: int, n_oracle: int, seed: int) -> dict[str, Any]:
    engine = DistanceEngine.of_scene(scene)
    robot = next(iter(scene.robots))
    qs = scene_trajectory(scene, robot, n_queries, seed)
    poses_list = [scene.poses_from_joints(robot, q) for q in qs]
    oracle_poses = poses_list[:n_oracle]
    oracle = [engine.query(p, method="brute") for p in oracle_poses]
    near = sum(int(np.isfinite(o.table[:, 0]).sum()) for o in oracle)
    out: dict[str, Any] = {
        "scene": scene.name,
        "robot": robot,
        "pairs_per_query": len(engine.state.pairs),
        "pairs": [[p.a, p.b, p.margin_m] for p in engine.state.pairs],
        "cloud_points": {n: c.size for n, c in engine.state.clouds.items()},
        "range_m": engine.range_m,
        "oracle_queries": len(oracle),
        "oracle_pairs_within_range": near,
        "methods": {},
    }
    runs = [("paper", "paper", False), ("fast", "fast", False), ("fast (cold)", "fast", True), ("fcl", "fcl", False)]
    for label, method, cold in runs:
        times, results = _time_method(engine, poses_list, method, cold=cold)
        _, checked = _time_method(engine, oracle_poses, method, cold=cold)
        out["methods"][label] = {**_stats_ms(times), **_errors(checked, oracle)}
    brute_times, brute_results = _time_method(engine, oracle_poses, "brute")
    out["methods"]["brute"] = {**_stats_ms(brute_times), **_errors(brute_results, oracle)}
    f, d = out["methods"]["fcl"]["p50_ms"], out["methods"]["fast"]["p50_ms"]
    out["fast_over_fcl_p50"] = d / f if f > 0 else math.nan
    return out


def run_scaling(scene, n_queries: int, seed: int) -> list[dict[str, Any]]:
    """Index build time and query p50/p99 of the default as the environment grows."""
    from clearance.server.engine.methods.fast import build_tree, tree_of

    robot = next(iter(scene.robots))
    # the environment: the largest cloud fixed in the world frame
    env_name = max((n for n, c in scene.clouds.items() if c.frame == "world"), key=lambda n: len(scene.clouds[n].points_local))
    qs = trajectory(scene.robots[robot], n_queries, seed + 1)
    rows = []
    for size in SCALING_SIZES:
        pts = scaled_environment(size)
        engine = DistanceEngine.of_scene(scene)
        t0 = time.perf_counter()
        build_tree(pts)
        build_s = time.perf_counter() - t0
        cloud = engine.put_cloud(env_name, pts)
        t0 = time.perf_counter()
        tree_of(cloud)
        engine_build_s = time.perf_counter() - t0
        poses_list = [scene.poses_from_joints(robot, q) for q in qs]
        times, _ = _time_method(engine, poses_list, "fast")
        st = _stats_ms(times)
        rows.append(
            {
                "environment_points": int(len(pts)),
                "index_build_s": build_s,
                "engine_index_build_s": engine_build_s,
                "query_p50_ms": st["p50_ms"],
                "query_p99_ms": st["p99_ms"],
                "query_max_ms": st["max_ms"],
            }
        )
    return rows


def print_report(fig: dict[str, Any]) -> None:
    m = fig["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}")
    r = fig["scenario"]
    print(
        f"scene {r['scene']!r} (robot {r['robot']!r}): {r['pairs_per_query']} pairs per query, clouds {r['cloud_points']}, "
        f"range {r['range_m']} m; {r['oracle_pairs_within_range']} pair answers within range checked "
        f"against brute force over {r['oracle_queries']} queries"
    )
    print()
    hdr = f"{'method':<12} {'mean':>8} {'std':>8} {'p50':>8} {'p99':>8} {'max':>8}   {'max err (margin)':>16} {'missed':>6}"
    print(hdr + "\n" + "-" * len(hdr))
    for name, s in r["methods"].items():
        print(
            f"{name:<12} {s['mean_ms']:8.4f} {s['std_ms']:8.4f} {s['p50_ms']:8.4f} {s['p99_ms']:8.4f} {s['max_ms']:8.4f}"
            f"   {s['max_error_within_margin_m']:16.2e} {s['missed_within_range']:>6}"
        )
    print("(times in ms per query, all pairs)")
    print(f"fast / fcl at p50: {r['fast_over_fcl_p50']:.2f}x")
    if fig.get("scaling"):
        print()
        hdr = f"{'env points':>10} {'build s':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}"
        print("default method, environment size scaling\n" + hdr + "\n" + "-" * len(hdr))
        for row in fig["scaling"]:
            print(
                f"{row['environment_points']:>10} {row['index_build_s']:8.3f} {row['query_p50_ms']:8.4f} "
                f"{row['query_p99_ms']:8.4f} {row['query_max_ms']:8.4f}"
            )


def run(args: argparse.Namespace) -> int:
    if args.e2e:
        from clearance.server.bench import e2e

        return e2e.run_e2e(args)
    from clearance.server.bench import arm
    from clearance.server.scene import load_scene

    scene = load_scene(args.scene)
    fig: dict[str, Any] = {"machine": machine(), "seed": args.seed}
    if args.motion:
        print(f"machine: {fig['machine']['cpu']}, {fig['machine']['cores']} cores, Python {fig['machine']['python']}")
        fig["motion"] = arm.run_motions(scene, args.robot or ["iiwa"], args.segments, args.seed)
        arm.print_motions(fig["motion"])
    elif args.batch:
        print(f"machine: {fig['machine']['cpu']}, {fig['machine']['cores']} cores, Python {fig['machine']['python']}")
        fig["batch"] = arm.run_batches(scene, args.robot or ["iiwa"], args.batch_size, args.seed)
        arm.print_batches(fig["batch"])
    else:
        if not args.only_robots:
            fig["scenario"] = run_methods(scene, args.queries, min(args.oracle_queries, args.queries), args.seed)
            if not args.no_scaling and all(m.kind == "dh" for m in scene.robots.values()):
                fig["scaling"] = run_scaling(scene, args.scaling_queries, args.seed)
            elif not args.no_scaling:  # the scaled environment is the paper's floor and box, where the crane works
                print("(environment scaling: the crane scenes only)")
            print_report(fig)
        else:
            print(f"machine: {fig['machine']['cpu']}, {fig['machine']['cores']} cores, Python {fig['machine']['python']}")
        fig["robots"] = {}
        from clearance.server.bench import many_links

        for name in args.robot or []:
            if name in many_links.ROBOTS:  # example-robot-data's, as `clearance serve --urdf` serves them
                fig["robots"][name] = many_links.run_robot(name, args.arm_queries, args.many_link_oracle_queries,
                                                           args.many_link_coal_queries, args.seed)
                many_links.print_robot(fig["robots"][name])
                continue
            fig["robots"][name] = arm.run_arm(name, args.arm_queries, min(args.oracle_queries, args.arm_queries),
                                              args.seed, args.threads)
            arm.print_arm(fig["robots"][name])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(fig, f, indent=2)
        print(f"\nwrote {args.json}")
    return 0
