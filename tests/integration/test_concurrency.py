"""No torn reads under concurrent puts; a slow request does not delay the next fast one."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from integration.zutil import arm_points, pose_z, upload_basic
from scipy.spatial.distance import cdist

from clearance.client.client import Client

pytestmark = pytest.mark.timeout(120)


def _obstacle(k: int) -> np.ndarray:
    """Version k of the replaced cloud: the same shape, 5 mm higher per version."""
    base = np.random.default_rng(11).uniform(-0.2, 0.2, (150, 3))
    return base + [0.0, 0.0, 0.5 + 0.005 * k]


def test_queries_during_replacement_see_exactly_one_version(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    arm = arm_points()
    expected = {}  # scene version -> distance (arm at the origin) of the obstacle version it holds
    info = c.put_cloud("obst", _obstacle(0), pairs=[("arm", "obst", 0.3)])
    expected[c.objects().scene_version] = float(np.sqrt(cdist(arm, _obstacle(0), "sqeuclidean").min()))
    n_versions = 40
    writer_done = threading.Event()
    seen = []

    def writer():
        with Client.open(d.transport(), scene=d.scene) as w:
            for k in range(1, n_versions + 1):
                w.put_cloud("obst", _obstacle(k))
                expected[w.objects().scene_version] = float(np.sqrt(cdist(arm, _obstacle(k), "sqeuclidean").min()))
        writer_done.set()

    t = threading.Thread(target=writer)
    t.start()
    while not writer_done.is_set():
        r = c.distance({"arm": np.eye(4)}, pairs=[("arm", "obst")])
        seen.append((r.scene_version, r.pair("arm", "obst").distance_m))
    t.join()
    assert len({v for v, _ in seen}) > 5, "queries should have overlapped many versions"
    for version, dist in seen:
        assert version in expected, f"reply of scene version {version}, which no put produced"
        assert dist == pytest.approx(expected[version], abs=1e-12), f"torn read at version {version}"
    assert info.version == 1 and c.objects().clouds[-1].version == n_versions + 1


SLOW_CLIENT = """
import json, sys, time
import numpy as np
from clearance.client.client import Client
from clearance.proto.config import TransportConfig
endpoint, scene, what, arg = sys.argv[1:5]
if what == "put":
    huge = np.random.default_rng(4).uniform(-3, 3, (int(arg), 3))
with Client.open(TransportConfig.client(endpoint), scene=scene) as s:
    s.objects(timeout_s=5)
    print("ready", flush=True)
    sys.stdin.readline()
    if what == "exact":
        t0 = time.perf_counter()
        r = s.distance({"arm": np.eye(4)}, pairs=[("arm", "big")], exact=True, method=arg, timeout_s=60)
        out = {"exact_s": time.perf_counter() - t0, "exact_m": r.pair("arm", "big").distance_m}
    else:
        t0 = time.perf_counter()
        s.put_cloud("huge", huge, timeout_s=60)
        out = {"put_s": time.perf_counter() - t0}
print(json.dumps(out))
"""


def test_slow_requests_do_not_delay_fast_queries(daemon_factory, client_factory):
    """An exact query on a 200k-point cloud and a 300k-point (7 MB) put, each from
    another process, while this client queries at 100 Hz with the controller's 10 ms deadline.

    (Known limit, see the README, "Known limits": GIL-holding work in the server — the numpy
    brute / paper methods, and the payload copies of puts over ~10 MB — can still
    delay the fast lane by 10-50 ms on 2 cores.)"""
    import json
    import subprocess
    import sys

    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    big = np.random.default_rng(3).uniform(-3, 3, (200_000, 3)) + [0, 0, 4.0]
    c.put_cloud("big", big, pairs=[("arm", "big", 0.1)])
    for _ in range(20):  # warm the fast path
        c.distance({"arm": pose_z(0.3)}, pairs=[("arm", "env")])
    procs = [subprocess.Popen([sys.executable, "-c", SLOW_CLIENT, d.endpoint, d.scene, what, arg],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for what, arg in (("exact", "fast"), ("put", "300000"))]
    for p in procs:  # connected and ready: the slow requests then start together
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    rtt = []
    t_next = time.perf_counter()
    deadline = time.monotonic() + 40
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        t0 = time.perf_counter()
        c.distance({"arm": pose_z(0.3)}, pairs=[("arm", "env")], timeout_s=0.5)
        rtt.append(time.perf_counter() - t0)
        t_next += 0.01  # 100 Hz, as the controller
        time.sleep(max(0.0, t_next - time.perf_counter()))
    slow = {}
    for p in procs:
        out, _ = p.communicate(timeout=30)
        out = out.strip().splitlines()[-1]
        assert p.returncode == 0
        slow.update(json.loads(out))
    rtt = np.array(rtt)
    assert "exact_s" in slow and "put_s" in slow, slow
    assert slow["exact_m"] == pytest.approx(float(np.sqrt(cdist(arm_points(), big, "sqeuclidean").min())))
    print(f"\nslow: {slow}; fast queries meanwhile: n={rtt.size} p50={np.median(rtt) * 1e3:.2f} ms "
          f"p99={np.percentile(rtt, 99) * 1e3:.2f} ms max={rtt.max() * 1e3:.2f} ms")
    assert rtt.size >= 3
    # Every fast query was answered (a miss raises). Timing is a benchmark
    # figure, not a test (noisy 2-core machines); what must hold is that fast
    # queries do not queue behind the slow ones: the typical one stays well
    # inside the controller's 10 ms cycle while the slow requests run.
    assert np.median(rtt) < 0.005, np.sort(rtt)[-10:].round(4).tolist()
