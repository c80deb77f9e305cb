"""The demo's report (controller/experiment/base, report.py): one count of deadline misses in the legs' table,
the totals, the causes and the timing picture; the stops and their reasons; report.md; the command's verdict."""
from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np
import pytest
from demo_reports import loop, work_times

from clearance.controller.experiment import demo, report
from clearance.controller.experiment.base import late_cycles as lc
from clearance.controller.experiment.base.config import DemoConfig
from clearance.controller.experiment.base.legs import LegRun, stop_reasons, stops_outside_legs
from clearance.controller.experiment.base.plots import miss_marks
from clearance.controller.experiment.base.summary import summary_table, write_report_page
from clearance.proto.control import TELEMETRY_FIELDS

F = list(TELEMETRY_FIELDS)


def _crane_recording(seed: int) -> tuple[dict, list[LegRun], object]:
    """A recording of the paper's crane standing still at its start for 30 s (real model, real scenario),
    with the cycles' timing of the loop's pacing (demo_reports.loop), and three legs in it."""
    sc = report_scenario()
    rng = np.random.default_rng(seed)
    tel, statuses, _ = loop(work_times(rng, 3000), rtt_s=rng.choice([0.001, 0.0065], 3000, p=[0.9, 0.1]))
    n = len(sc.q_start)
    stamps = tel[:, 0]
    state = np.column_stack([stamps, stamps, np.zeros(len(stamps)), np.tile(sc.q_start, (len(stamps), 1)),
                             np.zeros((len(stamps), n))])
    pairs = np.array(list(sc.margins), dtype=str)
    truth = np.column_stack([stamps, stamps, np.full((len(stamps), len(pairs)), 0.5)])
    tel = np.column_stack([tel, np.tile(sc.q_start, (len(tel), 1)), np.zeros((len(tel), n))])
    data = {"state": state, "truth": truth, "truth_pairs": pairs, "tel": tel,
            "tel_fields": np.array(TELEMETRY_FIELDS, dtype=str), "status_counts": statuses, "events": [],
            "status_log": []}
    t0 = stamps[0]
    runs = [LegRun("avoid", "forward", sc.goal, sc.start, t0 + 1.0, None, t0 + 9.0, "timeout"),
            LegRun("avoid", "return", sc.start, sc.goal, t0 + 10.0, None, t0 + 19.0, "timeout"),
            LegRun("conventional", "forward", sc.goal, sc.start, t0 + 20.0, None, t0 + 29.0, "timeout")]
    return data, runs, sc


def _probe(stalls: list) -> dict:
    """A scheduler probe's report (controller.experiment.base.processes.PROBE_CODE's keys) with these stalls."""
    late = [x for _, x in stalls]
    return {"ticks": 3000, "late_over_1ms": len(late), "late_over_5ms": len(late), "late_over_10ms": len(late),
            "p99_ms": 0.1, "max_ms": 1e3 * max(late, default=0.0), "stalls_over_2ms": stalls}


def report_scenario():
    from clearance.controller.experiment.crane_demo import scenario_of

    return scenario_of(DemoConfig())


@pytest.mark.parametrize("seed", range(3))
def test_one_count_of_deadline_misses_in_the_table_the_totals_the_causes_and_the_picture(seed):
    data, runs, sc = _crane_recording(seed)
    tick = lc.column(data, "tick_s")
    probes = {"probe": _probe([(t, 0.02) for t in tick[::97]]), "probe_server": _probe([])}
    m = report.compute_metrics(data, runs, sc, DemoConfig(), False, 30.0, probes=probes)
    tot, by = m["totals"], m["totals"]["late_cycles_by_cause"]
    per_leg = [x["deadline_misses"] for x in m["legs"]]
    assert sum(per_leg) > 0
    assert tot["deadline_misses"] == sum(per_leg) == by["deadline_misses"] == sum(by["classes"].values())
    assert by["deadline_misses"] == by["late_cycles"] + by["skipped_ticks"]  # a late cycle and the ticks it ran into
    assert tot["deadline_miss_cycles"] == by["late_cycles"] == sum(x["late_cycles"] for x in m["legs"])
    assert tot["deadline_miss_cycles_during_probe_stalls"] == by["cycles_by_class"]["machine"]
    # the picture marks the same misses: the legs' by cause, and the others outside the legs
    marks = miss_marks(data, runs, by)
    assert sum(k for kind, _, _, k in marks if kind != "outside") == tot["deadline_misses"]
    assert sum(k for kind, _, _, k in marks if kind == "outside") == tot["deadline_misses_outside_legs"]
    assert tot["deadline_misses"] + tot["deadline_misses_outside_legs"] == lc.misses_per_cycle(data).sum()
    # the controller's own count, over the cycles its status messages span, is the recording's
    assert tot["deadline_misses_controller_check"]["agree"] is True
    crit = {c["criterion"]: c for c in m["acceptance"]["criteria"]}
    assert crit["deadline misses outside machine stalls (the scheduler probes), all legs"]["value"] == \
        by["classes"]["late answer"] + by["classes"]["own work"]
    text = summary_table(m)
    assert f"deadline misses in the legs: {tot['deadline_misses']} ({by['late_cycles']} late cycles + " \
           f"{by['skipped_ticks']} ticks skipped)" in text


def test_report_page_has_the_legs_the_acceptance_and_the_pictures_that_exist(tmp_path):
    data, runs, sc = _crane_recording(0)
    m = report.compute_metrics(data, runs, sc, DemoConfig(command="clearance demo --quick"), True, 30.0,
                               probes={"probe": None, "probe_server": None}, load_at_start=(1.5, 1.0, 0.5))
    (tmp_path / "timing.png").write_bytes(b"png")
    (tmp_path / "metrics.json").write_text("{}")
    page = write_report_page(tmp_path, m, "the crane", report.PICTURES, links=report.LINKS).read_text()
    assert page.startswith("# the crane: acceptance FAIL")  # the legs timed out, no probe reported
    assert "Command: `clearance demo --quick`." in page
    assert "load average (1 / 5 / 15 min) start 1.50 / 1.00 / 0.50" in page
    rows = [x for x in page.splitlines() if x.startswith("| avoid") or x.startswith("| conventional")]
    assert len(rows) == len(runs)
    for c in m["acceptance"]["criteria"]:
        assert f"{'PASS' if c['pass'] else 'FAIL'}** {c['criterion']}" in page
    assert "![" in page and "](timing.png)" in page and "paths.png" not in page  # only the pictures there, relative
    assert "[metrics.json](metrics.json)" in page and "ablation.md" not in page
    assert "scheduler probe at the controller's priority: no report" in page


def test_protective_stops_are_reported_with_their_reasons_and_outside_the_legs():
    ticks = 100.0 + 0.01 * np.arange(100)
    tel = np.zeros((100, len(F) + 1))
    tel[:, F.index("stamp_s")] = tel[:, F.index("tick_s")] = ticks
    tel[:, F.index("lateness_s")] = -0.008
    tel[:, len(F)] = np.arange(1, 101)
    code = np.ones(100)
    code[[10, 11, 40, 90]] = 5  # two stops in the leg (10-11 is one), one after it
    tel[:, F.index("state_code")] = code
    data = {"tel": tel, "tel_fields": np.array(TELEMETRY_FIELDS, dtype=str),
            "status_log": [(ticks[10], "protective_stop", "cli", "no fresh distance answer (RequestTimeout: ...)"),
                           (ticks[12], "moving", "cli", ""),
                           (ticks[40], "protective_stop", "cli", "joint state too old (41.0 ms > 30.0 ms)"),
                           (ticks[41], "moving", "cli", ""),
                           (ticks[90], "protective_stop", "cli", "after the leg")]}
    runs = [SimpleNamespace(t_start=100.0, t_end=100.5)]
    assert stop_reasons(data, 100.0, 100.5) == ["no fresh distance answer (RequestTimeout: ...)",
                                                "joint state too old (41.0 ms > 30.0 ms)"]
    assert stops_outside_legs(data, runs) == 1


def _args(*flags: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    return p.parse_args(list(flags))


def test_strict_is_the_default_and_no_strict_keeps_going():
    assert _args().strict is True and _args("--strict").strict is True  # --strict: accepted, changes nothing
    assert _args("--no-strict").strict is False
    failed = {"acceptance": {"pass": False, "criteria": [{"criterion": "a", "pass": True},
                                                         {"criterion": "deadline misses", "pass": False}]}}
    passed = {"acceptance": {"pass": True, "criteria": [{"criterion": "a", "pass": True}]}}
    assert demo.exit_code(failed, True) == 3 and demo.exit_code(failed, False) == 0
    assert demo.exit_code(passed, True) == 0 and demo.exit_code(passed, False) == 0
    msg = demo.failed_message(failed, True)
    assert "1 of 2 criteria: deadline misses" in msg and "--no-strict" in msg


def test_the_command_line_is_recorded_as_clearance_demo():
    assert demo.command_line(["--quick", "--out", "/tmp/a b"]) == "clearance demo --quick --out '/tmp/a b'"
    cfg = demo.config_of(_args("--quick", "--no-strict"), "clearance demo --quick --no-strict")
    assert cfg.quick and cfg.hold_s == 0.5 and cfg.comparison == "quick" and cfg.command.endswith("--no-strict")
