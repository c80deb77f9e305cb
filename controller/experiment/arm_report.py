"""The arm demo's report: per-leg metrics, the ground truth of the run-time obstacles, the acceptance check, plots.

The per-leg figures are the crane's (controller.experiment.base.legs.leg_metrics:
goal error, true clearance per pair, contacts, TCP path, joint peaks, timing)
with the arm's model and world clouds. The pole of the elbow run and the moving
box are clouds put at run time, which the simulator does not know: their true
clearance to every link is computed here from the recorded joint states and
their true geometry (python-fcl, controller.sim.arm_truth), and enters the
leg's clearances and contacts like any other pair.

Acceptance (the crane's criteria, the issue's tolerances for the arm): both
avoidance legs reach within 1 cm, no contact (environment and self), minimum
clearance >= 0.9 x the safety distance over every pair, the return path
<= 1.15 x the forward one; the conventional controller hits the box; the
elbow run's conventional leg hits the pole with the arm's body while the
avoidance leg does not, reaches, keeps 0.9 x the safety distance, and its TCP
path stays within 5 mm of the conventional one; the moving obstacle: reached,
no contact, 0.9 x the safety distance; and no deadline miss outside a stall of
the machine: every late cycle is classified by cause against the two
scheduler probes (controller.experiment.base.late_cycles), as in the crane's
report.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from clearance.controller.experiment.arm_plan import ELBOW_TCP_DEVIATION_M, INTRUDER, POLE, TRAP_WALL
from clearance.controller.experiment.base.acceptance import CLEARANCE_FACTOR, Acceptance
from clearance.controller.experiment.base.config import run_info
from clearance.controller.experiment.base.legs import (
    contact_episodes,
    contacts_summary,
    leg_metrics,
    run_totals,
    tcp_path,
)
from clearance.controller.experiment.base.plots import plot_timing
from clearance.controller.experiment.base.recording import column, dof, percentiles_ms, window
from clearance.controller.experiment.base.summary import summary_table as _summary_table
from clearance.controller.experiment.base.summary import write_report_page

#: The arm's goal tolerance (the issue's 1 cm).
GOAL_TOL_M = 0.01
#: The links drawn as "the elbow" (the J4 housing sits on iiwa_link_3, link_4 starts there).
ELBOW_FRAME = "elbow"
#: report.md's pictures: (file, caption).
PICTURES = (("paths.png", "TCP paths round the box: top and front view"),
            ("clearance.png", "True clearance over time, with avoidance and without"),
            ("joints.png", "Joint positions and velocities (measured and commanded)"),
            ("timing.png", "Control cycle timing: the deadline misses of the legs by cause, the probe's stalls"),
            ("elbow.png", "The elbow run: the same TCP line, the elbow swings away from the pole"),
            ("trap.png", "The trap run: the plan's TCP via points and the followed TCP path over the wall"),
            ("moving.png", "The moving obstacle: clearance to it and the goal error"))
LINKS = (("metrics.json", "every figure of the run"), ("recording.npz", "the raw recording"))


#: The elbow run's criterion: the TCP path with avoidance against the conventional one.
ELBOW_CRITERION = f"elbow: TCP path with avoidance within {ELBOW_TCP_DEVIATION_M} m of the conventional one"

def _states(data: dict, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (n,), Q (n, dof)) of the simulator's joint states in [t0, t1]."""
    S = data["state"]
    w = window(S[:, 0], t0, t1)
    return S[w, 0], S[w, 3:3 + dof(data)]


def extra_truth(setup: Any, run: Any, data: dict, name: str, solids_at: Any, links: Sequence[str]) -> dict:
    """True clearance of every link against a run-time obstacle over a leg: {"pairs", "stamps", "clearance" (n, m)}.

    solids_at : stamp -> the obstacle's solids at that time (a list of server.model.solids.Solid).
    """
    from clearance.controller.sim.arm_truth import arm_truth, solid_shape

    stamps, Q = _states(data, run.t_start, run.t_end)
    first = solids_at(stamps[0] if len(stamps) else run.t_start)
    truth = arm_truth(setup, extra_world={name: first}, pairs=[(link, name) for link in links])
    C = np.empty((len(stamps), len(truth.pairs)))
    for i, (s, q) in enumerate(zip(stamps, Q)):
        truth.move_world(name, [solid_shape(x)[1] for x in solids_at(s)])
        C[i] = truth.clearances(q)
    return {"pairs": list(truth.pair_names), "stamps": stamps, "clearance": C}


def _merge_extra(m: dict, ex: dict, margin_m: float, world: Sequence[str]) -> None:
    """Put a run-time obstacle's truth into a leg's metrics (clearances, ratios, contacts)."""
    C, stamps = ex["clearance"], ex["stamps"]
    for i, p in enumerate(ex["pairs"]):
        c = C[:, i]
        m["min_clearance_m"][p] = float(c.min()) if len(c) else None
        m["min_clearance_over_margin"][p] = float(c.min()) / margin_m if len(c) else None
        if len(c):
            m["contacts"]["episodes"].extend(contact_episodes(p, stamps, c, stamps[0]))
    m["contacts"] = contacts_summary(m["contacts"]["episodes"])
    env = [v for p, v in m["min_clearance_m"].items() if v is not None and any(n in world for n in p.split(":"))]
    m["min_clearance_environment_m"] = min(env) if env else None


def polyline_distance(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(len(P),) the distance of each point of P (n, 3) to the polyline Q (m, 3)."""
    if len(Q) == 1:
        return np.linalg.norm(P - Q[0], axis=1)
    A, B = Q[:-1], Q[1:]
    AB = B - A
    L2 = np.maximum(np.einsum("ij,ij->i", AB, AB), 1e-18)
    out = np.empty(len(P))
    for k in range(0, len(P), 256):  # chunks: (256, m) at a time
        X = P[k:k + 256, None, :]
        t = np.clip(np.einsum("kij,ij->ki", X - A, AB) / L2, 0.0, 1.0)
        D = np.linalg.norm(X - (A + t[..., None] * AB), axis=2)
        out[k:k + 256] = D.min(axis=1)
    return out


def path_deviation_m(P: np.ndarray, Q: np.ndarray) -> float:
    """The symmetric Hausdorff distance between two paths (polylines), metres."""
    if not len(P) or not len(Q):
        return math.nan
    return float(max(polyline_distance(P, Q).max(), polyline_distance(Q, P).max()))


def _path(data: dict, kin: Any, run: Any) -> np.ndarray:
    t1 = run.t_reached if run.t_reached is not None else run.t_end
    _, Q = _states(data, run.t_start, t1)
    return tcp_path(kin, Q) if len(Q) else np.zeros((0, 3))


def _link_path(data: dict, kin: Any, run: Any, link: str) -> np.ndarray:
    t1 = run.t_reached if run.t_reached is not None else run.t_end
    _, Q = _states(data, run.t_start, t1)
    return np.array([kin.link_poses(q)[link][:3, 3] for q in Q]).reshape(-1, 3)


# ------------------------------------------------------------------ metrics
def compute_arm_metrics(data: dict, runs: Sequence[Any], setup: Any, plan: Any, cfg: Any, realtime: bool, wall_s: float,
                        *, intruder_log: dict | None = None, probe: dict | None = None,
                        probe_server: dict | None = None, load_at_start: tuple[float, ...] | None = None) -> dict:
    """metrics.json of the arm demo: the scenario, every leg, totals, the acceptance check.

    probe, probe_server : the scheduler probes' reports (controller.experiment.base.processes.read_probes).
    """
    legs = [_arm_leg(data, r, setup, plan, intruder_log) for r in runs]
    by = {(m["controller"], m["leg"]): m for m in legs}
    elbow = _elbow_summary(data, setup.kin, plan, runs, by)
    probes = {"probe": probe, "probe_server": probe_server}
    totals = run_totals(data, runs, legs, probes)
    trap = _trap(data, runs, by, Path(cfg.out_dir))
    return {
        "scenario": _scenario(setup, plan),
        "run": run_info(cfg, realtime, wall_s, probes, load_at_start),
        "legs": legs,
        "elbow": elbow,
        "trap": trap,
        "totals": totals,
        "acceptance": acceptance(by, elbow, totals, setup, trap).verdict(),
    }


def _trap(data: dict, runs: Sequence[Any], by: dict, out: Path) -> dict | None:
    """metrics.json's "trap" (base.trap.trap_summary; the wall's truth is in the leg's metrics), its plan read
    from the trap run's controller log."""
    from clearance.controller.experiment.base.trap import TRAP, plans_of_log, states_seen, trap_summary

    run = next((r for r in runs if r.controller == TRAP), None)
    if run is None:
        return None
    name = f"{TRAP}-{run.leg}"
    text = "".join(p.read_text() for p in sorted((out / "logs").glob(f"control_*_{TRAP}.log")))
    return trap_summary(by[(TRAP, run.leg)], plans_of_log(text, name), states_seen(data, name), run.warm_up_s)


def _arm_leg(data: dict, r: Any, setup: Any, plan: Any, intruder_log: dict | None) -> dict:
    """One leg's metrics with the run-time obstacle's truth merged in (the pole, the moving box)."""
    from clearance.controller.experiment.base.trap import TRAP

    world = (*setup.world, POLE, INTRUDER, TRAP_WALL)
    links = list(setup.moving_links)
    m = leg_metrics(data, r, setup.kin, dict(plan.margins), world=world, goal_tol_m=GOAL_TOL_M)
    if r.controller == TRAP and plan.trap_wall is not None:
        ex = extra_truth(setup, r, data, TRAP_WALL, lambda s: [plan.trap_wall], links)
        _merge_extra(m, ex, plan.margin_m, world)
        m["trap_pairs"] = ex["pairs"]
        m["trap_min_clearance_over_margin"] = float(ex["clearance"].min()) / plan.margin_m \
            if ex["clearance"].size else None
    if r.leg == "elbow":
        ex = extra_truth(setup, r, data, POLE, lambda s: [plan.pole], links)
        _merge_extra(m, ex, plan.margin_m, world)
        m["pole_min_clearance_m"] = float(ex["clearance"].min()) if ex["clearance"].size else None
        m["pole_closest_link"] = ex["pairs"][int(np.argmin(ex["clearance"].min(axis=0)))].split(":")[0] \
            if ex["clearance"].size else None
    if r.leg == "moving" and intruder_log is not None:
        t0 = float(intruder_log["t0_stamp_s"])
        ex = extra_truth(setup, r, data, INTRUDER, lambda s: [plan.moving.solid(s - t0)], links)
        _merge_extra(m, ex, plan.margin_m, world)
        m["intruder_min_clearance_m"] = float(ex["clearance"].min()) if ex["clearance"].size else None
        puts = intruder_log.get("puts", [])
        m["intruder_puts"] = {"count": len(puts), "failed": sum(not p["ok"] for p in puts),
                              "rate_hz": (len(puts) - 1) / (puts[-1]["stamp_s"] - puts[0]["stamp_s"])
                              if len(puts) > 1 else None,
                              "put_ms": percentiles_ms(np.array([p["put_s"] for p in puts]))}
        in_way = t0 + plan.moving.delay_s + plan.moving.travel_s
        m["intruder_in_way_s"] = [float(in_way - r.t_start), float(in_way + plan.moving.dwell_s - r.t_start)]
    return m


def _elbow_link(kin: Any) -> str:
    return "iiwa_link_4" if "iiwa_link_4" in kin.links else kin.tcp_link


def _elbow_summary(data: dict, kin: Any, plan: Any, runs: Sequence[Any], by: dict) -> dict:
    """The elbow run's two legs side by side: TCP paths apart, from the chord, the elbows apart, the pole."""
    ce, ae = by.get(("conventional", "elbow")), by.get(("avoid", "elbow"))
    rc = next((r for r in runs if (r.controller, r.leg) == ("conventional", "elbow")), None)
    ra = next((r for r in runs if (r.controller, r.leg) == ("avoid", "elbow")), None)
    if not (ce and ae and rc and ra):
        return {}
    # both TCP paths end at the goal: a leg is REACHED anywhere within the law's goal tolerance, and where in it
    # each leg stopped is not the shape of its path (the Hausdorff distance would count that gap, up to 2 tolerances)
    goal = np.asarray(plan.elbow_goal, dtype=float)[None, :]
    Pc, Pa = (np.vstack([P, goal]) if len(P) and r.t_reached is not None else P
              for P, r in ((_path(data, kin, rc), rc), (_path(data, kin, ra), ra)))
    Ec, Ea = _link_path(data, kin, rc, _elbow_link(kin)), _link_path(data, kin, ra, _elbow_link(kin))
    chord = np.array([plan.elbow_start, plan.elbow_goal])
    return {"tcp_path_deviation_m": path_deviation_m(Pa, Pc),
            "tcp_path_deviation_from_chord_m": {
                "conventional": float(polyline_distance(Pc, chord).max()) if len(Pc) else None,
                "avoid": float(polyline_distance(Pa, chord).max()) if len(Pa) else None},
            "elbow_path_deviation_m": path_deviation_m(Ea, Ec),
            "pole_min_clearance_m": {"conventional": ce.get("pole_min_clearance_m"),
                                     "avoid": ae.get("pole_min_clearance_m")},
            "pole_closest_link": {"conventional": ce.get("pole_closest_link"), "avoid": ae.get("pole_closest_link")}}


def acceptance(by: dict, elbow: dict, totals: dict, setup: Any, trap: dict | None = None) -> Acceptance:
    """The arm's criteria (module docstring), in order."""
    acc = Acceptance()
    acc.clean_leg("avoid forward", by.get(("avoid", "forward")), GOAL_TOL_M)
    acc.clean_leg("avoid return", by.get(("avoid", "return")), GOAL_TOL_M)
    acc.return_path(by.get(("avoid", "forward")), by.get(("avoid", "return")))
    cf, ce = by.get(("conventional", "forward")), by.get(("conventional", "elbow"))
    acc.hit("conventional forward: contact with the obstacle",
            [c for c in (cf["contacts"]["episodes"] if cf else []) if c["pair"].split(":")[1] in setup.world])
    acc.clean_leg("elbow, avoid", by.get(("avoid", "elbow")), GOAL_TOL_M)
    acc.hit("elbow, conventional: the arm's body hits the pole",
            [c for c in (ce["contacts"]["episodes"] if ce else []) if c["pair"].endswith(f":{POLE}")])
    dev = elbow.get("tcp_path_deviation_m")
    acc.check(ELBOW_CRITERION, dev,
              ELBOW_TCP_DEVIATION_M, dev is not None and dev <= ELBOW_TCP_DEVIATION_M)
    acc.clean_leg("moving obstacle, avoid", by.get(("avoid", "moving")), GOAL_TOL_M)
    if trap is not None:
        from clearance.controller.experiment.base.trap import TRAP, trap_acceptance

        trap_acceptance(acc, by.get((TRAP, "forward")), trap, GOAL_TOL_M)
    acc.timing(totals["late_cycles_by_cause"])
    return acc


def _scenario(setup: Any, plan: Any) -> dict:
    kin = setup.kin
    return {
        "scene": setup.scene_path, "robot": setup.robot, "tcp_link": kin.tcp_link,
        "tcp_offset_m": kin.tcp_offset_m.tolist(), "task": kin.task, "dof": kin.dof,
        "joints": list(kin.joint_names), "start_tcp_world_m": list(plan.start), "goal_tcp_world_m": list(plan.goal),
        "q_start": list(plan.q_start), "elbow_start_m": list(plan.elbow_start), "elbow_goal_m": list(plan.elbow_goal),
        "q_elbow": list(plan.q_elbow),
        "pole": {"centre_m": list(plan.pole.centre_m), "radius_m": plan.pole.radius_m, "height_m": plan.pole.height_m},
        "moving": {k: (list(v) if isinstance(v, tuple) else v) for k, v in plan.moving.__dict__.items()},
        "pair_margins_m": dict(plan.margins), "run_time_cloud_margin_m": plan.margin_m,
    }


def elbow_notes(metrics: dict) -> list[str]:
    """The elbow run in one line (nothing when it did not run)."""
    e = metrics.get("elbow") or {}
    if not e:
        return []
    pm = e["pole_min_clearance_m"]
    return [f"elbow run: TCP paths {1e3 * e['tcp_path_deviation_m']:.1f} mm apart, elbow paths "
            f"{1e3 * e['elbow_path_deviation_m']:.0f} mm apart; pole clearance conventional "
            f"{pm['conventional']:.3f} m, avoidance {pm['avoid']:.3f} m"]


def summary_table(metrics: dict) -> str:
    """A plain-text table of the legs and the acceptance verdicts, the timing by cause, the elbow run."""
    from clearance.controller.experiment.base.trap import trap_lines

    return _summary_table(metrics, [*elbow_notes(metrics), *trap_lines(metrics.get("trap"))])


def write_page(out: Path, metrics: dict) -> Path:
    """report.md: the legs table, the acceptance list, the timing by cause, the elbow run and the pictures."""
    from clearance.controller.experiment.base.trap import trap_lines

    return write_report_page(out, metrics, f"clearance demo: the arm ({metrics['scenario']['robot']})", PICTURES,
                             [*elbow_notes(metrics), *trap_lines(metrics.get("trap"))], LINKS)


# ------------------------------------------------------------------ plots
_STYLE = {
    ("avoid", "forward"): dict(color="tab:blue", ls="-"),
    ("avoid", "return"): dict(color="tab:green", ls="-"),
    ("conventional", "forward"): dict(color="tab:red", ls="--"),
    ("conventional", "return"): dict(color="tab:orange", ls=":"),
    ("conventional", "elbow"): dict(color="tab:red", ls="--"),
    ("avoid", "elbow"): dict(color="tab:blue", ls="-"),
    ("avoid", "moving"): dict(color="tab:purple", ls="-"),
}


def write_arm_plots(out: Path, data: dict, runs: Sequence[Any], setup: Any, plan: Any, metrics: dict) -> list[Path]:
    """paths.png, clearance.png, joints.png, timing.png, elbow.png, moving.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clouds = {n: np.load(out / f"world_{n}.npy") for n in setup.world if (out / f"world_{n}.npy").exists()}
    files = [_plot_paths(plt, out, data, runs, setup, plan, clouds), _plot_clearance(plt, out, data, runs, setup),
             _plot_joints(plt, out, data, runs, setup.kin), plot_timing(plt, out, data, runs, *_timing_of(metrics)),
             _plot_elbow(plt, out, data, runs, setup, plan), _plot_moving(plt, out, data, runs, setup, plan)]
    run = next((r for r in runs if r.controller == "trap"), None)
    if metrics.get("trap") and run is not None:
        files.append(_plot_trap(plt, out, data, run, metrics["trap"], setup, plan))
    return files


def _plot_trap(plt: Any, out: Path, data: dict, run: Any, trap: dict, setup: Any, plan: Any) -> Path:
    """trap.png: top view and front view (y-z: the wall's face), plan vs followed, the wall and the box."""
    from clearance.controller.experiment.base.trap import plot_trap

    P = _path(data, setup.kin, run)
    vias = np.asarray(trap["plans"][-1]["via_points"] if trap["plans"] else [], dtype=float).reshape(-1, 3)
    w = plan.trap_wall
    return plot_trap(plt, out, P, vias, [(w.centre_m, w.size_m)], run.start, run.goal,
                     f"Trap run: the plan's TCP via points ({len(vias)}) and the followed TCP path over the wall "
                     f"(plan {trap['time_to_plan_s'] or float('nan'):.2f} s)", ((0, 1), (1, 2)))


def _label(r: Any) -> str:
    return f"{'avoidance' if r.controller == 'avoid' else 'conventional'}, {r.leg}"


def _solid_outline(ax: Any, plt: Any, s: Any, view: str, **kw: Any) -> None:
    c = np.asarray(s.centre_m)
    if view == "top":
        if s.kind == "cylinder":
            ax.add_patch(plt.Circle((c[0], c[1]), s.radius_m, fill=False, **kw))
        else:
            ax.add_patch(plt.Rectangle((c[0] - s.size_m[0] / 2, c[1] - s.size_m[1] / 2), s.size_m[0], s.size_m[1],
                                       angle=0.0, fill=False, **kw))
    else:  # side: y against z
        w = 2 * s.radius_m if s.kind == "cylinder" else s.size_m[1]
        h = s.height_m if s.kind == "cylinder" else s.size_m[2]
        ax.add_patch(plt.Rectangle((c[1] - w / 2, c[2] - h / 2), w, h, fill=False, **kw))


def _plot_paths(plt: Any, out: Path, data: dict, runs: Sequence[Any], setup: Any, plan: Any, clouds: dict) -> Path:
    kin = setup.kin
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(15, 6.5))
    obst = clouds.get("obstacles")
    if obst is not None:
        top = obst[obst[:, 2] > 0.01]
        ax1.scatter(top[:, 0], top[:, 1], s=0.5, c="0.6", rasterized=True, label="obstacle cloud")
        ax2.scatter(obst[:, 1], obst[:, 2], s=0.5, c="0.75", rasterized=True)
    for name, solids in setup.world.items():
        for s in solids:
            if s.name.startswith("table"):
                continue
            _solid_outline(ax1, plt, s, "top", ec="k", ls="--", lw=1)
            _solid_outline(ax2, plt, s, "side", ec="k", ls="--", lw=1)
    ax2.axhline(0.0, color="0.4", lw=1.5, label="table top")
    for r in runs:
        if r.leg not in ("forward", "return"):
            continue
        P = _path(data, kin, r)
        if not len(P):
            continue
        st = _STYLE.get((r.controller, r.leg), {})
        ax1.plot(P[:, 0], P[:, 1], lw=2, label=f"TCP, {_label(r)}", **st)
        ax2.plot(P[:, 1], P[:, 2], lw=2, label=f"TCP, {_label(r)}", **st)
    # the arm at the middle of the avoidance forward leg, in both views
    fw = next((r for r in runs if (r.controller, r.leg) == ("avoid", "forward")), None)
    if fw is not None:
        _, Q = _states(data, fw.t_start, fw.t_reached or fw.t_end)
        if len(Q):
            Pl = kin.link_poses(Q[len(Q) // 2])
            chain = np.array([Pl[n][:3, 3] for n in kin.tree.link_names] + [kin.tcp_position(Q[len(Q) // 2])])
            ax1.plot(chain[:, 0], chain[:, 1], "-o", color="tab:blue", alpha=0.4, lw=4, ms=4,
                     label="arm, mid-leg (avoid)")
            ax2.plot(chain[:, 1], chain[:, 2], "-o", color="tab:blue", alpha=0.4, lw=4, ms=4)
    for p, mk, txt in ((plan.start, "ko", "start"), (plan.goal, "k*", "goal")):
        ax1.plot(p[0], p[1], mk, ms=9)
        ax1.annotate(txt, p[:2], xytext=(6, 4), textcoords="offset points")
        ax2.plot(p[1], p[2], mk, ms=9)
    ax1.plot(0, 0, "ks", ms=8)
    ax1.annotate("arm base", (0, 0), xytext=(6, -10), textcoords="offset points")
    for ax in (ax1, ax2):
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    ax1.set_xlim(-0.25, 1.05)
    ax1.set_ylim(-0.75, 0.75)
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.set_title("Top view: TCP paths round the box (dashed: true solids)")
    ax1.legend(fontsize=7.5, loc="lower left")
    ax2.set_xlim(0.75, -0.75)
    ax2.set_ylim(-0.05, 1.0)
    ax2.set_xlabel("y (m)  (seen from the front, +x towards the viewer)")
    ax2.set_ylabel("z above the table (m)")
    ax2.set_title("Front view")
    ax2.legend(fontsize=7.5, loc="upper right")
    fig.tight_layout()
    p = out / "paths.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _truth_groups(data: dict, world: Sequence[str]) -> dict[str, np.ndarray]:
    """Per group of the simulator's pairs ("links-<world cloud>", "self"), the smallest true clearance per sample."""
    T = data["truth"]
    pairs = [str(p) for p in data["truth_pairs"]]
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(pairs):
        a, b = p.split(":")
        g = f"links - {b}" if b in world else (f"links - {a}" if a in world else "self (link - link)")
        groups.setdefault(g, []).append(i)
    return {g: T[:, [2 + i for i in idx]].min(axis=1) for g, idx in groups.items()} if len(T) else {}


def _plot_clearance(plt: Any, out: Path, data: dict, runs: Sequence[Any], setup: Any) -> Path:
    T = data["truth"]
    world = tuple(setup.world)
    groups = _truth_groups(data, world)
    env_m = max((m for a, b, m in setup.pairs if a in world or b in world), default=0.05)
    self_m = min((m for a, b, m in setup.pairs if a in setup.kin.links and b in setup.kin.links), default=None)
    fig, axes = plt.subplots(1, 2, figsize=(14, 5), sharey=True)
    for ax, ctl in zip(axes, ("avoid", "conventional")):
        legs = [r for r in runs if r.controller == ctl and r.leg in ("forward", "return")]
        if not legs or not len(T):
            ax.set_visible(False)
            continue
        t0 = legs[0].t_start
        w = window(T[:, 0], t0, legs[-1].t_end)
        for g, c in groups.items():
            ax.plot(T[w, 0] - t0, c[w], lw=1.3, label=f"{g} (true, smallest)")
        ax.axhline(env_m, color="tab:red", ls="--", lw=1, label=f"safety distance (environment) {env_m:.2f} m")
        ax.axhline(CLEARANCE_FACTOR * env_m, color="tab:red", ls=":", lw=1, label=f"{CLEARANCE_FACTOR} x safety")
        if self_m is not None:
            ax.axhline(self_m, color="tab:purple", ls="--", lw=0.8, label=f"safety distance (self) {self_m:.2f} m")
        ax.axhline(0.0, color="k", lw=0.8)
        for r in legs:
            ax.axvspan(r.t_start - t0, r.t_end - t0, color=_STYLE.get((r.controller, r.leg), {}).get("color", "0.8"),
                       alpha=0.06)
            ax.text(r.t_start - t0 + 0.2, 0.95, r.leg, transform=ax.get_xaxis_transform(), fontsize=9)
        ax.set_title(f"{'With avoidance' if ctl == 'avoid' else 'Conventional (no avoidance)'}: true clearance")
        ax.set_xlabel("time since the first leg started (s)")
        ax.set_ylim(-0.15, 0.5)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("distance (m); < 0: penetration depth")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    p = out / "clearance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _plot_joints(plt: Any, out: Path, data: dict, runs: Sequence[Any], kin: Any) -> Path:
    n = dof(data)
    S = data["state"]
    t0 = runs[0].t_start if runs else (S[0, 0] if len(S) else 0.0)
    t = S[:, 0] - t0
    fig, axes = plt.subplots(n, 2, figsize=(14, 1.7 * n + 1), sharex=True)
    tel = data["tel"]
    F = len(data["tel_fields"])
    k = 180 / math.pi
    for j, name in enumerate(kin.joint_names):
        ax = axes[j, 0]
        ax.plot(t, S[:, 3 + j] * k, lw=1.0)
        ax.axhline(kin.lower[j] * k, color="0.5", ls=":", lw=0.8)
        ax.axhline(kin.upper[j] * k, color="0.5", ls=":", lw=0.8)
        ax.set_ylabel(f"{name.split('_')[-1]} (deg)")
        ax = axes[j, 1]
        ax.plot(t, S[:, 3 + n + j] * k, lw=1.0, label="measured")
        if len(tel):
            ax.plot(tel[:, 0] - t0, tel[:, F + 1 + n + j] * k, lw=0.6, alpha=0.7, label="commanded")
        ax.axhline(kin.v_max[j] * k, color="0.5", ls=":", lw=0.8)
        ax.axhline(-kin.v_max[j] * k, color="0.5", ls=":", lw=0.8)
        ax.set_ylabel(f"{name.split('_')[-1]} (deg/s)")
        for r in runs:
            for a in axes[j]:
                a.axvspan(r.t_start - t0, r.t_end - t0, color=_STYLE.get((r.controller, r.leg), {}).get("color", "0.8"),
                          alpha=0.06)
    axes[0, 0].set_title("Joint positions (limits dotted)")
    axes[0, 1].set_title("Joint velocities (limits dotted)")
    axes[0, 1].legend(fontsize=8, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s); each leg shaded")
    fig.tight_layout()
    p = out / "joints.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p


def _plot_elbow(plt: Any, out: Path, data: dict, runs: Sequence[Any], setup: Any, plan: Any) -> Path:
    kin = setup.kin
    elbow_link = "iiwa_link_4" if "iiwa_link_4" in kin.links else kin.tcp_link
    links = list(setup.moving_links)
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(17, 5.5), gridspec_kw={"width_ratios": [1.1, 1.0, 1.0]})
    _solid_outline(ax1, plt, plan.pole, "top", ec="k", lw=1.5)
    ax1.add_patch(plt.Circle(plan.pole.centre_m[:2], plan.pole.radius_m, color="0.3", alpha=0.6, label="pole"))
    legs = [r for r in runs if r.leg == "elbow"]
    paths = {}
    for r in legs:
        st = _STYLE.get((r.controller, r.leg), {})
        P, E = _path(data, kin, r), _link_path(data, kin, r, elbow_link)
        paths[r.controller] = P
        if len(P):
            ax1.plot(P[:, 0], P[:, 1], lw=2, label=f"TCP, {r.controller}", **st)
        if len(E):
            ax1.plot(E[:, 0], E[:, 1], lw=1.2, alpha=0.8, color=st.get("color"), ls=":",
                     label=f"elbow (J4), {r.controller}")
        ex = extra_truth(setup, r, data, POLE, lambda s: [plan.pole], links)
        if ex["clearance"].size:
            ax2.plot(ex["stamps"] - r.t_start, ex["clearance"].min(axis=1), lw=1.6,
                     label=f"arm - pole (true), {r.controller}", **st)
    ax2.axhline(plan.margin_m, color="tab:red", ls="--", lw=1, label=f"safety distance {plan.margin_m:.2f} m")
    ax2.axhline(0.0, color="k", lw=0.8)
    if "avoid" in paths and "conventional" in paths and len(paths["avoid"]) and len(paths["conventional"]):
        d = polyline_distance(paths["avoid"], paths["conventional"]) * 1e3
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(paths["avoid"], axis=0), axis=1))]
        ax3.plot(s, d, color="tab:blue", lw=1.5, label="avoidance TCP path's distance to the conventional one")
        ax3.axhline(1e3 * ELBOW_TCP_DEVIATION_M, color="tab:red", ls="--", lw=1, label="5 mm")
        ax3.set_ylim(0.0, max(6.0, 1.2 * float(d.max())))
    ax1.plot(0, 0, "ks", ms=8)
    ax1.set_aspect("equal")
    ax1.grid(alpha=0.3)
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.set_title("Elbow run, top view: the TCP line is the same, the elbow swings away")
    ax1.legend(fontsize=7.5, loc="lower left")
    ax2.set_xlabel("time since the leg started (s)")
    ax2.set_ylabel("smallest true clearance to the pole (m)")
    ax2.set_title("Arm - pole clearance")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    ax3.set_xlabel("TCP path length (m)")
    ax3.set_ylabel("mm")
    ax3.set_title("The null-space term leaves the TCP path")
    ax3.grid(alpha=0.3)
    ax3.legend(fontsize=8)
    fig.tight_layout()
    p = out / "elbow.png"
    fig.savefig(p, dpi=105)
    plt.close(fig)
    return p


def _plot_moving(plt: Any, out: Path, data: dict, runs: Sequence[Any], setup: Any, plan: Any) -> Path:
    import json

    kin = setup.kin
    links = list(setup.moving_links)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(15, 5.5))
    r = next((x for x in runs if x.leg == "moving"), None)
    try:
        log = json.loads((out / "logs" / "intruder.json").read_text())
    except (OSError, ValueError):
        log = None
    if r is not None and log is not None:
        t0 = float(log["t0_stamp_s"])
        P = _path(data, kin, r)
        for s in setup.world.get("obstacles", ()):
            _solid_outline(ax1, plt, s, "top", ec="k", ls="--", lw=1)
        for dt in np.linspace(0.0, plan.moving.duration_s, 9):
            _solid_outline(ax1, plt, plan.moving.solid(dt), "top", ec="tab:purple", lw=0.8, alpha=0.5)
        _solid_outline(ax1, plt, plan.moving.solid(plan.moving.delay_s + plan.moving.travel_s), "top",
                       ec="tab:purple", lw=2)
        if len(P):
            ax1.plot(P[:, 0], P[:, 1], color="tab:purple", lw=2, label="TCP path")
        ax1.plot(plan.goal[0], plan.goal[1], "k*", ms=10)
        ex = extra_truth(setup, r, data, INTRUDER, lambda s: [plan.moving.solid(s - t0)], links)
        if ex["clearance"].size:
            ax2.plot(ex["stamps"] - r.t_start, ex["clearance"].min(axis=1), color="tab:purple", lw=1.6,
                     label="arm - moving box (true)")
        T = data["truth"]
        w = window(T[:, 0], r.t_start, r.t_end) if len(T) else np.zeros(0, dtype=bool)
        if w.any():
            ax2.plot(T[w, 0] - r.t_start, T[w, 2:].min(axis=1), color="0.4", lw=1.0, label="every other pair (true)")
        tel = data["tel"]
        wt = window(tel[:, 0], r.t_start, r.t_end)
        ax2.plot(tel[wt, 0] - r.t_start, column(data, "error_m")[wt], color="tab:green", lw=1.2, label="goal error (m)")
        a = plan.moving.delay_s + plan.moving.travel_s
        b = a + plan.moving.dwell_s
        ax2.axvspan(t0 + a - r.t_start, t0 + b - r.t_start, color="tab:purple", alpha=0.08, label="the box in the way")
        ax2.axhline(plan.margin_m, color="tab:red", ls="--", lw=1, label=f"safety distance {plan.margin_m:.2f} m")
    ax1.set_aspect("equal")
    ax1.grid(alpha=0.3)
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.set_title("Moving obstacle, top view (purple: the box every 1/8 of its motion; bold: in the way)")
    ax1.legend(fontsize=8)
    ax2.set_xlabel("time since the leg started (s)")
    ax2.set_ylabel("m")
    ax2.set_title("Clearance to the moving box, and the goal error")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    p = out / "moving.png"
    fig.savefig(p, dpi=105)
    plt.close(fig)
    return p


def _timing_of(metrics: dict | None) -> tuple[dict | None, Any]:
    """(the late cycles by cause, the controller-priority probe's stalls) of metrics, for the timing plot."""
    if metrics is None:
        return None, None
    probe = metrics.get("run", {}).get("scheduler_probe")
    return metrics["totals"].get("late_cycles_by_cause"), (probe or {}).get("stalls_over_2ms")
