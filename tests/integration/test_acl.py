"""Access control with the shipped secure configuration (`clearance secure-init`): only the writer
changes clouds, readers only query, anyone else gets nothing. On loopback: the server enforcing it
itself (user/password, and mutual TLS), and a router enforcing it in front of the server."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from integration.conftest import Daemon, free_port, wait_for_server
from integration.test_router import RouterProc, router_factory  # noqa: F401  (fixture)
from integration.zutil import pose_z, upload_basic

from clearance.client.client import Client
from clearance.client.errors import NoServer
from clearance.proto import keys
from clearance.proto.config import TransportConfig
from clearance.proto.errors import TransportError
from clearance.server.ops.secure import load_template, secure_init

pytestmark = pytest.mark.timeout(120)


def _client(path, scene: str) -> Client:
    return Client.open(TransportConfig(config_file=str(path)), scene=scene, timeout_s=2.0)


def _config_as(src, dst, user: str, password: str, **connect) -> None:
    """A copy of the client config ``src`` with another user / password (and connect settings)."""
    text = src.read_text()
    cfg = json.loads("\n".join(ln for ln in text.splitlines() if not ln.startswith("//")))
    cfg["transport"]["auth"]["usrpwd"] = {"user": user, "password": password}
    cfg["connect"].update(connect)
    dst.write_text(json.dumps(cfg))


def _unauthenticated(endpoint: str) -> TransportConfig:
    """A peer with no credentials that keeps retrying instead of failing (exit_on_failure false)."""
    return TransportConfig(mode="peer", listen=(), connect=(endpoint,))


def _check_roles(writer: Client, reader: Client, scene: str) -> None:
    # the writer may change clouds and query
    upload_basic(writer)
    info = writer.put_cloud("box", np.random.default_rng(2).uniform(-1, 1, (100, 3)) + [0, 0, 3.0])
    assert writer.get_cloud("box")[0].sha256 == info.sha256
    writer.delete_cloud("box")
    d = writer.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m
    # the reader may query...
    wait_for_server(reader)
    assert reader.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m == d
    # ... batches too (a planner with read access)
    assert reader.distance_batch(poses_batch={"arm": np.stack([pose_z(0.3)] * 2)}).distance_m[1, 0] == d
    assert {x.name for x in reader.objects().clouds} == {"env", "arm"}
    assert reader.stats().requests["distance"] >= 1
    assert reader.server_alive()
    # ...but not change anything, nor read the points: no reply at all, reported as such
    for attempt in (lambda: reader.put_cloud("env", [[0.0, 0.0, 9.0]], timeout_s=2.0),
                    lambda: reader.delete_cloud("arm", timeout_s=2.0),
                    lambda: reader.get_cloud("env", timeout_s=2.0)):
        t0 = time.perf_counter()
        with pytest.raises(NoServer, match="denied by access control"):
            attempt()
        assert time.perf_counter() - t0 < 1.5  # denied at once, not a timeout
    # a wildcard query is not inside any allowed key: nothing
    assert list(reader.session.get(f"clearance/{scene}/**", timeout=1.0)) == []
    # nothing changed
    assert {(x.name, x.n_points) for x in writer.objects().clouds} == {("env", 2000), ("arm", 300)}


def _check_outsiders(endpoint: str, out, scene: str, *, plain_peer: bool = True, log=None) -> None:
    # a wrong password, an unknown user, with the shipped client config (exit_on_failure, a 5 s
    # connect timeout): refused in well under the timeout, and the error says so, naming the endpoint
    for label, user, password in (("wrong password", "reader", "not-the-password"),
                                  ("unknown user", "nobody", "whatever-123")):
        wrong = out / "wrong.json5"
        _config_as(out / "reader.json5", wrong, user, password)
        t0 = time.perf_counter()
        with pytest.raises(TransportError) as err:
            _client(wrong, scene)
        assert time.perf_counter() - t0 < 1.0, f"{label}: refused after {time.perf_counter() - t0:.2f} s"
        assert f"authentication failed or server unreachable: {endpoint}" in str(err.value), str(err.value)
        assert "accepts TCP connections but refused the Zenoh session" in str(err.value), str(err.value)
    # the node that enforces it logged both refusals (Zenoh says why only in its debug log: sessionlog)
    if log is not None:
        deadline = time.monotonic() + 5
        while not ("(invalid password)" in log() and "(unknown user)" in log()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "refused a session from 127.0.0.1:" in log() and "user/password authentication failed (invalid password)" \
            in log(), log()[-3000:]
        assert "user/password authentication failed (unknown user)" in log(), log()[-3000:]
    # a wrong password in peer mode (no exit_on_failure): the session opens, reaches no one, and says why
    _config_as(out / "reader.json5", out / "wrong-peer.json5", "reader", "not-the-password", exit_on_failure=False)
    cfg = json.loads((out / "wrong-peer.json5").read_text())
    (out / "wrong-peer.json5").write_text(json.dumps(dict(cfg, mode="peer")))
    with _client(out / "wrong-peer.json5", scene) as c:
        with pytest.raises(NoServer, match=f"connected to no Zenoh node \\(authentication failed or server "
                                           f"unreachable: {endpoint}\\)"):
            c.objects()
    # a user the dictionary knows but no policy names (default deny): connects, gets nothing
    with _client(out / "intruder.json5", scene) as c:
        time.sleep(0.5)
        with pytest.raises(NoServer):
            c.objects()
        with pytest.raises(NoServer):
            c.distance({"arm": pose_z(0.3)})
        with pytest.raises(NoServer):
            c.put_cloud("env", [[0.0, 0.0, 9.0]], timeout_s=2.0)
        assert not c.server_alive()
    # no credentials at all, a peer that retries: its session opens but it reaches no one
    if plain_peer:
        with Client.open(_unauthenticated(endpoint), scene=scene, timeout_s=1.0) as c:
            time.sleep(1.0)
            for call in (c.objects, lambda: c.distance({"arm": pose_z(0.3)}),
                         lambda: c.put_cloud("env", [[0.0, 0.0, 9.0]], timeout_s=1.0)):
                with pytest.raises(NoServer):
                    call()
            assert not c.server_alive()


def _add_intruder(out) -> None:
    with open(out / "users.txt", "a") as f:
        f.write("intruder:intruder-password-123\n")
    _config_as(out / "reader.json5", out / "intruder.json5", "intruder", "intruder-password-123")


def test_server_enforces_acl_with_user_password(daemon_factory, tmp_path):
    port = free_port()
    out = tmp_path / "secure"
    secure_init(out, listen=f"tcp/127.0.0.1:{port}")
    _add_intruder(out)
    d = daemon_factory("--empty", "--config", str(out / "server.json5"), port=port)
    with _client(out / "writer.json5", d.scene) as w, _client(out / "reader.json5", d.scene) as r:
        wait_for_server(w)
        _check_roles(w, r, d.scene)
        _check_outsiders(d.endpoint, out, d.scene, log=d.log)
        assert w.distance({"arm": pose_z(0.3)}).pairs  # the server still serves the writer
    assert d.alive


@pytest.mark.skipif(shutil.which("openssl") is None, reason="secure-init --tls needs the openssl command")
def test_server_enforces_acl_with_mutual_tls(daemon_factory, tmp_path):
    port = free_port()
    out = tmp_path / "secure"
    r = secure_init(out, listen=f"tcp/127.0.0.1:{port}", tls=True)
    assert r["listen"] == f"tls/127.0.0.1:{port}"
    _add_intruder(out)
    cfg = json.loads("\n".join(ln for ln in (out / "intruder.json5").read_text().splitlines() if not ln.startswith("//")))
    cfg["transport"]["link"]["tls"].update(connect_certificate=str(out / "tls/reader.pem"),
                                          connect_private_key=str(out / "tls/reader.key"))
    (out / "intruder.json5").write_text(json.dumps(cfg))
    d = TLSDaemon(tmp_path / "daemon.log", "--empty", "--config", str(out / "server.json5"), port=port).start()
    try:
        with _client(out / "writer.json5", d.scene) as w, _client(out / "reader.json5", d.scene) as rd:
            wait_for_server(w)
            _check_roles(w, rd, d.scene)
            _check_outsiders(d.endpoint, out, d.scene, plain_peer=False)
            # the reader's password but no client certificate: the TLS handshake fails
            cfg = json.loads("\n".join(ln for ln in (out / "reader.json5").read_text().splitlines()
                                       if not ln.startswith("//")))
            for k in ("connect_certificate", "connect_private_key"):
                del cfg["transport"]["link"]["tls"][k]
            cfg["connect"]["timeout_ms"] = 1500
            (out / "nocert.json5").write_text(json.dumps(cfg))
            with pytest.raises(Exception):
                _client(out / "nocert.json5", d.scene)
            # plain TCP to the TLS port: nothing
            with pytest.raises(Exception):
                Client.open(TransportConfig(config_file=str(out / "nocert.json5"), connect=(f"tcp/127.0.0.1:{port}",)),
                            scene=d.scene)
    finally:
        d.stop()


class TLSDaemon(Daemon):
    """The daemon on a tls/ endpoint (the conftest one listens on tcp/)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.endpoint = f"tls/127.0.0.1:{self.port}"


class BehindRouter(Daemon):
    """The daemon in client mode behind a router, listening nowhere (the config file says so):
    everything reaches it through the router, which enforces the ACL."""

    def start(self, timeout_s: float = 30.0) -> "BehindRouter":
        cmd = [sys.executable, "-m", "clearance.client.cli", "serve", "--scene-name", self.scene, *self.args]
        self._log = open(self.log_path, "ab")
        self._offset = self.log_path.stat().st_size
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        deadline = time.monotonic() + timeout_s
        while "listening on" not in self.log():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise RuntimeError(f"daemon did not start:\n{self.log()}")
            time.sleep(0.05)
        return self


def test_router_enforces_acl(router_factory, tmp_path):  # noqa: F811
    port = free_port()
    out = tmp_path / "secure"
    secure_init(out, listen=f"tcp/127.0.0.1:{port}")
    _add_intruder(out)
    router = router_factory("--config", str(out / "router.json5"), port=port)
    d = BehindRouter(tmp_path / "daemon.log", "--empty", "--config", str(out / "server-client.json5")).start()
    try:
        assert f"connected to tcp/127.0.0.1:{port}" in d.log() or "endpoints of" in d.log()
        with _client(out / "writer.json5", d.scene) as w, _client(out / "reader.json5", d.scene) as r:
            wait_for_server(w)
            _check_roles(w, r, d.scene)
            _check_outsiders(router.endpoint, out, d.scene, log=router.log)
    finally:
        d.stop()
    assert load_template("router.json5")["access_control"]["default_permission"] == "deny"


def test_shipped_templates_are_complete(tmp_path):
    """Every placeholder is filled; files are private; each config opens in Zenoh's parser."""
    import zenoh

    r = secure_init(tmp_path / "s", listen="tcp/127.0.0.1:7447", readers=("hmi", "logger"), writers=("scanner",))
    for name, path in r["files"].items():
        text = path.read_text()
        assert "@@" not in text, name
        assert (path.stat().st_mode & 0o077) == 0, name
        if path.suffix == ".json5":
            zenoh.Config.from_file(str(path))
    users = dict(ln.split(":", 1) for ln in (tmp_path / "s/users.txt").read_text().splitlines())
    assert set(users) == {"server", "router", "scanner", "hmi", "logger"}
    assert len(set(users.values())) == 5 and all(len(p) >= 24 for p in users.values())
    srv = json.loads("\n".join(ln for ln in r["files"]["server"].read_text().splitlines() if not ln.startswith("//")))
    subj = {s["id"]: s["usernames"] for s in srv["access_control"]["subjects"]}
    assert subj == {"readers": ["hmi", "logger"], "writers": ["scanner"]}
    assert keys.cloud("x", "y").startswith("clearance/x/v1/cloud/")  # the key the write rule names
