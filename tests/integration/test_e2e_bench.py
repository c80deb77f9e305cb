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


IIWA_SCENE = str(__import__("pathlib").Path(__file__).parents[2] / "server" / "scenes" / "iiwa.toml")


def test_e2e_bench_sends_the_iiwas_joints(tmp_path):
    """The e2e bench with joint requests for a URDF robot (the shipped iiwa scene)."""
    out = tmp_path / "e2e.json"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "bench", "--e2e", "--joints", "--scene", IIWA_SCENE,
                        "--e2e-queries", "60", "--warmup", "6", "--json", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    fig = json.loads(out.read_text())
    assert (fig["scene"], fig["payload"], fig["pairs"]) == ("iiwa", "joints", 10)
    assert fig["server_errors"] == {} and fig["server_raw"]["n"] > 0


def test_distance_bench_of_the_iiwa_checks_every_method_against_brute_force(tmp_path):
    """`clearance bench --scene <the iiwa scene>`: every method on the same poses, brute-force checked (short)."""
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "bench", "--scene", IIWA_SCENE, "--queries", "24",
                        "--oracle-queries", "6", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    fig = json.loads(out.read_text())["scenario"]
    assert fig["scene"] == "iiwa" and fig["pairs_per_query"] == 10 and fig["oracle_pairs_within_range"] > 0
    for name in ("paper", "fast", "fast (cold)", "fcl", "brute"):
        m = fig["methods"][name]
        assert m["missed_within_range"] == 0 and m["max_error_within_range_m"] <= 1e-9, (name, m)
