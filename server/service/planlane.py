"""The plan lane's worker process: plans off the daemon's GIL.

A plan runs OMPL with Python callbacks for every state and segment it checks, holding the GIL most of its time
budget; in the daemon's process that delayed the 100 Hz distance answers by up to 0.5 s (measured: p99 46 ms,
max 466 ms during back-to-back 1 s plans, against 2 ms without). ``PlanLane`` answers plan requests in a child
process instead: the slow lane's mirror of the engine (snapshot, then every change in order, so a plan sees the
clouds of its moment and their scene versions) plus the scene's robot models, loaded from the scene file there.
"""
from __future__ import annotations

import os
import time
from typing import Any

from clearance.proto.errors import ClearanceError, InternalError
from clearance.server.engine import DistanceEngine
from clearance.server.service.slowlane import SlowLane, apply_mirror


def _plan_worker_main(conn: Any, range_m: float, scene_path: str | None) -> None:
    """The child: the scene's robots, the engine's mirror, then plan requests (msgpack / JSON bytes) answered."""
    try:  # planning yields the CPU to the distance lane (2 cores are shared)
        os.nice(10)
    except OSError:
        pass
    from clearance.proto.messages import PlanRequest
    from clearance.server.plan.solve import solve
    from clearance.server.scene import load_scene

    robots = load_scene(scene_path).robots
    engine = DistanceEngine(range_m)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if apply_mirror(engine, msg) or msg[0] != "plan":
            continue
        data, fmt, t0 = msg[1:]
        try:
            conn.send((True, solve(engine, robots, PlanRequest.decode(data, fmt), t0).encode(fmt)))
        except ClearanceError as exc:
            conn.send((False, exc))
        except Exception as exc:  # a bug: reported, the worker goes on
            conn.send((False, InternalError(f"plan lane: {type(exc).__name__}: {exc}")))


class PlanLane(SlowLane):
    """Plan requests answered by a worker process holding the engine's mirror and the scene's robots.

    scene_path : the scene file the daemon loaded (None: the shipped paper scene).
    """

    worker = staticmethod(_plan_worker_main)

    def __init__(self, engine: DistanceEngine, scene_path: str | None) -> None:
        self.scene_path = scene_path
        super().__init__(engine)

    def worker_args(self) -> tuple:
        return (self.engine.range_m, self.scene_path)

    def plan(self, data: bytes, fmt: str, t0: float | None = None) -> bytes:
        """The PlanReply bytes of a plan request, from the worker (started by the first plan)."""
        t0 = time.perf_counter() if t0 is None else t0
        with self._query_lock:
            try:
                with self._send_lock:
                    if self._conn is None:
                        self._start()
                    # the child's clock is not ours: it gets a t0 relative to its own receive
                    self._conn.send(("plan", bytes(data), fmt, None))
                ok, payload = self._conn.recv()
            except (OSError, EOFError, ValueError, AttributeError) as exc:
                with self._send_lock:
                    self._drop()
                raise InternalError(f"the plan worker stopped ({type(exc).__name__}); "
                                    "the next plan starts a new one") from None
        if not ok:
            raise payload
        return payload
