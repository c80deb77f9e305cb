"""The trap leg both demos share: an obstacle put at run time between start and goal where the law alone stalls
(a local minimum), the goal planned for before the law moves (the goal's fallback "first": the server's plan,
followed as TCP via points with the law's avoidance on), its plan read back from the controller's log, its
acceptance and its picture.

The run-time obstacles are clouds the simulator does not know: their ground truth is computed by each demo's
report from the recorded joints and the obstacles' true solids, and merged into the leg's metrics as pairs
"<link>:<obstacle>".
"""
from __future__ import annotations

import ast
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: The trap leg's controller label (LegRun.controller) and the law it runs: cbf keeps >= 1.0 x the safety
#: distance against static obstacles (avoid rests at ~0.9 x at a stall); the goal planned for at once.
TRAP = "trap"
TRAP_LAW = "cbf"
TRAP_FALLBACK = "first"
#: The demos' controllers plan with BIT* for 1 s: RRT-Connect's first path, shortcut, lifted the crane's grabber
#: up to 3.7 m over a 1.3 m wall (TCP paths 7-9 m in process, against 4.0-4.1 m with BIT* in 1 s).
TRAP_PLAN_ARGS = ("--plan-planner", "bitstar", "--plan-time-limit-s", "1.0")
#: The trap leg's clearance criterion: >= this x the safety distance on every pair of the trap's obstacles.
TRAP_CLEARANCE_FACTOR = 1.0

_PLAN = re.compile(r"fallback: plan (\d+) in ([0-9.]+) s \(([^,]+), (\d+) via joints, ([0-9.]+) s\): following "
                   r"(\d+) TCP via points to goal \[[^\]]*\] \(leg '([^']*)'\)")
_VIAS = re.compile(r"fallback: plan (\d+) TCP via points of leg '([^']*)' \(world, m\): (\[.*\])")


def plans_of_log(text: str, leg: str) -> list[dict]:
    """The plans the controller followed for goals of leg ``leg``, in order, from its log (controller.fallback's
    lines): each {"plan", "time_to_plan_s" (the request's wall time), "planner", "via_joints", "duration_s" (the
    plan's timed trajectory), "via_points" (n, 3) TCP world m as followed}."""
    out: list[dict] = []
    vias: dict[int, list] = {}
    for line in text.splitlines():
        m = _PLAN.search(line)
        if m and m.group(7) == leg:
            out.append({"plan": int(m.group(1)), "time_to_plan_s": float(m.group(2)), "planner": m.group(3),
                        "via_joints": int(m.group(4)), "duration_s": float(m.group(5)),
                        "via_points_count": int(m.group(6))})
        v = _VIAS.search(line)
        if v and v.group(2) == leg:
            vias[len(out)] = ast.literal_eval(v.group(3))
    for k, p in enumerate(out, start=1):
        p["via_points"] = vias.get(k, [])
    return out


def states_seen(data: dict, leg_name: str) -> list[str]:
    """The controller's states reported (status changes) for goals of leg ``leg_name``, first seen first."""
    seen: list[str] = []
    for _stamp, state, leg, _reason in data.get("status_log", ()):
        if leg == leg_name and state not in seen:
            seen.append(state)
    return seen


def merge_obstacle_truth(m: dict, pairs: Sequence[str], stamps: np.ndarray, C: np.ndarray, margin_m: float) -> None:
    """Put the true clearance of the trap's obstacles (C (n, len(pairs)), m, at stamps (n,)) into a leg's metrics:
    minima, ratios to margin_m, contacts; m["trap_min_clearance_over_margin"] the smallest ratio."""
    from clearance.controller.experiment.base.legs import contact_episodes, contacts_summary

    ratios = []
    for i, p in enumerate(pairs):
        c = C[:, i]
        m["min_clearance_m"][p] = float(c.min()) if len(c) else None
        m["min_clearance_over_margin"][p] = float(c.min()) / margin_m if len(c) else None
        if len(c):
            ratios.append(float(c.min()) / margin_m)
            m["contacts"]["episodes"].extend(contact_episodes(p, stamps, c, stamps[0]))
    m["contacts"] = contacts_summary(m["contacts"]["episodes"])
    m["trap_pairs"] = list(pairs)
    m["trap_min_clearance_over_margin"] = min(ratios) if ratios else None


def trap_summary(m: dict, plans: list[dict], seen: list[str], warm_up_s: float | None = None) -> dict:
    """metrics.json's "trap": the leg's outcome, its clearance on the trap's pairs, the plans, the states;
    warm_up_s: the server's plan worker's start-up before the leg (warm_plan_lane)."""
    first = plans[0] if plans else {}
    return {"plan_worker_start_s": warm_up_s,"leg": f"{m['controller']}-{m['leg']}", "law": TRAP_LAW, "fallback": TRAP_FALLBACK,
            "reached": m["reached"], "goal_error_m": m["goal_error_m"], "duration_s": m["duration_s"],
            "tcp_path_m": m["tcp_path_m"], "min_clearance_over_margin": m.get("trap_min_clearance_over_margin"),
            "states_seen": seen, "plans": plans, "time_to_plan_s": first.get("time_to_plan_s"),
            "via_points_count": first.get("via_points_count")}


def trap_acceptance(acc: Any, m: dict | None, trap: dict | None, goal_tol_m: float) -> None:
    """The trap leg's criteria into acc (base.acceptance.Acceptance): reached, >= 1.0 x the safety distance on
    every pair of the trap's obstacles, planning and following seen, a plan followed."""
    if m is None or trap is None:
        acc.check("trap: leg ran", None, None, False)
        return
    acc.check(f"trap: reaches the goal within {goal_tol_m} m", m["goal_error_m"], goal_tol_m, m["reached"])
    w = trap["min_clearance_over_margin"]
    acc.check(f"trap: min true clearance >= {TRAP_CLEARANCE_FACTOR} x the safety distance (every pair of the "
              f"trap's obstacles)", w, TRAP_CLEARANCE_FACTOR, w is not None and w >= TRAP_CLEARANCE_FACTOR)
    seen = [s for s in ("planning", "following") if s in trap["states_seen"]]
    acc.check("trap: states planning and following seen", seen, ["planning", "following"], len(seen) == 2)
    n = trap["via_points_count"]
    acc.check("trap: a plan followed (its TCP via points)", n, ">= 1", bool(n))


def trap_lines(trap: dict | None) -> list[str]:
    """report.md's lines on the trap leg."""
    if not trap:
        return []
    plans = trap["plans"]
    said = "; ".join(f"plan {p['plan']}: {p['time_to_plan_s']:.2f} s to plan ({p['planner']}), {p['via_joints']} via "
                     f"joints, {p['via_points_count']} TCP via points, a {p['duration_s']:.1f} s trajectory"
                     for p in plans) or "no plan"
    dur = trap["duration_s"]
    w = trap["min_clearance_over_margin"]
    return [f"trap leg ({trap['law']}, fallback {trap['fallback']}): {'reached' if trap['reached'] else 'NOT reached'}"
            f"{f' in {dur:.1f} s' if dur else ''}, TCP path {trap['tcp_path_m']:.2f} m, min true clearance "
            f"{'n/a' if w is None else f'{w:.2f}'} x the safety distance on the trap's pairs; states "
            f"{', '.join(trap['states_seen'])}; {said}"
            + (f" (the server's plan worker started before the leg, in {trap['plan_worker_start_s']:.1f} s)"
               if trap.get("plan_worker_start_s") is not None else "")]


def plot_trap(plt: Any, out: Path, followed: np.ndarray, vias: np.ndarray, boxes: Sequence[tuple[Any, Any]],
              start: Sequence[float], goal: Sequence[float], title: str, views: Sequence[tuple[int, int]]) -> Path:
    """trap.png: the plan's TCP via points against the followed TCP path (world, m) over the obstacles' boxes
    ((centre (3,), size (3,)) each), in each view (a pair of axes indices: (0, 1) top, (1, 2) front, ...)."""
    names = "xyz"
    fig, axes = plt.subplots(1, len(views), figsize=(6.5 * len(views), 5.5))
    for ax, (i, j) in zip(np.atleast_1d(axes), views):
        for c, s in boxes:
            ax.add_patch(plt.Rectangle((c[i] - s[i] / 2, c[j] - s[j] / 2), s[i], s[j], color="0.8", ec="0.4"))
        if len(followed):
            ax.plot(followed[:, i], followed[:, j], color="tab:blue", lw=2, label="TCP, followed")
        if len(vias):
            ax.plot(vias[:, i], vias[:, j], "o--", color="tab:orange", ms=3, lw=1, label="plan: TCP via points")
        ax.plot(start[i], start[j], "ko", ms=7)
        ax.plot(goal[i], goal[j], "k*", ms=12)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{names[i]} (m)")
        ax.set_ylabel(f"{names[j]} (m)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    p = out / "trap.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def warm_plan_lane(client: Any, robot: str, q: Sequence[float]) -> float:
    """Start the server's plan worker (a process started by its first plan: seconds on a loaded machine) with a
    plan from q to q, so that the trap leg's time to plan is the plan's; returns the wall seconds it took (the
    worker's start-up, reported beside the time to plan). Its answer (any status) is not used."""
    import time

    t0 = time.monotonic()
    client.plan(robot, list(q), list(q), time_limit_s=0.1, timeout_s=60.0)
    return time.monotonic() - t0
