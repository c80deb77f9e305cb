"""The demo reports' test helpers: recordings from the controller's pacing rule, and checks of a report folder.

``loop`` runs controller/loop.py's pacing on a virtual clock: a cycle runs at its absolute tick; one whose
command goes out after tick + period is a deadline miss, and one that overran whole periods skips those ticks
(a miss each) and does not catch up; with the telemetry rows and status messages the loop publishes.
``check_one_count`` and ``check_report_page`` check a demo's metrics.json and report.md.
"""
from __future__ import annotations

import numpy as np

from clearance.proto.control import TELEMETRY_FIELDS

PERIOD = 0.01
F = list(TELEMETRY_FIELDS)


def loop(work_s: np.ndarray, rtt_s: np.ndarray | None = None, t0: float = 100.0, status_every: int = 10,
         wake_s: np.ndarray | None = None, post_s: np.ndarray | None = None):
    """The loop's pacing on a virtual clock: (telemetry rows with their cycle numbers, status rows
    (stamp, cycle, the controller's count), the controller's count by the last cycle's command: the ticks
    that cycle then skips are after the last telemetry, which cannot show them). wake_s : each cycle's
    wake-up delay after its tick (the scheduler's; default none); post_s : each cycle's time after its
    command and lateness are taken (publishing telemetry and status; default none)."""
    tick, now, misses = t0 + PERIOD, t0, 0
    rows, statuses = [], []
    for k, w in enumerate(work_s, start=1):
        now = max(now, tick) + (0.0 if wake_s is None else wake_s[k - 1])  # sleep until the tick
        start = now
        now = start + w
        lateness = now - (tick + PERIOD)
        if lateness > 0.0:
            misses += 1
        by_last_command = misses
        row = np.zeros(len(F) + 1)
        row[F.index("stamp_s")], row[F.index("tick_s")], row[F.index("lateness_s")] = start, tick, lateness
        row[F.index("rtt_s")] = 0.001 if rtt_s is None else rtt_s[k - 1]
        row[F.index("work_s")], row[F.index("fresh")], row[len(F)] = w, 1.0, k
        rows.append(row)
        if k % status_every == 0:
            statuses.append((start, float(k), float(misses)))
        now += 0.0 if post_s is None else post_s[k - 1]
        tick += PERIOD
        if tick < now:  # overran a whole period: count the skipped ticks as misses, do not catch up
            skipped = int((now - tick) // PERIOD) + 1
            misses += skipped
            tick += skipped * PERIOD
    return np.array(rows), np.array(statuses, dtype=float).reshape(-1, 3), by_last_command


def recording(tel: np.ndarray, statuses: np.ndarray | None = None) -> dict:
    return {"tel": tel, "tel_fields": np.array(TELEMETRY_FIELDS, dtype=str),
            "status_counts": np.zeros((0, 3)) if statuses is None else statuses, "events": []}


def work_times(rng: np.random.Generator, n: int) -> np.ndarray:
    """Mostly 1-3 ms; a few cycles 9-12 ms (late by a little), some 15-45 ms (overrunning whole periods)."""
    w = rng.uniform(0.001, 0.003, n)
    late = rng.random(n) < 0.03
    w[late] = rng.uniform(0.009, 0.012, late.sum())
    stall = rng.random(n) < 0.01
    w[stall] = rng.uniform(0.015, 0.045, stall.sum())
    return w


def check_one_count(m: dict) -> None:
    """The legs' deadline misses: one count in the table, the totals and the causes (both probes reported), and
    the controller's own counter over the same cycles."""
    tot, by = m["totals"], m["totals"]["late_cycles_by_cause"]
    assert by["probes_reported"] == {"control": True, "server": True}
    assert tot["deadline_misses"] == sum(x["deadline_misses"] for x in m["legs"]) == by["deadline_misses"] \
        == sum(by["classes"].values()) == by["late_cycles"] + by["skipped_ticks"]
    chk = tot["deadline_misses_controller_check"]
    assert chk["processes"] and chk["agree"] is not False, chk
    timing = next(c for c in m["acceptance"]["criteria"] if c["criterion"].startswith("deadline misses outside"))
    assert timing["value"] == by["classes"]["late answer"] + by["classes"]["own work"]


def check_report_page(out, m: dict, pictures: tuple[str, ...]) -> None:
    """report.md: the verdict, a row per leg, every criterion, the pictures by relative links to files there."""
    page = (out / "report.md").read_text()
    assert page.splitlines()[0].endswith(f"acceptance {'PASS' if m['acceptance']['pass'] else 'FAIL'}")
    assert sum(x.startswith(("| avoid |", "| conventional |", "| trap |")) for x in page.splitlines()) == len(m["legs"])
    for c in m["acceptance"]["criteria"]:
        assert c["criterion"] in page
    for name in pictures:
        assert f"]({name})" in page and (out / name).exists(), name


def software_misses(m: dict) -> int:
    """The legs' deadline misses the scheduler probes do not show the machine's (late answer, own work); all of
    them with CLEARANCE_STRICT_DEADLINES set."""
    import os

    by = m["totals"]["late_cycles_by_cause"]
    if os.environ.get("CLEARANCE_STRICT_DEADLINES"):
        return by["deadline_misses"]
    return by["classes"]["late answer"] + by["classes"]["own work"]


def check_trap(out, m: dict, goal_tol_m: float) -> None:
    """The trap leg's figures (controller.experiment.base.trap): it reached the goal, kept >= 1.0 x the safety
    distance on every pair of the trap's obstacles (true clearance from the recorded joints), planning and
    following seen, a plan followed with its time to plan and via points; its criteria passed; trap.png and
    the report's line on it."""
    legs = {(x["controller"], x["leg"]): x for x in m["legs"]}
    (leg,) = [x for (c, _), x in legs.items() if c == "trap"]
    t = m["trap"]
    assert leg["reached"] and leg["goal_error_m"] <= goal_tol_m, (leg["goal_error_m"], t)
    assert leg["trap_pairs"] and all(leg["min_clearance_m"][p] is not None for p in leg["trap_pairs"]), leg
    assert t["min_clearance_over_margin"] >= 1.0, t
    assert t["min_clearance_over_margin"] == min(leg["min_clearance_over_margin"][p] for p in leg["trap_pairs"])
    assert leg["contacts"]["count"] == 0, leg["contacts"]
    assert {"planning", "following"} <= set(t["states_seen"]), t["states_seen"]
    assert t["plans"] and 0.0 < t["time_to_plan_s"] < 30.0, t["plans"]
    assert t["via_points_count"] >= 2 and len(t["plans"][-1]["via_points"]) == t["plans"][-1]["via_points_count"]
    assert t["law"] == "cbf" and t["fallback"] == "first"
    assert t["plans"][-1]["planner"] == "bitstar"  # the demos' --plan-planner reaches the server
    for c in m["acceptance"]["criteria"]:
        if c["criterion"].startswith("trap:"):
            assert c["pass"], c
    assert (out / "trap.png").stat().st_size > 10_000
    assert "trap leg (cbf, fallback first): reached" in (out / "report.md").read_text()
