"""The lifecycle every long-running clearance process shares (uvicorn style).

start-up, serve until SIGINT / SIGTERM (the handlers only set a flag), shut
down, one ``<process>: stopped`` line; a start-up failure is exactly one bare
line on stderr (``<process>: cannot start: <what is wrong>``, no log prefix, no
source path of a dependency) and exit code 1, never a traceback, nor a
``stopped`` line after it. What start-up built is frozen out of the garbage
collector before serving; a real-time loop collects in its slack time (SlackGC).

Real-time priority (``--realtime auto|on|off``, default auto): once started,
every thread of a real-time process (REALTIME_PRIORITY) runs under SCHED_FIFO
at its priority and its memory is locked as it is touched (mlockall), each
where this machine permits it; ``on`` makes a refusal a start-up error, ``off``
leaves the process as it was started (e.g. under ``chrt``). A worker process
started inside ``at_normal_priority`` runs at normal priority. One-shot
commands (query, info, upload, scan) share ``one_shot``: any error of the
request or the transport is one line on stderr and exit code 1.
"""
from __future__ import annotations

import functools
import gc
import logging
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable

from clearance.proto.errors import ClearanceError
from clearance.proto.session import clean_message

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


#: The choices of --realtime.
REALTIME_MODES = ("auto", "on", "off")
#: The real-time processes and their SCHED_FIFO priority, as `clearance demo` gives them: the controller
#: above the simulator above the server (each waits on the one below it only while it sleeps). Every
#: other process (the router, the view, the ROS 2 bridge) runs as it was started.
REALTIME_PRIORITY = {"clearance serve": 20, "clearance serve-live": 20, "clearance sim": 30, "clearance control": 40,
                     "clearance ros2-control": 40}
_CAP_IPC_LOCK = 14  # capability bit: may lock memory beyond RLIMIT_MEMLOCK
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def add_realtime_argument(parser: Any) -> None:
    """--realtime auto|on|off [env CLEARANCE_REALTIME]: the one flag of every real-time process."""
    from clearance.proto.config import env

    parser.add_argument("--realtime", choices=REALTIME_MODES, default=env("realtime", "auto"),
                        help="auto: run under SCHED_FIFO and with locked memory where this machine permits them "
                             "(root, or rtprio / memlock limits), said in the start line; on: the same, and a "
                             "start-up error where not permitted; off: neither (the priority it was started with) "
                             "(default auto) [env CLEARANCE_REALTIME]")


def _policy_words(policy: int, priority: int) -> str:
    names = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    return f"{names[policy]} {priority}" if policy in names else "normal priority"


def _fifo_refusal(priority: int) -> str | None:
    """Why SCHED_FIFO at ``priority`` is not permitted here, in words; None when it is.
    Tried on a thread of its own, which ends: nothing changes in the rest of the process."""
    out: list[str | None] = [None]

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError:
            out[0] = "SCHED_FIFO not permitted (needs root, CAP_SYS_NICE or an rtprio limit: ulimit -r)"
        except (OSError, AttributeError) as exc:
            out[0] = f"SCHED_FIFO not available ({exc})"

    t = threading.Thread(target=probe, name="clearance-realtime-probe")
    t.start()
    t.join()
    return out[0]


def _memlock_refusal() -> str | None:
    """Why locking all memory is not permitted here, in words; None when it is (CAP_IPC_LOCK, or no
    RLIMIT_MEMLOCK): under a finite limit, locking future allocations would make them fail instead."""
    import resource

    try:
        with open("/proc/self/status") as f:
            caps = next((int(line.split()[1], 16) for line in f if line.startswith("CapEff:")), 0)
    except OSError:
        caps = 0
    if caps >> _CAP_IPC_LOCK & 1:
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft == resource.RLIM_INFINITY:
        return None
    return f"memory not locked (RLIMIT_MEMLOCK {soft >> 10} KiB and no CAP_IPC_LOCK: ulimit -l unlimited)"


@dataclass(frozen=True)
class Realtime:
    """What ``--realtime`` gives a process (``plan`` before start-up, ``apply`` after it).

    mode : "auto" | "on" | "off".
    priority : the SCHED_FIFO priority ``apply`` gives every thread; None: the scheduling stays as started.
    started_as : the policy the process was started with, in words ("normal priority", "SCHED_FIFO 50").
    lock_memory : ``apply`` locks all memory, present and future, as it is touched (mlockall with MCL_ONFAULT:
        nothing used is paged out, and nothing unused, e.g. a thread's whole stack, is made resident).
    refused : what auto could not have here, in words.
    """

    mode: str
    priority: int | None
    started_as: str
    lock_memory: bool
    refused: tuple[str, ...] = ()

    @classmethod
    def plan(cls, mode: str, priority: int) -> "Realtime":
        """What ``mode`` gives here; a ClearanceError when it is not a mode, or "on" is not permitted."""
        if mode not in REALTIME_MODES:
            raise ClearanceError(f"--realtime: expected one of {', '.join(REALTIME_MODES)}, got {mode!r}")
        policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK  # the policy, not its flag
        started_as = _policy_words(policy, os.sched_getparam(0).sched_priority)
        if mode == "off":
            return cls(mode, None, started_as, False)
        # already real-time (started under chrt, or by `clearance demo`): keep that priority
        fifo_no = None if policy in (os.SCHED_FIFO, os.SCHED_RR) else _fifo_refusal(priority)
        lock_no = _memlock_refusal()
        refused = tuple(r for r in (fifo_no, lock_no) if r)
        if mode == "on" and refused:
            raise ClearanceError(f"--realtime on: {'; '.join(refused)}")
        keep = policy in (os.SCHED_FIFO, os.SCHED_RR) or fifo_no is not None
        return cls(mode, None if keep else priority, started_as, lock_no is None, refused)

    def apply(self) -> None:
        """SCHED_FIFO on every thread of the process (threads started later inherit it), then mlockall."""
        if self.priority is not None:
            for tid in os.listdir("/proc/self/task"):
                try:
                    os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(self.priority))
                except ProcessLookupError:  # a thread that ended meanwhile
                    pass
        if self.lock_memory:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
                raise ClearanceError(f"--realtime {self.mode}: mlockall: {os.strerror(ctypes.get_errno())}")

    def words(self) -> str:
        """For the start line: "real-time auto: SCHED_FIFO 20, memory locked", "real-time off (normal priority)", ..."""
        if self.mode == "off":
            return f"real-time off ({self.started_as})"
        sched = f"SCHED_FIFO {self.priority}" if self.priority is not None else self.started_as
        if self.priority is None and self.started_as != "normal priority":
            sched += " (as started)"
        parts = [sched, "memory locked" if self.lock_memory else None, *self.refused]
        return f"real-time {self.mode}: " + ", ".join(p for p in parts if p)


class at_normal_priority:
    """``with at_normal_priority(): proc.start()``: the calling thread under SCHED_OTHER meanwhile, so that a
    child process it starts (a worker) does not inherit SCHED_FIFO; the thread's policy is restored after."""

    def __enter__(self) -> "at_normal_priority":
        self._policy, self._param = os.sched_getscheduler(0), os.sched_getparam(0)
        if self._policy != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._policy != os.SCHED_OTHER:
            os.sched_setscheduler(0, self._policy, self._param)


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
    ``stopped`` line: ``run`` does, with ``stop_summary()``).

    The ``--realtime`` mode is ``self.config.realtime`` when the config has one, else
    ``CLEARANCE_REALTIME``, else auto; ``self.realtime`` (planned before ``startup``, applied after
    it) says in words what it gave, for the start line (``realtime_words()``).
    """

    process_name = "clearance"
    _log = logging.getLogger("clearance")
    should_exit: threading.Event
    realtime: Realtime | None = None
    _realtime_said = False

    def install_signal_handlers(self) -> None:
        def on_signal(signum: int, frame: Any) -> None:
            self._log.info("%s: %s received, shutting down", self.process_name, signal.Signals(signum).name)
            self.should_exit.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

    def realtime_mode(self) -> str:
        from clearance.proto.config import env

        mode = getattr(getattr(self, "config", None), "realtime", None)
        return mode if mode is not None else env("realtime", "auto") or "auto"

    def realtime_words(self) -> str:
        """What --realtime gave this process, for its start line ("real-time auto: SCHED_FIFO 20, memory locked")."""
        self._realtime_said = True
        return self.realtime.words() if self.realtime is not None else "real-time off"

    def _start(self) -> None:
        """Plan the real-time priority (a process of REALTIME_PRIORITY), start up, then apply it (start-up
        itself runs at normal priority: building indexes is no real-time work, and must not take a core
        from the machine)."""
        prio = REALTIME_PRIORITY.get(self.process_name)
        self.realtime = None if prio is None else Realtime.plan(self.realtime_mode(), prio)
        self.startup()  # type: ignore[attr-defined]
        if self.realtime is not None:
            self.realtime.apply()
            if not self._realtime_said:  # a start line that does not say it: one line of its own
                self._log.info("%s: %s", self.process_name, self.realtime_words())

    def run(self) -> int:
        """Start, serve, shut down; the process exit code (0, or 1 when it cannot start)."""
        self.install_signal_handlers()
        try:
            self._start()
        except Exception as exc:  # a bad scene / point file, a taken port, a bad Zenoh config...
            # ClearanceErrors (SceneError, TransportError, ...) already name the file / flag and the field.
            what = str(exc) if isinstance(exc, ClearanceError) else clean_message(f"{type(exc).__name__}: {exc}")
            # the bare line, not a log record: it is the process's whole answer (no time, level or logger)
            print(f"{self.process_name}: cannot start: {what}", file=sys.stderr, flush=True)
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


def one_shot(prog: str) -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Decorator of a one-shot command's ``run(args)``: any error of the request, the transport or
    the input (a ClearanceError, a Zenoh error) is one line ``<prog>: <Type>: <what>`` on stderr and
    exit code 1, never a traceback."""

    def wrap(run: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(run)
        def guarded(*args: Any, **kw: Any) -> int:
            try:
                return run(*args, **kw)
            except Exception as exc:
                if not isinstance(exc, ClearanceError) and not type(exc).__module__.startswith("zenoh"):
                    raise  # a bug: its traceback is the report
                what = str(exc) if isinstance(exc, ClearanceError) else clean_message(str(exc))
                print(f"{prog}: {type(exc).__name__}: {what}", file=sys.stderr, flush=True)
                return 1
        return guarded
    return wrap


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
