"""Benchmark: the law's step (``ControlLaw.step``) in process, for the crane and the iiwa arm, every mode.

The law runs in a closed kinematic loop (q integrated with its own command, dt = 10 ms) against a
synthetic answer of the scene's monitored pairs, rebuilt at every step from the configuration:
``--near K`` pairs are near (a point fixed on a moving link at a seeded offset, its distance inside
the pair's influence distance and its direction seeded per pair), the others clear (proven beyond
their influence distance). Every pair goes through the trust check in ``step`` as the loop passes
it (the views already checked: ``check_pairs`` once, as controller.cycle does). The answer is built
outside the timed call; only ``step`` is timed: wall time (perf_counter) p50 / p99 / max, and the thread's
CPU time (thread_time) p50 / p99, which a shared machine's preemption does not inflate, in microseconds.

    clearance law-bench [--steps 2000] [--near 0 3 6 10] [--robot crane iiwa] [--mode avoid cbf]

Run it under ``chrt -f 20``; it prints the load average beside each line.
"""
from __future__ import annotations

import argparse
import math
import time
from types import SimpleNamespace
from typing import Any

import numpy as np


def _crane() -> tuple[Any, Any, list[tuple[str, str, float]], Any]:
    """(law model, Gains, monitored pairs (a, b, margin), q0) of the paper scene's crane."""
    from clearance.controller.law import Gains
    from clearance.server.scene import robot_from_scene, scene_table

    table = scene_table(None)
    model = robot_from_scene(table, "crane")
    pairs = [(p["a"], p["b"], float(p["margin_m"])) for p in table["pairs"]]
    return model, Gains(), pairs, (model.lower + model.upper) / 2


def _iiwa() -> tuple[Any, Any, list[tuple[str, str, float]], Any]:
    """The same of the iiwa_table scene's arm (its gains from the scene)."""
    from clearance.controller.arm_scene import load_arm, resolve_scene
    from clearance.controller.law import arm_gains
    from clearance.server.scene import scene_table

    path = resolve_scene("iiwa_table")
    setup = load_arm(scene_table(path), "iiwa", path)
    kin = setup.kin
    q0 = kin.q_centre if kin.q_centre is not None else (kin.lower + kin.upper) / 2
    return kin, arm_gains(setup), list(setup.pairs), np.asarray(q0, dtype=float)


ROBOTS = {"crane": _crane, "iiwa": _iiwa}


class _Answer:
    """The synthetic answer (module docstring): ``near`` of the monitored pairs near, the rest clear."""

    def __init__(self, law: Any, pairs: list[tuple[str, str, float]], near: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        kin = law.kin
        moving = [i for i, (a, b, _) in enumerate(pairs) if a in kin.links and law._moved_by_joints(a)
                  or b in kin.links and law._moved_by_joints(b)]
        if not moving and hasattr(kin, "model"):  # the crane: every link of the DH chain moves
            moving = [i for i, (a, b, _) in enumerate(pairs) if a in kin.links or b in kin.links]
        if near > len(moving):
            raise SystemExit(f"--near {near}: the scene has only {len(moving)} pairs of moving links")
        self.law, self.pairs = law, pairs
        self.near = {int(i): None for i in rng.choice(moving, size=near, replace=False)}
        for i in self.near:
            a, b, margin = pairs[i]
            link = a if a in kin.links else b
            rho = law.influence_m(a, b)
            d = margin + (0.3 + 0.6 * rng.random()) * (rho - margin)
            n = rng.normal(size=3)
            self.near[i] = (link, rng.normal(scale=0.03, size=3), d, n / np.linalg.norm(n))

    def at(self, q: np.ndarray) -> list[Any]:
        """The answer's pairs at joints q."""
        poses = self.law.kin.link_poses(q)
        nan3 = np.full(3, math.nan)
        out = []
        for i, (a, b, margin) in enumerate(self.pairs):
            spec = self.near.get(i)
            if spec is None:
                lb = self.law.influence_m(a, b) + 0.01
                out.append(SimpleNamespace(a=a, b=b, distance_m=math.inf, lower_bound_m=lb, point_a_world=nan3,
                                           point_b_world=nan3, direction_world=np.zeros(3), margin_m=margin))
                continue
            link, off, d, n = spec
            T = poses[link]
            p_link = T[:3, :3] @ off + T[:3, 3]
            # n points from b's point to a's
            pa, pb = (p_link, p_link - d * n) if link == a else (p_link + d * n, p_link)
            out.append(SimpleNamespace(a=a, b=b, distance_m=d, lower_bound_m=d, point_a_world=pa, point_b_world=pb,
                                       direction_world=n, margin_m=margin))
        return out


def run_case(robot: str, mode: str, near: int, steps: int, seed: int = 1) -> dict[str, float]:
    """``steps`` law steps in the closed kinematic loop; figures in microseconds, and the near pairs the law saw."""
    from clearance.controller.law import ControlLaw, ProtectiveStop
    from clearance.controller.trust import check_pairs

    model, gains, pairs, q0 = ROBOTS[robot]()
    law = ControlLaw(model, gains)
    q = np.array(q0, dtype=float)
    p0 = law.kin.frames(q).p_tcp
    law.set_goal(p0 + np.array([0.0, -0.3, 0.0]) * (1.0 if robot == "iiwa" else 3.0), mode)
    answer = _Answer(law, pairs, near, seed)
    times, cpu, seen, stops = [], [], [], 0
    dt = 0.01
    for _ in range(steps):
        views = check_pairs(answer.at(q), seen_range_m=law.influence_m)
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            out = law.step(q, views, dt)
        except ProtectiveStop:
            stops += 1
            law.hold()
            continue
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        seen.append(len(out.terms.get("pairs", ())))
        q = np.clip(q + out.qdot * dt, law.lower, law.upper)
    t, c = np.array(times) * 1e6, np.array(cpu) * 1e6
    return {"steps": float(len(t)), "stops": float(stops), "near": float(np.mean(seen)) if seen else 0.0,
            "p50_us": float(np.percentile(t, 50)), "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max()),
            "cpu_p50_us": float(np.percentile(c, 50)), "cpu_p99_us": float(np.percentile(c, 99))}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=2000, help="law steps per case")
    parser.add_argument("--near", type=int, nargs="+", default=[0, 3, 6, 10],
                        help="near pairs per case (the crane has 4 pairs of the environment: at most 3 of them)")
    parser.add_argument("--robot", nargs="+", default=["crane", "iiwa"], choices=sorted(ROBOTS), help="the robots")
    parser.add_argument("--mode", nargs="+", default=["avoid", "cbf"], help="law modes")


def run(args: argparse.Namespace) -> int:
    for robot in args.robot:
        for mode in args.mode:
            for k in args.near:
                if robot == "crane" and k > 3:
                    continue
                r = run_case(robot, mode, k, args.steps)
                with open("/proc/loadavg") as fh:
                    load = " ".join(fh.read().split()[:3])
                print(f"{robot:5s} {mode:6s} near {k:2d} (law saw {r['near']:.1f}, stops {r['stops']:.0f})  "
                      f"step p50 {r['p50_us']:5.0f} us p99 {r['p99_us']:6.0f} us max {r['max_us']:6.0f} us; "
                      f"cpu p50 {r['cpu_p50_us']:5.0f} us p99 {r['cpu_p99_us']:5.0f} us  "
                      f"(load {load})", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    from clearance.proto.config import command_main

    return command_main("clearance law-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
