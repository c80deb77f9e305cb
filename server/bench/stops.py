"""`clearance stop-bench`: protective stops of the standalone commands beside busy processes, per --realtime mode.

For each mode of ``--modes`` (default ``off,on``) it starts, as the README's standalone commands do,
``clearance serve``, ``clearance sim --tcp0 A`` and ``clearance control`` on free loopback ports, each
with ``--realtime <mode>`` (the controller by ``CLEARANCE_REALTIME``, which every flag has), plus
``--busy`` processes that only burn a core (``python -c 'while 1: pass'``, normal priority). It sends the
controller goals A and B in turn (the demo's start and goal, around the paper scene's box) and counts,
for ``--duration-s``: the commands the controller sent and those with the stop flag, the protective-stop
episodes (the controller's status entering PROTECTIVE_STOP) and the legs reached; then the controller's
own ``stopped`` line (cycles, deadline misses, protective stops). Nothing is faulted: every stop is one
the machine's scheduling caused. The load average is recorded before and after each mode.

    clearance stop-bench                               # off then on, 50 s each, 2 busy processes
    clearance stop-bench --modes on --duration-s 10    # a quick look

Prints one JSON report (``--json FILE`` also writes it).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from clearance.proto.config import command_main, floats_arg
from clearance.proto.lifecycle import free_port, wait_for_log

SCENE = "paper"
#: The demo's start and goal TCP positions (r 2.5 m at +-30 degrees of slew, 1 m high), metres, world frame.
GOAL_A = (2.5 * math.cos(math.radians(30)), 2.5 * math.sin(math.radians(30)), 1.0)
GOAL_B = (GOAL_A[0], -GOAL_A[1], GOAL_A[2])
BUSY_CODE = "while 1: pass"


class _Counts:
    """What the bench's subscribers saw (Zenoh callback threads; one writer per field)."""

    def __init__(self) -> None:
        self.commands = self.stop_commands = self.episodes = self.reached = 0
        self.state = ""

    def on_command(self, sample: Any) -> None:
        from clearance.proto.control import JointCommand

        cmd = JointCommand.decode(sample.payload.to_bytes())
        self.commands += 1
        self.stop_commands += bool(cmd.stop)

    def on_status(self, sample: Any) -> None:
        from clearance.proto.control import PROTECTIVE_STOP, REACHED, Status

        st = Status.decode(sample.payload.to_bytes())
        if st.state != self.state:
            self.episodes += st.state == PROTECTIVE_STOP
            self.reached += st.state == REACHED
            self.state = st.state


def _start(argv: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "clearance.client.cli", *argv], stdout=open(log, "wb"),
                            stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})))


def _stop(procs: list[subprocess.Popen]) -> None:
    """Each process by its own pid: SIGTERM, then SIGKILL after 10 s."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _stopped_line(log: Path) -> dict[str, int]:
    """The controller's ``stopped after N cycles, M deadline misses, K protective stops, L late answers used``."""
    text = log.read_text(errors="replace")
    m = re.search(r"stopped after (\d+) cycles, (\d+) deadline misses, (\d+) protective stops, (\d+) late", text)
    if m is None:
        raise RuntimeError(f"{log.name}: no stopped line:\n{text[-2000:]}")
    return dict(zip(("cycles", "deadline_misses", "protective_stops", "late_answers_used"), map(int, m.groups())))


def _stop_reasons(log: Path) -> dict[str, int]:
    """How often the controller logged each reason of a protective stop (numbers in the reason blanked)."""
    from collections import Counter

    reasons = re.findall(r"protective stop: ([^\n(]*)", log.read_text(errors="replace"))
    return dict(Counter(re.sub(r"[\d.]+", "#", r).strip() for r in reasons))


def _drive(session: Any, counts: _Counts, duration_s: float, goals: tuple[tuple[float, ...], ...]) -> None:
    """Goals in turn, the next one when the last is reached (or after 15 s), for ``duration_s``."""
    from clearance.proto import control

    pub = session.declare_publisher(control.crane_key(SCENE, "crane", control.GOAL))
    end = time.monotonic() + duration_s
    k, reached, sent_at = 0, -1, -math.inf
    while time.monotonic() < end:
        if counts.reached != reached or time.monotonic() - sent_at > 15.0:
            reached, sent_at = counts.reached, time.monotonic()
            pub.put(control.Goal(tuple(goals[k % len(goals)]), control.MODE_AVOID, f"leg{k}").encode())
            k += 1
        time.sleep(0.05)
    pub.undeclare()


def run_mode(mode: str, duration_s: float, busy: int, out: Path) -> dict[str, Any]:
    """One mode: the three processes and the busy ones, driven for ``duration_s``; the counts."""
    import zenoh

    from clearance.proto import control
    from clearance.proto.config import TransportConfig, zenoh_config

    ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "sim", "control")}
    logs = {k: out / f"{mode}_{k}.log" for k in ep}
    rt = ["--realtime", mode]
    procs = [_start(["serve", "--listen", ep["server"], "--scene-name", SCENE, *rt], logs["server"])]
    try:
        wait_for_log(logs["server"], "listening on", procs[0], 120.0)
        procs.append(_start(["sim", "--listen", ep["sim"], "--connect", ep["server"], "--scene-name", SCENE,
                             "--tcp0", ",".join(f"{x:.6f}" for x in GOAL_A), *rt], logs["sim"]))
        wait_for_log(logs["sim"], "clearance sim: robot", procs[1], 120.0)  # its joint state flows first
        procs.append(_start(["control", "--listen", ep["control"], "--connect", ep["server"], "--connect", ep["sim"],
                             "--scene-name", SCENE], logs["control"], env={"CLEARANCE_REALTIME": mode}))
        wait_for_log(logs["control"], "clearance control: real-time", procs[2], 120.0)
        burners = [subprocess.Popen([sys.executable, "-c", BUSY_CODE]) for _ in range(busy)]
        procs += burners
        time.sleep(2.0)  # the burners at full speed before the count starts
        counts = _Counts()
        tc = TransportConfig(listen=(), connect=(ep["server"], ep["sim"], ep["control"]))
        session = zenoh.open(zenoh_config(tc, role="client"))
        key = lambda leaf: control.crane_key(SCENE, "crane", leaf)  # noqa: E731
        subs = [session.declare_subscriber(key(control.COMMAND), counts.on_command),
                session.declare_subscriber(key(control.STATUS), counts.on_status)]
        load_before = os.getloadavg()
        _drive(session, counts, duration_s, (GOAL_B, GOAL_A))
        load_after = os.getloadavg()
        for s in subs:
            s.undeclare()
        session.close()
    finally:
        _stop(procs[::-1])
    lines = {k: next((ln for ln in logs[k].read_text(errors="replace").splitlines()
                      if "real-time" in ln), "") for k in ("server", "sim", "control")}
    return {"mode": mode, "duration_s": duration_s, "busy": busy, "loadavg_before": load_before,
            "loadavg_after": load_after, "commands": counts.commands, "stop_commands": counts.stop_commands,
            "stop_fraction": counts.stop_commands / counts.commands if counts.commands else math.nan,
            "stop_episodes": counts.episodes, "legs_reached": counts.reached,
            "controller": _stopped_line(logs["control"]), "stop_reasons": _stop_reasons(logs["control"]),
            "realtime": {k: v.split("real-time", 1)[1].split(", pid")[0].strip(" :;") for k, v in lines.items()}}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--modes", default="off,on", help="the --realtime modes to measure, in order, comma-separated")
    parser.add_argument("--duration-s", type=float, default=50.0, help="measured time per mode, seconds")
    parser.add_argument("--busy", type=int, default=2, help="processes that only burn a core, beside the three")
    parser.add_argument("--logs", metavar="DIR", default=None,
                        help="keep the processes' logs here (default: a temp dir)")
    parser.add_argument("--json", metavar="FILE", default=None, help="also write the report here")


def run(args: argparse.Namespace) -> int:
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in ("auto", "on", "off") for m in modes):
        raise SystemExit(f"--modes: expected auto, on or off, comma-separated, got {args.modes!r}")
    floats_arg(str(args.duration_s), 1, "--duration-s")
    out = Path(args.logs or tempfile.mkdtemp(prefix="stop-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    report = {"machine": {"cpus": os.cpu_count(), "kernel": os.uname().release}, "logs": str(out),
              "runs": [run_mode(m, args.duration_s, args.busy, out) for m in modes]}
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance stop-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
