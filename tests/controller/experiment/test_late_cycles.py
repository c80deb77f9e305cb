"""The demo's one count of deadline misses and the late cycles by cause (controller/experiment/base/late_cycles.py).

The oracle for the count is the controller's own pacing (controller/loop.py): cycles at absolute ticks, a cycle
whose command goes out after tick + period is one miss, one that overran whole periods skips those ticks (a miss
each) and does not catch up. ``demo_reports.loop`` runs that rule on a virtual clock over random work times (seeded),
with the telemetry and the status messages the loop publishes; the recording's count must equal the
controller's, and a telemetry message lost on the way must not be taken for a skipped tick.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from demo_reports import F, loop, recording, work_times

from clearance.controller.experiment.base import late_cycles as lc
from clearance.controller.experiment.base.acceptance import TIMING_CRITERION, Acceptance


@pytest.mark.parametrize("seed", range(8))
def test_the_recording_counts_what_the_controller_counts(seed):
    rng = np.random.default_rng(seed)
    post = np.where(rng.random(3000) < 0.05, 0.003, 0.0002)  # publishing: sometimes past the deadline
    tel, statuses, controller = loop(work_times(rng, 3000), post_s=post)
    data = recording(tel, statuses)
    misses = lc.misses_per_cycle(data)
    assert misses.sum() == controller
    late = lc.column(data, "lateness_s") > 0
    assert lc.skipped_after(data).sum() > 0 and late.sum() > 0  # both kinds ran
    assert np.any(~late & (lc.skipped_after(data) > 0))  # and a cycle on time whose publishing ran into the next tick
    by = lc.classify(data, [SimpleNamespace(t_start=0.0, t_end=1e9)], [], [])
    assert by["deadline_misses"] == controller == by["late_cycles"] + by["skipped_ticks"]
    assert by["late_cycles"] == late.sum() < len(by["cycles"])
    chk = lc.controller_check(data)
    assert chk["agree"] is True and len(chk["processes"]) == 1
    assert chk["processes"][0]["controller"] == chk["processes"][0]["recording"] > 0


@pytest.mark.parametrize("seed", range(4))
def test_lost_telemetry_is_not_taken_for_skipped_ticks(seed):
    rng = np.random.default_rng(100 + seed)
    tel, statuses, controller = loop(work_times(rng, 3000))
    data = recording(tel, statuses)
    keep = rng.random(len(tel)) > 0.02
    lost = recording(tel[keep], statuses)
    # every tick skipped after a kept cycle is still counted, none for the lost messages themselves
    skipped = lc.skipped_after(data)
    kept_skips = lc.skipped_after(lost)
    # a skip recorded after a kept row is the skip of the last cycle before the next kept row: of a kept cycle
    # itself when its successor was kept, else possibly of a lost one; never more than all the skips
    assert kept_skips.sum() <= skipped.sum()
    both = keep[:-1] & keep[1:]
    idx_kept = np.flatnonzero(keep)
    pos = {i: j for j, i in enumerate(idx_kept)}
    for i in np.flatnonzero(both):
        assert kept_skips[pos[i]] == skipped[i]
    first, last = np.flatnonzero(keep)[[0, -1]]
    assert lc.telemetry_gaps(lost).sum() == (~keep[first:last]).sum()
    chk = lc.controller_check(lost)
    assert all(p["telemetry_gaps"] > 0 for p in chk["processes"])  # 2 % lost: the spans are not complete
    assert chk["agree"] is None  # not comparable, and not called a disagreement


def test_a_new_controller_process_skips_nothing_and_is_checked_alone():
    rng = np.random.default_rng(7)
    a, sa, ca = loop(work_times(rng, 1500), t0=100.0)
    b, sb, cb = loop(work_times(rng, 1500), t0=150.0)  # a second controller: its cycle numbers restart at 1
    data = recording(np.vstack([a, b]), np.vstack([sa, sb]))
    assert lc.skipped_after(data)[len(a) - 1] == lc.skipped_after(recording(a))[-1]  # nothing across the restart
    assert lc.misses_per_cycle(data).sum() == ca + cb
    chk = lc.controller_check(data)
    assert chk["agree"] is True and [p["process"] for p in chk["processes"]] == [0, 1]


def _one_late(kind_rtt: float, t0: float = 100.0):
    """300 cycles, cycle 100 late by 4 ms with the given round trip, cycle 200 by 25 ms (2.5 periods).

    The controller counts cycle 100 twice (its own deadline, and the next tick: it ran into it, so that tick
    is skipped) and cycle 200 four times (its own, and the three ticks it ran into)."""
    w = np.full(300, 0.002)
    w[99], w[199] = 0.014, 0.035
    rtt = np.full(300, 0.001)
    rtt[99] = rtt[199] = kind_rtt
    tel, statuses, controller = loop(w, rtt, t0=t0)
    return recording(tel, statuses), controller


def test_causes_follow_the_probes_and_the_answer():
    data, controller = _one_late(0.0065)  # both late cycles waited 6.5 ms for their answer
    runs = [SimpleNamespace(t_start=100.0, t_end=104.0)]
    tick = lc.column(data, "tick_s")
    stall = [(tick[99] + 0.004, 0.006)]  # held off during cycle 100 only
    none = lc.classify(data, runs, [], [])
    assert none["deadline_misses"] == controller == (1 + 1) + (1 + 3)
    assert none["late_cycles"] == 2 and none["skipped_ticks"] == 1 + 3
    assert none["classes"] == {"machine": 0, "late wake-up": 0, "server starved": 0, "late answer": 6, "own work": 0}
    assert none["cycles_by_class"] == {"machine": 0, "late wake-up": 0, "server starved": 0, "late answer": 2,
                                            "own work": 0}
    machine = lc.classify(data, runs, stall, [])
    assert machine["classes"]["machine"] == 2 and machine["classes"]["late answer"] == 4
    starved = lc.classify(data, runs, [], [(tick[199] + 0.020, 0.010)])  # the server's probe, in the overrun
    assert starved["classes"] == {"machine": 0, "late wake-up": 0, "server starved": 4, "late answer": 2, "own work": 0}
    assert lc.unexplained(starved) == 2 and lc.unexplained(machine) == 4
    # a stall that ends before the cycle's tick, or starts after its command, is not its cause
    apart = lc.classify(data, runs, [(tick[99] - 0.010, 0.009), (tick[99] + 0.0145, 0.002)], [])
    assert apart["classes"]["machine"] == 0


def test_a_fast_answer_makes_it_the_controllers_own_work_and_outside_the_legs_is_not_counted():
    data, _ = _one_late(0.001)
    by = lc.classify(data, [SimpleNamespace(t_start=100.0, t_end=101.5)], [], [])  # cycle 100 only
    assert by["classes"] == {"machine": 0, "late wake-up": 0, "server starved": 0, "late answer": 0, "own work": 2}
    assert [c["cycle"] for c in by["cycles"]] == [100] and by["cycles"][0]["lateness_ms"] == pytest.approx(4.0)
    assert by["cycles"][0]["misses"] == 2 and by["cycles"][0]["skipped_ticks"] == 1


def test_a_cycle_woken_late_whose_work_fits_the_period_is_a_late_wake_up():
    """Cycle 50 wakes 7 ms after its tick and works 4 ms (late by 1 ms, its work fitted); cycle 150 wakes 1 ms
    late and works 11 ms (late by 2 ms: its work did not fit, with a fast answer: its own work)."""
    w, wake = np.full(300, 0.002), np.zeros(300)
    w[49], wake[49] = 0.004, 0.007
    w[149], wake[149] = 0.011, 0.001
    tel, statuses, controller = loop(w, wake_s=wake)
    by = lc.classify(recording(tel, statuses), [SimpleNamespace(t_start=100.0, t_end=104.0)], [], [])
    assert by["deadline_misses"] == controller == 4
    assert by["classes"] == {"machine": 0, "late wake-up": 2, "server starved": 0, "late answer": 0, "own work": 2}
    c50, c150 = by["cycles"]
    assert c50["wake_up_delay_ms"] == pytest.approx(7.0) and c50["lateness_ms"] == pytest.approx(1.0)
    assert c150["wake_up_delay_ms"] == pytest.approx(1.0) and c150["class"] == "own work"
    assert lc.unexplained(by) == 2  # a late wake-up is the machine's


def test_without_both_probes_no_miss_is_the_machines_and_the_criterion_fails():
    data, _ = _one_late(0.0065)
    runs = [SimpleNamespace(t_start=100.0, t_end=104.0)]
    tick = lc.column(data, "tick_s")
    by = lc.classify(data, runs, [(tick[99], 0.02), (tick[199], 0.05)], None)  # the server's probe did not report
    assert by["probes_reported"] == {"control": True, "server": False}
    assert lc.unexplained(by) is None
    acc = Acceptance()
    acc.timing(by)
    assert acc.criteria == [{"criterion": TIMING_CRITERION, "value": None, "limit": 0, "pass": False}]
    acc2 = Acceptance()
    acc2.timing(lc.classify(data, runs, [(tick[99], 0.02), (tick[199], 0.05)], []))  # every miss in a stall
    assert acc2.verdict()["pass"] and acc2.criteria[0]["value"] == 0


def test_an_empty_recording_has_no_misses():
    data = recording(np.zeros((0, len(F) + 1)))
    by = lc.classify(data, [], None, None)
    assert by["deadline_misses"] == 0 and by["cycles"] == [] and lc.unexplained(by) is None
    assert lc.controller_check(data) == {"processes": [], "agree": None}
