"""Run the README's quick start as written, in a network namespace of its own (tests/docs/test_quickstart.py).

Usage: ``unshare --net python quickstart_run.py WORKDIR`` (as root, or ``unshare --user --map-root-user
--net``): a fresh loopback, so the quick start's default endpoints (the server's tcp/127.0.0.1:7447, the view's
port 8080) are its own on a shared machine, and the commands need no other port than the one they show.

Every code block of the README's quick start runs in order, in WORKDIR (which links ``server`` to the
checkout's, for the paths the commands name), with this interpreter's ``bin`` first on PATH: an ``sh``
block's lines one by one through bash, a ``python`` block through this interpreter. A command of a
long-running process (``clearance serve``, ``view`` ...: "in another terminal") is started and waited for
until it says it is ready; every other one must exit 0. Prints one JSON object: each step's command, exit
code and output, and the HTTP status of the page the view said to open.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from readme_blocks import commands, quick_start_blocks  # noqa: E402

#: subcommands that run until stopped, and what their output says once they serve
LONG_RUNNING = {"serve", "serve-live", "router", "sim", "control", "view"}
READY = {"view": re.compile(r"clearance view: open http")}
READY_DEFAULT = re.compile(r"clearance [\w-]+: .*listening on")
VIEW_URL = re.compile(r"clearance view: open (http://\S+)")
STEP_TIMEOUT_S = 120.0


def run(workdir: Path) -> dict:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    env = {k: v for k, v in env.items() if not k.startswith("CLEARANCE_")}  # the commands' own defaults
    steps: list[dict] = []
    background: list[tuple[subprocess.Popen, Path]] = []
    try:
        for i, block in enumerate(quick_start_blocks()):
            if block.lang == "sh":
                for cmd in commands(block):
                    words = shlex.split(cmd)
                    if words[:1] == ["clearance"] and len(words) > 1 and words[1] in LONG_RUNNING:
                        steps.append(start(cmd, READY.get(words[1], READY_DEFAULT), workdir, env, background))
                    else:
                        steps.append(once(["bash", "-c", cmd], cmd, workdir, env))
            elif block.lang == "python":
                steps.append(once([sys.executable, "-c", block.text], f"python block {i}", workdir, env))
            else:
                raise SystemExit(f"quick start block {i}: expected sh or python, got {block.lang!r}")
            if steps and steps[-1]["returncode"] != 0:
                break
        urls = [m.group(1) for s in steps for m in [VIEW_URL.search(s["output"])] if m]
        page = http_status(urls[0]) if urls else None
    finally:
        for p, _ in background:
            p.terminate()
        for p, _ in background:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    return {"steps": steps, "view_page_status": page}


def once(argv: list[str], cmd: str, workdir: Path, env: dict) -> dict:
    t0 = time.monotonic()
    r = subprocess.run(argv, cwd=workdir, env=env, capture_output=True, text=True, timeout=STEP_TIMEOUT_S)
    return {"command": cmd, "returncode": r.returncode, "output": r.stdout + r.stderr,
            "seconds": round(time.monotonic() - t0, 2)}


def start(cmd: str, ready: re.Pattern, workdir: Path, env: dict, background: list) -> dict:
    """Start a long-running command; its step is done (returncode 0) once its output says it is ready."""
    log = workdir / f"bg{len(background)}.log"
    t0 = time.monotonic()
    with open(log, "w") as f:
        p = subprocess.Popen(["bash", "-c", f"exec {cmd}"], cwd=workdir, env=env, stdout=f, stderr=subprocess.STDOUT)
    background.append((p, log))
    while time.monotonic() - t0 < STEP_TIMEOUT_S:
        text = log.read_text()
        if ready.search(text):
            return {"command": cmd, "returncode": 0, "output": text, "seconds": round(time.monotonic() - t0, 2)}
        if p.poll() is not None:
            return {"command": cmd, "returncode": p.returncode or 1, "output": log.read_text(),
                    "seconds": round(time.monotonic() - t0, 2)}
        time.sleep(0.1)
    return {"command": cmd, "returncode": -1, "output": log.read_text() + "\n(not ready in time)",
            "seconds": round(time.monotonic() - t0, 2)}


def http_status(url: str) -> int | None:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status
    except OSError:
        return None


def main() -> int:
    workdir = Path(sys.argv[1])
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)  # a new namespace's loopback is down
    print(json.dumps(run(workdir)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
