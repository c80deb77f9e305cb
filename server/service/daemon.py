"""The collision server daemon (`clearance serve`): Config + Server + lifecycle.

Start-up loads the scene, builds its engine, replays the durable store, opens
a Zenoh session, declares one queryable per operation and a liveliness token,
and logs one line saying where it listens. It serves until SIGINT / SIGTERM
(the handlers only set a flag), then undeclares everything, closes the session
and exits 0. Any start-up failure (a bad scene or point file, a taken port, a
bad Zenoh config) is one ``cannot start:`` line naming the file and what is
wrong, and exit code 1.

Threads: each queryable has its own receive loop, so a slow request of one
kind never blocks another kind: the distance loop answers ordinary queries
inline and hands exact / non-default-method queries to a slow lane; cloud puts
(big payloads, store writes) have their own loop. Distance queries are sorted
by their client id into per-client rings as they arrive (server/service/fairqueue.py)
and served round robin: a client that floods the server only ever loses its
own oldest queries (each answered ``busy``), never another client's.
"""
from __future__ import annotations

import argparse
import logging
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from clearance.proto.config import (
    TransportConfig,
    add_log_level_argument,
    add_transport_arguments,
    command_main,
    env,
)
from clearance.proto.errors import Busy, ClearanceError, InvalidInput, PayloadTooLarge
from clearance.proto.lifecycle import Lifecycle, add_realtime_argument, configure_logging
from clearance.proto.messages import DEFAULT_MAX_PAYLOAD_BYTES, METHODS
from clearance.server.service.fairqueue import FairQueue, client_id_of

# Heavier modules (numpy, the engine, Zenoh) are imported when the server starts,
# so that `clearance --help` stays quick.

#: Default cap on a request payload, bytes.

#: Capacity of Zenoh's FIFO in front of the per-client rings (drained before every query served;
#: when full, Zenoh holds the sending link: its queries wait, none is dropped unseen).
DISTANCE_CHANNEL = 1024

log = logging.getLogger("clearance.server")



@dataclass(frozen=True)
class Config:
    """Everything `clearance serve` is told.

    scene_path : scene TOML file; None = the shipped paper scene.
    empty : start with no clouds, pairs or robots (tests, ad-hoc use).
    scene_name : overrides the scene's name in the key expressions.
    store_dir : durable cloud store directory; None = run-time clouds are not kept.
    default_method : distance method of requests that name none.
    max_payload_bytes : larger requests get a payload_too_large error.
    distance_ring : capacity of each client's ring of distance queries (a full
        ring drops that client's oldest query: stale answers are useless at 100 Hz).
    distance_clients : client ids that may hold a ring at once (beyond: the shared one).
    slow_lane : capacity of the queue of exact / non-default-method queries.
    range_m : engine range for an empty scene, metres.
    switch_interval_s : Python's GIL switch interval; short, so a busy thread
        (a big put) yields to the distance loop quickly.
    slow_lane_process : run queries of the numpy methods (paper, brute, fcl) in a
        worker process (server/service/slowlane.py), so their long numpy calls cannot
        hold this process's GIL.
    hot_path : answer the common distance requests by one compiled call
        (server/service/hotpath.py); False (``--no-hot-path``): all take the Python path.
    urdf_path, environment_path, package_paths : ``--urdf``: serve this URDF robot without a
        scene file (scene.urdf_scene), with the points of ``--environment`` as the world cloud.
    """

    scene_path: str | None = None
    empty: bool = False
    scene_name: str | None = None
    store_dir: str | None = None
    transport: TransportConfig = field(default_factory=TransportConfig)
    default_method: str = "fast"
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
    distance_ring: int = 16
    distance_clients: int = 64
    slow_lane: int = 16
    range_m: float = 1.0
    switch_interval_s: float = 0.0005
    slow_lane_process: bool = True
    hot_path: bool = True
    urdf_path: str | None = None
    environment_path: str | None = None
    package_paths: tuple[str, ...] = ()
    realtime: str = "auto"

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "Config":
        return cls(
            scene_path=args.scene,
            empty=args.empty,
            scene_name=args.scene_name,
            store_dir=args.store,
            transport=TransportConfig.from_args(args),
            default_method=args.default_method,
            max_payload_bytes=args.max_payload_mib * 1024 * 1024,
            range_m=args.range_m,
            slow_lane_process=not args.slow_lane_in_process,
            hot_path=not args.no_hot_path,
            urdf_path=args.urdf,
            environment_path=args.environment,
            package_paths=tuple(args.package_path or ()),
            realtime=args.realtime,
        )


def load_scene(path: str | None) -> Any:
    """The Scene of ``path`` (None = the shipped paper scene)."""
    from clearance.server import (
        scene as scene_mod,  # the scene loader lives beside the engine
    )

    return scene_mod.load_scene(path)


def open_store(path: str) -> Any:
    """The CloudStore of ``--store DIR`` (made when missing); InvalidInput naming the flag when DIR is a file,
    cannot be made, or is not writable."""
    from pathlib import Path

    from clearance.server.service.store import CloudStore

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InvalidInput(f"--store {path}: expected a directory (the durable cloud store; made when missing), "
                           "got a file")
    try:
        store = CloudStore(p)
    except OSError as exc:
        raise InvalidInput(f"--store {path}: cannot make the directory: {(exc.strerror or str(exc)).lower()}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise InvalidInput(f"--store {path}: expected a directory this process may write, got a read-only one")
    return store


def urdf_scene_of(cfg: Config) -> Any:
    """The scene of ``--urdf`` (scene.urdf_scene): refused beside --scene or --empty (one scene per server)."""
    from clearance.server.scene import urdf_scene

    if cfg.scene_path is not None or cfg.empty:
        raise InvalidInput(f"--urdf {cfg.urdf_path}: give --urdf, --scene or --empty, not two of them")
    return urdf_scene(cfg.urdf_path, environment=cfg.environment_path, package_paths=cfg.package_paths,
                      range_m=cfg.range_m)


def client_flags(listen: Any, scene: str) -> str:
    """The flags a client on another process gives to reach a server listening on ``listen`` with scene
    ``scene`` (an unspecified address, 0.0.0.0 or [::], is this host's name or address)."""
    connect = []
    for e in listen or ():
        proto, _, addr = str(e).partition("/")
        host, _, port = addr.rpartition(":")
        if host in ("0.0.0.0", "[::]"):
            addr = f"<this host>:{port}"
        connect.append(f"--connect {proto}/{addr}")
    return " ".join([*connect[:1], f"--scene-name {scene}"])


class Server(Lifecycle):
    """The daemon. Give ``engine`` (and optionally ``scene``) to serve a prepared engine."""

    process_name = "clearance serve"
    _log = log

    def __init__(self, config: Config, *, engine: Any = None, scene: Any = None) -> None:
        self.config = config
        self._engine = engine
        self._scene = scene
        self.should_exit = threading.Event()
        self.started = threading.Event()
        self.service: Any = None
        self.session: Any = None
        self._declared: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._slow: queue.Queue = queue.Queue(maxsize=config.slow_lane)
        self._fair: FairQueue = FairQueue(config.distance_ring, config.distance_clients)
        self._drop_logged: dict[str, tuple[float, int]] = {}  # client -> (when, dropped count) last logged

    # -------------------------------------------------------------- startup
    def _build_service(self) -> Any:
        from clearance.server.engine import DistanceEngine
        from clearance.server.service.handlers import Service

        cfg = self.config
        scene, engine = self._scene, self._engine
        if engine is None:
            if cfg.urdf_path is not None:  # a URDF robot without a scene file
                scene = urdf_scene_of(cfg)
                engine = DistanceEngine.of_scene(scene)
            elif cfg.environment_path is not None or cfg.package_paths:
                raise InvalidInput("--environment and --package-path go with --urdf")
            elif cfg.empty:
                engine = DistanceEngine(cfg.range_m)
            else:
                scene = load_scene(cfg.scene_path)
                engine = DistanceEngine.of_scene(scene)
        name = cfg.scene_name or getattr(scene, "name", None) or ("empty" if cfg.empty else "paper")
        store = open_store(cfg.store_dir) if cfg.store_dir else None
        svc = Service(engine, scene_name=name, scene=scene, store=store, default_method=cfg.default_method,
                      max_payload_bytes=cfg.max_payload_bytes, hot_path=cfg.hot_path)
        svc.restore()
        svc.warm_up(None)  # build every index before the first query
        return svc

    def startup(self) -> None:
        import zenoh

        from clearance.proto import keys
        from clearance.proto.session import build_config, open_session
        from clearance.proto.sessionlog import watch_refusals, watch_sessions

        sys.setswitchinterval(self.config.switch_interval_s)
        # the flags first (a bad endpoint or config file fails at once, before the scene loads)
        watch_refusals(build_config(self.config.transport, role="server"), log)
        self.service = svc = self._build_service()
        if self.config.slow_lane_process:
            from clearance.server.service.slowlane import SlowLane

            svc.slow_engine = SlowLane(svc.engine)  # its worker starts with the first slow query
            if self.config.urdf_path is None and not self.config.empty:  # robots from the scene file
                from clearance.server.service.planlane import PlanLane

                svc.plan_lane = PlanLane(svc.engine, self.config.scene_path)  # started by the first plan
        self.session = open_session(self.config.transport, role="server")
        self._declared.append(watch_sessions(self.session, log))
        name = svc.scene_name
        fifo = zenoh.handlers.FifoChannel
        # distance: a FIFO inside Zenoh (Rust side: no Python on Zenoh's receive thread, no Python
        # wake-up between threads), drained by the distance loop into per-client rings before each
        # query it serves (fair service, _distance_loop). Sorting on Zenoh's receive thread instead
        # (a direct Callback) cost ~0.1-0.15 ms of every round trip at 100 Hz (the hand-off between
        # two Python threads) and p99 +0.4 ms when the receive thread also answered.
        sort = fifo(DISTANCE_CHANNEL)
        plan = [
            ("distance", keys.distance(name), sort),
            ("distance_batch", keys.distance_batch(name), fifo(16)),  # its own loop: a long batch delays no query
            ("motion_check", keys.motion_check(name), fifo(16)),  # its own loop too (up to 20,000 evaluations)
            ("plan", keys.plan(name), fifo(4)),  # its own loop: a plan takes up to its time budget
            ("cloud", keys.cloud(name), fifo(64)),
            ("objects", keys.objects(name), fifo(64)),
            ("stats", keys.stats(name), fifo(64)),
        ]
        for kind, key, handler in plan:
            qbl = self.session.declare_queryable(key, handler, complete=True)
            self._declared.append(qbl)
            loop = self._distance_loop if kind == "distance" else self._loop
            t = threading.Thread(target=loop, args=(kind, qbl.handler), name=f"clearance-{kind}", daemon=True)
            t.start()
            self._threads.append(t)
        t = threading.Thread(target=self._slow_loop, name="clearance-slow", daemon=True)
        t.start()
        self._threads.append(t)
        if svc.world is not None:  # the robots' joint states (server.service.world), on Zenoh's receive thread
            self._declared.append(self.session.declare_subscriber(keys.joint_state(name), self._on_joint_state))
        self._declared.append(self.session.liveliness().declare_token(keys.alive(name)))
        log.info("%s", self._start_line())
        self.started.set()

    def _start_line(self) -> str:
        """Where it listens, what it serves, its real-time priority, and how a client reaches it."""
        from clearance.proto import keys

        svc, st = self.service, self.service.engine.state
        name = svc.scene_name
        settings = dict(self.config.transport.zenoh_settings(role="server"))
        listen = settings.get("listen/endpoints")
        where = ", ".join(listen) if listen else f"the endpoints of {self.config.transport.config_file}"
        if settings.get("connect/endpoints"):  # e.g. client mode behind a router
            where += f" ({settings.get('mode', 'mode of the config file')} mode, connected to " \
                     f"{', '.join(settings['connect/endpoints'])})"
        return (f"{self.process_name}: scene {name!r} ({len(st.clouds)} clouds, {len(st.pairs)} pairs, version "
                f"{st.version}) listening on {where}, keys {keys.prefix(name)}/*, default method {svc.default_method}, "
                f"store {self.config.store_dir or 'none'}, {self.realtime_words()}, pid {os.getpid()}; "
                f"clients reach it with {client_flags(listen, name)}")

    def _on_joint_state(self, sample: Any) -> None:
        """A JointState put: recorded, or refused in the log (what came, what was expected) and counted."""
        from clearance.proto import codec

        key = str(sample.key_expr)
        try:
            self.service.joint_state(key, sample.payload.to_bytes(), codec.format_of(sample.encoding))
        except ClearanceError as exc:
            log.warning("joint_state %s -> error %s: %s", key, exc.code, str(exc)[:300])
            self.service.stats.error(exc.code)
        except Exception:  # a bug: logged, the server keeps serving
            log.exception("joint_state %s", key)

    # ---------------------------------------------------------------- loops
    def _read(self, q: Any) -> tuple[bytes | None, str, Any]:
        """The query's payload bytes and format; or an error Reply (oversized)."""
        from clearance.proto import codec

        fmt = codec.format_of(q.encoding)
        payload = q.payload
        if payload is None:
            return b"", fmt, None
        n = len(payload)
        if n > self.config.max_payload_bytes:  # refuse before copying it out of Zenoh
            exc = PayloadTooLarge(f"payload: expected at most {self.config.max_payload_bytes} bytes, got {n}")
            return None, fmt, self.service._error("request", str(q.key_expr), exc, fmt)
        return payload.to_bytes(), fmt, None

    @staticmethod
    def _send_ok(q: Any, payload: bytes, fmt: str) -> None:
        try:
            q.reply(q.key_expr, payload, encoding=fmt)
        except Exception as exc:  # e.g. the querier is gone
            log.warning("reply on %s failed: %s", q.key_expr, exc)

    @staticmethod
    def _send(q: Any, rep: Any) -> None:
        try:
            if rep.ok:
                q.reply(q.key_expr, rep.payload, encoding=rep.fmt)
            else:
                q.reply_err(rep.payload, encoding=rep.fmt)
        except Exception as exc:  # e.g. the querier is gone
            log.warning("reply on %s failed: %s", q.key_expr, exc)

    def _loop(self, kind: str, handler: Any) -> None:
        svc = self.service
        while True:
            try:
                q = handler.recv()
            except Exception:  # the channel closed: undeclared at shutdown
                return
            with q:  # finalize every query, whatever happens
                try:
                    data, fmt, err = self._read(q)
                    self._send(q, err or svc.handle(kind, str(q.key_expr), data, fmt))
                except Exception:
                    log.exception("%s loop", kind)

    def _sort_distance_query(self, q: Any) -> None:
        """The query into its client's ring (a full ring pushes out that client's oldest query,
        answered ``busy``)."""
        try:
            client, out = self._fair.put(client_id_of(q.parameters), q)
        except Exception:
            log.exception("distance query sorting")
            q.drop()
            return
        if out is not None:
            self._refuse_stale(client, out)

    def _refuse_stale(self, client: str, q: Any) -> None:
        """A query pushed out of its client's ring: a ``busy`` error reply, then finalised.
        Logged once a second per client at most (a flood must not flood the log too)."""
        from clearance.proto import codec
        from clearance.proto.messages import ErrorReply

        try:
            fmt = codec.format_of(q.encoding)
            msg = (f"{self._fair.per_client} newer distance queries of client {client or '(no id)'!r} are queued: "
                   "this one was dropped as stale (send the next query when the last is answered)")
            q.reply_err(ErrorReply(Busy.code, msg).encode(fmt), encoding=fmt)
        except Exception as exc:  # e.g. the querier is gone
            log.debug("busy reply failed: %s", exc)
        finally:
            q.drop()
        self.service.stats.error(Busy.code)
        now = time.monotonic()
        dropped = self._fair.dropped.get(client, 0)
        when, logged = self._drop_logged.get(client, (-1e9, 0))
        if now - when >= 1.0:
            log.warning("distance: client %r sends faster than it is answered: %d of its queries dropped "
                        "(%d since the last such line), each answered busy; clients with other ids are not "
                        "affected", client or "(no id)", dropped, dropped - logged)
            if len(self._drop_logged) > 4 * self._fair.max_clients:  # ids that come and go: bounded
                self._drop_logged.clear()
            self._drop_logged[client] = (now, dropped)

    def _distance_loop(self, kind: str, channel: Any) -> None:
        """Serve distance queries round robin by client: before each query served, every query
        that has arrived in Zenoh's FIFO is sorted into its client's ring, so a query waits behind
        at most one query of each other client (and the one being served)."""
        fair = self._fair
        while True:
            if not len(fair):  # nothing sorted: wait for Zenoh
                try:
                    self._sort_distance_query(channel.recv())
                except Exception:  # the channel closed: undeclared at shutdown
                    return
            while True:  # and whatever else has come meanwhile, without waiting
                try:
                    more = channel.try_recv()
                except Exception:
                    break
                if more is None:
                    break
                self._sort_distance_query(more)
            got = fair.get()
            if got is None:
                continue
            q = got[1]
            handed_off = False
            try:
                t0 = time.perf_counter()
                data, fmt, err = self._read(q)
                if err is not None:
                    self._send(q, err)
                    continue
                handed_off = self._dispatch(kind, q, data, fmt, t0)
            except Exception:
                log.exception("distance loop")
            finally:
                if not handed_off:
                    q.drop()

    def _dispatch(self, kind: str, q: Any, data: bytes, fmt: str, t0: float) -> bool:
        """Answer one distance query: the compiled hot path, else decoded and validated here, then
        answered inline or handed to the slow lane (True: handed off, the slow loop finalises it)."""
        from clearance.proto.messages import DistanceRequest

        svc = self.service
        out = svc.distance_hot(data, fmt, t0)  # the common request, in one compiled call
        if out is not None:
            dt = time.perf_counter() - t0
            self._send_ok(q, out, fmt)
            svc.stats.ok(kind, dt)  # after the reply: off the round trip
            return False
        try:
            req = DistanceRequest.decode(data, fmt)
        except Exception:  # a refusal (or a bug): handle() decodes again and says which, as a reply
            self._send(q, svc.handle(kind, str(q.key_expr), data, fmt, t0))  # the error reply
            return False
        if req.method is not None and req.method not in METHODS:
            # refused before dispatch: an unknown method must not start the slow lane's worker first
            exc = InvalidInput(f"method: expected one of {METHODS}, got {req.method!r}")
            self._send(q, svc._error(kind, str(q.key_expr), exc, fmt))
            return False
        if svc.is_slow(req):
            try:
                self._slow.put_nowait((q, req, fmt, t0))
                return True
            except queue.Full:
                exc = Busy(f"busy: {self._slow.maxsize} slow (exact / non-default method) queries already queued; "
                           "retry later")
                self._send(q, svc._error(kind, str(q.key_expr), exc, fmt))
                return False
        self._send(q, svc.handle(kind, str(q.key_expr), req, fmt, t0))
        return False

    def _slow_loop(self) -> None:
        svc = self.service
        while True:
            item = self._slow.get()
            if item is None:
                return
            q, req, fmt, t0 = item
            try:
                self._send(q, svc.handle("distance", str(q.key_expr), req, fmt, t0))
            except Exception:
                log.exception("slow lane")
            finally:
                q.drop()

    # -------------------------------------------------------------- running
    def serve_forever(self) -> None:
        while not self.should_exit.wait(0.5):
            pass

    def shutdown(self) -> None:
        for d in reversed(self._declared):  # token first, then queryables (closes their channels)
            try:
                d.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        for q in self._fair.close():  # queued, never to be answered: finalised now
            q.drop()
        self._slow.put(None)
        for t in self._threads:
            t.join(timeout=5.0)
        if self.service is not None and self.service.slow_engine is not None:
            self.service.slow_engine.close()
        if self.service is not None and self.service.plan_lane is not None:
            self.service.plan_lane.close()
        if self.session is not None:
            self.session.close()
            self.session = None


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", metavar="SCENE_FILE", default=env("scene"),
                        help="scene TOML file (default: the shipped paper scene) [env CLEARANCE_SCENE]")
    parser.add_argument("--empty", action="store_true", help="start with no clouds, pairs or robots")
    parser.add_argument("--urdf", metavar="URDF_FILE", default=env("urdf"),
                        help="serve this URDF robot without a scene file: its link clouds, self-collision pairs and "
                             "environment pairs generated (a path or package://pkg/path) [env CLEARANCE_URDF]")
    parser.add_argument("--environment", metavar="POINT_FILE", default=None,
                        help="with --urdf: the world cloud 'environment' (PLY, PCD, XYZ, CSV, NPY, LAS, E57)")
    parser.add_argument("--package-path", action="append", metavar="DIR", default=None,
                        help="with --urdf: a folder for package:// URIs, before ROS_PACKAGE_PATH / AMENT_PREFIX_PATH; "
                             "repeatable")
    parser.add_argument("--store", metavar="DIR", default=env("store"),
                        help="durable cloud store directory (clouds put at run time survive restarts) [env CLEARANCE_STORE]")
    parser.add_argument("--default-method", default=env("default-method", "fast"),
                        choices=METHODS, help="method of queries that name none (default fast)")
    parser.add_argument("--max-payload-mib", type=int, default=int(env("max-payload-mib", str(DEFAULT_MAX_PAYLOAD_BYTES >> 20))),
                        help=f"largest request payload accepted, MiB (default {DEFAULT_MAX_PAYLOAD_BYTES >> 20})")
    parser.add_argument("--range-m", type=float, default=1.0,
                        help="engine range of an --empty or --urdf scene, metres")
    parser.add_argument("--slow-lane-in-process", action="store_true",
                        help="answer paper / brute / fcl queries in this process (default: a worker process)")
    parser.add_argument("--no-hot-path", action="store_true",
                        help="answer every distance request by the Python path (decode, engine, encode), "
                             "not the compiled one (a baseline, or to rule it out)")
    add_log_level_argument(parser)
    add_realtime_argument(parser)
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    return Server(Config.from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance serve", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
