"""The demos' processes: a subprocess with its log, the real-time priorities, the scheduler probes.

Every process runs on loopback with explicit endpoints; each is stopped by its
own pid only. The scheduler probes are bare 100 Hz sleep loops, one at the
controller's priority and one at the server's: their wake-up delays during the
run tell a stall of the machine (every process held off the CPU) from a late
answer or the controller's own work (controller.experiment.base.late_cycles).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from clearance.proto.lifecycle import free_port, realtime_permitted, realtime_preexec

__all__ = ["PROBE_CODE", "PROBES", "Proc", "free_port", "read_probes", "realtime_priorities", "start_probes"]

#: SCHED_FIFO priorities of the demo's processes (the controller highest: it has the 10 ms deadline).
REALTIME_PRIORITIES = {"server": 20, "sim": 30, "control": 40}

#: The scheduler probes: (name, whose priority it runs at); each writes logs/<name>.json when stopped.
PROBES = (("probe", "control"), ("probe_server", "server"))

#: A bare 100 Hz sleep loop: the scheduler's own wake-up delays during the run, for telling machine
#: stalls from controller faults. Writes {"ticks", "late_over_1ms", "late_over_5ms", "late_over_10ms",
#: "p99_ms", "max_ms", "stalls_over_2ms": [(due time s, lateness s), ...]} to argv[1] on SIGTERM.
PROBE_CODE = r'''
import json, signal, sys, time
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
p = 0.01; t = time.perf_counter() + p; late = []; stalls = []
while not stop:
    d = t - time.perf_counter()
    if d > 0:
        time.sleep(d)
    x = time.perf_counter() - t
    late.append(x)
    if x > 0.002 and len(stalls) < 5000:  # perf_counter is CLOCK_MONOTONIC: comparable with the controller's ticks
        stalls.append((t, x))
    t += p
    if t < time.perf_counter():
        t = time.perf_counter() + p
late.sort()
n = len(late)
json.dump({"ticks": n, "late_over_1ms": sum(x > 0.001 for x in late), "late_over_5ms": sum(x > 0.005 for x in late),
           "late_over_10ms": sum(x > 0.010 for x in late), "p99_ms": 1e3 * late[int(0.99 * (n - 1))] if n else None,
           "max_ms": 1e3 * late[-1] if n else None, "stalls_over_2ms": stalls}, open(sys.argv[1], "w"))
'''


class Proc:
    """One subprocess with its log file; stopped by its own pid only."""

    def __init__(self, name: str, argv: list[str], log_path: Path, *, realtime_priority: int | None = None,
                 niceness: int = 0) -> None:
        self.name, self.argv, self.log_path = name, argv, log_path
        self.rt = realtime_priority
        self.niceness = niceness
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Proc":
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        pre = realtime_preexec(self.rt) if self.rt else (lambda: os.nice(self.niceness)) if self.niceness else None
        self.proc = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=env, preexec_fn=pre)
        return self

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for_log(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log()[-3000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"{self.name} did not start within {timeout_s} s:\n{self.log()[-3000:]}")

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def check_alive(self) -> None:
        """RuntimeError with the tail of its log when the process has exited."""
        if not self.alive:
            code = self.proc.returncode if self.proc is not None else None
            raise RuntimeError(f"{self.name} exited with {code}:\n{self.log()[-3000:]}")

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def realtime_priorities(mode: str) -> dict[str, int]:
    """The SCHED_FIFO priority per role ({} without real time) for --realtime auto | on | off.

    RuntimeError for "on" where SCHED_FIFO is not permitted.
    """
    ok = mode != "off" and realtime_permitted()
    if mode == "on" and not ok:
        raise RuntimeError("--realtime on: SCHED_FIFO is not permitted here")
    return dict(REALTIME_PRIORITIES) if ok else {}


def start_probes(logs: Path, python: str, rt: dict[str, int]) -> list[Proc]:
    """Start the scheduler probes (PROBES) at their roles' priorities; they write logs/<name>.json when stopped."""
    procs = []
    for name, role in PROBES:
        p = Proc(name, [python, "-c", PROBE_CODE, str(logs / f"{name}.json")], logs / f"{name}.log",
                 realtime_priority=rt.get(role))
        procs.append(p.start())
    return procs


def read_probes(logs: Path) -> dict[str, dict | None]:
    """Each probe's report (None for one that wrote none: it did not run, or was killed)."""
    out: dict[str, dict | None] = {}
    for name, _ in PROBES:
        try:
            out[name] = json.loads((logs / f"{name}.json").read_text())
        except (OSError, ValueError):
            out[name] = None
    return out
