"""The demo's deadline misses, counted once, and every late cycle by its cause.

One count: a deadline miss is a tick of the controller's 10 ms clock by whose
deadline (tick + period) no command went out. The controller counts them
itself (proto.control.Status.deadline_misses): a cycle whose command went out
late is one, and when it overran a whole period the ticks it skipped are one
each (the loop does not catch up). The recording counts the same from the
telemetry: lateness > 0, and the ticks missing between two consecutive cycles
(tick spacing against the cycle numbers, so a telemetry message lost on the way
is not taken for a skipped tick). Every table, plot and verdict of the report
reads ``misses_per_cycle``.

By cause, each late cycle (with its misses) against the two scheduler probes
(controller.experiment.base.processes: bare 100 Hz sleep loops, one at the
controller's priority, one at the server's), over the cycle's span [tick,
its command's time], and against its own times (telemetry: the work from
wake-up to command, the round trip):

- "machine": the controller-priority probe was held off the CPU too (> 2 ms late);
- "late wake-up": else, the cycle woke late and its work alone fitted the period
  (work <= period < wake-up delay + work): the scheduler held the controller off
  before its cycle began, on a core the probe was not on;
- "server starved": else, the distance answer came late (after the controller's
  on-time ``ON_TIME_S``, or not at all) while the server-priority probe was held off;
- "late answer": else, the answer came late alone (the server or the transport);
- "own work": else, the controller's own work (the law, its Python) made it late.

The first three are the machine's (a shared machine, a kernel without real-time
preemption); the last two count against the demo's timing criterion. What the
probes cannot tell: a late wake-up the controller's own threads caused (a Zenoh
callback holding the GIL past the switch interval, a collection in the slack
overrunning the tick) counts as the machine's.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from clearance.controller.experiment.base.recording import column, in_legs, seq

#: The controller's on-time (controller.loop.ControllerConfig.on_time_s): an answer after it is a late answer.
ON_TIME_S = 0.005
CAUSES = ("machine", "late wake-up", "server starved", "late answer", "own work")
#: The causes that are the machine's, not the demo's software.
MACHINE_CAUSES = ("machine", "late wake-up", "server starved")


def period_s(data: dict) -> float:
    """The controller's period: the median tick spacing of consecutive cycles (0.01 s with fewer than two)."""
    ticks, n = column(data, "tick_s"), seq(data)
    step = np.diff(ticks)[np.diff(n) == 1]
    return float(np.median(step)) if len(step) else 0.01


def skipped_after(data: dict) -> np.ndarray:
    """(n,) int: the ticks the controller skipped after each recorded cycle (it overran a whole period).

    Between consecutive rows of one controller process (cycle numbers going up), the tick
    spacing in periods minus the cycle-number step; a new process (its numbers restart) skips none.
    """
    ticks, n = column(data, "tick_s"), seq(data)
    out = np.zeros(len(ticks), dtype=int)
    if len(ticks) > 1:
        dseq = np.diff(n)
        gap = np.rint(np.diff(ticks) / period_s(data)) - dseq
        out[:-1] = np.where(dseq >= 1, np.maximum(gap, 0), 0).astype(int)
    return out


def telemetry_gaps(data: dict) -> np.ndarray:
    """(n,) int: the cycles whose telemetry never arrived, after each row (same process only)."""
    n = seq(data)
    out = np.zeros(len(n), dtype=int)
    if len(n) > 1:
        d = np.diff(n)
        out[:-1] = np.where(d >= 1, d - 1, 0).astype(int)
    return out


def misses_per_cycle(data: dict) -> np.ndarray:
    """(n,) int: the deadline misses of each recorded cycle: 1 when its command went out late, plus the ticks
    it skipped. Their sum over some cycles is what the controller itself counts over them."""
    if not len(data["tel"]):
        return np.zeros(0, dtype=int)
    return (column(data, "lateness_s") > 0.0).astype(int) + skipped_after(data)


def _spans(data: dict, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(c0, c1) of the cycles ``rows``: from the tick to when its command went out (for one that skipped
    ticks, at least until one period before the next recorded tick: it overran into it)."""
    ticks, late = column(data, "tick_s"), column(data, "lateness_s")
    p = period_s(data)
    c0 = ticks[rows]
    c1 = c0 + p + np.maximum(late[rows], 0.0)
    nxt = np.minimum(rows + 1, len(ticks) - 1)
    skipped = skipped_after(data)[rows] > 0
    c1 = np.where(skipped, np.maximum(c1, ticks[nxt] - p), c1)
    return c0, c1


def _overlaps(stalls: Any, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """(k,) bool: which spans [c0, c1] a probe stall (due time s, lateness s) overlaps; all False without a probe."""
    if stalls is None:
        return np.zeros(len(c0), dtype=bool)
    S = np.asarray(stalls, dtype=float).reshape(-1, 2)
    return ((S[None, :, 0] <= c1[:, None]) & (S[None, :, 0] + S[None, :, 1] >= c0[:, None])).any(axis=1)


def classify(data: dict, runs: Sequence[Any], stalls_control: Any, stalls_server: Any,
             on_time_s: float = ON_TIME_S) -> dict:
    """Every late cycle of the legs by cause (module docstring), with its deadline misses.

    stalls_control, stalls_server : the probes' "stalls_over_2ms" [(due time s, lateness s), ...], None when
    that probe did not report. Returns {"deadline_misses" (= "late_cycles" + "skipped_ticks"), "late_cycles"
    (commands after their deadline), "skipped_ticks", "classes" (misses by cause), "cycles_by_class", "cycles"
    (one dict per cycle with misses: a late one, or one on time whose publishing ran into the next tick; "row":
    its telemetry row in the recording), "probes_reported"}.
    """
    reported = {"control": stalls_control is not None, "server": stalls_server is not None}
    if not len(data["tel"]):
        return {"deadline_misses": 0, "late_cycles": 0, "skipped_ticks": 0, "classes": dict.fromkeys(CAUSES, 0),
                "cycles_by_class": dict.fromkeys(CAUSES, 0), "cycles": [], "probes_reported": reported}
    misses, skipped, p = misses_per_cycle(data), skipped_after(data), period_s(data)
    rows = np.flatnonzero((misses > 0) & in_legs(data, runs))
    c0, c1 = _spans(data, rows)
    late, compute, work = column(data, "lateness_s"), column(data, "compute_s"), column(data, "work_s")
    rtt = column(data, "rtt_s")[rows]
    slow = ~(rtt <= on_time_s)  # NaN: no answer at all
    machine = _overlaps(stalls_control, c0, c1)
    woke_late = ~machine & (late[rows] > 0.0) & (work[rows] <= p)
    starved = ~machine & ~woke_late & slow & _overlaps(stalls_server, c0, c1)
    kinds = np.select([machine, woke_late, starved, slow], ["machine", "late wake-up", "server starved", "late answer"],
                      "own work")
    cycles = [{"row": int(i), "stamp_s": float(data["tel"][i, 0]), "cycle": int(seq(data)[i]), "misses": int(misses[i]),
               "skipped_ticks": int(skipped[i]), "lateness_ms": float(late[i] * 1e3),
               "wake_up_delay_ms": float((p + late[i] - work[i]) * 1e3), "rtt_ms": float(rtt[k] * 1e3),
               "compute_ms": float(compute[i] * 1e3), "work_ms": float(work[i] * 1e3), "class": str(kinds[k])}
              for k, i in enumerate(rows)]
    return {"deadline_misses": int(misses[rows].sum()), "late_cycles": int(np.sum(late[rows] > 0.0)),
            "skipped_ticks": int(skipped[rows].sum()),
            "classes": {c: int(misses[rows][kinds == c].sum()) for c in CAUSES},
            "cycles_by_class": {c: int(np.sum(kinds == c)) for c in CAUSES},
            "cycles": cycles, "probes_reported": reported}


def unexplained(by_cause: dict) -> int | None:
    """The deadline misses not the machine's ("late answer" + "own work"); None unless both probes reported
    (without them no miss can be told the machine's)."""
    if not all(by_cause["probes_reported"].values()):
        return None
    return sum(n for c, n in by_cause["classes"].items() if c not in MACHINE_CAUSES)


def controller_check(data: dict) -> dict:
    """The recording's count against the controller's own, over the same cycles.

    For each controller process, between the first and the last of its status messages the demo
    heard (each carries the cycle it was sent in and the count so far; matched to that cycle's
    telemetry by cycle number and stamp): the controller's count went up by ``controller``, the
    recording counts ``recording`` over those cycles. They agree unless telemetry was lost there
    (``telemetry_gaps`` > 0: those cycles' lateness is not known).
    """
    tel, counts = data["tel"], data.get("status_counts", np.zeros((0, 3)))
    if not len(tel) or not len(counts):
        return {"processes": [], "agree": None}
    n = seq(data)
    proc = np.r_[0, np.cumsum(np.diff(n) < 1)]  # a new controller process: its cycle numbers restart
    where = {(float(n[i]), float(tel[i, 0])): i for i in range(len(tel))}
    hits: dict[int, list[tuple[int, float]]] = {}
    for stamp, cycle, count in counts:
        i = where.get((float(cycle), float(stamp)))
        if i is not None:
            hits.setdefault(int(proc[i]), []).append((i, float(count)))
    late, skipped, gaps = column(data, "lateness_s") > 0.0, skipped_after(data), telemetry_gaps(data)
    out = []
    for p, h in sorted(hits.items()):
        (a, ca), (b, cb) = h[0], h[-1]
        # the status of cycle k goes out after k's own lateness is counted, before the ticks it skips
        rec = int(late[a + 1:b + 1].sum() + skipped[a:b].sum())
        out.append({"process": p, "from_cycle": int(n[a]), "to_cycle": int(n[b]), "controller": int(cb - ca),
                    "recording": rec, "telemetry_gaps": int(gaps[a:b].sum())})
    ok = [x["controller"] == x["recording"] for x in out if x["telemetry_gaps"] == 0]
    return {"processes": out, "agree": all(ok) if ok else None}
