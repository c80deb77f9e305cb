"""The crane demo's report: per-leg metrics from the recording, the acceptance check, PNG plots, the summary.

Inputs are the recorded streams (controller.experiment.base.recording): the
simulator's joint states and ground truth, the controller's per-cycle
telemetry, events; and the legs (time windows on the shared monotonic clock).
The per-leg metrics, the totals, the late cycles by cause and the shared
criteria are the base's (controller.experiment.base); here are the crane's
scenario, its criteria and its pictures.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from clearance.controller.experiment.base.acceptance import CLEARANCE_FACTOR, Acceptance
from clearance.controller.experiment.base.config import run_info
from clearance.controller.experiment.base.legs import leg_metrics, run_totals, tcp_path
from clearance.controller.experiment.base.plots import plot_timing
from clearance.controller.experiment.base.recording import column, dof, window
from clearance.controller.experiment.base.summary import summary_table as _summary_table
from clearance.controller.experiment.base.summary import write_report_page

#: The crane's goal tolerance: within 2 cm.
GOAL_TOL_M = 0.02
#: The trap leg's run-time obstacles, (name, centre (3,), size (3,)) world m: a wall 1.3 m tall across the way
#: from +30 to -30 deg of slew, 0.8 m to 3.6 m out (the TCP's rise does not clear it: `avoid` alone stalls in
#: front of it), and the ground (the scanned floor covers only the box's surroundings; a plan round the back
#: would otherwise run the grabber through the true floor). Both paired with TRAP_LINKS at the environment's
#: safety distance.
TRAP_OBSTACLES = (("trap_wall", (2.2, 0.0, 0.65), (2.8, 0.1, 1.3)), ("trap_ground", (0.0, 0.0, -0.05), (8.0, 8.0, 0.1)))
TRAP_LINKS = ("grabber", "boom", "jib", "telescope")
#: The trap clouds' point spacing (m): the wall's, the ground's.
TRAP_SPACING_M = {"trap_wall": 0.03, "trap_ground": 0.1}
#: report.md's pictures: (file, caption).
PICTURES = (("paths.png", "Grabber paths around the obstacle: top view over the scanned cloud, side view in the "
                          "arm's plane"),
            ("clearance.png", "True shortest distance over time, with avoidance and without"),
            ("joints.png", "Joint positions and velocities (measured and commanded)"),
            ("timing.png", "Control cycle timing: the deadline misses of the legs by cause, the probe's stalls"),
            ("trap.png", "The trap leg: the plan's TCP via points and the followed TCP path over the wall"),
            ("modes.png", "The laws side by side in lockstep (the comparison)"))
LINKS = (("metrics.json", "every figure of the run"), ("ablation.md", "the comparison's tables"),
         ("comparison.json", "the comparison's figures"), ("recording.npz", "the raw recording"))


# ------------------------------------------------------------------ metrics
def compute_metrics(data: dict, runs: Sequence[Any], sc: Any, cfg: Any, realtime: bool, wall_s: float, *,
                    probes: dict | None = None, load_at_start: tuple[float, ...] | None = None) -> dict:
    """metrics.json: the scenario, every leg's metrics, totals and the acceptance check.

    probes : controller.experiment.base.processes.read_probes' reports (None: no probe ran).
    """
    from clearance.server.scene import robot_from_scene, scene_table

    model = robot_from_scene(scene_table(cfg.scene_path), "crane")
    legs = [leg_metrics(data, r, model, sc.margins, goal_tol_m=GOAL_TOL_M) for r in runs]
    by = {(m["controller"], m["leg"]): m for m in legs}
    totals = run_totals(data, runs, legs, probes or {})
    trap = _trap(data, runs, by, model, sc, cfg)
    r = by.get(("avoid", "return"))
    q_rep = None
    if r is not None and r["q_end"] is not None:
        q_rep = (np.asarray(r["q_end"]) - np.asarray(sc.q_start)).tolist()
    return {
        "scenario": {
            "start_tcp_world_m": list(sc.start), "goal_tcp_world_m": list(sc.goal), "q_start": list(sc.q_start),
            "box_centre_xy_m": list(sc.box_centre_xy_m), "box_size_m": list(sc.box_size_m),
            "pair_margins_m": sc.margins,
            "radius_m": cfg.radius_m, "slew_deg": cfg.slew_deg, "height_m": cfg.height_m,
            "environment_source": getattr(cfg, "environment", "grid"),
        },
        "run": run_info(cfg, realtime, wall_s, probes, load_at_start),
        "legs": legs,
        "totals": totals,
        "repeatability_q_after_return": q_rep,
        "trap": trap,
        "acceptance": acceptance(by, legs, totals, trap).verdict(),
    }


def _trap(data: dict, runs: Sequence[Any], by: dict, model: Any, sc: Any, cfg: Any) -> dict | None:
    """metrics.json's "trap" (base.trap.trap_summary): the trap leg's true clearance to the wall and the ground
    (from the recorded joints, fcl boxes: the simulator does not know run-time clouds) merged into its metrics,
    its plan read from the controller's log."""
    from clearance.controller.experiment.base.trap import (
        TRAP,
        merge_obstacle_truth,
        plans_of_log,
        states_seen,
        trap_summary,
    )

    run = next((r for r in runs if r.controller == TRAP), None)
    if run is None:
        return None
    m = by[(TRAP, run.leg)]
    pairs, stamps, C = trap_truth(model, data, run)
    merge_obstacle_truth(m, pairs, stamps, C, sc.margins.get("grabber:environment", 0.1))
    log = Path(cfg.out_dir) / "logs" / "control.log"
    plans = plans_of_log(log.read_text() if log.exists() else "", f"{TRAP}-{run.leg}")
    return trap_summary(m, plans, states_seen(data, f"{TRAP}-{run.leg}"), run.warm_up_s)


def trap_truth(model: Any, data: dict, run: Any) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(pairs "<link>:<obstacle>", stamps (n,), true clearance (n, pairs) m) of the crane's links against the trap's
    wall and ground (crane_demo.TRAP_OBSTACLES as fcl boxes) at the simulator's recorded joints over the leg."""
    import fcl

    from clearance.controller.sim.groundtruth import ENVIRONMENT, GroundTruth, Solid

    S = data["state"]
    w = window(S[:, 0], run.t_start, run.t_end)
    truths, pairs = [], []
    for name, centre, size in TRAP_OBSTACLES:
        T = np.eye(4)
        T[:3, 3] = centre
        truths.append(GroundTruth(model, [(link, ENVIRONMENT) for link in TRAP_LINKS],
                                  environment=[Solid(name, fcl.Box(*size), T)]))
        pairs += [f"{link}:{name}" for link in TRAP_LINKS]
    Q = S[w, 3:3 + dof(data)]
    C = np.array([np.concatenate([g.clearances(q) for g in truths]) for q in Q]).reshape(len(Q), len(pairs))
    return pairs, S[w, 0], C


def acceptance(by: dict, legs: Sequence[dict], totals: dict, trap: dict | None = None) -> Acceptance:
    """The crane's criteria: both avoidance legs clean, the return path, the timing, no stop with avoidance,
    the conventional controller hits the box."""
    acc = Acceptance()
    for leg in ("forward", "return"):
        acc.clean_leg(f"avoid {leg}", by.get(("avoid", leg)), GOAL_TOL_M)
    acc.return_path(by.get(("avoid", "forward")), by.get(("avoid", "return")))
    acc.timing(totals["late_cycles_by_cause"])
    # a stop with no fault injected is one the crane's operator would see; the conventional legs drive into
    # the box on purpose (late answers there cannot prove anything), so only the avoidance legs count
    avoid_stops = sum(m["protective_stops"] for m in legs if m["controller"] == "avoid")
    acc.check("zero protective stops in the avoidance legs (no fault is injected)", avoid_stops, 0, avoid_stops == 0)
    cf = by.get(("conventional", "forward"))
    acc.hit("conventional forward: contact with the obstacle",
            [c for c in (cf["contacts"]["episodes"] if cf else []) if c["pair"].endswith(":environment")])
    from clearance.controller.experiment.base.trap import TRAP, trap_acceptance

    trap_leg = next((m for m in legs if m["controller"] == TRAP), None)
    trap_acceptance(acc, trap_leg, trap, GOAL_TOL_M)
    return acc


def summary_table(metrics: dict) -> str:
    """A plain-text table of the legs and the acceptance verdicts (controller.experiment.base.summary)."""
    return _summary_table(metrics)


def write_page(out: Path, metrics: dict) -> Path:
    """report.md: the legs table, the acceptance list, the timing by cause and the pictures."""
    from clearance.controller.experiment.base.trap import trap_lines

    return write_report_page(out, metrics, "clearance demo: the crane (the paper's experiment)", PICTURES,
                             notes=trap_lines(metrics.get("trap")), links=LINKS)


# ------------------------------------------------------------------ plots
_LEG_STYLE = {
    ("avoid", "forward"): dict(color="tab:blue", ls="-"),
    ("avoid", "return"): dict(color="tab:green", ls="-"),
    ("conventional", "forward"): dict(color="tab:red", ls="--"),
    ("conventional", "return"): dict(color="tab:orange", ls=":"),
}


def write_plots(out: Path, data: dict, runs: Sequence[Any], sc: Any, cfg: Any,
                metrics: dict | None = None) -> list[Path]:
    """paths.png (top and side view over the cloud), clearance.png, joints.png, timing.png (with metrics: the
    deadline misses by cause and the probe's stalls)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clearance.server.scene import load_scene, robot_from_scene, scene_table

    model = robot_from_scene(scene_table(cfg.scene_path), "crane")
    scanned = out / "environment.npy"  # the demo's simulated scan, when it used one
    env = np.load(scanned) if scanned.exists() else load_scene(cfg.scene_path).clouds["environment"].points_local
    files = [_plot_paths(plt, out, data, runs, sc, model, env), _plot_clearance(plt, out, data, runs, sc),
             _plot_joints(plt, out, data, runs, model), plot_timing(plt, out, data, runs, *_timing_of(metrics))]
    trap = (metrics or {}).get("trap")
    run = next((r for r in runs if r.controller == "trap"), None)
    if trap and run is not None:
        files.append(_plot_trap(plt, out, data, run, trap, model, sc))
    return files


def _plot_trap(plt: Any, out: Path, data: dict, run: Any, trap: dict, model: Any, sc: Any) -> Path:
    """trap.png: top view and the view along x (y-z: the wall's face), plan vs followed, the wall and the scene's
    box (the law's avoidance keeps off it too)."""
    from clearance.controller.experiment.base.trap import plot_trap

    S = data["state"]
    w = window(S[:, 0], run.t_start, run.t_reached if run.t_reached is not None else run.t_end)
    P = tcp_path(model, S[w, 3:3 + dof(data)]) if w.any() else np.zeros((0, 3))
    vias = np.asarray(trap["plans"][-1]["via_points"] if trap["plans"] else [], dtype=float).reshape(-1, 3)
    boxes = [(c, s) for name, c, s in TRAP_OBSTACLES if name != "trap_ground"]
    boxes.append(((*sc.box_centre_xy_m, sc.box_size_m[2] / 2.0), sc.box_size_m))
    return plot_trap(plt, out, P, vias, boxes, run.start, run.goal,
                     f"Trap leg: the plan's TCP via points ({len(vias)}) and the followed TCP path over the wall "
                     f"(plan {trap['time_to_plan_s'] or float('nan'):.2f} s)", ((0, 1), (1, 2)))


def _leg_label(r: Any) -> str:
    return f"{'avoidance' if r.controller == 'avoid' else 'conventional'}, {r.leg}"


def _grabber_outline(p: np.ndarray, yaw: float, half=(0.2, 0.15)) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * np.asarray(half)
    R = np.array([[c, -s], [s, c]])
    return corners @ R.T + p[:2]


def _plot_paths(plt: Any, out: Path, data: dict, runs: Sequence[Any], sc: Any, model: Any, env: np.ndarray) -> Path:
    """Top view (x-y) over the cloud, and a side view in the arm's plane (radius-height) with the crane drawn."""
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(15, 6.4), gridspec_kw={"width_ratios": [1.0, 1.25]})
    # floor vs obstacle points; 5 cm is well above a scan's range noise on the floor
    floor, box = env[env[:, 2] < 0.05], env[env[:, 2] >= 0.05]
    ax1.scatter(floor[:, 0], floor[:, 1], s=0.3, c="0.85", rasterized=True)
    ax1.scatter(box[:, 0], box[:, 1], s=1.0, c="0.45", rasterized=True, label="scanned cloud (box: front and top)")
    cx, cy = sc.box_centre_xy_m
    sx, sy, sz = sc.box_size_m
    ax1.add_patch(plt.Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fill=False, ec="k", ls="--", lw=1,
                                label="true box"))
    # side view in the arm's vertical plane: radius from the slew axis against height; the
    # box's radial shadow (every radius it covers at some slew angle) for reference
    r_box = np.hypot(box[:, 0], box[:, 1])
    ax2.add_patch(plt.Rectangle((r_box.min(), 0.0), r_box.max() - r_box.min(), sz, color="0.85",
                                label="box (radial extent)"))
    ax2.axhline(0.0, color="0.5", lw=1)
    for r in runs:
        _draw_leg_paths(plt, ax1, ax2, data, r, model)
    _finish_paths(ax1, ax2, sc)
    fig.suptitle("Grabber paths around the obstacle (cloud: the scanner's view; its occluded faces are missing)")
    fig.tight_layout()
    p = out / "paths.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _draw_leg_paths(plt: Any, ax1: Any, ax2: Any, data: dict, r: Any, model: Any) -> None:
    """One leg's TCP path in both views, grabber footprints every 1.5 s (filled: the closest approach), and
    on a forward leg the crane at its closest approach, in its own plane."""
    from clearance.server.model.kinematics import frame_poses

    S, T, n = data["state"], data["truth"], dof(data)
    t_to = r.t_reached if r.t_reached is not None else r.t_end
    w = window(S[:, 0], r.t_start, t_to)
    if not w.any():
        return
    Q = S[w, 3:3 + n]
    P = tcp_path(model, Q)
    st = _LEG_STYLE.get((r.controller, r.leg), {})
    ax1.plot(P[:, 0], P[:, 1], lw=2, label=f"TCP, {_leg_label(r)}", **st)
    ax2.plot(np.hypot(P[:, 0], P[:, 1]), P[:, 2], lw=2, label=f"TCP, {_leg_label(r)}", **st)
    for k in range(0, len(P), 150):
        o = _grabber_outline(P[k], Q[k, 0])
        ax1.plot(o[:, 0], o[:, 1], color=st.get("color"), lw=0.6, alpha=0.5)
    wt = window(T[:, 0], r.t_start, t_to)
    if not wt.any():
        return
    t_min = T[wt][int(np.argmin(T[wt, 2])), 0]  # closest approach of the grabber
    j = int(np.argmin(np.abs(S[w, 0] - t_min)))
    o = _grabber_outline(P[j], Q[j, 0])
    ax1.fill(o[:, 0], o[:, 1], color=st.get("color"), alpha=0.3)
    if r.leg == "forward":
        origins = np.array([f[:3, 3] for f in frame_poses(model, Q[j])])
        rr, zz = np.hypot(origins[:, 0], origins[:, 1]), origins[:, 2]
        ax2.plot(np.r_[0.0, rr], np.r_[0.0, zz], "-o", color=st.get("color"), lw=3, ms=4, alpha=0.7,
                 label=f"crane at closest approach, {r.controller}")
        ax2.add_patch(plt.Rectangle((rr[-1] - 0.2, zz[-1] - 0.6), 0.4, 0.5, color=st.get("color"), alpha=0.3))


def _finish_paths(ax1: Any, ax2: Any, sc: Any) -> None:
    """Start and goal, limits, labels and legends of the two views."""
    ax1.plot(*sc.start[:2], "ko", ms=7)
    ax1.annotate("start", sc.start[:2], xytext=(8, 4), textcoords="offset points")
    ax1.plot(*sc.goal[:2], "k*", ms=12)
    ax1.annotate("goal", sc.goal[:2], xytext=(8, -10), textcoords="offset points")
    ax1.set_aspect("equal")
    ax1.set_xlim(1.3, 3.6)
    ax1.set_ylim(-1.6, 1.6)
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.set_title("Top view: TCP paths, grabber footprints (filled: closest approach)")
    ax1.legend(loc="upper right", fontsize=7.5)
    ax2.set_aspect("equal")
    ax2.set_xlim(-0.1, 3.1)
    ax2.set_ylim(-0.05, 2.2)
    ax2.set_xlabel("radius from the slew axis (m)")
    ax2.set_ylabel("z (m)")
    ax2.set_title("Side view in the arm's plane: the arm folds in to go round the box front")
    ax2.legend(loc="upper left", fontsize=7.5)


def _shade_legs(ax: Any, runs: Sequence[Any], t0: float) -> None:
    for r in runs:
        st = _LEG_STYLE.get((r.controller, r.leg), {})
        ax.axvspan(r.t_start - t0, r.t_end - t0, color=st.get("color", "0.8"), alpha=0.07)


def _plot_clearance(plt: Any, out: Path, data: dict, runs: Sequence[Any], sc: Any) -> Path:
    T = data["truth"]
    pairs = [str(p) for p in data["truth_pairs"]]
    fig, axes = plt.subplots(1, 2, figsize=(14, 5), sharey=True)
    tel = data["tel"]
    margin = sc.margins.get("grabber:environment", 0.1)
    for ax, ctl in zip(axes, ("avoid", "conventional")):
        legs = [r for r in runs if r.controller == ctl]
        if not legs:
            ax.set_visible(False)
            continue
        t0 = legs[0].t_start
        w = window(T[:, 0], t0, legs[-1].t_end)
        t = T[w, 0] - t0
        for i, p in enumerate(pairs):
            if p.endswith(":environment"):
                ax.plot(t, T[w, 2 + i], lw=1.6 if p.startswith("grabber") else 1.0, label=f"{p} (true)")
        wt = window(tel[:, 0], t0, legs[-1].t_end)
        d = column(data, "d_min_m")[wt]
        ax.plot(tel[wt, 0] - t0, np.where(np.isfinite(d), d, np.nan), color="k", lw=0.7, alpha=0.6,
                label="server: smallest cloud distance")
        ax.axhline(margin, color="tab:red", ls="--", lw=1, label=f"safety distance {margin:.2f} m")
        ax.axhline(CLEARANCE_FACTOR * margin, color="tab:red", ls=":", lw=1, label=f"{CLEARANCE_FACTOR} x safety")
        ax.axhline(0.0, color="k", lw=0.8)
        _shade_legs(ax, legs, t0)
        for r in legs:
            ax.text(r.t_start - t0 + 0.3, 0.95, r.leg, transform=ax.get_xaxis_transform(), fontsize=9)
        ax.set_title(f"{'With avoidance' if ctl == 'avoid' else 'Conventional (no avoidance)'}: "
                     f"shortest distance over time")
        ax.set_xlabel("time since the first leg started (s)")
        ax.set_ylim(-0.3, 1.0)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("distance (m); < 0: penetration depth")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    p = out / "clearance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _plot_joints(plt: Any, out: Path, data: dict, runs: Sequence[Any], model: Any) -> Path:
    n = dof(data)
    S = data["state"]
    t0 = runs[0].t_start if runs else (S[0, 0] if len(S) else 0.0)
    t = S[:, 0] - t0
    fig, axes = plt.subplots(n, 2, figsize=(14, 2.2 * n), sharex=True)
    tel = data["tel"]
    F = len(data["tel_fields"])
    for j, jt in enumerate(model.joints):
        unit, k = ("deg", 180 / math.pi) if jt.kind == "revolute" else ("m", 1.0)
        ax = axes[j, 0]
        ax.plot(t, S[:, 3 + j] * k, lw=1.2)
        ax.axhline(jt.lower * k, color="0.5", ls=":", lw=0.8)
        ax.axhline(jt.upper * k, color="0.5", ls=":", lw=0.8)
        ax.set_ylabel(f"{jt.name} ({unit})")
        _shade_legs(ax, runs, t0)
        ax = axes[j, 1]
        ax.plot(t, S[:, 3 + n + j] * k, lw=1.2, label="measured")
        if len(tel):
            ax.plot(tel[:, 0] - t0, tel[:, F + 1 + n + j] * k, lw=0.7, alpha=0.7, label="commanded")
        ax.axhline(jt.v_max * k, color="0.5", ls=":", lw=0.8)
        ax.axhline(-jt.v_max * k, color="0.5", ls=":", lw=0.8)
        ax.set_ylabel(f"{jt.name} ({unit}/s)")
        _shade_legs(ax, runs, t0)
    axes[0, 0].set_title("Joint positions (limits dotted)")
    axes[0, 1].set_title("Joint velocities (limits dotted)")
    axes[0, 1].legend(fontsize=8, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s); legs shaded: blue/green avoidance, red/orange conventional")
    fig.tight_layout()
    p = out / "joints.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _timing_of(metrics: dict | None) -> tuple[dict | None, Any]:
    """(the late cycles by cause, the controller-priority probe's stalls) of metrics, for the timing plot."""
    if metrics is None:
        return None, None
    probe = metrics.get("run", {}).get("scheduler_probe")
    return metrics["totals"].get("late_cycles_by_cause"), (probe or {}).get("stalls_over_2ms")
