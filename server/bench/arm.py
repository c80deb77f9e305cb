"""`clearance bench --robot iiwa`: every distance method on a real-CAD arm, and `--batch`: configurations per second.

The arm case (bench/arm_case.py): link clouds of ~1000 points from the URDF's
collision meshes, every link against a table / box / post environment plus the
self pairs, the engine's range the controller's influence distance
(arm_case.ARM_RANGE_M). Two views of the same scene: uniform random
configurations (a sampling planner's) and a smooth 100 Hz trajectory (a
controller's). Every method answers the same queries in the same run; brute
force is the oracle. Baselines: python-fcl (the engine's ``fcl`` method) and coal
(hpp-fcl's successor, the [bench] extra) on the same points as degenerate
triangles in a BVH of OBBRSS (coal's point-cloud BVH has no distance query), one
``coal.distance`` per pair -- it computes every distance, however far.
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from clearance.server.bench import arm_case
from clearance.server.native import _native


# ------------------------------------------------------------------ coal baseline
class CoalPairs:
    """coal's BVH distance over the same clouds: each cloud a BVHModelOBBRSS of (p, p, p) triangles."""

    def __init__(self, clouds: dict[str, np.ndarray], pairs: list[tuple[str, str, float]]) -> None:
        import coal

        self._coal = coal
        self.models = {}
        for n, pts in clouds.items():
            m = coal.BVHModelOBBRSS()
            m.beginModel(len(pts), len(pts))
            m.addVertices(np.asarray(pts, dtype=np.float64))
            m.addTriangles(np.repeat(np.arange(len(pts))[:, None], 3, axis=1))
            m.endModel()
            self.models[n] = m
        self.pairs = [(a, b) for a, b, _ in pairs]
        self.request = coal.DistanceRequest()

    def distances(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        """(m,) distance of every pair at poses (name -> (4, 4); missing = identity)."""
        coal = self._coal
        tf = {n: coal.Transform3s(T[:3, :3], T[:3, 3]) for n, T in poses.items()}
        eye = coal.Transform3s()
        out = np.empty(len(self.pairs))
        for k, (a, b) in enumerate(self.pairs):
            res = coal.DistanceResult()
            out[k] = coal.distance(self.models[a], tf.get(a, eye), self.models[b], tf.get(b, eye), self.request, res)
        return out


# ------------------------------------------------------------------ timing
def stats_ms(samples_s) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "mean_ms": float(a.mean()), "n": int(a.size)}


def _time(fn, items, warm: int = 5) -> tuple[list[float], list]:
    for x in items[:warm]:
        fn(x)
    times, results = [], []
    for x in items:
        t0 = time.perf_counter()
        r = fn(x)
        times.append(time.perf_counter() - t0)
        results.append(r)
    return times, results


def errors(dists: list[np.ndarray], oracle: list[np.ndarray], cutoff) -> dict[str, Any]:
    """Largest |d - d_brute| over pairs within their range (cutoff: (m,) or a number); such pairs reported clear (missed)."""
    err, missed, within = 0.0, 0, 0
    for d, o in zip(dists, oracle):
        fin = o <= cutoff
        within += int(fin.sum())
        missed += int((~np.isfinite(d[fin])).sum())
        ok = fin & np.isfinite(d)
        if ok.any():
            err = max(err, float(np.abs(d[ok] - o[ok]).max()))
    return {"max_error_m": err, "missed_within_range": missed, "pairs_within_range": within}


def with_threads(n: int, fn, *args, **kwargs):
    old = _native.get_threads()
    _native.set_threads(n)
    try:
        return fn(*args, **kwargs)
    finally:
        _native.set_threads(old)


# ------------------------------------------------------------------ the arm run
def run_view(case, engine, flat, coal_pairs, Q: np.ndarray, n_oracle: int, threads: int) -> dict[str, Any]:
    """Every method over the configurations Q (n, dof) of one view.

    engine : the arm scene (self pairs at their own range); flat : the same with
    every pair at the engine's range, for comparison (None: skipped).
    """
    poses = [case.poses(q) for q in Q]
    oracle_poses = poses[:n_oracle]
    oracle_rows = [engine.query(p, method="brute", exact=True).table[:, 0] for p in oracle_poses]
    specs = engine.state.pairs
    cut = engine.cutoffs(engine.state, specs)
    within = [np.where(o <= cut, o, math.inf) for o in oracle_rows]
    self_idx = [i for i, p in enumerate(specs) if arm_case.ENVIRONMENT not in (p.a, p.b)]
    env_idx = [i for i, p in enumerate(specs) if i not in self_idx]
    out: dict[str, Any] = {"queries": len(Q), "oracle_queries": len(oracle_poses),
                           "pairs_within_range_per_query": float(np.mean([np.isfinite(w).sum() for w in within]))}
    rows: dict[str, Any] = {}

    def fast_run(label, th, exact=False, pairs=None, cold=False, eng=engine):
        def one(p):
            if cold:
                eng.forget_warm_starts()
            return eng.query(p, exact=exact, pairs=pairs).table[:, 0]
        eng.forget_warm_starts()
        times, _ = with_threads(th, _time, one, poses)
        _, checked = with_threads(th, _time, one, oracle_poses, 0)
        if pairs is None:
            c = eng.cutoffs(eng.state, eng.state.pairs)
            ref = [o if exact else np.where(o <= c, o, math.inf) for o in oracle_rows]
            rows[label] = {**stats_ms(times), **errors(checked, ref, math.inf if exact else c)}
        else:
            rows[label] = stats_ms(times)

    fast_run("fast", 1)
    if threads > 1:
        fast_run(f"fast, {threads} threads", threads)
    fast_run("fast (cold)", 1, cold=True)
    fast_run("fast, exact=True", 1, exact=True)
    fast_run("fast, self pairs", 1, pairs=[specs[i].key for i in self_idx])
    fast_run("fast, environment pairs", 1, pairs=[specs[i].key for i in env_idx])
    if flat is not None:
        fast_run(f"fast, every pair at {flat.range_m} m", 1, eng=flat)
    for label, method in (("fcl", "fcl"), ("paper", "paper")):
        sub = poses if method == "fcl" else oracle_poses
        times, res = _time(lambda p: engine.query(p, method=method).table[:, 0], sub)
        _, checked = _time(lambda p: engine.query(p, method=method).table[:, 0], oracle_poses, 0)
        rows[label] = {**stats_ms(times), **errors(checked, within, cut)}
    if coal_pairs is not None:
        times, _ = _time(coal_pairs.distances, poses)
        _, checked = _time(coal_pairs.distances, oracle_poses, 0)
        rows["coal"] = {**stats_ms(times), **errors(checked, oracle_rows, math.inf)}
    times, _ = _time(lambda p: engine.query(p, method="brute").table[:, 0], oracle_poses)
    rows["brute"] = stats_ms(times)
    out["methods"] = rows
    if "coal" in rows:
        c = rows["coal"]["p50_ms"]
        out["coal_over_fast_p50"] = c / rows["fast"]["p50_ms"]
        out["coal_over_fast_exact_p50"] = c / rows["fast, exact=True"]["p50_ms"]
    return out


def run_arm(name: str, n_queries: int, n_oracle: int, seed: int, threads: int = 2) -> dict[str, Any]:
    t0 = time.perf_counter()
    case = arm_case.load_arm(name, seed=seed)
    build_s = time.perf_counter() - t0
    engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
    flat = arm_case.engine_of(case)
    try:
        coal_pairs = CoalPairs(case.clouds, case.pairs)
    except ImportError:
        coal_pairs = None
    n_self = sum(1 for a, b, _ in case.pairs if arm_case.ENVIRONMENT not in (a, b))
    fig: dict[str, Any] = {
        "robot": name, "urdf": case.urdf_path.split("pybullet_data/")[-1], "dof": case.dof,
        "links": len(case.links), "cloud_points": {n: len(p) for n, p in case.clouds.items()},
        "pairs": len(case.pairs), "self_pairs": n_self, "environment_pairs": len(case.pairs) - n_self,
        "range_m": engine.range_m, "self_range_m": arm_case.SELF_RANGE_M, "case_build_s": build_s, "views": {},
    }
    views = (("trajectory, 100 Hz", case.trajectory(n_queries, seed + 1)),
             ("random configurations", case.random_configurations(n_queries, seed + 2)))
    for label, Q in views:
        engine.forget_warm_starts()
        fig["views"][label] = run_view(case, engine, flat, coal_pairs, Q, min(n_oracle, n_queries), threads)
    return fig


def print_arm(fig: dict[str, Any]) -> None:
    print(f"\n{fig['robot']} ({fig['urdf']}): {fig['dof']} DOF, {fig['links']} link clouds "
          f"({sum(v for k, v in fig['cloud_points'].items() if k != arm_case.ENVIRONMENT)} points), environment "
          f"{fig['cloud_points'][arm_case.ENVIRONMENT]} points; {fig['pairs']} pairs ({fig['environment_pairs']} "
          f"link-environment, {fig['self_pairs']} self); range {fig['range_m']} m, self pairs {fig['self_range_m']} m")
    for view, v in fig["views"].items():
        print(f"  {view}: {v['queries']} queries, {v['pairs_within_range_per_query']:.1f} pairs within range per "
              f"query; brute-force checked over {v['oracle_queries']}")
        hdr = f"    {'method':<30} {'p50':>8} {'p99':>8} {'max':>8} {'max err m':>10} {'missed':>6}"
        print(hdr + "\n    " + "-" * (len(hdr) - 4))
        for name, s in v["methods"].items():
            err = f"{s['max_error_m']:10.1e} {s['missed_within_range']:>6}" if "max_error_m" in s else ""
            print(f"    {name:<30} {s['p50_ms']:8.4f} {s['p99_ms']:8.4f} {s['max_ms']:8.4f} {err}")
        if "coal_over_fast_p50" in v:
            print(f"    coal / fast at p50: {v['coal_over_fast_p50']:.1f}x; coal / fast exact=True: "
                  f"{v['coal_over_fast_exact_p50']:.1f}x")


# ------------------------------------------------------------------ batches
#: The crane controller's influence distance (controller.law.Gains.rho_0_m, its
#: default; the server does not import the controller: tests/server/bench hold them equal).
CRANE_RHO_0_M = 0.6

def run_batch(engine, poses_of, Q: np.ndarray, coal_pairs, n_coal: int, n_check: int,
              range_m: float | None = None) -> dict[str, Any]:
    """Configurations per second of one query_batch call over Q (k, dof), one core; coal's loop beside it.

    poses_of : q (dof,) -> name -> (4, 4). The poses are made before the clock
    starts (forward kinematics timed apart); answers checked equal to single queries.
    range_m : the batch's own range (0: each pair's margin, a planner's question), None: the engine's.
    """
    rq = None if range_m is None else max(range_m, 1e-9)
    per = [poses_of(q) for q in Q]
    t0 = time.perf_counter()
    batch = {n: np.stack([p[n] for p in per]) for n in per[0]}
    stack_s = time.perf_counter() - t0
    engine.forget_warm_starts()
    with_threads(1, engine.query_batch, {n: v[:50] for n, v in batch.items()}, range_m=rq)  # warm: trees, plan
    engine.forget_warm_starts()
    times = []
    for _ in range(3):
        engine.forget_warm_starts()
        t0 = time.perf_counter()
        res = with_threads(1, engine.query_batch, batch, range_m=rq)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    with_threads(1, engine.query_batch, batch, points=True, range_m=rq)
    pts_s = time.perf_counter() - t0
    worst = 0.0
    for c in range(0, len(Q), max(1, len(Q) // n_check)):
        single = engine.query(per[c]).table[:, 0]
        if rq is not None:  # the batch computed up to the margins only
            single = np.where(single <= engine.cutoffs(engine.state, res.specs, rq), single, math.inf)
        both = np.isfinite(single) | np.isfinite(res.distance_m[c])
        worst = max(worst, float(np.abs(single[both] - res.distance_m[c][both]).max()) if both.any() else 0.0)
    out = {"configurations": len(Q), "pairs": len(res.specs), "batch_s": min(times),
           "configurations_per_s": len(Q) / min(times), "with_points_per_s": len(Q) / pts_s,
           "pose_stacking_s": stack_s, "max_diff_vs_single_m": worst}
    if coal_pairs is not None:
        sub = per[:n_coal]
        t0 = time.perf_counter()
        for p in sub:
            coal_pairs.distances(p)
        out["coal_configurations_per_s"] = len(sub) / (time.perf_counter() - t0)
    return out


def run_batches(scene, arms: list[str], k: int, seed: int) -> dict[str, Any]:
    from clearance.server.bench.trajectories import random_configurations, scene_trajectory

    fig: dict[str, Any] = {}
    from clearance.server.engine import DistanceEngine

    engine = DistanceEngine.of_scene(scene)
    robot = next(iter(scene.robots))
    Q = random_configurations(scene.robots[robot], k, seed)
    clouds = {n: c.points_local for n, c in scene.clouds.items()}
    try:
        coal_pairs = CoalPairs(clouds, [(p.a, p.b, p.margin_m) for p in engine.state.pairs])
    except ImportError:
        coal_pairs = None
    t0 = time.perf_counter()
    poses_of = lambda q: scene.poses_from_joints(robot, q)  # noqa: E731
    [poses_of(q) for q in Q[:1000]]
    fk_s = (time.perf_counter() - t0) / 1000
    fig[f"{scene.name} ({robot}), random configurations"] = {
        **run_batch(engine, poses_of, Q, coal_pairs, 1000, 200), "fk_per_configuration_us": fk_s * 1e6}
    if scene.robots[robot].kind != "urdf":
        # The crane's controller needs each pair only up to its influence distance (rho_0 of
        # eqs 4-5): a model-predictive controller's batch asks for that range (request range_m).
        rho_0 = min(CRANE_RHO_0_M, engine.range_m)
        fig[f"{scene.name} ({robot}), random, range rho_0 = {rho_0:g} m"] = {
            **run_batch(engine, poses_of, Q, None, 0, 200, range_m=rho_0), "fk_per_configuration_us": fk_s * 1e6}
    fig[f"{scene.name} ({robot}), random, up to the margins"] = {
        **run_batch(engine, poses_of, Q, None, 0, 200, range_m=0.0), "fk_per_configuration_us": fk_s * 1e6}
    Qt = scene_trajectory(scene, robot, k, seed + 1)
    fig[f"{scene.name} ({robot}), trajectory, 100 Hz"] = {
        **run_batch(engine, poses_of, Qt, coal_pairs, 1000, 200), "fk_per_configuration_us": fk_s * 1e6}
    for name in arms:
        case = arm_case.load_arm(name, seed=seed)
        engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
        coal_pairs = CoalPairs(case.clouds, case.pairs) if coal_pairs is not None else None
        for label, Qa in (("random configurations", case.random_configurations(k, seed + 2)),
                          ("trajectory, 100 Hz", case.trajectory(k, seed + 1))):
            t0 = time.perf_counter()
            case.fk(Qa)
            fk = (time.perf_counter() - t0) / len(Qa)
            fig[f"{name}, {label}"] = {**run_batch(engine, case.poses, Qa, coal_pairs, 500, 200),
                                       "fk_per_configuration_us": fk * 1e6}
    return fig


def print_batches(fig: dict[str, Any]) -> None:
    print("\nbatch queries (query_batch, one core; poses made beforehand)")
    hdr = f"  {'case':<44} {'k':>6} {'pairs':>5} {'configs/s':>10} {'+points':>10} {'coal loop':>10} {'FK us':>6} {'diff':>8}"
    print(hdr + "\n  " + "-" * (len(hdr) - 2))
    for name, r in fig.items():
        coal = f"{r['coal_configurations_per_s']:10.0f}" if "coal_configurations_per_s" in r else f"{'-':>10}"
        print(f"  {name:<44} {r['configurations']:>6} {r['pairs']:>5} {r['configurations_per_s']:10.0f} "
              f"{r['with_points_per_s']:10.0f} {coal} {r['fk_per_configuration_us']:6.1f} {r['max_diff_vs_single_m']:8.1e}")


# ------------------------------------------------------------------ certified motion checks
def run_motion(engine, model, segments: list[tuple[np.ndarray, np.ndarray]], dense: int = 1000) -> dict[str, Any]:
    """check_segment over the segments, each checked against ``dense`` + 1 samples (one batch call)."""
    from clearance.server.engine.motion import check_segment

    verdicts = {"safe": 0, "unsafe": 0, "undecided": 0}
    evals, times, disagree = [], [], 0
    t_grid = np.linspace(0.0, 1.0, dense + 1)
    for q0, q1 in segments:
        t0 = time.perf_counter()
        got = check_segment(engine, model, q0, q1)
        times.append(time.perf_counter() - t0)
        evals.append(got.queries)
        verdicts[got.status] += 1
        per = [model.poses(q0 + s * (q1 - q0)) for s in t_grid]
        res = engine.query_batch({n: np.stack([p[n] for p in per]) for n in per[0]})
        margins = np.array([p.margin_m for p in res.specs])
        violated = (res.table[:, :, 1] <= margins).any(axis=1)
        if got.status == "safe" and violated.any():
            disagree += 1  # called safe, but a sample is within a margin: must never happen
        if got.status == "unsafe" and got.t_undecided is None and violated[t_grid < got.t_unsafe].any():
            disagree += 1  # a violation before the first one reported
    return {"segments": len(segments), "verdicts": verdicts, "evaluations_p50": float(np.median(evals)),
            "evaluations_max": int(max(evals)), **stats_ms(times), "dense_samples": dense,
            "disagreements_with_sampling": disagree}


def run_motions(scene, arms: list[str], n: int, seed: int) -> dict[str, Any]:
    from clearance.server.bench.trajectories import random_configurations
    from clearance.server.engine import DistanceEngine
    from clearance.server.model.motion_bounds import RobotMotion

    fig: dict[str, Any] = {}
    robot = next(iter(scene.robots))
    Q = random_configurations(scene.robots[robot], 2 * n, seed)
    fig[f"{scene.name} ({robot})"] = run_motion(DistanceEngine.of_scene(scene), RobotMotion.of_scene(scene, robot),
                                                [(Q[2 * i], Q[2 * i + 1]) for i in range(n)])
    rng = np.random.default_rng(seed)
    for name in arms:
        case = arm_case.load_arm(name, seed=seed)
        engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
        Q0 = case.random_configurations(n, seed + 3)
        Q1 = np.clip(Q0 + rng.normal(size=Q0.shape) * 0.3, case.lower, case.upper)  # a planner's local steps
        fig[name] = run_motion(engine, case, list(zip(Q0, Q1)))
    return fig


def print_motions(fig: dict[str, Any]) -> None:
    print("\ncertified motion checks (engine/motion.check_segment), random segments, dense sampling beside")
    hdr = f"  {'case':<16} {'segments':>8} {'safe':>5} {'unsafe':>6} {'undec.':>6} {'evals p50':>9} {'max':>5} {'ms p50':>7} {'ms p99':>7} {'wrong':>5}"
    print(hdr + "\n  " + "-" * (len(hdr) - 2))
    for name, r in fig.items():
        v = r["verdicts"]
        print(f"  {name:<16} {r['segments']:>8} {v['safe']:>5} {v['unsafe']:>6} {v['undecided']:>6} "
              f"{r['evaluations_p50']:>9.0f} {r['evaluations_max']:>5} {r['p50_ms']:7.2f} {r['p99_ms']:7.2f} "
              f"{r['disagreements_with_sampling']:>5}")
