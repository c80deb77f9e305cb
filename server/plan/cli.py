"""`clearance plan`: a path of a scene's robot, planned in this process on the same engine and checks as the
server's ``.../plan``; printed, and saved as the PlanReply (JSON)."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from clearance.proto import codec
from clearance.proto.errors import ClearanceError
from clearance.proto.messages import PLANNERS, PlanRequest


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default=None, help="scene file or shipped scene name (default: the paper scene)")
    p.add_argument("--robot", default=None, help="the scene's robot (default: its first)")
    p.add_argument("--start", default=None, metavar="Q",
                   help="start joint vector, comma-separated (rad / m) or NAME=VALUE pairs (default: the middle "
                        "of each joint's limits)")
    p.add_argument("--goal", required=True, metavar="Q", help="goal joint vector, as --start")
    p.add_argument("--planner", choices=PLANNERS, default="rrt_connect",
                   help="the OMPL planner (default rrt_connect: the fastest to a first path)")
    p.add_argument("--time-limit-s", type=float, default=2.0, help="planning budget, seconds (default 2)")
    p.add_argument("--margin-m", type=float, default=None, help="every pair's margin instead of its own, metres")
    p.add_argument("--no-simplify", action="store_true", help="keep the planner's path as it is (no shortcutting)")
    p.add_argument("--velocity-scale", type=float, default=1.0, help="fraction of the velocity limits (default 1)")
    p.add_argument("--sample-dt-s", type=float, default=0.01, help="trajectory sample period (default 0.01)")
    p.add_argument("--seed", type=int, default=None, help="OMPL's random seed (a reproducible plan)")
    p.add_argument("--out", default="plan.json", help="where the plan is saved, as the PlanReply's JSON "
                                                       "(default plan.json; '-' to skip)")


def _q(text: str | None, names: tuple[str, ...]) -> Any:
    if text is None:
        return None
    items = [x.strip() for x in text.split(",") if x.strip()]
    try:
        if any("=" in x for x in items):
            return {k.strip(): float(v) for k, _, v in (x.partition("=") for x in items)}
        return [float(x) for x in items]
    except ValueError:
        raise SystemExit(f"expected numbers or NAME=VALUE pairs, comma-separated, got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    from clearance.server.engine import DistanceEngine
    from clearance.server.plan.robot import PlanningRobot
    from clearance.server.plan.solve import solve
    from clearance.server.scene import load_scene

    try:
        scene = load_scene(args.scene)
        robot = args.robot or next(iter(scene.robots))
        engine = DistanceEngine.of_scene(scene)
        pr = PlanningRobot.of(scene.robots, robot, engine.state.clouds)
        start = _q(args.start, pr.joint_names)
        start = ((pr.lower + pr.upper) / 2).tolist() if start is None else start
        if args.seed is not None:
            from ompl import util as ou

            ou.RNG.setSeed(args.seed)
        req = PlanRequest(robot, start, _q(args.goal, pr.joint_names), args.planner, args.time_limit_s, None,
                          args.margin_m, not args.no_simplify, args.velocity_scale, 1.0, args.sample_dt_s)
        rep = solve(engine, scene.robots, req)
    except (ClearanceError, ImportError) as exc:
        print(f"clearance plan: {exc}", file=sys.stderr)
        return 1
    print_plan(rep)
    if args.out != "-":
        with open(args.out, "wb") as f:
            f.write(rep.encode(codec.JSON))
        print(f"wrote {args.out}")
    return 0 if rep.solved else 2


def print_plan(rep: Any) -> None:
    print(f"{rep.status}: {rep.planner}, planned in {rep.planning_s * 1e3:.1f} ms (+ {rep.simplify_s * 1e3:.1f} ms "
          f"shortcutting), {rep.states_checked} states and {rep.motions_checked} segments checked"
          + (f"; {rep.message}" if rep.message else ""))
    if not rep.solved:
        return
    print(f"{len(rep.waypoints_q)} via points, every segment certified: {rep.certified}; path {rep.length_rad:.3f} "
          f"rad, trajectory {rep.duration_s:.2f} s ({len(rep.t_s)} samples)")
    print(f"  {'t s':>7}  {'TCP x':>7} {'y':>7} {'z':>7}   q ({', '.join(rep.joint_names)})")
    for t, p, q in zip(rep.waypoints_t_s, rep.waypoints_tcp_world, rep.waypoints_q):
        print(f"  {t:7.2f}  {p[0]:7.3f} {p[1]:7.3f} {p[2]:7.3f}   " + ", ".join(f"{v:.4f}" for v in q))
