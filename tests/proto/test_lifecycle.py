"""The shared process lifecycle (proto/lifecycle.py)."""
from __future__ import annotations

import gc
import logging
import threading

from clearance.proto.lifecycle import Lifecycle


class _Proc(Lifecycle):
    _log = logging.getLogger("test")

    def __init__(self, fail: bool = False) -> None:
        self.should_exit = threading.Event()
        self.fail = fail
        self.frozen_while_serving = None
        self.shut = 0

    def startup(self) -> None:
        self.junk = [[i] for i in range(1000)]  # start-up objects
        if self.fail:
            raise OSError("port taken")

    def serve_forever(self) -> None:
        self.frozen_while_serving = gc.get_freeze_count()

    def shutdown(self) -> None:
        self.shut += 1


def test_startup_objects_are_frozen_out_of_the_collector_before_serving():
    gc.unfreeze()
    try:
        p = _Proc()
        p.install_signal_handlers = lambda: None  # not the main thread's business in a test
        assert p.run() == 0
        assert p.frozen_while_serving >= 1000 and p.shut == 1
    finally:
        gc.unfreeze()


def test_a_failed_startup_is_exit_code_1_and_still_shuts_down():
    p = _Proc(fail=True)
    p.install_signal_handlers = lambda: None
    assert p.run() == 1 and p.shut == 1 and p.frozen_while_serving is None


class _Noisy(_Proc):
    """Its shutdown logs what the real ones log (undeclares at debug); a summary for the stopped line."""

    def shutdown(self) -> None:
        super().shutdown()
        self._log.debug("undeclared")

    def stop_summary(self) -> str:
        return " after 3 cycles"


def test_a_failed_startup_is_exactly_one_bare_line_without_a_stopped_line_after_it(caplog, capsys):
    import zenoh

    p = _Noisy(fail=True)
    p.install_signal_handlers = lambda: None
    p.process_name = "clearance test"
    with caplog.at_level(logging.INFO, logger="test"):
        assert p.run() == 1
    # the bare line on stderr (no time, level or logger name), and no log record at INFO or above
    assert capsys.readouterr().err == "clearance test: cannot start: OSError: port taken\n"
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO] == []
    # an error of a dependency: its source locations are cut (e.g. Zenoh's Rust build paths)
    q = _Noisy()
    q.install_signal_handlers = lambda: None
    q.process_name = "clearance test"

    def boom() -> None:
        raise zenoh.ZError("invalid port value at /root/.cargo/git/checkouts/zenoh-x/io/zenoh-link-commons/src/lib.rs:62.")

    q.startup = boom
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="test"):
        assert q.run() == 1
    assert capsys.readouterr().err == "clearance test: cannot start: ZError: invalid port value\n"
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO] == []


def test_a_clean_run_ends_with_one_stopped_line_with_the_summary(caplog):
    gc.unfreeze()
    try:
        p = _Noisy()
        p.install_signal_handlers = lambda: None
        p.process_name = "clearance test"
        with caplog.at_level(logging.INFO, logger="test"):
            assert p.run() == 0
        assert [r.getMessage() for r in caplog.records] == ["clearance test: stopped after 3 cycles"]
    finally:
        gc.unfreeze()


# ------------------------------------------------------------------ --realtime (the plan; applied in a child)
REALTIME_CHILD = r"""
import json, os, sys, threading
from clearance.proto.lifecycle import Realtime, at_normal_priority
rt = Realtime.plan(sys.argv[1], 20)
rt.apply()
ev = threading.Event()
threading.Thread(target=ev.wait, daemon=True).start()  # a thread started after apply
child = None
if sys.argv[2] == "spawn":  # a child process started inside at_normal_priority
    import subprocess
    with at_normal_priority():
        out = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"], capture_output=True,
                             text=True, check=True).stdout
    child = int(out)
tasks = os.listdir("/proc/self/task")
pol = sorted({os.sched_getscheduler(int(t)) for t in tasks})
prio = sorted({os.sched_getparam(int(t)).sched_priority for t in tasks})
lck = int(next(ln for ln in open("/proc/self/status") if ln.startswith("VmLck:")).split()[1])
print(json.dumps({"words": rt.words(), "policies": pol, "priorities": prio, "threads": len(tasks), "child": child,
                  "main_after": os.sched_getscheduler(0), "vmlck_kib": lck}))
"""


def _realtime_child(mode: str, *prefix: str, spawn: bool = True) -> dict:
    import json
    import subprocess
    import sys

    r = subprocess.run([*prefix, sys.executable, "-c", REALTIME_CHILD, mode, "spawn" if spawn else "-"],
                       capture_output=True, text=True, timeout=60, cwd="/")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _fifo_permitted() -> bool:
    from clearance.proto.lifecycle import _fifo_refusal, _memlock_refusal

    return _fifo_refusal(20) is None and _memlock_refusal() is None


def test_realtime_off_changes_nothing_and_says_so():
    from clearance.proto.lifecycle import Realtime

    rt = Realtime.plan("off", 20)
    assert (rt.priority, rt.lock_memory) == (None, False)
    assert rt.words() == "real-time off (normal priority)"


def test_a_realtime_mode_that_is_none_is_refused_naming_the_choices():
    import pytest

    from clearance.proto.errors import ClearanceError
    from clearance.proto.lifecycle import Realtime

    with pytest.raises(ClearanceError, match=r"--realtime: expected one of auto, on, off, got 'yes'"):
        Realtime.plan("yes", 20)


def test_realtime_auto_puts_every_thread_under_sched_fifo_and_locks_memory_where_permitted():
    import os

    import pytest

    if not _fifo_permitted():
        pytest.skip("SCHED_FIFO or mlockall not permitted on this machine")
    got = _realtime_child("auto")
    assert got["words"] == "real-time auto: SCHED_FIFO 20, memory locked"
    # every thread, the one started after apply too; the child started inside at_normal_priority is not
    assert got["policies"] == [os.SCHED_FIFO] and got["priorities"] == [20] and got["threads"] >= 2, got
    assert got["child"] == os.SCHED_OTHER and got["main_after"] == os.SCHED_FIFO, got
    assert got["vmlck_kib"] >= 64 << 10, got  # every mapping locked (as it is touched)
    assert _realtime_child("off")["policies"] == [os.SCHED_OTHER]


def test_realtime_auto_where_not_permitted_runs_at_normal_priority_and_says_why():
    import os
    import shutil

    import pytest

    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root and setpriv to run a child as an unprivileged user")
    nobody = ("setpriv", "--reuid=65534", "--regid=65534", "--clear-groups")
    got = _realtime_child("auto", *nobody, spawn=False)
    assert got["words"].startswith("real-time auto: normal priority, SCHED_FIFO not permitted (needs root"), got
    assert "memory not locked (RLIMIT_MEMLOCK" in got["words"], got
    assert got["policies"] == [os.SCHED_OTHER] and got["vmlck_kib"] < 1 << 10, got


def test_a_process_whose_start_line_does_not_say_its_realtime_logs_it_in_a_line_of_its_own(caplog, monkeypatch):
    monkeypatch.setenv("CLEARANCE_REALTIME", "off")  # the plan without changing this test process
    gc.unfreeze()
    try:
        p = _Noisy()
        p.install_signal_handlers = lambda: None
        p.process_name = "clearance control"
        with caplog.at_level(logging.INFO, logger="test"):
            assert p.run() == 0
        assert [r.getMessage() for r in caplog.records] == ["clearance control: real-time off (normal priority)",
                                                            "clearance control: stopped after 3 cycles"]
    finally:
        gc.unfreeze()


def test_a_bad_realtime_mode_is_a_one_line_startup_error(capsys, monkeypatch):
    monkeypatch.setenv("CLEARANCE_REALTIME", "always")
    p = _Noisy()
    p.install_signal_handlers = lambda: None
    p.process_name = "clearance sim"
    assert p.run() == 1
    assert capsys.readouterr().err == ("clearance sim: cannot start: --realtime: expected one of auto, on, off, "
                                       "got 'always'\n")


# ------------------------------------------------------------------ one-shot commands
def test_one_shot_commands_turn_request_and_transport_errors_into_one_line_and_exit_code_1(capsys):
    import pytest
    import zenoh

    from clearance.proto.errors import NoServer, TransportError
    from clearance.proto.lifecycle import one_shot

    def failing(exc):
        @one_shot("clearance test")
        def run(args) -> int:
            raise exc
        return run

    assert failing(TransportError("--connect tcp/127.0.0.1:99999: port 99999 is not a number"))(None) == 1
    assert capsys.readouterr().err == ("clearance test: TransportError: --connect tcp/127.0.0.1:99999: port 99999 is "
                                       "not a number\n")
    assert failing(NoServer("no server answered on clearance/x/v1/objects"))(None) == 1
    assert capsys.readouterr().err == "clearance test: NoServer: no server answered on clearance/x/v1/objects\n"
    assert failing(zenoh.ZError("Timeout at /root/.cargo/x/src/lib.rs:12."))(None) == 1
    assert capsys.readouterr().err == "clearance test: ZError: Timeout\n"
    with pytest.raises(KeyError):  # a bug keeps its traceback
        failing(KeyError("bug"))(None)
