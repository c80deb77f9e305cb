"""`clearance stop-bench` runs as documented: the three standalone processes and the busy ones, driven, counted,
each stopped by its own pid (a short run: the figures themselves are the benchmark's, not this test's)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]  # ~25 s: three processes start, the server's scene


def test_the_stop_bench_counts_commands_and_stops_of_the_three_processes(tmp_path):
    out = tmp_path / "report.json"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "stop-bench", "--modes", "off", "--duration-s",
                        "3", "--busy", "1", "--logs", str(tmp_path / "logs"), "--json", str(out)],
                       capture_output=True, text=True, timeout=170)
    assert r.returncode == 0, r.stderr[-3000:]
    (run,) = json.loads(out.read_text())["runs"]
    assert run["mode"] == "off" and run["busy"] == 1
    assert run["realtime"] == {k: "off (normal priority)" for k in ("server", "sim", "control")}, run["realtime"]
    assert 0 < run["commands"] <= run["controller"]["cycles"], run  # the bench counts a window of the whole run
    assert 0 <= run["stop_commands"] <= run["commands"]
    assert run["controller"]["protective_stops"] >= run["stop_episodes"] >= 0
    logs = sorted(p.name for p in (tmp_path / "logs").iterdir())
    assert logs == ["off_control.log", "off_server.log", "off_sim.log"]
    assert all("stopped" in (tmp_path / "logs" / n).read_text() for n in logs)  # each shut down cleanly
