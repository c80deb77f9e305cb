"""`clearance bench --robot talos --robot baxter`: many-link robots of example-robot-data, served as `clearance serve
--urdf` serves them (every generated pair, the default ranges), fast against coal and brute force.

The robot's scene is ``scene.urdf_scene`` on the URDF of the example-robot-data wheel (the ``[bench]`` extra), with
its share folder as ``--package-path``: link clouds at the default spacing, MoveIt's pairs (self_collision, cached),
range 1.0 m. Two views of 100 Hz queries as in the arm benchmark (bench/arm_case: a controller's minimum-jerk
trajectory, a planner's uniform configurations); coal's BVH over the same points beside them; the first queries
checked against brute force. Then the broad phase's account: the same random configurations with every pair's range
cut to 0.05 / 0.1 / 0.3 / 1.0 m, the pairs within range per query beside the time, so the cost can be read against
the near pairs rather than all pairs.
"""
from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.bench import arm_case

#: name -> the URDF inside example-robot-data's robots/ folder
ROBOTS = {"talos": "talos_data/robots/talos_reduced.urdf", "baxter": "baxter_description/urdf/baxter.urdf"}
#: the ranges of the broad phase's account, metres
RANGE_STEPS_M = (0.05, 0.1, 0.3, 1.0)


def share_folder() -> str:
    """example-robot-data's share folder (its package path), from the installed wheel (cmeel's prefix)."""
    import site
    import sysconfig

    for base in dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *site.getsitepackages()]):
        share = os.path.join(base, "cmeel.prefix", "share")
        if os.path.isdir(os.path.join(share, "example-robot-data", "robots")):
            return share
    raise InvalidInput("the many-link benchmarks need example-robot-data: pip install example-robot-data")


def load_scene(name: str):
    """The scene `clearance serve --urdf <robot> --package-path <share>` builds (self pairs cached)."""
    from clearance.server.scene import default_cache_dir, parse_scene

    if name not in ROBOTS:
        raise InvalidInput(f"robot: expected one of {sorted(ROBOTS)}, got {name!r}")
    share = share_folder()
    urdf = os.path.join(share, "example-robot-data", "robots", ROBOTS[name])
    table = {"urdf": urdf, "package_paths": [share], "self_collision_cache": default_cache_dir()}
    return parse_scene({"name": name, "robots": {name: table}})


def _views(scene, name: str, n: int, seed: int) -> dict[str, np.ndarray]:
    tree = scene.robots[name].tree
    lower, upper = (np.array(v) for v in tree.sampling_bounds())
    case = arm_case.ArmCase(name, None, tree, (), {}, [], lower, upper)
    return {"trajectory, 100 Hz": case.trajectory(n, seed + 1), "random configurations": case.random_configurations(n, seed + 2)}


def _time(fn, items) -> list[float]:
    for x in items[:5]:
        fn(x)
    out = []
    for x in items:
        t0 = time.perf_counter()
        fn(x)
        out.append(time.perf_counter() - t0)
    return out


def run_robot(name: str, n_queries: int, n_oracle: int, n_coal: int, seed: int) -> dict[str, Any]:
    from clearance.server.bench.arm import CoalPairs, stats_ms
    from clearance.server.engine import DistanceEngine

    t0 = time.perf_counter()
    scene = load_scene(name)
    engine = DistanceEngine.of_scene(scene)
    specs = engine.state.pairs
    clouds = {n: c.points_local for n, c in engine.state.clouds.items()}
    fig: dict[str, Any] = {"robot": name, "urdf": ROBOTS[name], "dof": scene.robots[name].dof, "clouds": len(clouds),
                           "points": int(sum(len(p) for p in clouds.values())), "pairs": len(specs),
                           "range_m": engine.range_m, "scene_build_s": time.perf_counter() - t0, "views": {}}
    coal = CoalPairs(clouds, [(p.a, p.b, p.margin_m) for p in specs])
    for view, Q in _views(scene, name, n_queries, seed).items():
        poses = [scene.poses_from_joints(name, q) for q in Q]
        engine.forget_warm_starts()
        fast = _time(lambda p: engine.query(p), poses)
        rows = {"fast": stats_ms(fast), "coal": stats_ms(_time(coal.distances, poses[:n_coal]))}
        within, err, missed, pen = [], 0.0, 0, 0
        for p in poses[:n_oracle]:  # brute force: the exact point distances (penetration rows aside)
            got, ref = engine.query(p).table, engine.query(p, method="brute").table
            within.append(int(np.isfinite(got[:, 0]).sum()))
            pen += int((got[:, 0] <= 0).sum())
            both = np.isfinite(ref[:, 0]) & (ref[:, 0] > 0)
            missed += int((both & ~np.isfinite(got[:, 0])).sum())
            if both.any():
                err = max(err, float(np.abs(got[both, 0] - ref[both, 0]).max()))
        rows["fast"].update(max_error_m=err, missed_within_range=missed)
        fig["views"][view] = {"queries": len(Q), "coal_queries": min(n_coal, len(Q)), "oracle_queries": min(n_oracle, len(Q)),
                              "pairs_within_range_per_query": float(np.mean(within)) if within else math.nan,
                              "penetrating_pairs_in_oracle_queries": pen, "methods": rows,
                              "coal_over_fast_p50": rows["coal"]["p50_ms"] / rows["fast"]["p50_ms"]}
    fig["ranges"] = _range_account(engine, scene, name, _views(scene, name, n_queries, seed)["random configurations"])
    return fig


def _range_account(engine, scene, name: str, Q: np.ndarray) -> list[dict[str, Any]]:
    """p50 and the pairs within range per query with every pair's range cut to each of RANGE_STEPS_M."""
    from clearance.server.bench.arm import stats_ms

    poses = [scene.poses_from_joints(name, q) for q in Q]
    out = []
    for r in RANGE_STEPS_M:
        engine.set_pair_ranges([(p.a, p.b, max(r, p.margin_m)) for p in engine.state.pairs] if r < engine.range_m else [])
        engine.forget_warm_starts()
        times = _time(lambda p: engine.query(p), poses)
        near = float(np.mean([np.isfinite(engine.query(p).table[:, 0]).sum() for p in poses[:200]]))
        out.append({"range_m": r, "pairs_within_range_per_query": near, **stats_ms(times)})
    engine.set_pair_ranges([])
    return out


def print_robot(fig: dict[str, Any]) -> None:
    print(f"\n{fig['robot']} ({fig['urdf']}, example-robot-data): {fig['dof']} DOF, {fig['clouds']} link clouds "
          f"({fig['points']} points), {fig['pairs']} generated pairs monitored, range {fig['range_m']} m "
          f"(scene built in {fig['scene_build_s']:.1f} s)")
    for view, v in fig["views"].items():
        f, c = v["methods"]["fast"], v["methods"]["coal"]
        print(f"  {view}: {v['queries']} queries; {v['pairs_within_range_per_query']:.1f} pairs within range per query, "
              f"{v['penetrating_pairs_in_oracle_queries']} penetrating (brute force over {v['oracle_queries']})")
        print(f"    fast  p50 {f['p50_ms']:.3f}  p99 {f['p99_ms']:.3f}  max {f['max_ms']:.2f} ms; max error "
              f"{f['max_error_m']:.1e} m, missed {f['missed_within_range']}")
        print(f"    coal  p50 {c['p50_ms']:.2f}  p99 {c['p99_ms']:.2f} ms ({v['coal_queries']} queries): "
              f"{v['coal_over_fast_p50']:.1f}x fast")
    print("  every pair's range cut to: " + "; ".join(
        f"{r['range_m']:g} m: {r['pairs_within_range_per_query']:.1f} near, p50 {r['p50_ms']:.3f} ms" for r in fig["ranges"]))
