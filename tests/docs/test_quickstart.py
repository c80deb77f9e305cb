"""The README's five-minute quick start runs as written.

tests/docs/quickstart_run.py runs every code block of the section, in order, in a network namespace of its
own (the quick start uses the default endpoints, tcp/127.0.0.1:7447 and the view's port 8080, which other
processes of a shared machine may hold): the commands exactly as the README prints them, with this venv's
``bin`` on PATH, in a fresh folder that links ``server`` to the checkout's (the paths the commands name).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from docs.readme_blocks import ROOT, commands, quick_start_blocks

RUNNER = Path(__file__).with_name("quickstart_run.py")


def _netns_prefix() -> list[str] | None:
    """The unshare command that gives a process a network namespace of its own here, or None."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    for prefix in (["unshare", "--net"], ["unshare", "--user", "--map-root-user", "--net"]):
        probe = subprocess.run([*prefix, "ip", "link", "set", "lo", "up"], capture_output=True)
        if probe.returncode == 0:
            return prefix
    return None


def test_the_quick_start_has_the_steps_it_promises():
    blocks = quick_start_blocks()
    langs = [b.lang for b in blocks]
    assert "python" in langs and langs.count("sh") >= 3, f"expected sh and python blocks, got {langs}"
    text = " ".join(c for b in blocks if b.lang == "sh" for c in commands(b))
    for step in ("clearance serve --urdf", "--environment", "clearance query", "clearance view"):
        assert step in text, f"the quick start lost its step {step!r}"
    assert any("Client" in b.text for b in blocks if b.lang == "python")


@pytest.mark.slow  # 20-40 s: a scan, a server's start (link clouds, self-collision pairs), the view's
def test_the_quick_start_runs_as_written(tmp_path):
    prefix = _netns_prefix()
    if prefix is None:
        pytest.skip("the quick start runs in a network namespace of its own (its default ports may be taken on a "
                    "shared machine): needs unshare and ip, and root or unprivileged user namespaces")
    work = tmp_path / "qs"
    work.mkdir()
    (work / "server").symlink_to(ROOT / "server", target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLEARANCE_")}
    r = subprocess.run([*prefix, sys.executable, str(RUNNER), str(work)], capture_output=True, text=True,
                       timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout.strip().splitlines()[-1])
    steps = report["steps"]
    for s in steps:
        assert s["returncode"] == 0, f"{s['command']!r} exited {s['returncode']}:\n{s['output'][-3000:]}"
    expected = [c for b in quick_start_blocks() if b.lang == "sh" for c in commands(b)]
    ran = [s["command"] for s in steps if not s["command"].startswith("python block")]
    assert ran == expected, "every command of the quick start ran, in order"

    out = {s["command"].split()[1] if s["command"].startswith("clearance ") else "python": s["output"] for s in steps}
    # what the text around the commands says of them
    assert "scene 'iiwa14'" in out["serve"] and "listening on tcp/127.0.0.1:7447" in out["serve"], out["serve"]
    assert "robot 'iiwa14'" in out["info"] and "monitored" in out["info"], out["info"][-2000:]
    d = re.search(r"min distance: ([0-9.]+) m", out["query"])
    assert d is not None and 0.0 <= float(d.group(1)) < 1.0, out["query"][-2000:]
    lines = out["python"].strip().splitlines()
    assert any(ln.startswith("iiwa_tool - environment: ") for ln in lines), out["python"]
    tool = re.search(r"tool to pallet: (\S+) m", out["python"])
    assert tool is not None and math.isfinite(float(tool.group(1))), out["python"]
    assert report["view_page_status"] == 200, f"the page the view said to open answered {report['view_page_status']}"
