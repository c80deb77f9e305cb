"""The one-shot commands and the server at their edges, as a user meets them: real processes, their stderr read.

- query, info and upload on a bad port, nothing listening, a wrong password, an unknown user: one line on
  stderr, exit code 1, no traceback.
- No --scene-name: the one scene whose server answers (zero, one and two servers).
- `serve --empty` says in its start line how clients reach it; `--store` naming a file is one bare line naming
  the flag.
- A distance request of an unknown method, the first request of a cold server: refused invalid_argument within
  10 ms, and the slow lane's worker is not started for it.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
from integration.conftest import Daemon, free_port

from clearance.proto.config import TransportConfig

pytestmark = pytest.mark.timeout(180)

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def _cli(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "clearance.client.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def _run_all(cases: dict) -> dict:
    """Every case at once (they are independent processes), then each one's CompletedProcess."""
    procs = {k: _cli(*argv) for k, argv in cases.items()}
    out = {}
    for k, p in procs.items():
        try:
            o, e = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            p.kill()
            o, e = p.communicate()
        out[k] = subprocess.CompletedProcess(p.args, p.returncode, o, e)
    return out


def _one_line(r: subprocess.CompletedProcess, prog: str, label: str) -> str:
    lines = r.stderr.splitlines()
    assert r.returncode == 1, f"{label}: exit code {r.returncode}\n{r.stderr[-3000:]}"
    assert len(lines) == 1, f"{label}: expected one line on stderr, got {len(lines)}:\n{r.stderr[-3000:]}"
    line = lines[0]
    assert line.startswith(f"{prog}: "), f"{label}: {line!r}"
    for bad in ("Traceback", ".rs:", ".cargo", 'File "'):
        assert bad not in line, f"{label}: {bad!r} in {line!r}"
    return line


@pytest.fixture
def points_file(tmp_path):
    path = tmp_path / "scan.xyz"
    path.write_text("".join(f"{x * 0.1:.2f} 0.0 3.0\n" for x in range(30)))
    return str(path)


def _secure(tmp_path, daemon_factory):
    """A server enforcing user / password (`clearance secure-init`), and client configs with a wrong password
    and an unknown user (the shipped client config: exit_on_failure)."""
    from integration.test_acl import _config_as

    from clearance.server.ops.secure import secure_init

    port = free_port()
    out = tmp_path / "secure"
    secure_init(out, listen=f"tcp/127.0.0.1:{port}")
    d = daemon_factory("--empty", "--config", str(out / "server.json5"), port=port)
    _config_as(out / "reader.json5", out / "wrong-password.json5", "reader", "not-the-password")
    _config_as(out / "reader.json5", out / "unknown-user.json5", "nobody", "whatever-123")
    return d, out


def test_one_shot_commands_fail_in_one_line_with_exit_code_1(tmp_path, daemon_factory, points_file):
    d, secure = _secure(tmp_path, daemon_factory)
    nothing = f"tcp/127.0.0.1:{free_port()}"
    transports = {
        "bad port": (["--connect", "tcp/127.0.0.1:99999"], "TransportError: --connect tcp/127.0.0.1:99999: port 99999 "
                                                             "is not a number from 0 to 65535"),
        "nothing listening": (["--connect", nothing, "--scene-name", "paper"],
                              "NoServer: no server answered on clearance/paper/v1/"),
        "wrong password": (["--config", str(secure / "wrong-password.json5"), "--scene-name", d.scene],
                           f"TransportError: authentication failed or server unreachable: {d.endpoint}"),
        "unknown user": (["--config", str(secure / "unknown-user.json5"), "--scene-name", d.scene],
                         f"TransportError: authentication failed or server unreachable: {d.endpoint}"),
    }
    commands = {"query": ["query", "--robot", "crane", "--q", "0,0,0,0"], "info": ["info"],
                "upload": ["upload", points_file, "--as", "environment"]}
    # query meets every failure; info and upload (the same one_shot guard) two each, between them all four
    plan = {"query": list(transports), "info": ["wrong password", "nothing listening"],
            "upload": ["unknown user", "bad port"]}
    cases = {(c, t): [*commands[c], *transports[t][0]] for c, labels in plan.items() for t in labels}
    results = _run_all(cases)
    for (command, label), r in results.items():
        line = _one_line(r, f"clearance {command}", f"{command} / {label}")
        assert transports[label][1] in line, f"{command} / {label}: {line!r}"
    # the refusals are the session's, not a timeout: the password one says the endpoint accepts TCP
    assert "accepts TCP connections but refused the Zenoh session" in results[("info", "wrong password")].stderr
    assert "connected to no Zenoh node" in results[("info", "nothing listening")].stderr
    assert d.alive


def _serve_empty(tmp_path, name: str, *args: str) -> Daemon:
    """`clearance serve --empty` with no --scene-name (the conftest Daemon always gives one)."""
    d = Daemon(tmp_path / f"{name}.log", port=free_port(), scene="empty")
    d.command = ("-m", "clearance.client.cli", "serve", "--empty", *args)
    cmd = [sys.executable, *d.command, "--listen", d.endpoint]
    d._log = open(d.log_path, "ab")
    d._offset = 0
    d.proc = subprocess.Popen(cmd, stdout=d._log, stderr=subprocess.STDOUT, env=ENV)
    deadline = time.monotonic() + 60
    while "listening on" not in d.log():
        assert d.proc.poll() is None and time.monotonic() < deadline, d.log()
        time.sleep(0.05)
    return d


def test_clients_without_a_scene_name_find_the_one_scene_and_are_told_when_there_are_several(
        tmp_path, daemon_factory, points_file):
    import zenoh

    empty = _serve_empty(tmp_path, "empty")
    try:
        start = next(ln for ln in empty.log().splitlines() if "listening on" in ln)
        assert "scene 'empty'" in start and f"clients reach it with --connect {empty.endpoint} --scene-name empty" in \
            start, start
        other = daemon_factory("--empty", scene="other")
        # a Zenoh node with no server behind it: connected, but no scene answers
        bare_ep = f"tcp/127.0.0.1:{free_port()}"
        bare = zenoh.open(zenoh.Config.from_json5(TransportConfig.server(bare_ep).json5(role="server")))
        try:
            results = _run_all({
                "upload to the one": ["upload", points_file, "--as", "environment", "--connect", empty.endpoint],
                "info of the one": ["info", "--connect", other.endpoint],
                "none behind a node": ["query", "--connect", bare_ep, "--robot", "crane", "--q", "0,0,0,0"],
                "no node": ["info", "--connect", f"tcp/127.0.0.1:{free_port()}"],
            })
            # after those: a peer connected to both servers tells each about the other (Zenoh's gossip), and from
            # then on they are one network, in which both scenes answer whichever endpoint a client connects to
            results.update(_run_all({
                "two": ["info", "--connect", empty.endpoint, "--connect", other.endpoint],
                "two, named": ["info", "--connect", empty.endpoint, "--connect", other.endpoint,
                               "--scene-name", "other"],
            }))
        finally:
            bare.close()
    finally:
        empty.stop()
    ok = results["upload to the one"]
    assert ok.returncode == 0 and "cloud 'environment': 30 points" in ok.stdout, ok.stderr
    assert results["info of the one"].returncode == 0 and "scene 'other'" in results["info of the one"].stdout
    two = _one_line(results["two"], "clearance info", "two")
    assert two.endswith(f"SeveralScenes: 2 scenes answer via {empty.endpoint}, {other.endpoint}: 'empty', 'other'; "
                        "say which with --scene-name (e.g. --scene-name empty)"), two
    assert results["two, named"].returncode == 0 and "scene 'other'" in results["two, named"].stdout
    none = _one_line(results["none behind a node"], "clearance query", "none")
    assert f"NoServer: no server answered: no scene's server holds a liveliness token (clearance/*/v1/alive) via " \
           f"{bare_ep}" in none, none
    assert "connected to no Zenoh node" in _one_line(results["no node"], "clearance info", "no node")


def test_a_store_flag_naming_a_file_is_one_bare_line_naming_the_flag(tmp_path):
    a_file = tmp_path / "store.cloud"
    a_file.write_text("not a directory")
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where a folder is needed")
    results = _run_all({
        "file": ["serve", "--empty", "--store", str(a_file), "--listen", f"tcp/127.0.0.1:{free_port()}"],
        "under a file": ["serve", "--empty", "--store", str(blocked / "store"), "--listen",
                         f"tcp/127.0.0.1:{free_port()}"],
    })
    line = _one_line(results["file"], "clearance serve", "file")
    assert line == (f"clearance serve: cannot start: --store {a_file}: expected a directory (the durable cloud store; "
                    "made when missing), got a file"), line
    line = _one_line(results["under a file"], "clearance serve", "under a file")
    assert line == (f"clearance serve: cannot start: --store {blocked / 'store'}: cannot make the directory: "
                    "not a directory")


def test_an_unknown_method_is_refused_at_once_on_a_cold_server_without_starting_the_slow_lane(daemon_factory):
    from clearance.client.client import Client
    from clearance.client.errors import ServerError

    d = daemon_factory("--empty")
    with Client.open(d.transport(), scene=d.scene, use_querier=False, timeout_s=5.0) as c:
        c.wait_for_server(30.0)
        t0 = time.perf_counter()
        with pytest.raises(ServerError) as err:
            c.distance({}, method="FAST")  # the first distance request this server sees
        dt = time.perf_counter() - t0
    assert err.value.code == "invalid_argument"
    assert err.value.message == "method: expected one of ('fast', 'paper', 'fcl', 'brute'), got 'FAST'"
    assert "slow lane: worker" not in d.log(), d.log()[-2000:]
    children = open(f"/proc/{d.proc.pid}/task/{d.proc.pid}/children").read().split()
    assert children == [], f"the server started processes: {children}"
    assert dt <= 0.010, f"refused after {dt * 1e3:.1f} ms (load {os.getloadavg()[0]:.1f})"
