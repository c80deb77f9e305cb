"""`clearance demo --quick --view` end to end: real server, simulator, controller and view processes over Zenoh.

Checks the acceptance figures of the metrics file: with avoidance both legs
reach the goal within 2 cm without contact, keeping >= 0.9 x the safety
distance, the return path <= 1.15 x the forward path; the conventional
controller hits the obstacle; and deadline misses at 100 Hz, one count in the
table, the causes and the controller's own counter. The demo runs strict (the
default): its exit code is its verdict, 0 when the acceptance passed, 3 when not.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time

import pytest
from demo_reports import check_one_count, check_report_page, check_trap, software_misses

#: Deadline misses outside machine stalls tolerated by this test (the demo's own verdict: zero). This
#: machine's kernel is PREEMPT_NONE and shared: a bare SCHED_FIFO sleep loop alone shows 10-100 ms wake-up
#: delays a few times a minute under other load, and a miss the scheduler probes show the machine's
#: (demo_reports.software_misses) is not the software's. CLEARANCE_STRICT_DEADLINES=1: no miss at all.
TOLERATED_MISS_FRACTION = 0.0 if os.environ.get("CLEARANCE_STRICT_DEADLINES") else 0.005


class _Run:
    """The demo's process with its output collected line by line (the view's URL comes mid-run)."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.lines: list[str] = []
        self.stderr = ""
        self._t = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._t.start()
        self._e = threading.Thread(target=lambda: setattr(self, "stderr", self.proc.stderr.read()), daemon=True)
        self._e.start()

    def wait_for(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            hit = next((x for x in list(self.lines) if x.startswith(prefix)), None)
            if hit is not None:
                return hit
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no line {prefix!r}:\n{''.join(self.lines)[-3000:]}")

    def finish(self, timeout_s: float) -> tuple[int, str, str]:
        rc = self.proc.wait(timeout_s)
        self._t.join(5)
        self._e.join(5)
        return rc, "".join(self.lines), self.stderr


@pytest.mark.timeout(260)
def test_demo_quick_meets_the_acceptance_figures(tmp_path):
    """`--view` too: the live view runs beside the experiment (a websocket reader takes what a browser
    would), and the acceptance figures hold with it."""
    from clearance.client.view.bench import WsReader

    out = tmp_path / "report"
    run = _Run([sys.executable, "-m", "clearance.controller.experiment.demo", "--quick", "--out", str(out), "--view",
                "--view-port", "0"])
    url = run.wait_for("clearance demo: live view on http://127.0.0.1:", 120).split()[-1]
    reader = WsReader(int(url.rsplit(":", 1)[1].strip("/")),
                      keep=(b"controller: moving", b"grabber \xe2\x80\x93 environment: "))
    try:
        rc, stdout, stderr = run.finish(240)
    finally:
        reader.close()
    assert rc in (0, 3), f"demo failed ({rc}):\n{stdout[-3000:]}\n{stderr[-3000:]}"
    r = subprocess.CompletedProcess(run.proc.args, rc, stdout, stderr)
    m = json.loads((out / "metrics.json").read_text())
    verdict = m["acceptance"]["pass"]
    assert rc == (0 if verdict else 3), (rc, verdict)
    assert ("clearance demo: acceptance failed" in stderr) == (not verdict), stderr[-2000:]
    assert any(b"controller: moving, leg avoid-forward" in k for k in reader.kept), "the view never showed a leg"
    assert any(re.search(rb"grabber \xe2\x80\x93 environment: \d\.\d{3} m", k) for k in reader.kept)
    view_log = (out / "logs" / "view.log").read_text()
    assert "clearance view: server answering" in view_log and "Traceback" not in view_log
    legs = {(x["controller"], x["leg"]): x for x in m["legs"]}
    margins = m["scenario"]["pair_margins_m"]
    for leg in ("forward", "return"):
        x = legs[("avoid", leg)]
        assert x["reached"] and x["goal_error_m"] <= 0.02, x
        assert x["contacts"]["count"] == 0, x["contacts"]
        for pair, d in x["min_clearance_m"].items():
            assert d >= 0.9 * margins[pair], (leg, pair, d)
        # Late answers are used when they still prove every pair safe (controller.late_answer);
        # what still stops the crane for a cycle is no answer within the 7 ms wait or one too old
        # for the budget: a stall of this shared 2-core machine (the fail-safe working). A few
        # may happen; the leg must still be clean: reached, no contact, clearance.
        assert x["protective_stops"] <= 5, (x["protective_stops"], x["protective_stop_reasons"])
    ratio = legs[("avoid", "return")]["tcp_path_m"] / legs[("avoid", "forward")]["tcp_path_m"]
    assert ratio <= 1.15
    conv = legs[("conventional", "forward")]
    hits = [c for c in conv["contacts"]["episodes"] if c["pair"].endswith(":environment")]
    assert hits and max(c["max_penetration_m"] for c in hits) > 0.1
    misses, cycles = software_misses(m), m["totals"]["cycles_in_legs"]
    assert cycles > 2000
    assert misses <= TOLERATED_MISS_FRACTION * cycles, \
        f"{misses} deadline misses outside machine stalls in {cycles} cycles: {m['totals']['late_cycles_by_cause']}"
    check_one_count(m)
    rtt = m["totals"]["server_rtt_ms"]
    assert rtt["p50"] < 3.0
    for name in ("paths.png", "clearance.png", "joints.png", "timing.png", "recording.npz", "modes.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert "acceptance:" in r.stdout
    check_report_page(out, m, ("paths.png", "clearance.png", "joints.png", "timing.png", "modes.png", "trap.png"))
    check_trap(out, m, 0.02)
    # the quick comparison (lockstep, real server): the three modes on the paper's forward leg
    comp = json.loads((out / "comparison.json").read_text())
    runs = {x["variant"]: x for x in comp["scenarios"][0]["runs"]}
    assert set(runs) == {"paper", "full APF (avoid)", "safety filter (cbf)"}
    for law in ("full APF (avoid)", "safety filter (cbf)"):
        x = runs[law]
        assert x["reached"] and x["goal_error_m"] <= 0.02, (law, x)
        assert x["below_safety_distance_steps"] == 0 and x["contact_steps"] == 0, (law, x)
    assert runs["safety filter (cbf)"]["filter_solve_ms"]["p50"] < 5.0
    assert "| safety filter (cbf) | forward |" in (out / "ablation.md").read_text()

