"""Fair service: a client flooding the server never makes another client's queries go unanswered.

A flooder process (tests/integration/flooder.py, raw Zenoh: its own session
and GIL) sends bursts of 200 distance queries back to back; beside it a Client
queries at 100 Hz on a fixed schedule. The flood queries a pair of dense clouds
of its own (two interpenetrating 20,000-point clouds, the search's worst case), so a burst arrives faster than the server can answer it on any
machine; with the light pair alone a fast quiet machine kept up with the
flooder's sending (CI, 3,400 q/s, none refused) and the test showed nothing. The server queues distance queries per client
id and serves the queues round robin (server/service/fairqueue.py), so the
flood overflows only its own ring: its oldest queries are answered ``busy``,
the 100 Hz client loses none. Twice: the flood with a client id of its own,
and the flood of a raw client that sends none (it gets the shared queue).

Each 100 Hz answer is checked against brute force. Timing is printed (the
100 Hz client alone first, the baseline of the same run, then under each
flood), not asserted: a shared 2-core machine. CLEARANCE_FLOOD_S sets each
flood's length (default 4 s in CI; the issue's probe ran 10 s).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from integration.conftest import wait_for_server
from integration.zutil import arm_points, env_points, pose_z, upload_basic

from clearance.client.client import Client
from clearance.client.errors import ClientError
from clearance.proto import keys

pytestmark = pytest.mark.timeout(180)

FLOOD_S = float(os.environ.get("CLEARANCE_FLOOD_S", "4"))
BASELINE_S = 2.0
PERIOD_S = 0.01
TIMEOUT_S = 1.0  # a query unanswered by then is lost (as load-bench)
FLOODER = Path(__file__).with_name("flooder.py")


def _brute_distance(z: float) -> float:
    pa = arm_points() + [0.0, 0.0, z]
    pb = env_points()
    return float(np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1).min()))


def _at_100hz(c: Client, duration_s: float, expected_m: float) -> dict:
    """Queries on a fixed 10 ms schedule for ``duration_s``: lost count and round-trip percentiles (ms)."""
    rtts, lost, first_errors = [], 0, []
    t0 = time.perf_counter()
    k = 0
    while True:
        due = t0 + k * PERIOD_S
        if due - t0 >= duration_s:
            break
        k += 1
        if due > time.perf_counter():
            time.sleep(due - time.perf_counter())
        tq = time.perf_counter()
        try:
            d = c.distance({"arm": pose_z(0.3)}, pairs=[("arm", "env")],
                           timeout_s=TIMEOUT_S).pair("arm", "env").distance_m
        except ClientError as exc:
            lost += 1
            first_errors.append(f"{(time.perf_counter() - tq) * 1e3:.1f} ms: {exc}"[:160])
            continue
        rtts.append(time.perf_counter() - tq)
        assert abs(d - expected_m) <= 1e-9, (d, expected_m)
    r = np.array(rtts) * 1e3
    return {"queries": k, "lost": lost, "first_errors": first_errors[:5],
            "p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99)), "max": float(r.max())}


def upload_heavy(c: Client) -> None:
    """The flood's own pair, the engine's worst case: ``heavy`` and ``cube``, 20,000 points
    each spread through the same 0.2 m cube (``heavy`` posed at z = 0.3 m), so their
    closest points are a fraction of a millimetre apart and the search cannot prune
    the volume they share."""
    rng = np.random.default_rng(7)
    c.put_cloud("cube", rng.uniform(-0.1, 0.1, (20_000, 3)) + [0.0, 0.0, 0.3])
    c.put_cloud("heavy", rng.uniform(-0.1, 0.1, (20_000, 3)), frame="heavy", pairs=[("heavy", "cube", 0.2)])


def _flood_beside(d, c: Client, expected_m: float, client_id: str | None) -> tuple[dict, dict]:
    start = time.time() + 1.0  # both sides ready (the flooder's session is open by then)
    argv = [sys.executable, str(FLOODER), "--connect", d.endpoint, "--key", keys.distance(d.scene),
            "--burst", "200", "--duration-s", str(FLOOD_S), "--start-at", repr(start),
            "--object", "heavy", "--pair", "heavy", "cube"]
    if client_id is not None:
        argv += ["--client-id", client_id]
    flood = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(max(0.0, start - time.time()) + 0.1)
        mine = _at_100hz(c, FLOOD_S - 0.3, expected_m)
        out, err = flood.communicate(timeout=60)
    finally:
        if flood.poll() is None:
            flood.kill()
            flood.wait()
    assert flood.returncode == 0, err[-2000:]
    return mine, json.loads(out.strip().splitlines()[-1])


def test_a_flood_drops_only_the_flooders_own_queries(daemon_factory):
    d = daemon_factory("--empty")
    with Client.open(d.transport(), scene=d.scene, timeout_s=TIMEOUT_S, client_id="steady-100hz") as c:
        wait_for_server(c)
        upload_basic(c)
        upload_heavy(c)
        expected = _brute_distance(0.3)
        alone = _at_100hz(c, BASELINE_S, expected)
        assert alone["lost"] == 0, alone
        lines = [f"\n100 Hz client alone: {alone['queries']} queries, p50 {alone['p50']:.2f} / p99 "
                 f"{alone['p99']:.2f} / max {alone['max']:.2f} ms"]
        busy_total = 0
        for label, flood_id in (("a flood with its own client id", "flooder"), ("a flood without any id", None)):
            mine, flood = _flood_beside(d, c, expected, flood_id)
            lines.append(f"beside {label} ({flood['sent']} queries in {flood['elapsed_s']:.1f} s, "
                         f"{flood['rate_hz']:.0f} q/s; its own answered {flood['answered']}, busy {flood['busy']}, "
                         f"other errors {flood['error']}, no reply {flood['no_reply']}): 100 Hz client "
                         f"{mine['queries']} queries, lost {mine['lost']}, p50 {mine['p50']:.2f} / p99 "
                         f"{mine['p99']:.2f} / max {mine['max']:.2f} ms")
            assert mine["lost"] == 0, (label, mine, flood)
            # the pressure: bursts of 200 overflow the flooder's own ring of 16
            assert flood["busy"] > 0, flood
            # every flood query got its answer or its busy refusal: none vanished, none another error
            assert flood["answered"] + flood["busy"] == flood["sent"] and flood["error"] == 0, flood
            busy_total += flood["busy"]
        stats = c.stats()
        assert stats.errors.get("busy", 0) == busy_total, (stats.errors, busy_total)
    print("\n".join(lines))
    log = d.log()
    assert "client 'flooder' sends faster than it is answered" in log
    assert "client '(no id)' sends faster than it is answered" in log
    assert "steady-100hz" not in log  # never dropped, never named
    assert d.alive
