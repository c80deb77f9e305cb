"""The arm demo's report: per-leg metrics, the ground truth of the run-time obstacles, the acceptance check, plots.

The per-leg figures are the crane's (controller.experiment.report.leg_metrics:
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
the machine. Two scheduler probes (bare 100 Hz sleep loops) run beside the
processes, one at the controller's priority and one at the server's: a late
cycle during which the first was held off the CPU too is the machine's (as in
the crane's report); one whose distance answer (or its timeout) came late while
the second was held off is the server's process starved, the machine's too.
Every late cycle is classified, and the total is reported beside it.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from clearance.controller.experiment.report import (
    CLEARANCE_FACTOR,
    RETURN_PATH_FACTOR,
    _col,
    _cpus,
    _pct,
    _plot_timing,
    _window,
    leg_metrics,
    misses_during_stalls,
    tcp_path,
)

#: The arm's goal tolerance (the issue's 1 cm).
GOAL_TOL_M = 0.01
ELBOW_TCP_DEVIATION_M = 0.005
#: The links drawn as "the elbow" (the J4 housing sits on iiwa_link_3, link_4 starts there).
ELBOW_FRAME = "elbow"


def _dof(data: dict) -> int:
    return (data["state"].shape[1] - 3) // 2


def _states(data: dict, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (n,), Q (n, dof)) of the simulator's joint states in [t0, t1]."""
    S = data["state"]
    w = _window(S[:, 0], t0, t1)
    return S[w, 0], S[w, 3:3 + _dof(data)]


def extra_truth(setup: Any, run: Any, data: dict, name: str, solids_at: Any, links: Sequence[str]) -> dict:
    """True clearance of every link against a run-time obstacle over a leg: {"pairs", "stamps", "clearance" (n, m)}.

    solids_at : stamp -> the obstacle's solids at that time (a list of server.model.solids.Solid).
    """
    from clearance.controller.sim.arm_truth import arm_truth, solid_shape

    stamps, Q = _states(data, run.t_start, run.t_end)
    first = solids_at(stamps[0] if len(stamps) else run.t_start)
    truth = arm_truth(setup, extra_world={name: first}, pairs=[(l, name) for l in links])
    C = np.empty((len(stamps), len(truth.pairs)))
    for i, (s, q) in enumerate(zip(stamps, Q)):
        truth.move_world(name, [solid_shape(x)[1] for x in solids_at(s)])
        C[i] = truth.clearances(q)
    return {"pairs": list(truth.pair_names), "stamps": stamps, "clearance": C}


def _merge_extra(m: dict, ex: dict, margin_m: float) -> None:
    """Put a run-time obstacle's truth into a leg's metrics (clearances, ratios, contacts)."""
    C, stamps = ex["clearance"], ex["stamps"]
    for i, p in enumerate(ex["pairs"]):
        c = C[:, i]
        m["min_clearance_m"][p] = float(c.min()) if len(c) else None
        m["min_clearance_over_margin"][p] = float(c.min()) / margin_m if len(c) else None
        inside = c <= 0.0
        starts = np.flatnonzero(inside & ~np.r_[False, inside[:-1]]) if len(c) else []
        for s in starts:
            e = s
            while e + 1 < len(inside) and inside[e + 1]:
                e += 1
            m["contacts"]["episodes"].append({"pair": p, "t_first_s": float(stamps[s] - stamps[0]),
                                              "duration_s": float(stamps[e] - stamps[s]),
                                              "max_penetration_m": float(-c[s:e + 1].min())})
    eps = m["contacts"]["episodes"]
    m["contacts"].update(count=len(eps), first_contact_s=min((c["t_first_s"] for c in eps), default=None),
                         max_penetration_m=max((c["max_penetration_m"] for c in eps), default=0.0))
    env = [v for p, v in m["min_clearance_m"].items() if v is not None and any(
        n in m["_world"] for n in p.split(":"))]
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


def classify_late_cycles(data: dict, runs: Sequence[Any], stalls_control: Any, stalls_server: Any,
                         query_timeout_s: float = 0.005) -> dict:
    """Every late cycle of the legs, by what it overlapped: a stall of the controller-priority probe
    ("machine"), else a late distance answer during a stall of the server-priority probe ("server starved"),
    else a late answer alone ("late answer") or the cycle's own work ("own work"). Counts, and per cycle
    (lateness, round trip, law compute, class)."""
    tel = data["tel"]
    if not len(tel):
        return {"late_cycles": 0, "classes": {}, "cycles": []}
    in_legs = np.zeros(len(tel), dtype=bool)
    for r in runs:
        in_legs |= _window(tel[:, 0], r.t_start, r.t_end)
    late = _col(data, "lateness_s")
    ticks = _col(data, "tick_s")
    rtt = _col(data, "rtt_s")
    period = float(np.median(np.diff(ticks))) if len(ticks) > 1 else 0.01

    def during(stalls: Any, i: int) -> bool:
        if stalls is None:
            return False
        S = np.asarray(stalls, dtype=float).reshape(-1, 2)
        c0, c1 = ticks[i], ticks[i] + period + late[i]
        return bool(np.any((S[:, 0] <= c1) & (S[:, 0] + S[:, 1] >= c0)))

    out = []
    for i in np.flatnonzero((late > 0.0) & in_legs):
        slow = not rtt[i] <= query_timeout_s  # NaN: no answer at all
        if during(stalls_control, i):
            kind = "machine"
        elif slow and during(stalls_server, i):
            kind = "server starved"
        elif slow:
            kind = "late answer"
        else:
            kind = "own work"
        out.append({"lateness_ms": float(late[i] * 1e3), "rtt_ms": float(rtt[i] * 1e3),
                    "compute_ms": float(_col(data, "compute_s")[i] * 1e3), "class": kind})
    classes = {k: sum(c["class"] == k for c in out) for k in ("machine", "server starved", "late answer", "own work")}
    return {"late_cycles": len(out), "classes": classes, "cycles": out,
            "probes_reported": {"control": stalls_control is not None, "server": stalls_server is not None}}


def compute_arm_metrics(data: dict, runs: Sequence[Any], setup: Any, plan: Any, cfg: Any, realtime: bool, wall_s: float,
                        *, intruder_log: dict | None = None, probe: dict | None = None,
                        probe_server: dict | None = None) -> dict:
    """metrics.json of the arm demo: the scenario, every leg, totals, the acceptance check."""
    from clearance.controller.experiment.arm_demo import INTRUDER, POLE

    kin = setup.kin
    world = tuple(setup.world) + (POLE, INTRUDER)
    links = list(setup.moving_links)
    margins = dict(plan.margins)
    legs = []
    for r in runs:
        m = leg_metrics(data, r, kin, margins, world=world, goal_tol_m=GOAL_TOL_M)
        m["_world"] = world
        if r.leg == "elbow":
            ex = extra_truth(setup, r, data, POLE, lambda s: [plan.pole], links)
            _merge_extra(m, ex, plan.margin_m)
            m["pole_min_clearance_m"] = float(ex["clearance"].min()) if ex["clearance"].size else None
            m["pole_closest_link"] = ex["pairs"][int(np.argmin(ex["clearance"].min(axis=0)))].split(":")[0] \
                if ex["clearance"].size else None
        if r.leg == "moving" and intruder_log is not None:
            t0 = float(intruder_log["t0_stamp_s"])
            ex = extra_truth(setup, r, data, INTRUDER, lambda s: [plan.moving.solid(s - t0)], links)
            _merge_extra(m, ex, plan.margin_m)
            m["intruder_min_clearance_m"] = float(ex["clearance"].min()) if ex["clearance"].size else None
            puts = intruder_log.get("puts", [])
            m["intruder_puts"] = {"count": len(puts), "failed": sum(not p["ok"] for p in puts),
                                  "rate_hz": (len(puts) - 1) / (puts[-1]["stamp_s"] - puts[0]["stamp_s"])
                                  if len(puts) > 1 else None,
                                  "put_ms": _pct(np.array([p["put_s"] for p in puts]))}
            m["intruder_in_way_s"] = [float(t0 + plan.moving.delay_s + plan.moving.travel_s - r.t_start),
                                      float(t0 + plan.moving.delay_s + plan.moving.travel_s + plan.moving.dwell_s - r.t_start)]
        m.pop("_world")
        m["_run"] = r
        legs.append(m)
    by = {(m["controller"], m["leg"]): m for m in legs}
    elbow = {}
    ce, ae = by.get(("conventional", "elbow")), by.get(("avoid", "elbow"))
    if ce and ae:
        Pc, Pa = _path(data, kin, ce["_run"]), _path(data, kin, ae["_run"])
        Ec, Ea = _link_path(data, kin, ce["_run"], "iiwa_link_4" if "iiwa_link_4" in kin.links else kin.tcp_link), \
            _link_path(data, kin, ae["_run"], "iiwa_link_4" if "iiwa_link_4" in kin.links else kin.tcp_link)
        elbow = {"tcp_path_deviation_m": path_deviation_m(Pa, Pc),
                 "tcp_path_deviation_from_chord_m": {
                     "conventional": float(polyline_distance(Pc, np.array([plan.elbow_start, plan.elbow_goal])).max()) if len(Pc) else None,
                     "avoid": float(polyline_distance(Pa, np.array([plan.elbow_start, plan.elbow_goal])).max()) if len(Pa) else None},
                 "elbow_path_deviation_m": path_deviation_m(Ea, Ec),
                 "pole_min_clearance_m": {"conventional": ce.get("pole_min_clearance_m"), "avoid": ae.get("pole_min_clearance_m")},
                 "pole_closest_link": {"conventional": ce.get("pole_closest_link"), "avoid": ae.get("pole_closest_link")}}
    for m in legs:
        m.pop("_run")
    tel = data["tel"]
    in_legs = np.zeros(len(tel), dtype=bool)
    for r in runs:
        in_legs |= _window(tel[:, 0], r.t_start, r.t_end) if len(tel) else in_legs
    fresh = _col(data, "fresh") == 1 if len(tel) else np.zeros(0, dtype=bool)
    totals = {
        "cycles": int(len(tel)), "cycles_in_legs": int(in_legs.sum()),
        "deadline_misses": sum(m["deadline_misses"] for m in legs),
        "server_rtt_ms": _pct(_col(data, "rtt_s")[fresh & in_legs]) if len(tel) else _pct(np.zeros(0)),
        "cycle_work_ms": _pct(_col(data, "work_s")[in_legs]) if len(tel) else _pct(np.zeros(0)),
        "compute_ms": _pct(_col(data, "compute_s")[in_legs & fresh]) if len(tel) else _pct(np.zeros(0)),
        "protective_stops": sum(m["protective_stops"] for m in legs),
        "events": len(data["events"]),
    }
    totals.update(misses_during_stalls(data, runs, (probe or {}).get("stalls_over_2ms")))
    totals["late_cycles_by_cause"] = classify_late_cycles(data, runs, (probe or {}).get("stalls_over_2ms"),
                                                          (probe_server or {}).get("stalls_over_2ms"))
    crit = []

    def check(name: str, value: Any, limit: Any, ok: bool) -> None:
        crit.append({"criterion": name, "value": value, "limit": limit, "pass": bool(ok)})

    def clean_leg(label: str, m: dict | None) -> None:
        if m is None:
            check(f"{label}: leg ran", None, None, False)
            return
        check(f"{label}: reaches the goal within {GOAL_TOL_M} m", m["goal_error_m"], GOAL_TOL_M, m["reached"])
        check(f"{label}: no contact (environment and self)", m["contacts"]["count"], 0, m["contacts"]["count"] == 0)
        worst = min((v for v in m["min_clearance_over_margin"].values() if v is not None), default=None)
        check(f"{label}: min clearance >= {CLEARANCE_FACTOR} x the safety distance (every pair)", worst,
              CLEARANCE_FACTOR, worst is not None and worst >= CLEARANCE_FACTOR)

    clean_leg("avoid forward", by.get(("avoid", "forward")))
    clean_leg("avoid return", by.get(("avoid", "return")))
    f, r = by.get(("avoid", "forward")), by.get(("avoid", "return"))
    if f and r:
        ratio = r["tcp_path_m"] / f["tcp_path_m"] if f["tcp_path_m"] > 0 else None
        check(f"avoid: return path <= {RETURN_PATH_FACTOR} x forward path", ratio, RETURN_PATH_FACTOR,
              ratio is not None and ratio <= RETURN_PATH_FACTOR)
    cf = by.get(("conventional", "forward"))
    hits = [c for c in (cf["contacts"]["episodes"] if cf else []) if c["pair"].split(":")[1] in setup.world]
    check("conventional forward: contact with the obstacle", len(hits), ">= 1", len(hits) >= 1)
    clean_leg("elbow, avoid", ae)
    pole_hits = [c for c in (ce["contacts"]["episodes"] if ce else []) if c["pair"].endswith(f":{POLE}")]
    check("elbow, conventional: the arm's body hits the pole", len(pole_hits), ">= 1", len(pole_hits) >= 1)
    dev = elbow.get("tcp_path_deviation_m")
    check(f"elbow: TCP path with avoidance within {ELBOW_TCP_DEVIATION_M} m of the conventional one", dev,
          ELBOW_TCP_DEVIATION_M, dev is not None and dev <= ELBOW_TCP_DEVIATION_M)
    clean_leg("moving obstacle, avoid", by.get(("avoid", "moving")))
    lc = totals["late_cycles_by_cause"]
    unexplained = None
    if probe is not None and probe_server is not None:
        unexplained = lc["classes"].get("late answer", 0) + lc["classes"].get("own work", 0)
    check("late cycles outside machine stalls (the scheduler probes), all legs", unexplained, 0, unexplained == 0)
    return {
        "scenario": {
            "scene": setup.scene_path, "robot": setup.robot, "tcp_link": kin.tcp_link,
            "tcp_offset_m": kin.tcp_offset_m.tolist(), "task": kin.task, "dof": kin.dof,
            "joints": list(kin.joint_names), "start_tcp_world_m": list(plan.start), "goal_tcp_world_m": list(plan.goal),
            "q_start": list(plan.q_start), "elbow_start_m": list(plan.elbow_start), "elbow_goal_m": list(plan.elbow_goal),
            "q_elbow": list(plan.q_elbow), "pole": {"centre_m": list(plan.pole.centre_m), "radius_m": plan.pole.radius_m,
                                                    "height_m": plan.pole.height_m},
            "moving": {k: (list(v) if isinstance(v, tuple) else v) for k, v in plan.moving.__dict__.items()},
            "pair_margins_m": margins, "run_time_cloud_margin_m": plan.margin_m,
        },
        "run": {"quick": cfg.quick, "hold_s": cfg.hold_s, "realtime_sched_fifo": realtime, "wall_s": wall_s,
                "cpus": _cpus(), "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                "law": cfg.law, "scheduler_probe": probe, "scheduler_probe_server_priority": probe_server},
        "legs": legs,
        "elbow": elbow,
        "totals": totals,
        "acceptance": {"criteria": crit, "pass": all(c["pass"] for c in crit)},
    }


def summary_table(metrics: dict) -> str:
    """A plain-text table of the legs and the acceptance verdicts."""
    from clearance.controller.experiment.report import summary_table as crane_table

    text = crane_table(metrics)
    lc = metrics.get("totals", {}).get("late_cycles_by_cause")
    if lc and lc["late_cycles"]:
        c = lc["classes"]
        text = text.replace("\nacceptance:", "\n" + (
            f"  late cycles by cause: {c['machine']} machine stall (the controller-priority probe held off too), "
            f"{c['server starved']} late answer while the server-priority probe was held off, {c['late answer']} late "
            f"answer alone, {c['own work']} the controller's own work") + "\nacceptance:")
    e = metrics.get("elbow") or {}
    if e:
        pm = e["pole_min_clearance_m"]
        text = text.replace("\nacceptance:", "\n" + (
            f"  elbow run: TCP paths {1e3 * e['tcp_path_deviation_m']:.1f} mm apart, elbow paths "
            f"{1e3 * e['elbow_path_deviation_m']:.0f} mm apart; pole clearance conventional "
            f"{pm['conventional']:.3f} m, avoidance {pm['avoid']:.3f} m") + "\nacceptance:")
    return text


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
    return [_plot_paths(plt, out, data, runs, setup, plan, clouds), _plot_clearance(plt, out, data, runs, setup),
            _plot_joints(plt, out, data, runs, setup.kin), _plot_timing(plt, out, data, runs),
            _plot_elbow(plt, out, data, runs, setup, plan), _plot_moving(plt, out, data, runs, setup, plan)]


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
            ax1.plot(chain[:, 0], chain[:, 1], "-o", color="tab:blue", alpha=0.4, lw=4, ms=4, label="arm, mid-leg (avoid)")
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
        w = _window(T[:, 0], t0, legs[-1].t_end)
        for g, c in groups.items():
            ax.plot(T[w, 0] - t0, c[w], lw=1.3, label=f"{g} (true, smallest)")
        ax.axhline(env_m, color="tab:red", ls="--", lw=1, label=f"safety distance (environment) {env_m:.2f} m")
        ax.axhline(CLEARANCE_FACTOR * env_m, color="tab:red", ls=":", lw=1, label=f"{CLEARANCE_FACTOR} x safety")
        if self_m is not None:
            ax.axhline(self_m, color="tab:purple", ls="--", lw=0.8, label=f"safety distance (self) {self_m:.2f} m")
        ax.axhline(0.0, color="k", lw=0.8)
        for r in legs:
            ax.axvspan(r.t_start - t0, r.t_end - t0, color=_STYLE.get((r.controller, r.leg), {}).get("color", "0.8"), alpha=0.06)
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
    dof = _dof(data)
    S = data["state"]
    t0 = runs[0].t_start if runs else (S[0, 0] if len(S) else 0.0)
    t = S[:, 0] - t0
    fig, axes = plt.subplots(dof, 2, figsize=(14, 1.7 * dof + 1), sharex=True)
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
        ax.plot(t, S[:, 3 + dof + j] * k, lw=1.0, label="measured")
        if len(tel):
            ax.plot(tel[:, 0] - t0, tel[:, F + 1 + dof + j] * k, lw=0.6, alpha=0.7, label="commanded")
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
    from clearance.controller.experiment.arm_demo import POLE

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
            ax1.plot(E[:, 0], E[:, 1], lw=1.2, alpha=0.8, color=st.get("color"), ls=":", label=f"elbow (J4), {r.controller}")
        ex = extra_truth(setup, r, data, POLE, lambda s: [plan.pole], links)
        if ex["clearance"].size:
            ax2.plot(ex["stamps"] - r.t_start, ex["clearance"].min(axis=1), lw=1.6, label=f"arm - pole (true), {r.controller}", **st)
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

    from clearance.controller.experiment.arm_demo import INTRUDER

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
        _solid_outline(ax1, plt, plan.moving.solid(plan.moving.delay_s + plan.moving.travel_s), "top", ec="tab:purple", lw=2)
        if len(P):
            ax1.plot(P[:, 0], P[:, 1], color="tab:purple", lw=2, label="TCP path")
        ax1.plot(plan.goal[0], plan.goal[1], "k*", ms=10)
        ex = extra_truth(setup, r, data, INTRUDER, lambda s: [plan.moving.solid(s - t0)], links)
        if ex["clearance"].size:
            ax2.plot(ex["stamps"] - r.t_start, ex["clearance"].min(axis=1), color="tab:purple", lw=1.6,
                     label="arm - moving box (true)")
        T = data["truth"]
        w = _window(T[:, 0], r.t_start, r.t_end) if len(T) else np.zeros(0, dtype=bool)
        if w.any():
            ax2.plot(T[w, 0] - r.t_start, T[w, 2:].min(axis=1), color="0.4", lw=1.0, label="every other pair (true)")
        tel = data["tel"]
        wt = _window(tel[:, 0], r.t_start, r.t_end)
        ax2.plot(tel[wt, 0] - r.t_start, _col(data, "error_m")[wt], color="tab:green", lw=1.2, label="goal error (m)")
        a, b = plan.moving.delay_s + plan.moving.travel_s, plan.moving.delay_s + plan.moving.travel_s + plan.moving.dwell_s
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
