"""`--realtime auto|on|off` of the real-time processes (serve, sim, control), as real processes: what the start
line says is what the kernel shows for every thread (/proc/<pid>/task), the memory is locked (VmLck), a worker
process the server starts runs at normal priority, and "on" where it is not permitted is one bare line."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest
from integration.conftest import free_port

from clearance.proto.lifecycle import _fifo_refusal, _memlock_refusal

pytestmark = pytest.mark.timeout(120)

needs_permission = pytest.mark.skipif(_fifo_refusal(20) is not None or _memlock_refusal() is not None,
                                      reason="SCHED_FIFO or mlockall not permitted on this machine")


class _Proc:
    """A `clearance` command in a subprocess, its output in a log file."""

    def __init__(self, log, *argv: str, prefix: tuple[str, ...] = (), env: dict | None = None) -> None:
        self.log_path = log
        self._f = open(log, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", "clearance.client.cli", *argv], stdout=self._f,
                                     stderr=subprocess.STDOUT, env=env, cwd="/")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, text: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            line = next((ln for ln in self.log().splitlines() if text in ln), None)
            if line is not None:
                return line
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log()[-3000:]
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._f.close()


def _scheduling(pid: int) -> set[tuple[int, int]]:
    """{(policy, priority)} over every thread of process ``pid``."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add((os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority))
        except ProcessLookupError:
            pass
    return out


#: VmLck of a process whose memory is locked (every mapping: the size of the address space, GiB here) and of
#: one whose is not (a page or two some library locks itself), KiB.
LOCKED_KIB, UNLOCKED_KIB = 64 << 10, 1 << 10


def _locked_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(ln for ln in f if ln.startswith("VmLck:")).split()[1])


@needs_permission
def test_realtime_on_gives_every_thread_sched_fifo_and_locked_memory_and_workers_normal_priority(tmp_path):
    server_ep, sim_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    procs = []
    try:
        serve = _Proc(tmp_path / "serve.log", "serve", "--realtime", "on", "--listen", server_ep, "--scene-name", "rt")
        procs.append(serve)
        sim = _Proc(tmp_path / "sim.log", "sim", "--realtime", "on", "--no-truth", "--listen", sim_ep, "--connect",
                    server_ep, "--scene-name", "rt")
        procs.append(sim)
        # control has no flag of its own yet: the environment variable every flag has
        control = _Proc(tmp_path / "control.log", "control", "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect",
                        server_ep, "--connect", sim_ep, "--scene-name", "rt", env={"CLEARANCE_REALTIME": "on"})
        procs.append(control)
        lines = {"serve": serve.wait_for("listening on"), "sim": sim.wait_for("clearance sim: robot"),
                 "control": control.wait_for("clearance control: real-time")}
        assert "real-time on: SCHED_FIFO 20, memory locked" in lines["serve"], lines["serve"]
        assert "real-time on: SCHED_FIFO 30, memory locked" in lines["sim"], lines["sim"]
        assert lines["control"].endswith("clearance control: real-time on: SCHED_FIFO 40, memory locked"), lines
        for name, p, prio in (("serve", serve, 20), ("sim", sim, 30), ("control", control, 40)):
            assert _scheduling(p.proc.pid) == {(os.SCHED_FIFO, prio)}, (name, _scheduling(p.proc.pid))
            assert _locked_kib(p.proc.pid) >= LOCKED_KIB, (name, _locked_kib(p.proc.pid))
        # a brute-force query starts the slow lane's worker: a process of long numpy calls, at normal priority
        q = subprocess.run([sys.executable, "-m", "clearance.client.cli", "query", "--connect", server_ep,
                            "--scene-name", "rt", "--robot", "crane", "--q", "0,0,0,0", "--method", "brute",
                            "--timeout-s", "30"], capture_output=True, text=True, timeout=60)
        assert q.returncode == 0, q.stderr
        worker = int(serve.wait_for("slow lane: worker pid").split("worker pid ")[1].split()[0])
        assert _scheduling(worker) == {(os.SCHED_OTHER, 0)}
        assert _scheduling(serve.proc.pid) == {(os.SCHED_FIFO, 20)}  # the thread that started it: restored
    finally:
        for p in procs:
            p.stop()


def test_realtime_off_leaves_the_process_as_it_was_started(tmp_path):
    serve = _Proc(tmp_path / "serve.log", "serve", "--empty", "--realtime", "off", "--listen",
                  f"tcp/127.0.0.1:{free_port()}")
    try:
        line = serve.wait_for("listening on")
        assert "real-time off (normal priority)" in line, line
        assert _scheduling(serve.proc.pid) == {(os.SCHED_OTHER, 0)} and _locked_kib(serve.proc.pid) < UNLOCKED_KIB
    finally:
        serve.stop()


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root and setpriv to run the server as an unprivileged user")
def test_where_not_permitted_auto_says_why_and_on_is_one_bare_line(tmp_path):
    nobody = ("setpriv", "--reuid=65534", "--regid=65534", "--clear-groups")
    on = subprocess.run([*nobody, sys.executable, "-m", "clearance.client.cli", "serve", "--empty", "--realtime", "on",
                         "--listen", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60,
                        cwd="/")
    assert on.returncode == 1 and len(on.stderr.splitlines()) == 1, on.stderr
    assert on.stderr.startswith("clearance serve: cannot start: --realtime on: SCHED_FIFO not permitted (needs root"), \
        on.stderr
    auto = _Proc(tmp_path / "auto.log", "serve", "--empty", "--listen", f"tcp/127.0.0.1:{free_port()}", prefix=nobody)
    try:
        line = auto.wait_for("listening on")
        assert "real-time auto: normal priority, SCHED_FIFO not permitted" in line and "memory not locked" in line, line
        assert _scheduling(auto.proc.pid) == {(os.SCHED_OTHER, 0)}
    finally:
        auto.stop()
