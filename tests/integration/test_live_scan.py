"""Live environment: scan lines over Zenoh, rebuilt and swapped in while queries go on.

The server is `clearance serve-live` (the daemon with server.live_env's
LiveEnvironment attached) in a subprocess; the scanner is simulated in the
test process and its lines are published on ``.../scan/environment``.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from integration.conftest import Daemon, wait_for_server
from msgspec.structs import replace
from scipy.spatial.distance import cdist

from clearance.proto import codec, keys
from clearance.proto.errors import InvalidInput
from clearance.proto.messages import ScanLineMessage
from clearance.server.engine import DistanceEngine
from clearance.server.model.scenario import BoxObstacle
from clearance.server.scan.scanner import (
    ScannerParams,
    SimulatedScanner,
    SimWorld,
    message_points_world,
    scan_line_message,
)
from clearance.server.scan.cloudproc import NO_CROP
from clearance.server.service.live_env import LiveConfig, LiveEnvironment

pytestmark = pytest.mark.timeout(180)

PARAMS = ScannerParams()


def sweep_messages(world: SimWorld, seed: int = 0, robot: str | None = None) -> list[ScanLineMessage]:
    sc = SimulatedScanner(PARAMS, world, seed)
    return [scan_line_message(ln, PARAMS, robot) for ln in sc.sweep()]


def point_pose(xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


# ------------------------------------------------------------------ in process (no Zenoh)
def test_message_round_trip_and_errors():
    m = sweep_messages(SimWorld(crane=None), robot=None)[100]
    for fmt in (codec.MSGPACK, codec.JSON):
        back = ScanLineMessage.decode(m.encode(fmt), fmt)
        assert np.allclose(message_points_world(back), message_points_world(m), atol=1e-6)
    with_q = replace(m, robot="crane", q=(0.1, 0.2, 0.3, 0.4))
    assert ScanLineMessage.decode(with_q.encode()).q == (0.1, 0.2, 0.3, 0.4)
    pts = ScanLineMessage(1.0, 0.0, points_world=np.ones((5, 3)))
    assert np.array_equal(message_points_world(ScanLineMessage.decode(pts.encode())), np.ones((5, 3)))
    bad = {"t_s": 0.0, "encoder_rad": 0.0}
    with pytest.raises(InvalidInput, match="ranges_m"):
        ScanLineMessage.decode(codec.dumps(bad, codec.MSGPACK))
    with pytest.raises(InvalidInput, match="T_world_mount"):
        ScanLineMessage.decode(codec.dumps({**bad, "ranges_m": [1.0], "scan_min_rad": 0, "scan_step_rad": 0.1}, codec.MSGPACK))
    with pytest.raises(InvalidInput, match="t_s"):
        ScanLineMessage.decode(codec.dumps({"t_s": "x"}, codec.MSGPACK))


def test_live_environment_replaces_lines_by_encoder_bin():
    e = DistanceEngine(1.0)
    live = LiveEnvironment(e, LiveConfig(rate_hz=10.0))
    a = sweep_messages(SimWorld(crane=None))
    b = sweep_messages(SimWorld(boxes=(BoxObstacle((2.4, 0.5)),), crane=None))
    for m in a:
        live.add(m)
    ca = live.rebuild()
    assert ca is not None and ca.version == 1 and e.state.clouds["environment"].size == ca.size
    for m in b:  # the same encoder angles: every line replaced
        live.add(m)
    cb = live.rebuild()
    assert cb.version == 2 and live.stats.lines == len(a) + len(b)
    probe = np.array([[2.0, 0.9, 0.8]])  # in front of the moved box only
    assert cdist(probe, cb.points_local).min() < 0.25 < cdist(probe, ca.points_local).min()
    # A line naming an unknown robot is refused (worker path counts it).
    live.submit(replace(a[0], robot="nobody", q=(0.0,)).encode())
    live._drain(0.1)
    assert live.stats.refused == 1


# ------------------------------------------------------------------ over Zenoh
class LiveDaemon(Daemon):
    """`clearance serve-live` in a subprocess (conftest.Daemon runs `clearance serve`)."""

    command = ("-m", "clearance.server.service.live_env")

    def start(self, timeout_s: float = 60.0) -> "LiveDaemon":
        return super().start(timeout_s)


@pytest.fixture
def live_daemon(tmp_path):
    started = []

    def make(*args: str) -> LiveDaemon:
        d = LiveDaemon(tmp_path / f"live{len(started)}.log", *args)
        started.append(d)
        return d.start()

    yield make
    for d in started:
        if d.alive:
            d.stop()


def _publisher(client):
    import zenoh

    return client.session.declare_publisher(keys.scan(client.scene, "environment"), encoding=codec.MSGPACK,
                                            congestion_control=zenoh.CongestionControl.BLOCK)


def _wait_for_cloud(client, name: str, timeout_s: float = 20.0, newer_than: int = 0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in client.objects().clouds:
            if c.name == name and c.version > newer_than:
                return c.version
        time.sleep(0.02)
    raise AssertionError(f"cloud {name!r} (version > {newer_than}) did not appear within {timeout_s} s")


def test_moving_box_is_reflected_within_one_update_period(live_daemon):
    from clearance.client.client import Client

    period_s = 0.5
    d = live_daemon("--empty", "--live-rate-hz", str(1.0 / period_s))
    world_a = SimWorld(crane=None)
    world_b = world_a.with_boxes(BoxObstacle((2.4, 0.5)))
    msgs_a, msgs_b = sweep_messages(world_a, 1), sweep_messages(world_b, 2)
    oracle = LiveEnvironment(DistanceEngine(1.0))  # the same processing, in process: the expected clouds
    for m in msgs_a:
        oracle.add(m)
    env_a = oracle.rebuild().points_local
    for m in msgs_b:
        oracle.add(m)
    env_b = oracle.rebuild().points_local
    probe_xyz = np.array([2.0, 0.9, 0.8])
    d_a, d_b = cdist(probe_xyz[None], env_a).min(), cdist(probe_xyz[None], env_b).min()
    assert d_b < 0.25 < d_a

    with Client.open(d.transport(), scene=d.scene) as c:
        wait_for_server(c)
        pub = _publisher(c)
        time.sleep(0.3)  # the subscriber's declaration reaches this session
        for m in msgs_a:
            pub.put(m.encode())
        v1 = _wait_for_cloud(c, "environment")
        c.put_cloud("probe", np.zeros((1, 3)), frame="probe", pairs=[("probe", "environment", 0.5)])
        r = c.distance({"probe": point_pose(probe_xyz)}, exact=True)
        assert r.pair("probe", "environment").distance_m == pytest.approx(d_a, abs=1e-9)
        for m in msgs_b:  # the box moves; the next sweep sees it
            pub.put(m.encode())
        t_sent = time.monotonic()
        while True:
            r = c.distance({"probe": point_pose(probe_xyz)}, exact=True)
            dist = r.pair("probe", "environment").distance_m
            if abs(dist - d_b) < 1e-9:
                break
            assert time.monotonic() - t_sent < 5.0, f"the moved box not seen after 5 s (distance {dist})"
            time.sleep(0.005)
        latency = time.monotonic() - t_sent
        assert latency <= period_s + 0.3, f"reflected after {latency:.3f} s, update period {period_s} s"
        assert _wait_for_cloud(c, "environment", newer_than=v1) > v1
        pub.undeclare()


def test_updates_during_queries_never_tear_an_answer(live_daemon):
    """Every reply equals brute force against the one environment cloud of its version.

    A poller fetches the environment cloud (with its version) while a streamer
    publishes sweeps of a floor at alternating heights and the server swaps
    the rebuilt cloud in at 20 Hz; the querier's replies carry the scene
    version, which (only the live cloud changes) is the cloud version + K.
    """
    from clearance.client.client import Client

    d = live_daemon("--empty", "--live-rate-hz", "20")
    sweeps = [[m.encode() for m in sweep_messages(SimWorld(floor_z_m=z, boxes=(), crane=None), seed=k)]
              for k, z in enumerate((0.0, 0.2))]
    probes = {"p1": np.array([2.3, 0.1, 0.6]), "p2": np.array([2.0, -0.4, 0.9])}
    with Client.open(d.transport(), scene=d.scene) as c, Client.open(d.transport(), scene=d.scene) as poll:
        wait_for_server(c)
        wait_for_server(poll)
        pub = _publisher(c)
        time.sleep(0.3)
        for p in sweeps[0]:
            pub.put(p)
        _wait_for_cloud(c, "environment")
        for name in probes:
            c.put_cloud(name, np.zeros((1, 3)), frame=name, pairs=[(name, "environment", 1.0)])
        o = c.objects()
        K = o.scene_version - next(x.version for x in o.clouds if x.name == "environment")
        stop = threading.Event()
        clouds: dict[int, np.ndarray] = {}

        def stream() -> None:
            k = 1
            while not stop.is_set():
                for p in sweeps[k % 2]:
                    pub.put(p)
                k += 1

        def poller() -> None:
            while not stop.is_set():
                info, pts = poll.get_cloud("environment", timeout_s=5.0)
                clouds[info.version] = pts

        threads = [threading.Thread(target=stream, daemon=True), threading.Thread(target=poller, daemon=True)]
        for t in threads:
            t.start()
        seen, last_version = [], -1
        poses = {n: point_pose(x) for n, x in probes.items()}
        t_end = time.monotonic() + 6.0
        try:
            while time.monotonic() < t_end:
                r = c.distance(poses, exact=True)
                assert r.scene_version >= last_version
                last_version = r.scene_version
                seen.append((r.scene_version, {n: r.pair(n, "environment").distance_m for n in probes}))
        finally:
            stop.set()
            for t in threads:
                t.join(10)
            pub.undeclare()
    versions = {v for v, _ in seen}
    assert len(versions) > 10, f"only {len(versions)} versions seen: the updates did not overlap the queries"
    checked = set()
    for v, dist in seen:
        pts = clouds.get(v - K)
        if pts is None:
            continue
        checked.add(v)
        for n, x in probes.items():
            want = float(np.sqrt(cdist(x[None], pts, "sqeuclidean").min()))
            assert dist[n] == pytest.approx(want, abs=1e-9), f"torn answer at scene version {v}: {n}"
    assert len(checked) > 5, f"only {len(checked)} of {len(versions)} versions could be checked"


def test_close_with_a_full_inbox_stops_the_worker_process_cleanly():
    """The stop sentinel used to be dropped when the inbox was full: the child then sat on
    its inbox until a 5 s join timeout and was terminated (exit code -15)."""
    from clearance.server.service.live_env import INBOX_LINES

    live = LiveEnvironment(DistanceEngine(1.0), LiveConfig(rate_hz=10.0, worker="process")).start()
    line = codec.dumps({"t_s": "not a line"}, codec.MSGPACK)
    for _ in range(3 * INBOX_LINES):  # faster than the child drains: the inbox fills
        live.submit(line)
    proc = live._proc
    live.close()
    assert proc.exitcode == 0, f"the worker was terminated (exit code {proc.exitcode}), not stopped"


def test_a_urdf_robots_own_points_leave_its_scan_lines_in_either_worker():
    """Lines naming the iiwa: its points (on its links at the line's q) are removed, the rest kept; the process
    worker gets the robot's self-filter across the spawn (its pieces and kinematic tree)."""
    from clearance.server.scan.selffilter import SelfFilter
    from clearance.server.scene import load_scene, resolve_scene_path

    arm = load_scene(resolve_scene_path("iiwa_table")).robots["iiwa"]
    q = (0.2, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0)
    sf = SelfFilter(arm, padding_m=0.03)
    rng = np.random.default_rng(4)
    _, sphere = sf.placed(np.array([q]))
    on_arm = np.vstack([c[:3] + rng.normal(0, 0.02, (40, 3)) for c in sphere[0]])
    on_arm = on_arm[sf.classify(on_arm, q) == 1]
    floor = np.c_[rng.uniform(1.9, 2.6, (500, 2)), np.zeros(500)]
    for worker in ("thread", "process"):
        e = DistanceEngine(1.0)
        live = LiveEnvironment(e, LiveConfig(rate_hz=20.0, worker=worker, spacing_m=1e-6, crop=NO_CROP),
                               robots={"iiwa": arm})
        live.start()
        try:
            for k, pts in enumerate((on_arm, floor)):
                live.submit(ScanLineMessage(float(k), 0.01 * k, robot="iiwa", q=q, points_world=pts).encode())
            deadline = time.monotonic() + 30
            while "environment" not in e.state.clouds and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
            got = e.state.clouds["environment"].points_local
        finally:
            live.close()
        assert len(got) == len(floor) and cdist(got, floor).min(axis=1).max() < 1e-12, worker
