"""`clearance bench --batch --validity` and `--motion --validity`: validity at planner rates, coal beside.

Validity (engine/validity.py): is every pair beyond its margin, one bit per
configuration, from joint vectors (forward kinematics in C, timed with it: a
planner's call). Cases: the paper scene's crane (the `clearance bench` mix of
touching, near and far configurations), the iiwa and the Panda of the arm
bench (uniform random configurations: a sampling planner's). Every answer is
held against the exact distances of the same configurations (DistanceEngine.query,
penetration included; brute force on a subset): a configuration called valid
with a pair within its margin is counted, and must never be. coal's collision
check runs on the same clouds (degenerate triangles in its OBBRSS BVH, the
pair's margin as ``security_margin``, stopping at the first pair in collision
like ours) over a subset, its disagreements with the exact distances beside.

Motion (``--motion --validity``): certified segments of a planner's size (the
iiwa and the Panda: a random valid configuration and a step of 0.5 rad in a
random direction; the crane: 0.5 rad / m likewise) by the C conservative
advancement, against dense samples.
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from clearance.server.bench import arm_case
from clearance.server.bench.arm import stats_ms, with_threads


class CoalCollide:
    """coal's collision check of every pair at its margin (security_margin) over the same clouds, first hit stops."""

    def __init__(self, clouds: dict[str, np.ndarray], pairs: list[tuple[str, str, float]]) -> None:
        import coal

        from clearance.server.bench.arm import CoalPairs

        self._coal = coal
        self.models = CoalPairs(clouds, pairs).models
        self.pairs = [(a, b) for a, b, _ in pairs]
        self.requests = []
        for _, _, margin in pairs:
            r = coal.CollisionRequest()
            r.security_margin = float(margin)
            r.num_max_contacts = 1
            self.requests.append(r)

    def valid(self, poses: dict[str, np.ndarray]) -> bool:
        coal = self._coal
        tf = {n: coal.Transform3s(T[:3, :3], T[:3, 3]) for n, T in poses.items()}
        eye = coal.Transform3s()
        for (a, b), req in zip(self.pairs, self.requests):
            res = coal.CollisionResult()
            if coal.collide(self.models[a], tf.get(a, eye), self.models[b], tf.get(b, eye), req, res):
                return False
        return True


def _exact_within(engine, poses_of, Q: np.ndarray, n_brute: int) -> tuple[np.ndarray, np.ndarray]:
    """(k,) bool: some pair at or within its margin by the exact distances (fast query, penetration included);
    (n_brute,) the same by brute force on the first n_brute."""
    margins = np.array([p.margin_m for p in engine.state.pairs])
    fast = np.array([(engine.query(poses_of(q)).table[:, 0] <= margins).any() for q in Q])
    brute = np.array([(engine.query(poses_of(q), method="brute", exact=True).table[:, 0] <= margins).any()
                      for q in Q[:n_brute]])
    return fast, brute


def run_case(engine, model, poses_of, Q: np.ndarray, coal: CoalCollide | None, n_coal: int, n_brute: int,
             threads: int) -> dict[str, Any]:
    """Configurations per second of the RobotChecker over Q (k, dof), 1 and ``threads`` kernel threads."""
    checker = engine.checker(model)
    checker.valid(Q[:100])  # trees, scratch
    rates, got = {}, None
    for th in sorted({1, threads}):
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            got = with_threads(th, checker.valid, Q)
            best = min(best, time.perf_counter() - t0)
        rates[th] = len(Q) / best
    within, within_brute = _exact_within(engine, poses_of, Q, n_brute)
    out = {"configurations": len(Q), "pairs": len(checker.specs), "valid_fraction": float(got.valid.mean()),
           "configurations_per_s": rates[1], f"configurations_per_s_{threads}_threads": rates[threads],
           "threads": threads,
           "called_valid_but_within": int((got.valid & within).sum()),
           "called_invalid_but_clear": int((~got.valid & ~within).sum()),
           "brute_checked": n_brute, "brute_disagreements": int((got.valid[:n_brute] == within_brute).sum())}
    if coal is not None:
        sub = Q[:n_coal]
        t0 = time.perf_counter()
        cv = np.array([coal.valid(poses_of(q)) for q in sub])
        out["coal_configurations_per_s"] = len(sub) / (time.perf_counter() - t0)
        out["coal_checked"] = len(sub)
        out["coal_called_valid_but_within"] = int((cv & within[:n_coal]).sum())
        out["coal_called_invalid_but_clear"] = int((~cv & ~within[:n_coal]).sum())
    return out


def run_validity(scene, arms: list[str], k: int, seed: int, threads: int = 2, n_coal: int = 1000,
                 n_brute: int = 100) -> dict[str, Any]:
    from clearance.server.bench.trajectories import random_configurations
    from clearance.server.engine import DistanceEngine
    from clearance.server.model.motion_bounds import RobotMotion

    fig: dict[str, Any] = {}
    robot = next(iter(scene.robots))
    engine = DistanceEngine.of_scene(scene)
    model = RobotMotion.of_scene(scene, robot)
    Q = random_configurations(scene.robots[robot], k, seed)
    clouds = {n: c.points_local for n, c in scene.clouds.items()}
    try:
        coal = CoalCollide(clouds, [(p.a, p.b, p.margin_m) for p in engine.state.pairs])
    except ImportError:
        coal = None
    fig[f"{scene.name} ({robot}), random configurations"] = run_case(
        engine, model, lambda q: scene.poses_from_joints(robot, q), Q, coal, n_coal, n_brute, threads)
    for name in arms:
        case = arm_case.load_arm(name, seed=seed)
        engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
        coal = CoalCollide(case.clouds, case.pairs) if coal is not None else None
        fig[f"{name}, random configurations"] = run_case(
            engine, case, case.poses, case.random_configurations(k, seed + 2), coal, n_coal // 2, n_brute, threads)
    return fig


def print_validity(fig: dict[str, Any]) -> None:
    print("\nvalidity (engine.checker(model).valid: joint vectors in, forward kinematics in C included)")
    hdr = (f"  {'case':<36} {'k':>6} {'pairs':>5} {'valid':>6} {'configs/s':>10} {'2 thr':>10} {'coal':>8} "
           f"{'wrong':>5} {'coal wrong':>10}")
    print(hdr + "\n  " + "-" * (len(hdr) - 2))
    for name, r in fig.items():
        both = r.get(f"configurations_per_s_{r['threads']}_threads", r["configurations_per_s"])
        coal = f"{r['coal_configurations_per_s']:8.0f}" if "coal_configurations_per_s" in r else f"{'-':>8}"
        coal_wrong = (f"{r['coal_called_valid_but_within']}/{r['coal_called_invalid_but_clear']}"
                      if "coal_checked" in r else "-")
        print(f"  {name:<36} {r['configurations']:>6} {r['pairs']:>5} {r['valid_fraction']:6.2f} "
              f"{r['configurations_per_s']:10.0f} {both:10.0f} {coal} "
              f"{r['called_valid_but_within'] + r['brute_disagreements']:>5} {coal_wrong:>10}")
    print("  wrong: configurations called valid with a pair within its margin by the exact distances, plus "
          "disagreements with brute force; coal wrong: called valid but within / called invalid but clear")


# ------------------------------------------------------------------ motion checks in validity mode
def segments_of(checker, lower: np.ndarray, upper: np.ndarray, n: int, step: float, seed: int) -> list:
    """n segments (q0, q1): q0 a random valid configuration, q1 = q0 + step * a random unit direction, clipped."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        Q0 = lower + rng.random((4 * n, len(lower))) * (upper - lower)
        Q0 = Q0[checker.valid(Q0).valid]
        for q0 in Q0[: n - len(out)]:
            u = rng.normal(size=len(q0))
            out.append((q0, np.clip(q0 + step * u / np.linalg.norm(u), lower, upper)))
    return out


def run_motion_case(engine, model, segments: list, dense: int = 1000, threads: int = 1) -> dict[str, Any]:
    """The C motion check, validity mode (first violation stops) and full (the earliest), against dense samples."""
    checker = engine.checker(model)
    out: dict[str, Any] = {"segments": len(segments)}
    verdicts_all = {}
    for mode, first in (("validity", True), ("full", False)):
        times, evals, verdicts = [], [], []
        for q0, q1 in segments:
            t0 = time.perf_counter()
            got = with_threads(threads, checker.segment, q0, q1, first=first)
            times.append(time.perf_counter() - t0)
            evals.append(got.queries)
            verdicts.append(got)
        verdicts_all[mode] = verdicts
        out[mode] = {**stats_ms(times), "evaluations_p50": float(np.median(evals)),
                     "verdicts": {s: sum(v.status == s for v in verdicts) for s in ("safe", "unsafe", "undecided")}}
    t_grid = np.linspace(0.0, 1.0, dense + 1)
    wrong = 0
    for (q0, q1), v in zip(segments, verdicts_all["full"]):
        res = checker.valid(q0 + t_grid[:, None] * (q1 - q0))
        if v.status == "safe" and not res.valid.all():
            wrong += 1  # called safe, a sample within a margin: must never happen
        if v.status == "unsafe" and v.t_undecided is None and not res.valid[t_grid < v.t_unsafe].all():
            wrong += 1  # a violation before the first one reported
    for v_val, v_full in zip(verdicts_all["validity"], verdicts_all["full"]):
        if (v_val.status == "safe") != (v_full.status == "safe"):
            wrong += 1
    out["disagreements_with_sampling"] = wrong
    out["dense_samples"] = dense
    return out


def run_motions(scene, arms: list[str], n: int, seed: int, step: float = 0.5) -> dict[str, Any]:
    from clearance.server.engine import DistanceEngine
    from clearance.server.model.motion_bounds import RobotMotion

    fig: dict[str, Any] = {}
    robot = next(iter(scene.robots))
    engine = DistanceEngine.of_scene(scene)
    model = RobotMotion.of_scene(scene, robot)
    m = scene.robots[robot]
    segs = segments_of(engine.checker(model), np.asarray(m.lower), np.asarray(m.upper), n, step, seed)
    fig[f"{scene.name} ({robot})"] = run_motion_case(engine, model, segs)
    for name in arms:
        case = arm_case.load_arm(name, seed=seed)
        engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
        segs = segments_of(engine.checker(case), case.lower, case.upper, n, step, seed + 3)
        fig[name] = run_motion_case(engine, case, segs)
    return fig


def print_motions(fig: dict[str, Any], step: float = 0.5) -> None:
    print(f"\ncertified motion checks in C (engine.checker(model).segment), {step} rad steps from valid configurations")
    hdr = (f"  {'case':<16} {'mode':<9} {'segments':>8} {'safe':>5} {'unsafe':>6} {'undec.':>6} {'evals p50':>9} "
           f"{'ms p50':>7} {'ms p99':>7} {'wrong':>5}")
    print(hdr + "\n  " + "-" * (len(hdr) - 2))
    for name, r in fig.items():
        for mode in ("validity", "full"):
            s = r[mode]
            v = s["verdicts"]
            print(f"  {name:<16} {mode:<9} {r['segments']:>8} {v['safe']:>5} {v['unsafe']:>6} {v['undecided']:>6} "
                  f"{s['evaluations_p50']:>9.0f} {s['p50_ms']:7.3f} {s['p99_ms']:7.3f} "
                  f"{r['disagreements_with_sampling'] if mode == 'full' else '':>5}")


# ------------------------------------------------------------------ planning
#: scene -> (start, goal): both valid, the straight segment between them unsafe (the crane's box, the iiwa's
#: floor box, the table and its obstacles; found by a seeded search). tests/server/plan uses them too.
PLAN_PROBLEMS = {
    "paper": ([-0.8905, 0.0415, -0.9778, 0.5129], [2.6057, 0.6667, -1.7766, 0.7438]),
    "iiwa": ([2.6291, 0.0474, 2.8261, -1.7558, 0.6371, -0.5174, 1.8442],
             [-1.9314, 1.5567, 0.2608, 1.6848, -0.1356, -0.2911, 1.7651]),
    "iiwa_table": ([-1.3471, -0.0458, -1.785, -0.8508, 2.781, -0.1571, 0.0855],
                   [-1.1867, -2.0588, 1.2758, 2.0311, -1.8146, 0.5793, 0.3735]),
}


def run_plans(runs: int = 10, planners: tuple[str, ...] = ("rrt_connect",), time_limit_s: float = 5.0
              ) -> dict[str, Any]:
    """Each scene's problem planned ``runs`` times per planner (server.plan.solve, in process)."""
    from clearance.proto.messages import PlanRequest
    from clearance.server.engine import DistanceEngine
    from clearance.server.plan.solve import solve
    from clearance.server.scene import load_scene

    fig: dict[str, Any] = {}
    for name, (start, goal) in PLAN_PROBLEMS.items():
        scene = load_scene(name)
        engine = DistanceEngine.of_scene(scene)
        robot = next(iter(scene.robots))
        for planner in planners:
            reps = [solve(engine, scene.robots, PlanRequest(robot, start, goal, planner=planner,
                                                            time_limit_s=time_limit_s)) for _ in range(runs)]
            ok = [r for r in reps if r.solved]
            fig[f"{name} ({robot}), {planner}"] = {
                "runs": runs, "solved": len(ok), "certified": sum(r.certified for r in ok),
                "planning_ms_p50": float(np.median([r.planning_s for r in reps]) * 1e3),
                "planning_ms_max": float(max(r.planning_s for r in reps) * 1e3),
                "simplify_ms_p50": float(np.median([r.simplify_s for r in ok]) * 1e3) if ok else math.nan,
                "via_points_p50": float(np.median([len(r.waypoints_q) for r in ok])) if ok else math.nan,
                "length_rad_p50": float(np.median([r.length_rad for r in ok])) if ok else math.nan,
                "duration_s_p50": float(np.median([r.duration_s for r in ok])) if ok else math.nan,
                "states_p50": float(np.median([r.states_checked for r in reps])),
                "segments_p50": float(np.median([r.motions_checked for r in reps])),
            }
    return fig


def print_plans(fig: dict[str, Any]) -> None:
    print("\nplanning around each scene's obstacle (server.plan.solve in process; straight segment blocked)")
    hdr = (f"  {'case':<34} {'solved':>7} {'plan ms p50':>11} {'max':>7} {'shortcut ms':>11} {'via':>4} "
           f"{'rad':>6} {'traj s':>6} {'states':>6} {'segments':>8}")
    print(hdr + "\n  " + "-" * (len(hdr) - 2))
    for name, r in fig.items():
        print(f"  {name:<34} {r['solved']:>3}/{r['runs']:<3} {r['planning_ms_p50']:11.1f} {r['planning_ms_max']:7.1f} "
              f"{r['simplify_ms_p50']:11.1f} {r['via_points_p50']:4.0f} {r['length_rad_p50']:6.2f} "
              f"{r['duration_s_p50']:6.1f} {r['states_p50']:6.0f} {r['segments_p50']:8.0f}")
