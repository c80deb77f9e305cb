"""The lifecycle every long-running clearance process shares (uvicorn style).

start-up, serve until SIGINT / SIGTERM (the handlers only set a flag), shut
down, one ``<process>: stopped`` line; a start-up failure is exactly one log
line (``<process>: cannot start: <what is wrong>``, no source path of a
dependency) and exit code 1, never a traceback, nor a ``stopped`` line after it.
What start-up built is frozen out of the garbage collector before serving;
a real-time loop collects in its slack time (SlackGC).
"""
from __future__ import annotations

import gc
import logging
import os
import signal
import subprocess
import sys
import threading
from typing import Any, Callable

from clearance.proto.errors import ClearanceError
from clearance.proto.session import clean_message

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def realtime_preexec(priority: int | None) -> Callable[[], None] | None:
    """A ``preexec_fn`` putting a child process under SCHED_FIFO at ``priority`` (None: none);
    where that is not permitted the child runs at normal priority."""
    if priority is None:
        return None

    def apply() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (PermissionError, OSError, AttributeError):
            pass
    return apply


def realtime_permitted() -> bool:
    """True when a child process may use SCHED_FIFO here (root, or the rtprio limit); tried in a
    child, nothing changes in this process."""
    try:
        r = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"],
                           capture_output=True, timeout=10)
        return r.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for a loopback endpoint of a process the caller starts)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_log(path: Any, text: str, proc: subprocess.Popen, timeout_s: float) -> None:
    """Wait until the log file ``path`` of the child ``proc`` holds ``text`` (e.g. "listening on");
    RuntimeError naming the file, the exit code and the log's tail when the child exits or the
    time is up."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        with open(path, "rb") as f:
            log = f.read().decode(errors="replace")
        if text in log:
            return
        if proc.poll() is not None or time.monotonic() > deadline:
            why = f"exited ({proc.returncode})" if proc.poll() is not None else f"not ready within {timeout_s} s"
            raise RuntimeError(f"{os.path.basename(str(path))}: no {text!r}, {why}:\n{log[-2000:]}")
        time.sleep(0.05)


def configure_logging(level: str) -> None:
    """The log setup every long-running clearance process shares: one line per record on stderr."""
    logging.basicConfig(level=level, stream=sys.stderr, format=LOG_FORMAT)


class Lifecycle:
    """Mixin: subclasses set ``process_name`` and ``_log`` and define
    ``startup()``, ``serve_forever()`` (until ``should_exit`` is set) and
    ``shutdown()`` (safe to call after a partial start-up; it logs no
    ``stopped`` line: ``run`` does, with ``stop_summary()``)."""

    process_name = "clearance"
    _log = logging.getLogger("clearance")
    should_exit: threading.Event

    def install_signal_handlers(self) -> None:
        def on_signal(signum: int, frame: Any) -> None:
            self._log.info("%s: %s received, shutting down", self.process_name, signal.Signals(signum).name)
            self.should_exit.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

    def run(self) -> int:
        """Start, serve, shut down; the process exit code (0, or 1 when it cannot start)."""
        self.install_signal_handlers()
        try:
            self.startup()  # type: ignore[attr-defined]
        except Exception as exc:  # a bad scene / point file, a taken port, a bad Zenoh config...
            # ClearanceErrors (SceneError, TransportError, ...) already name the file / flag and the field.
            what = str(exc) if isinstance(exc, ClearanceError) else clean_message(f"{type(exc).__name__}: {exc}")
            self._log.error("%s: cannot start: %s", self.process_name, what)
            self._log.debug("start-up failure", exc_info=True)
            try:
                self.shutdown()  # type: ignore[attr-defined]  # an open session would keep the process alive
            except Exception:
                self._log.debug("shutdown after a failed start-up", exc_info=True)
            return 1
        # Start-up objects (scene, indexes, modules: ~60k in the server) leave the
        # collector's generations: a full collection over them took 10-16 ms,
        # longer than a control period, at an allocation nobody chose. What the
        # serving loop allocates is still collected.
        gc.collect()
        gc.freeze()
        try:
            self.serve_forever()  # type: ignore[attr-defined]
        finally:
            self.shutdown()  # type: ignore[attr-defined]
            self._log.info("%s: stopped%s", self.process_name, self.stop_summary())
        return 0

    def stop_summary(self) -> str:
        """Appended to the ``stopped`` line (e.g. " after 4200 cycles, ..."); empty by default."""
        return ""


class SlackGC:
    """Garbage collection in a loop's slack time instead of at random allocations.

    The automatic collector is disabled; ``idle(time_left_s)`` collects the young
    generation when at least ``min_slack_s`` remain before the next tick, the
    middle one every ``mid_every`` such calls. Start-up objects are frozen out
    of the generations, so nothing old is ever scanned inside the loop.
    """

    def __init__(self, min_slack_s: float = 0.003, mid_every: int = 50) -> None:
        gc.collect()
        gc.freeze()
        gc.disable()
        self.min_slack_s = min_slack_s
        self.mid_every = mid_every
        self._n = 0

    def idle(self, time_left_s: float) -> None:
        if time_left_s < self.min_slack_s:
            return
        self._n += 1
        gc.collect(1 if self._n % self.mid_every == 0 else 0)

    def close(self) -> None:
        gc.enable()
