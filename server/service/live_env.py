"""Live environment: scan lines streamed over Zenoh, rebuilt into a cloud and swapped in at a fixed rate.

Key ``clearance/<scene>/v1/scan/<cloud>`` (Zenoh put / subscriber, not a
query): each sample is one ScanLineMessage (msgpack or JSON). The server
turns the ranges into world points through the scanner's mounting pose, crops
them, removes the crane's own points at the line's joint state, and keeps the
newest line per encoder-angle bin (so one full sweep replaces the last; a box
that moved is seen where the scanner passes it again). At ``rate_hz`` the
kept lines are downsampled into the environment cloud and swapped in with
``DistanceEngine.put_cloud`` (atomic: a query sees the old or the new cloud,
never a mix). Its index is built before the swap is announced in the stats.

All work happens on one worker thread, or in a child process (worker
"process", the CLI's default) so that the daemon's GIL only sees the swap;
the Zenoh callback only enqueues the payload. The cloud is not written to the durable store (it is rebuilt from
the stream).

Until the daemon gains the hook, ``python -m clearance.server.service.live_env`` (or
`clearance serve-live`) runs `clearance serve` with it attached; see
LiveServer for the lines the daemon needs.
"""
from __future__ import annotations

import argparse
import logging
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping

from clearance.proto import keys
from clearance.proto.config import command_main
from clearance.proto.errors import ClearanceError, InvalidInput
from clearance.proto.lifecycle import configure_logging
from clearance.proto.messages import ScanLineMessage

if TYPE_CHECKING:
    import numpy as np

# numpy, the codec and the processing are imported where used, so that
# `clearance --help` (which imports every subcommand module) stays quick.
_MSGPACK = "application/msgpack"

log = logging.getLogger("clearance.server.live")

#: Lines queued for the worker at most (about 40 s of a 25 Hz scanner).
INBOX_LINES = 1024
# ------------------------------------------------------------------ the rebuilder
@dataclass(frozen=True)
class LiveConfig:
    """Tunables of the live environment.

    cloud : the engine cloud it owns (world frame). rate_hz : rebuilds per second
        (only when new lines came). spacing_m : minimum spacing of the cloud.
    crop : region kept (a cloudproc.Crop); None = the paper's working area.
    self_padding_m : padding of the robot's self-filter (selffilter.py; None: 0.1 m for a DH crane, 0.03 m for a
        URDF robot).
    bin_rad : lines whose encoder angles fall into one bin of this width replace
        each other (about the shaft's step between lines).
    max_age_s : lines older than this behind the newest line (by t_s) are
        dropped at a rebuild; None keeps them until replaced.
    worker : "thread" (processing on a thread of this process) or "process" (in
        a child process: the daemon's GIL, and so the distance queries, only
        see the swap).
    speed_bound_m_s : how fast the sensed obstacles can move, m/s: the cloud's speed bound, which
        the server reports per pair (server.service.speeds); default ISO 13855's walking speed.
    """

    cloud: str = "environment"
    rate_hz: float = 1.0
    spacing_m: float = 0.03
    crop: Any = None
    self_padding_m: float | None = None
    bin_rad: float = math.radians(0.2)
    max_age_s: float | None = None
    worker: str = "thread"
    speed_bound_m_s: float = 1.6  # proto.messages.LIVE_SPEED_BOUND_M_S (not imported here: a quick --help)

    def __post_init__(self) -> None:
        from clearance.proto.checks import check_name

        check_name(self.cloud, "live cloud name")
        if self.worker not in ("thread", "process"):
            raise InvalidInput(f"LiveConfig.worker: expected 'thread' or 'process', got {self.worker!r}")
        if self.crop is None:
            from clearance.server.scan.cloudproc import Crop

            object.__setattr__(self, "crop", Crop())
        from clearance.proto.checks import check_speed

        check_speed(self.speed_bound_m_s, "LiveConfig.speed_bound_m_s")
        for k in ("rate_hz", "spacing_m", "bin_rad"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InvalidInput(f"LiveConfig.{k}: expected a finite number > 0, got {v!r}")


@dataclass
class LiveStats:
    """Counters: lines accepted / refused / dropped (inbox full), rebuilds, the last rebuild's points and seconds, the cloud version."""

    lines: int = 0
    refused: int = 0
    dropped: int = 0
    rebuilds: int = 0
    points_in: int = 0
    n_points: int = 0
    last_rebuild_s: float = math.nan
    version: int = 0
    swapped_at: float = math.nan  # time.monotonic() of the last swap


class LiveEnvironment:
    """Receives scan lines, keeps the newest per encoder bin, swaps a rebuilt cloud into ``engine``.

    engine : the DistanceEngine. robots : robot name -> the scene's robot (a CraneModel or a UrdfRobot), for the
    self-filter of lines that name a robot. Call ``start()`` for the worker
    thread (or drive ``add`` / ``rebuild`` by hand in tests), ``attach(session,
    scene)`` to subscribe on Zenoh, ``close()`` to stop.
    """

    def __init__(self, engine: Any, config: LiveConfig | None = None, *, robots: Mapping[str, Any] | None = None,
                 on_swap: Callable[[Any], None] | None = None, filters: Mapping[str, Any] | None = None) -> None:
        self.engine = engine
        self.config = config if config is not None else LiveConfig()
        self.robots = dict(robots or {})
        self.on_swap = on_swap
        self.stats = LiveStats()
        self._bins: dict[int, tuple[float, Any]] = {}  # bin -> (t_s, points_world (m, 3))
        self._newest_t = -math.inf
        self._dirty = False
        self._filters: dict[str, Any] = dict(filters or {})  # robot -> selffilter.SelfFilter
        self._inbox: queue.Queue = queue.Queue(maxsize=INBOX_LINES)
        self._stop = threading.Event()
        self._got_none = False
        self._thread: threading.Thread | None = None
        self._sub: Any = None

    # -------------------------------------------------------------- input
    def add(self, msg: ScanLineMessage) -> int:
        """Process one line now (convert, crop, self-filter, keep); returns the points kept from it."""
        from clearance.server.scan.scanner import message_points_world

        p = message_points_world(msg)
        self.stats.points_in += len(p)
        p = self.config.crop.apply(p)
        if msg.robot is not None:
            model = self.robots.get(msg.robot, self._filters.get(msg.robot))
            if model is None:
                raise InvalidInput(f"scan line: no robot named {msg.robot!r} for the self-filter; known: {sorted(self.robots)}")
        if msg.robot is not None and len(p):
            p = self._filter(msg.robot).apply(p, msg.q)
        b = int(math.floor(msg.encoder_rad / self.config.bin_rad))
        self._bins[b] = (msg.t_s, p)
        self._newest_t = max(self._newest_t, msg.t_s)
        self._dirty = True
        self.stats.lines += 1
        return len(p)

    def _filter(self, robot: str) -> Any:
        """The robot's SelfFilter (selffilter.py: any served robot), built on first use."""
        sf = self._filters.get(robot)
        if sf is None:
            from clearance.server.scan.selffilter import SelfFilter, default_padding_m

            model = self.robots[robot]
            pad = default_padding_m(model) if self.config.self_padding_m is None else self.config.self_padding_m
            sf = self._filters[robot] = SelfFilter(model, padding_m=pad)
        return sf

    def submit(self, payload: bytes, fmt: str = _MSGPACK) -> None:
        """Queue one encoded line for the worker thread (what the Zenoh callback calls; never blocks).

        A full inbox (the worker far behind) drops the line and counts it.
        """
        try:
            self._inbox.put_nowait((payload, fmt))
        except queue.Full:
            self.stats.dropped += 1

    def _drain(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:  # rebuild on time even while lines keep coming
                return
            try:
                item = self._inbox.get(timeout=left)
            except queue.Empty:
                return
            if item is None:
                self._got_none = True
                return
            try:
                self.add(ScanLineMessage.decode(*item))
            except ClearanceError as exc:
                self.stats.refused += 1
                if self.stats.refused <= 5 or self.stats.refused % 1000 == 0:  # a bad stream: do not flood the log
                    log.warning("scan line refused (%d so far): %s", self.stats.refused, exc)
            except Exception:
                self.stats.refused += 1
                log.exception("scan line failed")

    # -------------------------------------------------------------- output
    def points(self) -> np.ndarray:
        """(n, 3) float64: the kept lines' points, not yet downsampled."""
        import numpy as np

        if self.config.max_age_s is not None:
            old = [b for b, (t, _) in self._bins.items() if t < self._newest_t - self.config.max_age_s]
            for b in old:
                del self._bins[b]
        parts = [p for _, p in self._bins.values() if len(p)]
        return np.concatenate(parts) if parts else np.zeros((0, 3))

    def build(self) -> Any:
        """(n, 3) float64: the kept lines downsampled (None when there are none); no swap."""
        from clearance.server.scan.cloudproc import downsample

        self._dirty = False
        pts = self.points()
        return downsample(pts, self.config.spacing_m) if len(pts) else None

    def swap(self, points_world: Any, build_s: float = math.nan) -> Any:
        """Put ``points_world`` in as the live cloud (atomic) and build its index; returns the new Cloud."""
        from clearance.server.engine.methods import fast

        t0 = time.perf_counter()
        cloud = self.engine.put_cloud(self.config.cloud, points_world, frame="world")
        fast.tree_of(cloud)  # its index now, on this thread, not in the next query
        st = self.stats
        st.rebuilds += 1
        st.n_points = cloud.size
        st.version = cloud.version
        st.last_rebuild_s = build_s + time.perf_counter() - t0
        st.swapped_at = time.monotonic()
        if self.on_swap is not None:
            self.on_swap(cloud)
        return cloud

    def rebuild(self) -> Any:
        """Downsample the kept lines and swap the cloud in; returns the new Cloud (None when empty)."""
        t0 = time.perf_counter()
        pts = self.build()
        return None if pts is None else self.swap(pts, time.perf_counter() - t0)

    # -------------------------------------------------------------- running
    def _ticks(self, on_tick: Callable[[], None]) -> None:
        """Drain the inbox; every 1 / rate_hz seconds call on_tick if new lines came."""
        period = 1.0 / self.config.rate_hz
        next_t = time.monotonic() + period
        while not self._stop.is_set():
            self._drain(max(next_t - time.monotonic(), 0.0))
            if time.monotonic() >= next_t:
                next_t += period
                if next_t < time.monotonic():  # fell behind: do not burst
                    next_t = time.monotonic() + period
                if self._dirty:
                    try:
                        on_tick()
                    except Exception:
                        log.exception("live rebuild of %r failed", self.config.cloud)

    def start(self) -> "LiveEnvironment":
        """Start the worker: a thread, or (config.worker "process") a child process that does all
        the processing, so that this process's GIL only sees the swap."""
        if self._thread is not None:
            return self
        if self.config.worker == "process":
            import multiprocessing as mp

            ctx = mp.get_context("spawn")  # never fork a process holding a Zenoh session
            self._inbox = ctx.Queue(maxsize=INBOX_LINES)
            self._outbox = ctx.Queue()
            # the child gets each robot's self-filter (picklable: its pieces and kinematics), not the robot
            filters = {name: self._filter(name) for name in self.robots}
            self._proc = ctx.Process(target=_process_main, args=(self._inbox, self._outbox, self.config, filters),
                                     name="clearance-live-worker", daemon=True)
            self._proc.start()
            target = self._receive
        else:
            target = lambda: self._ticks(self.rebuild)  # noqa: E731
        self._thread = threading.Thread(target=target, name="clearance-live", daemon=True)
        self._thread.start()
        return self

    def _receive(self) -> None:
        """Process mode: swap in each cloud the child sends."""
        while True:
            try:
                item = self._outbox.get()
            except (EOFError, OSError):
                return
            if item is None:
                return
            pts, build_s, counts = item
            for k, v in counts.items():
                setattr(self.stats, k, v)
            try:
                self.swap(pts, build_s)
            except Exception:
                log.exception("live swap of %r failed", self.config.cloud)

    def attach(self, session: Any, scene: str) -> "LiveEnvironment":
        """Subscribe to ``scan_key(scene, config.cloud)`` on an open Zenoh session and start."""
        from clearance.proto import codec

        def on_sample(sample: Any) -> None:
            self.submit(sample.payload.to_bytes(), codec.format_of(sample.encoding))

        self._sub = session.declare_subscriber(keys.scan(scene, self.config.cloud), on_sample)
        log.info("live environment: cloud %r from %s at %g Hz, spacing %g m", self.config.cloud,
                 keys.scan(scene, self.config.cloud), self.config.rate_hz, self.config.spacing_m)
        return self.start()

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
            self._sub = None
        self._stop.set()
        # The stop sentinel must reach the worker even when the inbox is full (a fast
        # scan stream): no new lines come (unsubscribed) and the worker keeps draining,
        # so wait for room. A dropped sentinel left the child process blocked on its
        # inbox until the 5 s join timeout and a terminate.
        try:
            self._inbox.put(None, timeout=5.0)
        except queue.Full:
            log.warning("live environment: the worker did not take the stop signal within 5 s")
        proc = getattr(self, "_proc", None)
        if proc is not None:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5.0)
            self._outbox.put(None)  # ends the receiver
            self._proc = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


def _process_main(inbox: Any, outbox: Any, config: LiveConfig, filters: Mapping[str, Any]) -> None:
    """The child of process mode: lines in, downsampled clouds (with the counters) out."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    live = LiveEnvironment(None, config, filters=filters)
    live._inbox = inbox
    fields = ("lines", "refused", "dropped", "points_in")

    def tick() -> None:
        t0 = time.perf_counter()
        pts = live.build()
        if pts is not None:
            outbox.put((pts, time.perf_counter() - t0, {k: getattr(live.stats, k) for k in fields}))

    orig_drain = live._drain

    def drain(timeout_s: float) -> None:
        orig_drain(timeout_s)
        if live._got_none:
            live._stop.set()

    live._drain = drain  # type: ignore[method-assign]
    live._ticks(tick)


# ------------------------------------------------------------------ the daemon with the hook
def live_config_from_args(args: argparse.Namespace) -> LiveConfig:
    from clearance.server.model.scenario import WorkingArea
    from clearance.server.scan.cloudproc import Crop

    crop = Crop() if not args.live_no_crop else Crop(area=None)
    if args.live_area is not None:
        r0, r1, half = (float(x) for x in args.live_area.split(","))
        crop = Crop(WorkingArea(r0, r1, math.radians(half)))
    return LiveConfig(cloud=args.live_cloud, rate_hz=args.live_rate_hz, spacing_m=args.live_spacing_m, crop=crop,
                      worker=args.live_worker, speed_bound_m_s=args.live_speed_bound_m_s)


def _server_class() -> type:
    from clearance.server.service.daemon import Server

    class LiveServer(Server):
        """`clearance serve` plus a LiveEnvironment: these are the lines the daemon needs."""

        process_name = "clearance serve-live"

        def __init__(self, config: Any, live: LiveConfig, **kw: Any) -> None:
            super().__init__(config, **kw)
            self.live_config = live
            self.live: LiveEnvironment | None = None

        def startup(self) -> None:
            super().startup()
            robots = getattr(self.service.scene, "robots", None) or {}
            # before its first swap: every pair of the live cloud is answered with its speed bound
            self.service.speeds.declare(self.live_config.cloud, self.live_config.speed_bound_m_s)
            self.live = LiveEnvironment(self.service.engine, self.live_config, robots=robots)
            self.live.attach(self.session, self.service.scene_name)

        def shutdown(self) -> None:
            if self.live is not None:
                self.live.close()
                self.live = None
            super().shutdown()

    return LiveServer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clearance.server.service.daemon import add_arguments as add_serve_arguments

    add_serve_arguments(parser)
    g = parser.add_argument_group("live environment (scan lines over Zenoh)")
    g.add_argument("--live-cloud", default="environment", help="the cloud rebuilt from the scan stream (default environment)")
    g.add_argument("--live-rate-hz", type=float, default=1.0, help="rebuilds per second (default 1)")
    g.add_argument("--live-spacing-m", type=float, default=0.03, help="minimum spacing of the rebuilt cloud (default 0.03)")
    g.add_argument("--live-area", metavar="R_MIN,R_MAX,HALF_DEG", default=None,
                   help="crop to this annulus sector about the slew axis (default: the paper's 1.8,2.8,45)")
    g.add_argument("--live-worker", choices=("process", "thread"), default="process",
                   help="where the scan processing runs (default process: off the daemon's GIL)")
    g.add_argument("--live-no-crop", action="store_true", help="keep every point (no working-area crop)")
    g.add_argument("--live-speed-bound-m-s", type=float, default=1.6, metavar="M_S",
                   help="how fast the sensed obstacles can move, m/s: reported per pair of the live cloud "
                        "(default 1.6, ISO 13855's walking speed)")


def run(args: argparse.Namespace) -> int:
    from clearance.server.service.daemon import Config

    configure_logging(args.log_level)
    return _server_class()(Config.from_args(args), live_config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance serve-live", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    # Run the importable module's main, so that the worker process (spawned)
    # unpickles clearance.server.service.live_env names, not __main__ ones.
    from clearance.server.service.live_env import main as _main

    sys.exit(_main())
