"""A leg of a demo: driving it (the goal sent, the controller's status watched) and its metrics from the recording.

A leg is a time window on the shared monotonic clock, [t_start, t_end] (the
hold at its end included); its path runs up to t_reached. The metrics are the
same for the crane and the arm: goal error, true clearance per pair and the
contacts, the TCP path, joint peaks, and the timing (deadline misses counted
as in controller.experiment.base.late_cycles, protective stops and their
reasons, late answers used, round trips).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from clearance.controller.experiment.base.config import DemoConfig
from clearance.controller.experiment.base.late_cycles import misses_per_cycle, skipped_after, telemetry_gaps
from clearance.controller.experiment.base.recording import Recorder, column, dof, in_legs, percentiles_ms, window

#: The controller's state code of a protective stop in telemetry (proto.control.STATE_CODES).
STOP_CODE = 5


@dataclass
class LegRun:
    """One leg as it ran: controller ("avoid" | "conventional"), leg name, its ends (TCP, world frame, m) and
    times (monotonic s; t_reached None when it did not reach), outcome ("reached" | "stalled" | "timeout");
    warm_up_s: the seconds spent before the leg starting what it needs (the trap leg's plan worker), or None."""

    controller: str
    leg: str
    goal: tuple[float, float, float]
    start: tuple[float, float, float]
    t_start: float
    t_reached: float | None = None
    t_end: float = math.nan
    outcome: str = ""
    warm_up_s: float | None = None


@dataclass
class Ends:
    """A leg's two ends, TCP in the world frame (m): the "goal" leg goes start -> goal, the "start" leg back."""

    start: tuple[float, float, float]
    goal: tuple[float, float, float]


# ------------------------------------------------------------------ driving
def run_leg(cfg: DemoConfig, rec: Recorder, pub_goal: Any, ends: Any, mode: str, leg: str, target: str, *,
            stall_ends: bool = True, timeout_s: float | None = None, law: str | None = None,
            fallback: str = "") -> LegRun:
    """One leg: the goal sent, then wait for REACHED (and hold), a STALLED state (when stall_ends; a
    leg that may wait for the way to clear goes on) or the timeout. ends : anything with start and goal.
    law : the goal's mode (default: cfg.law for "avoid", else mode); fallback : the goal's (proto Goal.fallback)."""
    from clearance.proto import control

    goal, start = (ends.goal, ends.start) if target == "goal" else (ends.start, ends.goal)
    timeout_s = cfg.leg_timeout_s if timeout_s is None else timeout_s
    name = f"{mode}-{leg}"
    run = LegRun(mode, leg, goal, start, time.monotonic())
    law = law or (cfg.law if mode == "avoid" else mode)
    pub_goal.put(control.Goal(goal, law, name, fallback).encode())
    progress = _Progress(cfg, name, run.t_start)
    hold_until = None
    while True:
        now = time.monotonic()
        st = rec.status
        if st is not None and st.leg == name:
            if st.state == control.REACHED and run.t_reached is None:
                run.t_reached = now
                hold_until = now + cfg.hold_s
            elif st.state == control.STALLED and not run.outcome and stall_ends:
                run.outcome = "stalled"
                hold_until = now + cfg.hold_s
        if hold_until is not None and now >= hold_until:
            break
        if now - run.t_start > timeout_s and hold_until is None:
            run.outcome = "timeout"
            break
        progress.line(now, rec)
        time.sleep(0.02)
    run.t_end = time.monotonic()
    run.outcome = run.outcome or ("reached" if run.t_reached is not None else "timeout")
    progress.done(run)
    return run


class _Progress:
    """The leg's progress line: rewritten in place on a terminal, a line every 5 s otherwise."""

    def __init__(self, cfg: DemoConfig, name: str, t0: float) -> None:
        self.on, self.name, self.t0 = cfg.progress, name, t0
        self.tty = sys.stdout.isatty()
        self.cr = "\r" if self.tty else ""
        self.last = 0.0

    def line(self, now: float, rec: Recorder) -> None:
        if not self.on or now - self.last <= (0.5 if self.tty else 5.0):
            return
        self.last = now
        st = rec.status
        clear = rec.truth[-1][2:] if rec.truth else ()
        dmin = min(clear) if clear else math.nan
        err = st.error_m if st is not None and st.leg == self.name else math.nan
        misses = st.deadline_misses if st is not None else 0
        stops = st.protective_stops if st is not None else 0
        state = st.state if st is not None else "-"
        sys.stdout.write(f"{self.cr}  {self.name:22s} t {now - self.t0:5.1f} s  {state:15s} "
                         f"goal error {err:6.3f} m  true min clearance {dmin:6.3f} m  deadline misses {misses}  "
                         f"stops {stops}   {'' if self.tty else chr(10)}")
        sys.stdout.flush()

    def done(self, run: LegRun) -> None:
        if self.on:
            dur = (run.t_reached - run.t_start) if run.t_reached else math.nan
            sys.stdout.write(f"{self.cr}  {self.name:22s} {run.outcome} in {dur:.1f} s" + " " * (80 if self.tty else 0)
                             + "\n")
            sys.stdout.flush()


# ------------------------------------------------------------------ metrics
def tcp_path(model: Any, Q: np.ndarray) -> np.ndarray:
    """(n, 3) TCP positions, world frame, of joint rows Q (n, dof): a crane model, or anything with tcp_position(q)."""
    f = getattr(model, "tcp_position", None)
    if f is None:
        from clearance.server.model.kinematics import tcp_position

        return np.array([tcp_position(model, q) for q in Q]).reshape(-1, 3)
    return np.array([f(q) for q in Q]).reshape(-1, 3)


def contact_episodes(pair: str, stamps: np.ndarray, clearance_m: np.ndarray, t0: float) -> list[dict]:
    """The contacts of one pair: each run of samples with clearance <= 0, as {"pair", "t_first_s" (since t0),
    "duration_s", "max_penetration_m"}. stamps, clearance_m : (n,)."""
    inside = clearance_m <= 0.0
    out = []
    for s in np.flatnonzero(inside & ~np.r_[False, inside[:-1]]):
        e = s
        while e + 1 < len(inside) and inside[e + 1]:
            e += 1
        out.append({"pair": pair, "t_first_s": float(stamps[s] - t0), "duration_s": float(stamps[e] - stamps[s]),
                    "max_penetration_m": float(-clearance_m[s:e + 1].min())})
    return out


def contacts_summary(episodes: list[dict]) -> dict:
    """{"count", "episodes", "first_contact_s", "max_penetration_m"} of a leg's contact episodes."""
    return {"count": len(episodes), "episodes": episodes,
            "first_contact_s": min((c["t_first_s"] for c in episodes), default=None),
            "max_penetration_m": max((c["max_penetration_m"] for c in episodes), default=0.0)}


def leg_metrics(data: dict, run: Any, model: Any, margins: dict, *, world: Sequence[str] = ("environment",),
                goal_tol_m: float) -> dict:
    """Metrics of one leg (window [t_start, t_end]; the path up to t_reached).

    model : the robot (tcp_path, v_max, joint names). margins : "a:b" -> safety distance (m).
    world : the world clouds' names (pairs naming one are environment pairs). goal_tol_m : "reached" within it.
    """
    out = {"controller": run.controller, "leg": run.leg, "outcome": run.outcome,
           "t_start_s": run.t_start, "t_reached_s": run.t_reached, "t_end_s": run.t_end}
    out.update(_motion(data, run, model, goal_tol_m))
    out.update(_clearance(data, run, margins, world))
    out.update(_joints(data, run, model))
    out.update(_timing(data, run))
    out["q_end"] = out.pop("_q_end")
    return out


def _motion(data: dict, run: Any, model: Any, goal_tol_m: float) -> dict:
    """Reached, goal error, duration, TCP path length against the chord."""
    S, n = data["state"], dof(data)
    ws = window(S[:, 0], run.t_start, run.t_end)
    Q = S[ws, 3:3 + n]
    wp = window(S[:, 0], run.t_start, run.t_reached if run.t_reached is not None else run.t_end)
    P = tcp_path(model, S[wp, 3:3 + n]) if wp.any() else np.zeros((0, 3))
    path_len = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if len(P) > 1 else 0.0
    chord = float(np.linalg.norm(np.subtract(run.goal, run.start)))
    p_end = tcp_path(model, Q[-1:])[0] if len(Q) else np.full(3, np.nan)
    goal_err = float(np.linalg.norm(p_end - np.asarray(run.goal)))
    return {"reached": bool(run.t_reached is not None and goal_err <= goal_tol_m), "goal_error_m": goal_err,
            "duration_s": (run.t_reached - run.t_start) if run.t_reached is not None else None,
            "window_s": run.t_end - run.t_start, "tcp_path_m": path_len, "chord_m": chord,
            "path_ratio": path_len / chord if chord > 0 else None, "_q_end": Q[-1].tolist() if len(Q) else None}


def _clearance(data: dict, run: Any, margins: dict, world: Sequence[str]) -> dict:
    """The simulator's true clearance per pair over the leg: minima, over the margins, contacts."""
    T = data["truth"]
    wt = window(T[:, 0], run.t_start, run.t_end)
    pairs = [str(p) for p in data["truth_pairs"]]
    C, stamps = T[wt, 2:], T[wt, 0]
    min_clear = {p: (float(C[:, i].min()) if len(C) else None) for i, p in enumerate(pairs)}
    episodes = [e for i, p in enumerate(pairs) for e in contact_episodes(p, stamps, C[:, i], run.t_start)] \
        if len(C) else []
    env_pairs = [p for p in pairs if any(n in world for n in p.split(":"))]
    return {
        "min_clearance_m": min_clear,
        "min_clearance_environment_m": min((min_clear[p] for p in env_pairs if min_clear[p] is not None), default=None),
        "min_clearance_over_margin": {p: (min_clear[p] / margins[p] if min_clear[p] is not None and margins.get(p)
                                          else None) for p in pairs},
        "contacts": contacts_summary(episodes),
    }


def _joints(data: dict, run: Any, model: Any) -> dict:
    """Joint velocity peaks and RMS, acceleration peaks, sign reversals of the command (chatter)."""
    S, n = data["state"], dof(data)
    ws = window(S[:, 0], run.t_start, run.t_end)
    V, ts = S[ws, 3 + n:3 + 2 * n], S[ws, 1]
    tel = data["tel"]
    qcmd = tel[window(tel[:, 0], run.t_start, run.t_end), len(data["tel_fields"]) + 1 + n:]
    v_max = model.v_max
    chatter = [int(np.sum(np.abs(np.diff(np.sign(np.where(np.abs(qcmd[:, j]) > 0.01 * v_max[j], qcmd[:, j], 0.0))))
                      > 1)) for j in range(n)] if len(qcmd) else [0] * n
    acc = np.abs(np.diff(V, axis=0) / np.maximum(np.diff(ts), 1e-6)[:, None]) if len(V) > 1 else np.zeros((0, n))
    names = list(getattr(model, "joint_names", None) or [j.name for j in model.joints])
    return {
        "joint_velocity_peak": {m: float(np.abs(V[:, j]).max()) if len(V) else None for j, m in enumerate(names)},
        "joint_velocity_rms": {m: float(np.sqrt(np.mean(V[:, j] ** 2))) if len(V) else None
                               for j, m in enumerate(names)},
        "joint_acceleration_peak": {m: float(acc[:, j].max()) if len(acc) else None for j, m in enumerate(names)},
        "command_sign_reversals": dict(zip(names, chatter)),
    }


def _timing(data: dict, run: Any) -> dict:
    """The leg's cycles: deadline misses (late_cycles' one count), stops, late answers, round trips."""
    tel = data["tel"]
    w = window(tel[:, 0], run.t_start, run.t_end)
    late, fresh, code = column(data, "lateness_s")[w], column(data, "fresh")[w], column(data, "state_code")[w]
    stops = int(np.sum((code == STOP_CODE) & ~np.r_[False, code[:-1] == STOP_CODE])) if len(code) else 0
    reserve = column(data, "late_reserve_m")[w]
    return {
        "cycles": int(w.sum()),
        "deadline_misses": int(misses_per_cycle(data)[w].sum()),
        "late_cycles": int(np.sum(late > 0.0)),
        "skipped_ticks": int(skipped_after(data)[w].sum()),
        "telemetry_gaps": int(telemetry_gaps(data)[w].sum()),
        "lateness_max_ms": float(late.max() * 1e3) if len(late) else None,
        "fresh_answer_fraction": float(fresh.mean()) if len(fresh) else None,
        "protective_stops": stops,
        "protective_stop_reasons": stop_reasons(data, run.t_start, run.t_end),
        "late_answers_used": int(np.sum((reserve > 0.0) & (code != STOP_CODE))),
        "late_reserve_max_m": float(reserve[reserve > 0.0].max()) if np.any(reserve > 0.0) else 0.0,
        "answer_age_ms": percentiles_ms(column(data, "answer_age_s")[w][fresh == 1]),
        "server_rtt_ms": percentiles_ms(column(data, "rtt_s")[w][fresh == 1]),
        "compute_ms": percentiles_ms(column(data, "compute_s")[w]),
        "cycle_work_ms": percentiles_ms(column(data, "work_s")[w]),
    }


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
    code = column(data, "state_code")
    start = (code == STOP_CODE) & ~np.r_[False, code[:-1] == STOP_CODE]
    return int(np.sum(start & ~in_legs(data, runs)))


def run_totals(data: dict, runs: Sequence[Any], legs: Sequence[dict], probes: dict) -> dict:
    """metrics.json's "totals": the cycles, the deadline misses (the legs' sum, by cause, outside the legs, and
    the check against the controller's own count), round trips, stops and late answers. probes: read_probes'."""
    from clearance.controller.experiment.base.late_cycles import classify, controller_check

    tel = data["tel"]
    legs_mask = in_legs(data, runs)
    fresh = column(data, "fresh") == 1
    stalls = {k: v.get("stalls_over_2ms") if v is not None else None for k, v in probes.items()}
    by_cause = classify(data, runs, stalls.get("probe"), stalls.get("probe_server"))
    return {
        "cycles": int(len(tel)), "cycles_in_legs": int(legs_mask.sum()),
        "deadline_misses": sum(m["deadline_misses"] for m in legs),
        "deadline_misses_outside_legs": int(misses_per_cycle(data)[~legs_mask].sum()),
        "deadline_miss_cycles": by_cause["late_cycles"],
        "deadline_miss_cycles_during_probe_stalls":
            by_cause["cycles_by_class"]["machine"] if stalls.get("probe") is not None else None,
        "late_cycles_by_cause": by_cause,
        "deadline_misses_controller_check": controller_check(data),
        "server_rtt_ms": percentiles_ms(column(data, "rtt_s")[fresh & legs_mask]),
        "cycle_work_ms": percentiles_ms(column(data, "work_s")[legs_mask]),
        "compute_ms": percentiles_ms(column(data, "compute_s")[fresh & legs_mask]),
        "protective_stops": sum(m["protective_stops"] for m in legs),
        "protective_stops_outside_legs": stops_outside_legs(data, runs),
        "late_answers_used": sum(m["late_answers_used"] for m in legs),
        "events": len(data["events"]),
    }
