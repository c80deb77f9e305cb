"""Integration fixtures: the daemon as a real subprocess, clients over real Zenoh on loopback.

Every session uses explicit tcp/127.0.0.1 endpoints on a free port, multicast
scouting off.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clearance.proto.config import TransportConfig

SCENE = "itest"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    """`clearance serve` in a subprocess; its log goes to ``log_path``."""

    def __init__(self, log_path: Path, *args: str, port: int | None = None, scene: str = SCENE) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_path = log_path
        self.scene = scene
        self.args = list(args)
        self.proc: subprocess.Popen | None = None

    #: the command that runs the daemon (before --listen ...)
    command: tuple[str, ...] = ("-m", "clearance.client.cli", "serve")

    def start(self, timeout_s: float = 30.0) -> "Daemon":
        cmd = [sys.executable, *self.command, "--listen", self.endpoint, "--scene-name", self.scene, *self.args]
        self._log = open(self.log_path, "ab")
        self._offset = self.log_path.stat().st_size
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "listening on" in self.log():
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"daemon exited with {self.proc.returncode}:\n{self.log()}")
            time.sleep(0.05)
        self.proc.kill()
        raise RuntimeError(f"daemon did not start within {timeout_s} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_bytes()[self._offset :].decode(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise
        finally:
            self._log.close()
        return rc

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def transport(self) -> TransportConfig:
        return TransportConfig.client(self.endpoint)


@pytest.fixture
def daemon_factory(tmp_path):
    started: list[Daemon] = []

    def make(*args: str, **kw) -> Daemon:
        d = Daemon(tmp_path / f"daemon{len(started)}.log", *args, **kw)
        started.append(d)
        return d.start()

    yield make
    for d in started:
        if d.alive:
            d.proc.kill()
            d.proc.wait()


@pytest.fixture
def client_factory():
    from clearance.client.client import Client

    made = []

    def make(daemon: Daemon, **kw) -> Client:
        c = Client.open(daemon.transport(), scene=daemon.scene, **kw)
        made.append(c)
        wait_for_server(c)
        return c

    yield make
    for c in made:
        c.close()


def wait_for_server(client, timeout_s: float = 10.0) -> None:
    """Until the client's session sees the daemon's queryables (connection set-up is async)."""
    from clearance.client.errors import NoServer

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            client.objects(timeout_s=2.0)
            return
        except NoServer:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
