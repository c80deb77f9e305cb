"""Beyond one machine: client -> `clearance router` -> server, every session in client mode behind the router."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from integration.conftest import free_port, wait_for_server
from integration.zutil import arm_points, env_points, pose_z, upload_basic

from clearance.client.client import Client
from clearance.client.errors import NoServer
from clearance.proto.config import TransportConfig

pytestmark = pytest.mark.timeout(90)


class RouterProc:
    """`clearance router` in a subprocess (extra flags, e.g. --config, in ``args``)."""

    def __init__(self, log_path: Path, *args: str, port: int | None = None, scheme: str = "tcp") -> None:
        self.port = port or free_port()
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "clearance.client.cli", "router", "--listen", self.endpoint, *args]
        self.log_path = log_path
        self._log = open(log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        deadline = time.monotonic() + 20
        while "listening on" not in self.log():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise RuntimeError(f"router did not start:\n{self.log()}")
            time.sleep(0.05)

    def log(self) -> str:
        return self.log_path.read_bytes().decode(errors="replace")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(15)
        finally:
            self._log.close()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def router_factory(tmp_path):
    made: list[RouterProc] = []

    def make(*args: str, **kw) -> RouterProc:
        r = RouterProc(tmp_path / f"router{len(made)}.log", *args, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.kill()


def test_client_router_server(daemon_factory, router_factory):
    router = router_factory()
    # the server behind the router: client mode, connected to it
    d = daemon_factory("--empty", "--mode", "client", "--connect", router.endpoint)
    assert f"connected to {router.endpoint}" in d.log()
    behind = TransportConfig(mode="client", listen=(), connect=(router.endpoint,))
    with Client.open(behind, scene=d.scene) as c:
        wait_for_server(c)
        upload_basic(c)
        r = c.distance({"arm": pose_z(0.3)})
        from scipy.spatial.distance import cdist

        want = float(np.sqrt(cdist(arm_points() + [0, 0, 0.3], env_points(), "sqeuclidean").min()))
        assert r.pair("arm", "env").distance_m == pytest.approx(want, abs=1e-9)
        assert c.server_alive()
        # a second client, with its own session through the router, sees the same scene
        with Client.open(behind, scene=d.scene) as c2:
            wait_for_server(c2)
            assert {x.name for x in c2.objects().clouds} == {"env", "arm"}
        # 100 Hz through the router, for the figures
        rtt = []
        for i in range(200):
            t0 = time.perf_counter()
            c.distance({"arm": pose_z(0.3)})
            rtt.append(time.perf_counter() - t0)
            time.sleep(max(0.0, 0.01 - (time.perf_counter() - t0)))
        rtt = np.array(rtt)
        print(f"\nclient -> router -> server at 100 Hz: p50 {np.median(rtt) * 1e3:.2f} ms, "
              f"p99 {np.percentile(rtt, 99) * 1e3:.2f} ms, max {rtt.max() * 1e3:.2f} ms")
        # the server goes away: the client is told at once, it does not hang
        d.proc.kill()
        d.proc.wait()
        t0 = time.perf_counter()
        deadline = time.monotonic() + 5
        while True:
            try:
                c.distance({"arm": pose_z(0.3)}, timeout_s=2.0)
            except NoServer:
                break
            assert time.monotonic() < deadline, "queries still answered after the server was killed"
            time.sleep(0.01)
        assert time.perf_counter() - t0 < 3.0
    assert router.stop() == 0
    assert "stopped" in router.log()


def test_router_refuses_a_taken_port(router_factory, tmp_path):
    r = router_factory()
    out = subprocess.run([sys.executable, "-m", "clearance.client.cli", "router", "--listen", r.endpoint],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode != 0
    assert "cannot start" in out.stderr
