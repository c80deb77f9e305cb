"""Start-up errors of every long-running command: a bad or taken endpoint is one bare line on stderr
(``clearance <command>: cannot start: ...``, no log prefix) that names the flag and the endpoint and says
what is wrong in words, no source path of a dependency (Zenoh's Rust build), and exit code 1; nothing
follows it (no ``stopped`` line).

Real processes, real sockets: the taken port is held by a listening socket of this test."""
from __future__ import annotations

import os
import re
import socket
import subprocess
import sys

import pytest
from integration.conftest import free_port

pytestmark = pytest.mark.timeout(180)

#: Every long-running command (they share proto/lifecycle.py and proto/session.py).
COMMANDS = {
    "serve": ["serve"],
    "serve-live": ["serve-live", "--live-worker", "thread"],
    "router": ["router"],
    "sim": ["sim", "--no-truth"],
    "control": ["control"],
}


def _run_all(cases: dict[str, list[str]]) -> dict[str, subprocess.CompletedProcess]:
    """Start every case at once (they are independent), then collect them."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = {k: subprocess.Popen([sys.executable, "-m", "clearance.client.cli", *argv], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=env) for k, argv in cases.items()}
    out = {}
    for k, p in procs.items():
        try:
            o, e = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            p.kill()
            o, e = p.communicate()
        out[k] = subprocess.CompletedProcess(p.args, p.returncode, o, e)
    return out


def _one_line(r: subprocess.CompletedProcess, label: str) -> str:
    lines = r.stderr.splitlines()
    assert r.returncode == 1, f"{label}: exit code {r.returncode}\n{r.stderr[-2000:]}"
    assert len(lines) == 1, f"{label}: expected exactly one line on stderr, got {len(lines)}:\n{r.stderr[-2000:]}"
    assert r.stdout == "", f"{label}: stdout {r.stdout[-500:]!r}"
    line = lines[0]
    assert re.match(r"clearance [a-z0-9-]+: cannot start: ", line), f"{label}: not the bare line: {line!r}"
    for bad in (".rs:", ".cargo", "ZError", "Traceback"):
        assert bad not in line, f"{label}: {bad!r} in {line!r}"
    return line


def test_a_bad_or_taken_listen_endpoint_is_one_line_naming_the_flag_and_the_endpoint():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        bad = "tcp/127.0.0.1:99999"
        cases = {}
        for name, argv in COMMANDS.items():
            cases[(name, "bad port")] = [*argv, "--listen", bad]
            cases[(name, "taken port")] = [*argv, "--listen", taken]
        cases[("serve", "no protocol")] = ["serve", "--listen", "127.0.0.1:7447"]
        cases[("serve", "not this host")] = ["serve", "--listen", f"tcp/192.0.2.1:{free_port()}"]
        cases[("serve", "missing config")] = ["serve", "--config", "/nonexistent/server.json5"]
        cases[("control", "nothing to connect to")] = ["control", "--mode", "client", "--connect",
                                                      f"tcp/127.0.0.1:{free_port()}"]
        results = _run_all(cases)
    lines = {k: _one_line(r, " ".join(k)) for k, r in results.items()}
    for name in COMMANDS:
        prog = f"clearance {name}"
        assert f"{prog}: cannot start: --listen {bad}: port 99999 is not a number from 0 to 65535" in \
            lines[(name, "bad port")], lines[(name, "bad port")]
        assert f"{prog}: cannot start: --listen {taken}: the address is already in use" in \
            lines[(name, "taken port")], lines[(name, "taken port")]
    assert "--listen 127.0.0.1:7447: expected <protocol>/<address>" in lines[("serve", "no protocol")]
    assert "not one of this machine's" in lines[("serve", "not this host")]
    assert "--config /nonexistent/server.json5: no such file" in lines[("serve", "missing config")]
    assert "authentication failed or server unreachable: tcp/127.0.0.1:" in lines[("control", "nothing to connect to")]
    assert "nothing accepts TCP connections" in lines[("control", "nothing to connect to")]
    print("\n" + "\n".join(f"{' / '.join(k)}: {v.split(': ', 1)[1] if ': ' in v else v}" for k, v in lines.items()))


def test_a_bad_scene_file_is_one_line_too(tmp_path):
    bad = tmp_path / "scene.toml"
    bad.write_text("this is = not [ toml")
    r = _run_all({"serve": ["serve", "--scene", str(bad), "--listen", f"tcp/127.0.0.1:{free_port()}"]})["serve"]
    assert "cannot start: " in _one_line(r, "bad scene")
