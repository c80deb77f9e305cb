"""Load, the short CI run of `clearance load-bench`: 8 client processes at 100 Hz each while the
environment is replaced once a second, 5 s. No reply lost, none wrong; timings are printed figures
(the documented 60 s run and its numbers: the README, "Reliability and security")."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(120)


def test_8_clients_at_100hz_while_env_is_replaced(tmp_path):
    out = tmp_path / "load.json"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "load-bench", "--clients", "8", "--rate-hz", "100",
                        "--duration-s", "5", "--replace-hz", "1", "--timeout-s", "2", "--json", str(out)],
                       capture_output=True, text=True, timeout=100, cwd=tmp_path)
    assert out.exists(), r.stdout[-2000:] + r.stderr[-3000:]
    rep = json.loads(out.read_text())
    print(f"\nload: {rep['requests']} requests from 8 clients ({rep['achieved_hz_per_client']} Hz each), "
          f"{rep['env_replacements']} env replacements ({rep['config']['env_points']} points, put p50 "
          f"{rep['put_p50_ms']} ms): lost {rep['lost']}, error replies {rep['error_replies']}; round trip p50 "
          f"{rep['rtt_p50_ms']} / p99 {rep['rtt_p99_ms']} / max {rep['rtt_max_ms']} ms, over 10 ms: "
          f"{rep['deadline_misses']}; server p50 {rep['server_p50_ms']} / p99 {rep['server_p99_ms']} / max "
          f"{rep['server_max_ms']} ms")
    assert rep["lost"] == 0, rep["first_errors"]
    assert rep["error_replies"] == 0 and rep["insane_replies"] == 0, rep["first_errors"]
    assert rep["answered"] == rep["requests"]
    assert rep["env_replacements"] >= 4 and rep["env_replacement_failures"] == 0
    # every client really ran (the rate itself is a figure: a shared 2-core machine)
    assert rep["requests"] >= 8 * 100 * 5 * 0.5
    assert r.returncode == 0, r.stderr[-3000:]
