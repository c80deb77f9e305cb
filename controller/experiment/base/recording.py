"""What a demo hears on the control topics, and the recording as arrays.

The Recorder appends from Zenoh callbacks: the simulator's joint states and
ground truth, the controller's per-cycle telemetry, status and events. After
the run ``recording_arrays`` makes arrays of it (one copy); every analysis
(legs, late cycles, plots) reads those, with the stamps on the one
CLOCK_MONOTONIC all processes share.
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Callable, Sequence

import msgspec
import numpy as np


class Recorder:
    """Everything the demo hears on the control topics, appended from Zenoh callbacks."""

    def __init__(self) -> None:
        self.state: list[tuple] = []  # (stamp_s, t_s, watchdog, *q, *qdot)
        self.truth: list[tuple] = []  # (stamp_s, t_s, *clearance)
        self.truth_pairs: tuple[str, ...] = ()
        self.tel: list[tuple] = []  # (*row, seq, *q, *qdot_cmd)
        self.tel_leg: list[str] = []
        self.tel_pairs: list[tuple] = []
        self.events: list[dict] = []
        self.status: Any = None
        self.status_log: list[tuple] = []  # (stamp_s, state, leg, reason) at each change of state or leg
        self.status_counts: list[tuple] = []  # (stamp_s, seq, deadline_misses): the controller's own count
        self.lock = threading.Lock()

    def on_state(self, sample: Any) -> None:
        from clearance.proto.control import JointState

        m = JointState.decode(sample.payload.to_bytes())
        self.state.append((m.stamp_s, m.t_s, float(m.watchdog), *m.q, *m.qdot))

    def on_truth(self, sample: Any) -> None:
        from clearance.proto.control import Truth

        m = Truth.decode(sample.payload.to_bytes())
        self.truth_pairs = m.pairs
        self.truth.append((m.stamp_s, m.t_s, *m.clearance_m))

    def on_telemetry(self, sample: Any) -> None:
        from clearance.proto.control import Telemetry

        m = Telemetry.decode(sample.payload.to_bytes())
        self.tel.append((*m.row, float(m.seq), *m.q, *m.qdot_cmd))
        self.tel_leg.append(m.leg)
        self.tel_pairs.append(m.distances_m)

    def on_status(self, sample: Any) -> None:
        from clearance.proto.control import Status

        m = Status.decode(sample.payload.to_bytes())
        if self.status is None or m.state != self.status.state or m.leg != self.status.leg:
            self.status_log.append((m.stamp_s, m.state, m.leg, m.reason))
        self.status_counts.append((m.stamp_s, float(m.cycles), float(m.deadline_misses)))
        self.status = m

    def on_event(self, sample: Any) -> None:
        from clearance.proto.control import Event

        m = Event.decode(sample.payload.to_bytes())
        self.events.append(msgspec.structs.asdict(m) | {"info": dict(m.info)})


def subscribe(session: Any, key: Callable[[str], str], rec: Recorder) -> tuple[list[Any], Any]:
    """The recorder's subscribers on a robot's control topics (key: leaf -> key expression), and the goal publisher."""
    from clearance.proto import control

    subs = [session.declare_subscriber(key(control.STATE), rec.on_state),
            session.declare_subscriber(key(control.TRUTH), rec.on_truth),
            session.declare_subscriber(key(control.TELEMETRY), rec.on_telemetry),
            session.declare_subscriber(key(control.STATUS), rec.on_status),
            session.declare_subscriber(key(control.EVENTS), rec.on_event)]
    return subs, session.declare_publisher(key(control.GOAL))


def recording_arrays(rec: Recorder) -> dict:
    """The Recorder's lists as arrays (copies taken once, after the run)."""
    from clearance.proto.control import TELEMETRY_FIELDS

    state = np.array(rec.state, dtype=float) if rec.state else np.zeros((0, 3))
    truth = np.array(rec.truth, dtype=float) if rec.truth else np.zeros((0, 2))
    tel = np.array(rec.tel, dtype=float) if rec.tel else np.zeros((0, len(TELEMETRY_FIELDS) + 1))
    m = max((len(x) for x in rec.tel_pairs), default=0)
    tel_d = np.full((len(rec.tel_pairs), m), np.nan)
    for i, x in enumerate(rec.tel_pairs):
        tel_d[i, : len(x)] = x
    counts = np.array(rec.status_counts, dtype=float).reshape(-1, 3)
    return {"state": state, "truth": truth, "truth_pairs": np.array(rec.truth_pairs, dtype=str),
            "tel": tel, "tel_fields": np.array(TELEMETRY_FIELDS, dtype=str),
            "tel_leg": np.array(rec.tel_leg, dtype=str),
            "tel_distances": tel_d, "status_counts": counts, "events": list(rec.events),
            "status_log": list(rec.status_log)}


def save_recording(path: Path, data: dict) -> None:
    """recording.npz: every array of the recording (the events and status changes are in metrics.json)."""
    arrays = {k: v for k, v in data.items() if isinstance(v, np.ndarray)}
    np.savez_compressed(path, **arrays)


def dof(data: dict) -> int:
    """The robot's joint count, from the joint-state rows (stamp, t, watchdog, q (dof), qdot (dof))."""
    return (data["state"].shape[1] - 3) // 2


def column(data: dict, name: str) -> np.ndarray:
    """(n,) one telemetry field (proto.control.TELEMETRY_FIELDS) over every recorded cycle."""
    return data["tel"][:, list(data["tel_fields"]).index(name)]


def seq(data: dict) -> np.ndarray:
    """(n,) the controller's cycle number of each telemetry row (from 1 in each controller process)."""
    return data["tel"][:, len(data["tel_fields"])]


def window(stamps: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """(n,) bool: the stamps in [t0, t1]."""
    return (stamps >= t0) & (stamps <= t1)


def in_legs(data: dict, runs: Sequence[Any]) -> np.ndarray:
    """(n,) bool: the telemetry rows inside some leg's window [t_start, t_end]."""
    tel = data["tel"]
    mask = np.zeros(len(tel), dtype=bool)
    for r in runs:
        mask |= window(tel[:, 0], r.t_start, r.t_end)
    return mask


def percentiles_ms(x: np.ndarray) -> dict:
    """p50, p99 and max of durations in seconds, as milliseconds (None each when there is no finite one)."""
    x = x[np.isfinite(x)]
    if not len(x):
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(x, 50) * 1e3), "p99": float(np.percentile(x, 99) * 1e3),
            "max": float(x.max() * 1e3)}
