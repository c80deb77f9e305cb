"""The demo's report: per-leg metrics from the recording, the acceptance check, PNG plots, a summary table.

Inputs are the recorded streams (``recording_arrays``): the simulator's joint
states and ground truth, the controller's per-cycle telemetry, events; and the
legs (time windows on the shared monotonic clock).
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: Acceptance thresholds (the issue's): goal within 2 cm, clearance >= 0.9 x margin,
#: return path <= 1.15 x forward path, zero deadline misses.
GOAL_TOL_M = 0.02
CLEARANCE_FACTOR = 0.9
RETURN_PATH_FACTOR = 1.15


# ------------------------------------------------------------------ recording
def recording_arrays(rec: Any) -> dict:
    """The Recorder's lists as arrays (copies taken once, after the run)."""
    from clearance.proto.control import TELEMETRY_FIELDS

    state = np.array(rec.state, dtype=float) if rec.state else np.zeros((0, 3))
    truth = np.array(rec.truth, dtype=float) if rec.truth else np.zeros((0, 2))
    tel = np.array(rec.tel, dtype=float) if rec.tel else np.zeros((0, len(TELEMETRY_FIELDS) + 1))
    m = max((len(x) for x in rec.tel_pairs), default=0)
    tel_d = np.full((len(rec.tel_pairs), m), np.nan)
    for i, x in enumerate(rec.tel_pairs):
        tel_d[i, : len(x)] = x
    return {"state": state, "truth": truth, "truth_pairs": np.array(rec.truth_pairs, dtype=str),
            "tel": tel, "tel_fields": np.array(TELEMETRY_FIELDS, dtype=str), "tel_leg": np.array(rec.tel_leg, dtype=str),
            "tel_distances": tel_d, "events": list(rec.events), "status_log": list(rec.status_log)}


def save_recording(path: Path, data: dict) -> None:
    arrays = {k: v for k, v in data.items() if isinstance(v, np.ndarray)}
    np.savez_compressed(path, **arrays)


def _dof(data: dict) -> int:
    return (data["state"].shape[1] - 3) // 2


def _col(data: dict, name: str) -> np.ndarray:
    return data["tel"][:, list(data["tel_fields"]).index(name)]


def _window(stamps: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return (stamps >= t0) & (stamps <= t1)


def _pct(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if not len(x):
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(x, 50) * 1e3), "p99": float(np.percentile(x, 99) * 1e3), "max": float(x.max() * 1e3)}


# ------------------------------------------------------------------ metrics
def tcp_path(model: Any, Q: np.ndarray) -> np.ndarray:
    """(n, 3) TCP positions, world frame, of joint rows Q (n, dof): a crane model, or anything with tcp_position(q)."""
    f = getattr(model, "tcp_position", None)
    if f is None:
        from clearance.server.model.kinematics import tcp_position

        return np.array([tcp_position(model, q) for q in Q]).reshape(-1, 3)
    return np.array([f(q) for q in Q]).reshape(-1, 3)


def leg_metrics(data: dict, run: Any, model: Any, margins: dict, *, world: Sequence[str] = ("environment",),
                goal_tol_m: float = GOAL_TOL_M) -> dict:
    """Metrics of one leg (window [t_start, t_end]; the path up to t_reached).

    world : the world clouds' names (pairs naming one are environment pairs). goal_tol_m : "reached" within it.
    """
    dof = _dof(data)
    S = data["state"]
    t1 = run.t_end
    ws = _window(S[:, 0], run.t_start, t1)
    Q, V, ts = S[ws, 3:3 + dof], S[ws, 3 + dof:3 + 2 * dof], S[ws, 1]
    t_path_end = run.t_reached if run.t_reached is not None else t1
    wp = _window(S[:, 0], run.t_start, t_path_end)
    P = tcp_path(model, S[wp, 3:3 + dof]) if wp.any() else np.zeros((0, 3))
    path_len = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if len(P) > 1 else 0.0
    chord = float(np.linalg.norm(np.subtract(run.goal, run.start)))
    p_end = tcp_path(model, Q[-1:])[0] if len(Q) else np.full(3, np.nan)
    goal_err = float(np.linalg.norm(p_end - np.asarray(run.goal)))

    T = data["truth"]
    wt = _window(T[:, 0], run.t_start, t1)
    pairs = [str(p) for p in data["truth_pairs"]]
    C = T[wt, 2:]
    min_clear = {p: (float(C[:, i].min()) if len(C) else None) for i, p in enumerate(pairs)}
    contacts = []
    for i, p in enumerate(pairs):
        inside = C[:, i] <= 0.0 if len(C) else np.zeros(0, dtype=bool)
        starts = np.flatnonzero(inside & ~np.r_[False, inside[:-1]]) if len(inside) else []
        for s in starts:
            e = s
            while e + 1 < len(inside) and inside[e + 1]:
                e += 1
            contacts.append({"pair": p, "t_first_s": float(T[wt][s, 0] - run.t_start),
                             "duration_s": float(T[wt][e, 0] - T[wt][s, 0]),
                             "max_penetration_m": float(-C[s:e + 1, i].min())})
    env_pairs = [p for p in pairs if any(n in world for n in p.split(":"))]

    tel = data["tel"]
    wtel = _window(tel[:, 0], run.t_start, t1)
    late = _col(data, "lateness_s")[wtel]
    fresh = _col(data, "fresh")[wtel]
    code = _col(data, "state_code")[wtel]
    seq = tel[wtel, len(data["tel_fields"])]
    gaps = int(np.sum(np.maximum(np.diff(seq) - 1, 0))) if len(seq) > 1 else 0  # telemetry lost on the way
    ticks = _col(data, "tick_s")[wtel]
    skipped = int(np.sum(np.maximum(np.round(np.diff(ticks) / 0.01) - 1, 0))) if len(ticks) > 1 else 0
    stops = int(np.sum((code == 5) & ~np.r_[False, code[:-1] == 5])) if len(code) else 0
    reserve = _col(data, "late_reserve_m")[wtel]
    late_used = int(np.sum((reserve > 0.0) & (code != 5)))
    age = _col(data, "answer_age_s")[wtel]
    reasons = stop_reasons(data, run.t_start, t1)
    qcmd = tel[wtel, len(data["tel_fields"]) + 1 + dof:]
    v_max = model.v_max
    chatter = [int(np.sum(np.abs(np.diff(np.sign(np.where(np.abs(qcmd[:, j]) > 0.01 * v_max[j], qcmd[:, j], 0.0)))) > 1))
               for j in range(dof)] if len(qcmd) else [0] * dof
    acc = np.abs(np.diff(V, axis=0) / np.maximum(np.diff(ts), 1e-6)[:, None]) if len(V) > 1 else np.zeros((0, dof))
    names = list(getattr(model, "joint_names", None) or [j.name for j in model.joints])
    out = {
        "controller": run.controller,
        "leg": run.leg,
        "outcome": run.outcome,
        "reached": bool(run.t_reached is not None and goal_err <= goal_tol_m),
        "goal_error_m": goal_err,
        "duration_s": (run.t_reached - run.t_start) if run.t_reached is not None else None,
        "window_s": t1 - run.t_start,
        "min_clearance_m": min_clear,
        "min_clearance_environment_m": min((min_clear[p] for p in env_pairs if min_clear[p] is not None), default=None),
        "min_clearance_over_margin": {p: (min_clear[p] / margins[p] if min_clear[p] is not None and margins.get(p) else None)
                                      for p in pairs},
        "contacts": {"count": len(contacts), "episodes": contacts,
                     "first_contact_s": min((c["t_first_s"] for c in contacts), default=None),
                     "max_penetration_m": max((c["max_penetration_m"] for c in contacts), default=0.0)},
        "tcp_path_m": path_len,
        "chord_m": chord,
        "path_ratio": path_len / chord if chord > 0 else None,
        "joint_velocity_peak": {n: float(np.abs(V[:, j]).max()) if len(V) else None for j, n in enumerate(names)},
        "joint_velocity_rms": {n: float(np.sqrt(np.mean(V[:, j] ** 2))) if len(V) else None for j, n in enumerate(names)},
        "joint_acceleration_peak": {n: float(acc[:, j].max()) if len(acc) else None for j, n in enumerate(names)},
        "command_sign_reversals": dict(zip(names, chatter)),
        "cycles": int(wtel.sum()),
        "deadline_misses": int(np.sum(late > 0.0)) + skipped,
        "skipped_ticks": skipped,
        "telemetry_gaps": gaps,
        "lateness_max_ms": float(late.max() * 1e3) if len(late) else None,
        "fresh_answer_fraction": float(fresh.mean()) if len(fresh) else None,
        "protective_stops": stops,
        "protective_stop_reasons": reasons,
        "late_answers_used": late_used,
        "late_reserve_max_m": float(reserve[reserve > 0.0].max()) if np.any(reserve > 0.0) else 0.0,
        "answer_age_ms": _pct(age[fresh == 1]),
        "server_rtt_ms": _pct(_col(data, "rtt_s")[wtel][fresh == 1]),
        "compute_ms": _pct(_col(data, "compute_s")[wtel]),
        "cycle_work_ms": _pct(_col(data, "work_s")[wtel]),
        "q_end": Q[-1].tolist() if len(Q) else None,
    }
    return out


def stop_reasons(data: dict, t0: float, t1: float) -> list[str]:
    """The reason of each protective stop the controller reported in [t0, t1] (its status messages:
    one when the state turns PROTECTIVE_STOP), in order."""
    out, prev = [], ""
    for stamp, state, _leg, reason in data.get("status_log", ()):
        if state == "protective_stop" and prev != "protective_stop" and t0 <= stamp <= t1:
            out.append(str(reason)[:200])
        prev = state
    return out


def stops_outside_legs(data: dict, runs: Sequence[Any]) -> int:
    """Protective stops in cycles that belong to no leg (start-up, the holds between legs)."""
    tel = data["tel"]
    if not len(tel):
        return 0
    code = _col(data, "state_code")
    start = (code == 5) & ~np.r_[False, code[:-1] == 5]
    in_legs = np.zeros(len(tel), dtype=bool)
    for r in runs:
        in_legs |= _window(tel[:, 0], r.t_start, r.t_end)
    return int(np.sum(start & ~in_legs))


def compute_metrics(data: dict, runs: Sequence[Any], sc: Any, cfg: Any, realtime: bool, wall_s: float) -> dict:
    """metrics.json: the scenario, every leg's metrics, totals and the acceptance check."""
    from clearance.server.scene import robot_from_scene, scene_table

    model = robot_from_scene(scene_table(cfg.scene_path), "crane")
    legs = [leg_metrics(data, r, model, sc.margins) for r in runs]
    by = {(m["controller"], m["leg"]): m for m in legs}
    tel = data["tel"]
    late = _col(data, "lateness_s") if len(tel) else np.zeros(0)
    in_legs = np.zeros(len(tel), dtype=bool)
    for r in runs:
        in_legs |= _window(tel[:, 0], r.t_start, r.t_end) if len(tel) else in_legs
    totals = {
        "cycles": int(len(tel)),
        "cycles_in_legs": int(in_legs.sum()),
        "deadline_misses": sum(m["deadline_misses"] for m in legs),
        "deadline_misses_outside_legs": int(np.sum((late > 0.0) & ~in_legs)),
        "server_rtt_ms": _pct(_col(data, "rtt_s")[_col(data, "fresh") == 1]) if len(tel) else _pct(np.zeros(0)),
        "cycle_work_ms": _pct(_col(data, "work_s")) if len(tel) else _pct(np.zeros(0)),
        "compute_ms": _pct(_col(data, "compute_s")) if len(tel) else _pct(np.zeros(0)),
        "protective_stops": sum(m["protective_stops"] for m in legs),
        "protective_stops_outside_legs": stops_outside_legs(data, runs),
        "late_answers_used": sum(m["late_answers_used"] for m in legs),
        "events": len(data["events"]),
    }
    crit = []

    def check(name: str, value: Any, limit: Any, ok: bool) -> None:
        crit.append({"criterion": name, "value": value, "limit": limit, "pass": bool(ok)})

    for leg in ("forward", "return"):
        m = by.get(("avoid", leg))
        if m is None:
            check(f"avoid {leg}: leg ran", None, None, False)
            continue
        check(f"avoid {leg}: reaches the goal within {GOAL_TOL_M} m", m["goal_error_m"], GOAL_TOL_M, m["reached"])
        check(f"avoid {leg}: no contact", m["contacts"]["count"], 0, m["contacts"]["count"] == 0)
        worst = min((v for v in m["min_clearance_over_margin"].values() if v is not None), default=None)
        check(f"avoid {leg}: min clearance >= {CLEARANCE_FACTOR} x margin (every pair)", worst, CLEARANCE_FACTOR,
              worst is not None and worst >= CLEARANCE_FACTOR)
    f, r = by.get(("avoid", "forward")), by.get(("avoid", "return"))
    if f and r:
        ratio = r["tcp_path_m"] / f["tcp_path_m"] if f["tcp_path_m"] > 0 else None
        check(f"avoid: return path <= {RETURN_PATH_FACTOR} x forward path", ratio, RETURN_PATH_FACTOR,
              ratio is not None and ratio <= RETURN_PATH_FACTOR)
    check("zero deadline misses at 100 Hz (all legs)", totals["deadline_misses"], 0, totals["deadline_misses"] == 0)
    # a stop with no fault injected is one the crane's operator would see; the conventional legs drive into
    # the box on purpose (late answers there cannot prove anything), so only the avoidance legs count
    avoid_stops = sum(m["protective_stops"] for m in legs if m["controller"] == "avoid")
    check("zero protective stops in the avoidance legs (no fault is injected)", avoid_stops, 0, avoid_stops == 0)
    cf = by.get(("conventional", "forward"))
    hits = [c for c in (cf["contacts"]["episodes"] if cf else []) if c["pair"].endswith(":environment")]
    check("conventional forward: contact with the obstacle", len(hits), ">= 1", len(hits) >= 1)

    q_rep = None
    if r is not None and r["q_end"] is not None:
        q_rep = (np.asarray(r["q_end"]) - np.asarray(sc.q_start)).tolist()
    return {
        "scenario": {
            "start_tcp_world_m": list(sc.start), "goal_tcp_world_m": list(sc.goal), "q_start": list(sc.q_start),
            "box_centre_xy_m": list(sc.box_centre_xy_m), "box_size_m": list(sc.box_size_m), "pair_margins_m": sc.margins,
            "radius_m": cfg.radius_m, "slew_deg": cfg.slew_deg, "height_m": cfg.height_m,
            "environment_source": getattr(cfg, "environment", "grid"),
        },
        "run": {"quick": cfg.quick, "hold_s": cfg.hold_s, "realtime_sched_fifo": realtime, "wall_s": wall_s,
                "cpus": _cpus(), "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "legs": legs,
        "totals": totals,
        "repeatability_q_after_return": q_rep,
        "acceptance": {"criteria": crit, "pass": all(c["pass"] for c in crit)},
    }


def misses_during_stalls(data: dict, runs: Sequence[Any], stalls: Sequence[Sequence[float]] | None) -> dict:
    """How many of the legs' late cycles overlap a stall that the scheduler probe saw.

    The probe is a separate bare 100 Hz sleep loop; stalls: its (due time s, lateness s)
    wake-ups more than 2 ms late, on the same CLOCK_MONOTONIC as the controller's ticks.
    A late cycle spans [tick, tick + period + lateness] (period: the ticks' median
    spacing). A miss during a probe stall
    points at the machine (both processes held off the CPU), one without at the controller.
    None for the second count when the probe did not report.
    """
    tel = data["tel"]
    if not len(tel):
        return {"deadline_miss_cycles": 0, "deadline_miss_cycles_during_probe_stalls": 0 if stalls is not None else None}
    in_legs = np.zeros(len(tel), dtype=bool)
    for r in runs:
        in_legs |= _window(tel[:, 0], r.t_start, r.t_end)
    late = _col(data, "lateness_s")
    miss = (late > 0.0) & in_legs
    out = {"deadline_miss_cycles": int(miss.sum()), "deadline_miss_cycles_during_probe_stalls": None}
    if stalls is not None:
        S = np.asarray(stalls, dtype=float).reshape(-1, 2)
        ticks = _col(data, "tick_s")
        period_s = float(np.median(np.diff(ticks))) if len(ticks) > 1 else 0.0
        c0 = ticks[miss]
        c1 = c0 + period_s + late[miss]
        hit = (S[None, :, 0] <= c1[:, None]) & (S[None, :, 0] + S[None, :, 1] >= c0[:, None])
        out["deadline_miss_cycles_during_probe_stalls"] = int(hit.any(axis=1).sum())
    return out


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0)


def summary_table(metrics: dict) -> str:
    """A plain-text table of the legs and the acceptance verdicts."""
    rows = [("controller", "leg", "reached", "goal err m", "time s", "min clear m", "contacts", "penetr. m",
             "path m", "ratio", "misses", "stops", "late used", "rtt p50/p99/max ms")]
    for m in metrics["legs"]:
        rtt = m["server_rtt_ms"]
        rows.append((
            m["controller"], m["leg"], "yes" if m["reached"] else "NO", f"{m['goal_error_m']:.4f}",
            f"{m['duration_s']:.1f}" if m["duration_s"] is not None else "-",
            f"{m['min_clearance_environment_m']:.3f}" if m["min_clearance_environment_m"] is not None else "-",
            str(m["contacts"]["count"]), f"{m['contacts']['max_penetration_m']:.3f}", f"{m['tcp_path_m']:.3f}",
            f"{m['path_ratio']:.3f}" if m["path_ratio"] else "-", str(m["deadline_misses"]),
            str(m["protective_stops"]), str(m["late_answers_used"]),
            "/".join("-" if rtt[k] is None else f"{rtt[k]:.2f}" for k in ("p50", "p99", "max")),
        ))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    lines.append("")
    for c in metrics["acceptance"]["criteria"]:
        v = c["value"]
        vs = f"{v:.4g}" if isinstance(v, float) else str(v)
        lines.append(f"  [{'PASS' if c['pass'] else 'FAIL'}] {c['criterion']}: {vs}")
    probe = metrics.get("run", {}).get("scheduler_probe")
    if probe:
        lines.append(f"  scheduler probe (a bare 100 Hz sleep loop beside the controller): {probe['late_over_10ms']} "
                     f"wake-ups > 10 ms late of {probe['ticks']}, max {probe['max_ms']:.1f} ms")
    tot = metrics.get("totals", {})
    if tot.get("deadline_miss_cycles") and tot.get("deadline_miss_cycles_during_probe_stalls") is not None:
        lines.append(f"  late cycles in the legs: {tot['deadline_miss_cycles']}, of which "
                     f"{tot['deadline_miss_cycles_during_probe_stalls']} while the probe was also held off "
                     "the CPU (> 2 ms late): a machine stall, not the controller's work")
    for m in metrics["legs"]:
        for why in m.get("protective_stop_reasons", ()):
            lines.append(f"  protective stop in {m['controller']} {m['leg']}: {why}")
    lines.append(f"acceptance: {'PASS' if metrics['acceptance']['pass'] else 'FAIL'}")
    return "\n".join(lines)


# ------------------------------------------------------------------ plots
_LEG_STYLE = {
    ("avoid", "forward"): dict(color="tab:blue", ls="-"),
    ("avoid", "return"): dict(color="tab:green", ls="-"),
    ("conventional", "forward"): dict(color="tab:red", ls="--"),
    ("conventional", "return"): dict(color="tab:orange", ls=":"),
}


def write_plots(out: Path, data: dict, runs: Sequence[Any], sc: Any, cfg: Any) -> list[Path]:
    """paths.png (top and side view over the cloud), clearance.png, joints.png, timing.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clearance.server.scene import load_scene, robot_from_scene, scene_table

    model = robot_from_scene(scene_table(cfg.scene_path), "crane")
    scanned = out / "environment.npy"  # the demo's simulated scan, when it used one
    env = np.load(scanned) if scanned.exists() else load_scene(cfg.scene_path).clouds["environment"].points_local
    files = [_plot_paths(plt, out, data, runs, sc, model, env), _plot_clearance(plt, out, data, runs, sc),
             _plot_joints(plt, out, data, runs, model), _plot_timing(plt, out, data, runs)]
    return files


def _leg_label(r: Any) -> str:
    return f"{'avoidance' if r.controller == 'avoid' else 'conventional'}, {r.leg}"


def _grabber_outline(p: np.ndarray, yaw: float, half=(0.2, 0.15)) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * np.asarray(half)
    R = np.array([[c, -s], [s, c]])
    return corners @ R.T + p[:2]


def _plot_paths(plt: Any, out: Path, data: dict, runs: Sequence[Any], sc: Any, model: Any, env: np.ndarray) -> Path:
    """Top view (x-y) over the cloud, and a side view in the arm's plane (radius-height) with the crane drawn."""
    from clearance.server.model.kinematics import frame_poses

    dof = _dof(data)
    S = data["state"]
    T = data["truth"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(15, 6.4), gridspec_kw={"width_ratios": [1.0, 1.25]})
    # floor vs obstacle points; 5 cm is well above a scan's range noise on the floor
    floor, box = env[env[:, 2] < 0.05], env[env[:, 2] >= 0.05]
    ax1.scatter(floor[:, 0], floor[:, 1], s=0.3, c="0.85", rasterized=True)
    ax1.scatter(box[:, 0], box[:, 1], s=1.0, c="0.45", rasterized=True, label="scanned cloud (box: front and top)")
    cx, cy = sc.box_centre_xy_m
    sx, sy, sz = sc.box_size_m
    ax1.add_patch(plt.Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fill=False, ec="k", ls="--", lw=1, label="true box"))
    # side view in the arm's vertical plane: radius from the slew axis against height; the
    # box's radial shadow (every radius it covers at some slew angle) for reference
    r_box = np.hypot(box[:, 0], box[:, 1])
    ax2.add_patch(plt.Rectangle((r_box.min(), 0.0), r_box.max() - r_box.min(), sz, color="0.85", label="box (radial extent)"))
    ax2.axhline(0.0, color="0.5", lw=1)
    for r in runs:
        t_to = r.t_reached if r.t_reached is not None else r.t_end
        w = _window(S[:, 0], r.t_start, t_to)
        if not w.any():
            continue
        Q = S[w, 3:3 + dof]
        P = tcp_path(model, Q)
        st = _LEG_STYLE.get((r.controller, r.leg), {})
        ax1.plot(P[:, 0], P[:, 1], lw=2, label=f"TCP, {_leg_label(r)}", **st)
        ax2.plot(np.hypot(P[:, 0], P[:, 1]), P[:, 2], lw=2, label=f"TCP, {_leg_label(r)}", **st)
        for k in range(0, len(P), 150):  # grabber footprints every 1.5 s
            o = _grabber_outline(P[k], Q[k, 0])
            ax1.plot(o[:, 0], o[:, 1], color=st.get("color"), lw=0.6, alpha=0.5)
        wt = _window(T[:, 0], r.t_start, t_to)
        if not wt.any():
            continue
        t_min = T[wt][int(np.argmin(T[wt, 2])), 0]  # closest approach of the grabber
        j = int(np.argmin(np.abs(S[w, 0] - t_min)))
        o = _grabber_outline(P[j], Q[j, 0])
        ax1.fill(o[:, 0], o[:, 1], color=st.get("color"), alpha=0.3)
        if r.leg == "forward":  # the crane at the closest approach, in its own plane
            F = frame_poses(model, Q[j])
            O = np.array([f[:3, 3] for f in F])
            rr, zz = np.hypot(O[:, 0], O[:, 1]), O[:, 2]
            ax2.plot(np.r_[0.0, rr], np.r_[0.0, zz], "-o", color=st.get("color"), lw=3, ms=4, alpha=0.7,
                     label=f"crane at closest approach, {r.controller}")
            rt, zt = rr[-1], zz[-1]
            ax2.add_patch(plt.Rectangle((rt - 0.2, zt - 0.6), 0.4, 0.5, color=st.get("color"), alpha=0.3))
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
    fig.suptitle("Grabber paths around the obstacle (cloud: the scanner's view; its occluded faces are missing)")
    fig.tight_layout()
    p = out / "paths.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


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
        w = _window(T[:, 0], t0, legs[-1].t_end)
        t = T[w, 0] - t0
        for i, p in enumerate(pairs):
            if p.endswith(":environment"):
                ax.plot(t, T[w, 2 + i], lw=1.6 if p.startswith("grabber") else 1.0, label=f"{p} (true)")
        wt = _window(tel[:, 0], t0, legs[-1].t_end)
        d = _col(data, "d_min_m")[wt]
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
    dof = _dof(data)
    S = data["state"]
    t0 = runs[0].t_start if runs else (S[0, 0] if len(S) else 0.0)
    t = S[:, 0] - t0
    fig, axes = plt.subplots(dof, 2, figsize=(14, 2.2 * dof), sharex=True)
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
        ax.plot(t, S[:, 3 + dof + j] * k, lw=1.2, label="measured")
        if len(tel):
            ax.plot(tel[:, 0] - t0, tel[:, F + 1 + dof + j] * k, lw=0.7, alpha=0.7, label="commanded")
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


def _plot_timing(plt: Any, out: Path, data: dict, runs: Sequence[Any]) -> Path:
    tel = data["tel"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(14, 4.5))
    if len(tel):
        t0 = runs[0].t_start if runs else tel[0, 0]
        t = tel[:, 0] - t0
        work, rtt, late = _col(data, "work_s") * 1e3, _col(data, "rtt_s") * 1e3, _col(data, "lateness_s") * 1e3
        done = late + 10.0  # command sent, ms after the cycle's tick (wake-up delay included)
        ax1.plot(t, done, ".", ms=1.5, label="command sent, after the tick")
        ax1.plot(t, rtt, ".", ms=1.5, label="server round trip")
        ax1.axhline(10.0, color="tab:red", ls="--", lw=1, label="deadline (tick + 10 ms)")
        miss = late > 0
        if miss.any():
            ax1.plot(t[miss], done[miss], "rx", label=f"deadline miss ({int(miss.sum())})")
        ax1.set_xlabel("time (s)")
        ax1.set_ylabel("ms")
        ax1.set_yscale("log")
        ax1.legend(fontsize=8)
        ax1.set_title("Control cycle timing")
        bins = np.logspace(-2, 1.5, 60)
        ax2.hist(work[np.isfinite(work)], bins=bins, alpha=0.6, label="cycle work (wake-up to command)")
        ax2.hist(rtt[np.isfinite(rtt)], bins=bins, alpha=0.6, label="server round trip")
        ax2.hist(_col(data, "compute_s") * 1e3, bins=bins, alpha=0.6, label="law compute")
        ax2.axvline(10.0, color="tab:red", ls="--", lw=1)
        ax2.set_xscale("log")
        ax2.set_yscale("log")
        ax2.set_xlabel("ms")
        ax2.set_ylabel("cycles")
        ax2.legend(fontsize=8)
        ax2.set_title("Distributions")
    fig.tight_layout()
    p = out / "timing.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p
