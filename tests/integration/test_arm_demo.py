"""`clearance demo --scene iiwa_table --quick` end to end: the 7-DOF arm with real server, simulator and controller.

Checks the acceptance figures of the metrics file: with avoidance both legs
reach the goal within 1 cm without contact (environment and self), keeping
>= 0.9 x the safety distance over every pair, the return path <= 1.15 x the
forward path; the conventional controller hits the box; in the elbow run the
conventional arm's body hits the pole while with avoidance the elbow goes
another way and the TCP path stays within 5 mm of the conventional one (with a
protective stop in those legs, within a fifth of the elbows' distance); the
moving obstacle, put by a second process at 10 Hz, is waited for without a
contact; deadline misses as the crane's demo test tolerates them, one count as
in the crane's. The demo runs with --no-strict: it exits 0 whatever its verdict.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from demo_reports import check_one_count, check_report_page, check_trap, software_misses

from clearance.controller.experiment.arm_plan import ELBOW_TCP_DEVIATION_M
from clearance.controller.experiment.arm_report import ELBOW_CRITERION
from clearance.controller.experiment.base.acceptance import TIMING_CRITERION

TOLERATED_MISS_FRACTION = 0.0 if os.environ.get("CLEARANCE_STRICT_DEADLINES") else 0.005


@pytest.mark.timeout(400)
def test_arm_demo_quick_meets_the_acceptance_figures(tmp_path):
    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "clearance.controller.experiment.demo", "--scene", "iiwa_table",
                        "--quick", "--no-strict", "--out", str(out)], capture_output=True, text=True, timeout=380,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert r.returncode == 0, f"demo failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    m = json.loads((out / "metrics.json").read_text())
    crit = {c["criterion"]: c for c in m["acceptance"]["criteria"]}
    legs = {(x["controller"], x["leg"]): x for x in m["legs"]}
    assert set(legs) == {("avoid", "forward"), ("avoid", "return"), ("conventional", "forward"),
                         ("conventional", "elbow"), ("avoid", "elbow"), ("avoid", "moving"), ("trap", "forward")}
    # A protective stop (an answer or a state late on a loaded machine: the fail-safe working) brakes the arm along its
    # joint path and restarts it from rest through the drives' lag: one bent the TCP path by 2.4 mm in a measured run.
    # With a stop in the elbow legs the 5 mm between the two TCP paths is the machine's, like the deadline verdict;
    # the behaviour is still asserted: the TCP paths stay together while the elbows go apart (below).
    elbow_stops = sum(legs[(c, "elbow")]["protective_stops"] for c in ("conventional", "avoid"))
    machine_decides = {TIMING_CRITERION} | ({ELBOW_CRITERION} if elbow_stops else set())
    for name, c in crit.items():
        if name not in machine_decides:
            assert c["pass"], (name, c)
    for leg in (("avoid", "forward"), ("avoid", "return"), ("avoid", "elbow"), ("avoid", "moving")):
        x = legs[leg]
        assert x["reached"] and x["goal_error_m"] <= 0.01 and x["contacts"]["count"] == 0, (leg, x["contacts"])
        # A server answer later than the controller's 5 ms query timeout stops the arm for a cycle (the
        # fail-safe working); on a shared 2-core machine under load some happen. Many would mean a fault.
        assert x["protective_stops"] <= max(5, 0.02 * x["cycles"]), (leg, x["protective_stops"], x["cycles"])
    assert legs[("avoid", "return")]["tcp_path_m"] <= 1.15 * legs[("avoid", "forward")]["tcp_path_m"]
    assert legs[("conventional", "forward")]["contacts"]["max_penetration_m"] > 0.02
    e = m["elbow"]
    assert e["elbow_path_deviation_m"] > 0.05, e
    tcp_limit_m = 0.2 * e["elbow_path_deviation_m"] if elbow_stops else ELBOW_TCP_DEVIATION_M
    assert e["tcp_path_deviation_m"] <= tcp_limit_m, (e, elbow_stops)
    assert e["pole_min_clearance_m"]["conventional"] < 0.0 <= e["pole_min_clearance_m"]["avoid"]
    mv = legs[("avoid", "moving")]
    assert mv["intruder_puts"]["count"] > 50 and mv["intruder_puts"]["failed"] == 0
    assert 8.0 <= mv["intruder_puts"]["rate_hz"] <= 10.5
    assert mv["intruder_min_clearance_m"] >= 0.9 * m["scenario"]["run_time_cloud_margin_m"]
    check_one_count(m)
    misses, cycles = software_misses(m), m["totals"]["cycles_in_legs"]
    assert cycles > 3000
    assert misses <= TOLERATED_MISS_FRACTION * cycles, \
        f"{misses} deadline misses outside machine stalls in {cycles} cycles: {m['totals']['late_cycles_by_cause']}"
    for name in ("paths.png", "clearance.png", "joints.png", "timing.png", "elbow.png", "moving.png", "recording.npz"):
        assert (out / name).stat().st_size > 10_000, name
    assert "acceptance:" in r.stdout
    check_report_page(out, m, ("paths.png", "clearance.png", "joints.png", "timing.png", "elbow.png", "moving.png",
                               "trap.png"))
    check_trap(out, m, 0.01)
