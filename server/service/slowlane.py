"""The slow lane's worker process: queries of the numpy methods off the daemon's GIL.

A `paper` or `brute` query on a big cloud runs long numpy calls that hold the
GIL, and in the daemon's process they would delay the 100 Hz distance lane by
10 ms and more. ``SlowLane`` runs them in a child process that keeps a mirror
of the scene: started on the first slow query with a snapshot of the engine,
then sent every change in order (an engine listener), so a slow query sees
every change made before it, with the same scene versions. The child holds no
Zenoh session; if it dies, the query in flight gets an ``internal`` error and
the next one starts a new child.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from typing import Any

from clearance.proto.errors import ClearanceError, InternalError
from clearance.server.engine import DistanceEngine, PairSpec, QueryResult

log = logging.getLogger("clearance.server")


def _worker_main(conn: Any, range_m: float) -> None:
    """The child: apply snapshot and changes in order; answer queries."""
    try:  # slow work yields the CPU to the distance lane (2 cores are shared)
        os.nice(10)
    except OSError:
        pass
    engine = DistanceEngine(range_m)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "snapshot":
            engine.load_snapshot(*msg[1:])
        elif kind == "change":
            op, args, version = msg[1:]
            if version <= engine.state.version:
                continue  # already in the snapshot
            if op == "put_cloud":
                name, pts, frame, pairs, solid = args
                engine.put_cloud(name, pts, frame=frame, pairs=pairs, solid=solid)
            else:
                getattr(engine, op)(*args)
        elif kind == "query":
            poses, kw = msg[1:]
            try:
                r = engine.query(poses, **kw)
                conn.send((True, (r.specs, r.table, r.scene_version, r.compute_s, r.method)))
            except ClearanceError as exc:
                conn.send((False, exc))
            except Exception as exc:  # a bug: reported, the worker goes on
                conn.send((False, InternalError(f"slow lane: {type(exc).__name__}: {exc}")))


class SlowLane:
    """The engine's ``query`` for slow requests, answered by a worker process.

    engine : the daemon's DistanceEngine (the source of truth; mirrored).
    """

    def __init__(self, engine: DistanceEngine) -> None:
        self.engine = engine
        self._send_lock = threading.Lock()  # one message at a time, in change order
        self._query_lock = threading.Lock()  # one query in flight (its reply is the next message)
        self._conn: Any = None
        self._proc: Any = None
        engine.add_listener(self._mirror)

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def _start(self) -> None:
        """Start a worker and send it the scene (caller holds _send_lock)."""
        t0 = time.perf_counter()
        ctx = multiprocessing.get_context("spawn")  # never fork a process with Zenoh threads
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker_main, args=(child, self.engine.range_m), daemon=True,
                           name="clearance-slow-lane")
        proc.start()
        child.close()
        # The snapshot is read after _conn is set: a change made meanwhile is
        # either in it or sent after it (the worker skips versions it has).
        self._conn, self._proc = parent, proc
        parent.send(("snapshot", *self.engine.snapshot()))
        log.info("slow lane: worker pid %d started (%.2f s)", proc.pid, time.perf_counter() - t0)

    def _drop(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        if conn is not None:
            conn.close()
        if proc is not None and proc.is_alive():
            proc.kill()

    def _mirror(self, op: str, args: tuple, version: int) -> None:
        with self._send_lock:
            if self._conn is None:
                return  # no worker yet: the next one starts from a snapshot
            try:
                self._conn.send(("change", op, args, version))
            except (OSError, EOFError, ValueError):
                self._drop()

    def query(self, poses: Any, **kw: Any) -> QueryResult:
        """As DistanceEngine.query, in the worker process."""
        with self._query_lock:
            try:
                with self._send_lock:
                    if self._conn is None:
                        self._start()
                    self._conn.send(("query", {str(k): v for k, v in poses.items()}, kw))
                ok, payload = self._conn.recv()
            except (OSError, EOFError, ValueError, AttributeError) as exc:
                with self._send_lock:
                    self._drop()
                raise InternalError(f"the slow-lane worker stopped ({type(exc).__name__}); "
                                    "the next slow query starts a new one") from None
        if not ok:
            raise payload
        specs, table, version, compute_s, method = payload
        return QueryResult(tuple(PairSpec(*s) if not isinstance(s, PairSpec) else s for s in specs),
                           table, version, compute_s, method)

    def close(self) -> None:
        with self._send_lock:
            self._drop()
