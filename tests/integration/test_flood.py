"""Fair service: a client flooding the server never makes another client's queries go unanswered.

A flooder process (tests/integration/flooder.py, raw Zenoh: its own session
and GIL) sends bursts of 200 distance queries back to back, as fast as the
server answers them (~2,000-3,000 queries/s here); beside it a Client queries
at 100 Hz on a fixed schedule. The server queues distance queries per client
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

from clearance.client.client import Client
from clearance.client.errors import ClientError
from clearance.proto import keys
from integration.conftest import wait_for_server
from integration.zutil import arm_points, env_points, pose_z, upload_basic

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
            d = c.distance({"arm": pose_z(0.3)}, timeout_s=TIMEOUT_S).pair("arm", "env").distance_m
        except ClientError as exc:
            lost += 1
            first_errors.append(f"{(time.perf_counter() - tq) * 1e3:.1f} ms: {exc}"[:160])
            continue
        rtts.append(time.perf_counter() - tq)
        assert abs(d - expected_m) <= 1e-9, (d, expected_m)
    r = np.array(rtts) * 1e3
    return {"queries": k, "lost": lost, "first_errors": first_errors[:5],
            "p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99)), "max": float(r.max())}


def _flood_beside(d, c: Client, expected_m: float, client_id: str | None) -> tuple[dict, dict]:
    start = time.time() + 1.0  # both sides ready (the flooder's session is open by then)
    argv = [sys.executable, str(FLOODER), "--connect", d.endpoint, "--key", keys.distance(d.scene),
            "--burst", "200", "--duration-s", str(FLOOD_S), "--start-at", repr(start)]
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
            # the pressure: bursts of 200 overflow the flooder's own ring of 16, at >= 1,000 q/s
            assert flood["rate_hz"] >= 1000.0 and flood["busy"] > 0, flood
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
