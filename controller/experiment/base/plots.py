"""The timing plot both demos draw: every cycle's command time against its deadline, the deadline misses of the
legs by cause (the same count as the report's table: controller.experiment.base.late_cycles), the scheduler
probes' stalls, and the distributions of cycle work, round trip and law compute."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from clearance.controller.experiment.base.late_cycles import CAUSES, misses_per_cycle
from clearance.controller.experiment.base.recording import column, in_legs

#: marker and colour of the marks: a late cycle of each cause, of the legs (no causes known), outside the legs
_MARK_STYLE = {"machine": ("x", "0.45"), "late wake-up": ("x", "tab:brown"), "server starved": ("x", "tab:purple"),
               "late answer": ("x", "tab:orange"), "own work": ("x", "tab:red"), "legs": ("x", "tab:red"),
               "outside": ("+", "0.6")}
CAUSE_LABELS = {"machine": "machine stall", "late wake-up": "late wake-up", "server starved": "server starved",
                "late answer": "late answer", "own work": "controller's own work"}


def plot_timing(plt: Any, out: Path, data: dict, runs: Sequence[Any], by_cause: dict | None = None,
                stalls: Any = None) -> Path:
    """timing.png: the command time after each tick, the round trip, the legs' deadline misses by cause
    (by_cause: late_cycles.classify), the controller-priority probe's stalls (their lateness); the distributions."""
    tel = data["tel"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(14, 4.5))
    if len(tel):
        t0 = runs[0].t_start if runs else tel[0, 0]
        t = tel[:, 0] - t0
        work, rtt, late = column(data, "work_s") * 1e3, column(data, "rtt_s") * 1e3, column(data, "lateness_s") * 1e3
        done = late + 10.0  # command sent, ms after the cycle's tick (wake-up delay included)
        ax1.plot(t, done, ".", ms=1.5, label="command sent, after the tick")
        ax1.plot(t, rtt, ".", ms=1.5, label="server round trip")
        ax1.axhline(10.0, color="tab:red", ls="--", lw=1, label="deadline (tick + 10 ms)")
        _mark_misses(ax1, data, runs, by_cause, t, done)
        _probe_stalls(ax1, stalls, t0)
        ax1.set_xlabel("time (s)")
        ax1.set_ylabel("ms")
        ax1.set_yscale("log")
        ax1.legend(fontsize=8)
        total = int(misses_per_cycle(data)[in_legs(data, runs)].sum())
        ax1.set_title(f"Control cycle timing: {total} deadline misses in the legs")
        bins = np.logspace(-2, 2.3, 70)  # to 200 ms: a cycle held off that long is shown, not dropped
        ax2.hist(work[np.isfinite(work)], bins=bins, alpha=0.6, label="cycle work (wake-up to command)")
        ax2.hist(rtt[np.isfinite(rtt)], bins=bins, alpha=0.6, label="server round trip")
        ax2.hist(column(data, "compute_s") * 1e3, bins=bins, alpha=0.6, label="law compute")
        ax2.axvline(10.0, color="tab:red", ls="--", lw=1)
        ax2.set_xscale("log")
        ax2.set_yscale("log")
        ax2.set_xlabel("ms")
        ax2.set_ylabel("cycles")
        ax2.legend(fontsize=8)
        ax2.set_title("Distributions")
    fig.tight_layout()
    p = out / "timing.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def miss_marks(data: dict, runs: Sequence[Any], by_cause: dict | None) -> list[tuple[str, str, np.ndarray, int]]:
    """The late cycles the plot marks: (kind, label, telemetry rows, their deadline misses); kind is a cause
    (by_cause: late_cycles.classify), "legs" (all of the legs' without by_cause) or "outside" (no leg's).
    The legs' misses add up to the report's count (late_cycles.misses_per_cycle)."""
    misses = misses_per_cycle(data)
    legs = in_legs(data, runs)
    marks = []
    if by_cause is not None:
        for cause in CAUSES:
            rows = np.array([c["row"] for c in by_cause["cycles"] if c["class"] == cause], dtype=int)
            marks.append((cause, f"deadline misses, {CAUSE_LABELS[cause]}", rows, int(misses[rows].sum())))
    else:
        rows = np.flatnonzero((misses > 0) & legs)
        marks.append(("legs", "deadline misses in the legs", rows, int(misses[rows].sum())))
    rows = np.flatnonzero((misses > 0) & ~legs)
    marks.append(("outside", "deadline misses outside the legs", rows, int(misses[rows].sum())))
    return [m for m in marks if len(m[2])]


def _mark_misses(ax: Any, data: dict, runs: Sequence[Any], by_cause: dict | None, t: np.ndarray,
                 done: np.ndarray) -> None:
    """The late cycles, each kind with its count of deadline misses in the legend."""
    for kind, label, rows, n in miss_marks(data, runs, by_cause):
        mk, col = _MARK_STYLE[kind]
        ax.plot(t[rows], done[rows], mk, color=col, label=f"{label} ({n})")


def _probe_stalls(ax: Any, stalls: Any, t0: float) -> None:
    """The controller-priority probe's wake-ups > 2 ms late, at their lateness (ms, the axis' unit)."""
    if not stalls:
        return
    S = np.asarray(stalls, dtype=float).reshape(-1, 2)
    ax.plot(S[:, 0] - t0, S[:, 1] * 1e3, "v", color="0.35", ms=4, mfc="none",
            label="probe's wake-up > 2 ms late (the machine)")
