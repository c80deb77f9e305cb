"""The daemon over real Zenoh: start, answer, shut down cleanly on SIGTERM / SIGINT."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from integration.zutil import arm_points, env_points, pose_z, upload_basic

from clearance.proto import codec, keys
from clearance.server.engine import DistanceEngine

pytestmark = pytest.mark.timeout(60)


def brute_distance(a_world: np.ndarray, b_world: np.ndarray) -> float:
    from scipy.spatial.distance import cdist

    return float(np.sqrt(cdist(a_world, b_world, "sqeuclidean").min()))


def test_query_matches_brute_force_and_engine(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    for z in (0.15, 0.3, 0.6):
        r = c.distance({"arm": pose_z(z)})
        p = r.pair("arm", "env")
        ref = brute_distance(arm_points() + [0, 0, z], env_points())
        assert p.distance_m == pytest.approx(ref, abs=1e-9)
        assert p.within_margin == (ref <= 0.2)
        assert np.linalg.norm(p.point_a_world - p.point_b_world) == pytest.approx(ref, abs=1e-9)
        np.testing.assert_allclose(p.direction_world, (p.point_a_world - p.point_b_world) / ref, atol=1e-9)
        assert r.compute_s > 0 and r.server_s >= r.compute_s and r.method == "fast"
    # clear beyond the range; exact gives the true distance; margin override; brute method
    far = c.distance({"arm": pose_z(3.0)}).pair("arm", "env")
    assert far.clear and far.lower_bound_m >= 1.0 and np.isnan(far.point_a_world).all()
    # the first slow query starts the slow lane's worker process (a spawn that imports the engine: ~1 s on a
    # quiet machine, more on a loaded one): its timeout covers that, not the client's 1 s default
    ex = c.distance({"arm": pose_z(3.0)}, exact=True, method="brute", timeout_s=30.0).pair("arm", "env")
    assert ex.distance_m == pytest.approx(brute_distance(arm_points() + [0, 0, 3.0], env_points()))
    assert c.distance({"arm": pose_z(0.6)}, margin_m=0.9).pair("arm", "env").within_margin
    o = c.objects()
    assert {x.name: x.n_points for x in o.clouds} == {"env": 2000, "arm": 300}
    assert [(p.a, p.b, p.margin_m) for p in o.pairs] == [("arm", "env", 0.2)]
    s = c.stats()
    assert s.requests["distance"] >= 5 and s.window_n >= 5 and 0 < s.distance_p50_s <= s.distance_max_s
    assert c.server_alive()


def test_json_requests_get_json_replies(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    body = {"poses": {"arm": {"quat_xyzw": [0, 0, 0, 1], "t": [0, 0, 3.0]}}}
    replies = list(c.session.get(keys.distance(d.scene), payload=json.dumps(body).encode(),
                                 encoding=codec.JSON, timeout=5))
    assert len(replies) == 1 and replies[0].ok is not None
    s = replies[0].ok
    assert "json" in str(s.encoding)
    out = json.loads(s.payload.to_bytes())
    p = out["pairs"][0]
    assert p["distance_m"] is None and p["point_a_world"] == [None, None, None]  # inf / NaN -> null
    # a JSON error reply is JSON too
    bad = list(c.session.get(keys.distance(d.scene), payload=b'{"poses": {"nope": {"T": []}}}',
                             encoding=codec.JSON, timeout=5))
    err = json.loads(bad[0].err.payload.to_bytes())
    assert err["code"] == "invalid_argument" and "16 floats" in err["message"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_shuts_down_cleanly(daemon_factory, client_factory, sig):
    import zenoh

    d = daemon_factory("--empty")
    c = client_factory(d)
    sub = c.session.liveliness().declare_subscriber(keys.alive(d.scene), history=True)
    first = sub.recv()
    assert first.kind == zenoh.SampleKind.PUT
    t0 = time.monotonic()
    assert d.stop(sig) == 0
    assert time.monotonic() - t0 < 10
    gone = sub.recv()
    assert gone.kind == zenoh.SampleKind.DELETE
    assert not c.server_alive(timeout_s=0.5)
    from clearance.client.errors import NoServer

    with pytest.raises(NoServer, match="no server answered"):
        c.objects()
    assert "stopped" in d.log()


def test_cli_query_and_info(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    base = [sys.executable, "-m", "clearance.client.cli"]
    flags = ["--connect", d.endpoint, "--scene-name", d.scene]
    T = ",".join(str(x) for x in pose_z(0.3).ravel())
    out = subprocess.run(base + ["query", *flags, "--pose", f"arm={T}", "--json"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["pairs"][0]["a"] == "arm" and r["pairs"][0]["distance_m"] == pytest.approx(
        brute_distance(arm_points() + [0, 0, 0.3], env_points()))
    out = subprocess.run(base + ["query", *flags, "--pose", "arm=0,0,0.3,0,0,0,1"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "min distance" in out.stdout, out.stderr
    out = subprocess.run(base + ["info", *flags], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "arm" in out.stdout and "p50" in out.stdout, out.stderr
    out = subprocess.run(base + ["info", "--connect", d.endpoint, "--scene-name", "nosuchscene"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and "NoServer" in out.stderr


def test_in_process_server_from_an_engine():
    """Server can also serve an engine built in code (no scene, no subprocess)."""
    from integration.conftest import free_port, wait_for_server

    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig
    from clearance.server.service.daemon import Config, Server

    e = DistanceEngine(1.0)
    e.put_cloud("env", env_points())
    e.put_cloud("arm", arm_points(), frame="arm")
    e.set_pairs([("arm", "env", 0.2)])
    ep = f"tcp/127.0.0.1:{free_port()}"
    srv = Server(Config(transport=TransportConfig.server(ep), scene_name="inproc"), engine=e)
    srv.startup()
    try:
        with Client.open(TransportConfig.client(ep), scene="inproc") as c:
            wait_for_server(c)
            r = c.distance({"arm": pose_z(0.3)})
            assert r.scene_version == e.state.version
            assert r.pair("arm", "env").distance_m == pytest.approx(brute_distance(arm_points() + [0, 0, 0.3], env_points()))
    finally:
        srv.shutdown()
