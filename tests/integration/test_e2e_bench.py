"""`clearance bench --e2e`, a short run: three server / echo processes, both request
paths, every figure reported (timings are the benchmark's business, not asserted)."""
from __future__ import annotations

import json
import subprocess
import sys


def test_e2e_bench_runs_both_paths_and_reports_every_figure(tmp_path):
    out = tmp_path / "e2e.json"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "bench", "--e2e", "--e2e-queries", "80",
                        "--warmup", "8", "--baseline-python-path", "--json", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    fig = json.loads(out.read_text())
    assert fig["server_client_lib"]["n"] + sum(v for v in fig["lost"].values() if v) >= 40
    for key in ("server_client_lib", "server_raw", "server_raw_python_path", "echo", "server_side", "compute"):
        assert fig[key]["n"] > 0 and fig[key]["p50_ms"] > 0, key
    assert fig["server_errors"] == {}
    assert "server --no-hot-path, raw bytes" in r.stdout and "overhead over the echo" in r.stdout
