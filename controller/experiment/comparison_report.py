"""Tables and figures of the law comparison (controller.experiment.comparison)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: The three modes drawn side by side.
MODES_SHOWN = ("paper", "full APF (avoid)", "safety filter (cbf)")
_COLOURS = {"paper": "tab:red", "full APF (avoid)": "tab:blue", "safety filter (cbf)": "tab:green"}


def _f(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def markdown_tables(summary: dict) -> str:
    """One table per scenario: every variant and leg."""
    lines = [f"Law comparison in lockstep (hydraulic joint model, real server over Zenoh, scanned environment); "
             f"{'quick' if summary.get('quick') else 'full'} run, {summary.get('wall_s', 0.0):.0f} s.", ""]
    for sc in summary["scenarios"]:
        s = sc["scenario"]
        lines += [f"### Scenario `{s['name']}`: {s['description']}", "",
                  "| law | leg | outcome | goal error m | time s | TCP path m | min true clearance m (any link / body) "
                  "| worst server distance ÷ margin (pair) | steps below a safety distance | stops | filter solve ms p50 / p99 |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sc["runs"]:
            fs = r.get("filter_solve_ms")
            lines.append(
                f"| {r['variant']} | {r['leg']} | {r['outcome']} | {_f(r['goal_error_m'])} | {_f(r['time_s'], '.1f')} "
                f"| {_f(r['tcp_path_m'], '.2f')} | {_f(r['min_true_clearance_environment_m'])} / "
                f"{_f(r['min_true_clearance_body_environment_m'])} | {_f(r['worst_server_distance_over_margin'], '.2f')} "
                f"({r['worst_pair']}) | {r['below_safety_distance_steps']} | {r['protective_stops']} | "
                f"{(_f(fs['p50'], '.3f') + ' / ' + _f(fs['p99'], '.3f')) if fs else '-'} |")
        lines.append("")
    return "\n".join(lines)


def plot_modes(path: Path, results: Sequence[dict]) -> Path:
    """Per scenario: the three modes' TCP paths (top view over the scanned cloud) and the
    smallest distance over its margin (server) against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(n, 2, figsize=(14, 4.6 * n), squeeze=False)
    for row, res in zip(axes, results):
        sc = res["scenario"]
        env_file = path.parent / "comparison" / f"environment_{sc['name']}.npy"
        env = np.load(env_file) if env_file.exists() else np.zeros((0, 3))
        ax, ax2 = row
        high = env[env[:, 2] >= 0.05] if len(env) else env
        ax.scatter(high[:, 0], high[:, 1], s=1.0, c="0.55", rasterized=True, label="scanned obstacle points")
        (cx, cy), (sx, sy, _) = sc["box_centre_xy_m"], sc["box_size_m"]
        ax.add_patch(plt.Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fill=False, ec="k", ls="--", lw=1))
        for (label, leg), rec in res["_records"].items():
            if label not in MODES_SHOWN:
                continue
            P = np.array(rec.tcp)
            ls = "-" if leg == "forward" else ":"
            ax.plot(P[:, 0], P[:, 1], ls, color=_COLOURS[label], lw=1.8, label=f"{label}, {leg}")
            S = np.array(rec.server)
            margins = _margins_of(res, rec)
            ratio = np.min(S / margins[None, :], axis=1)
            ax2.plot(np.array(rec.t), ratio, ls, color=_COLOURS[label], lw=1.4, label=f"{label}, {leg}")
        ax.plot(*sc["start"][:2], "ko")
        ax.plot(*sc["goal"][:2], "k*", ms=11)
        ax.set_aspect("equal")
        ax.set_title(f"{sc['name']}: TCP paths (top view)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7, loc="best")
        ax2.axhline(1.0, color="k", ls="--", lw=1, label="safety distance")
        ax2.set_ylim(0.0, 4.0)
        ax2.set_xlabel("time in the leg (s)")
        ax2.set_ylabel("min over pairs: server distance / its margin")
        ax2.set_title(f"{sc['name']}: closest pair relative to its safety distance")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _margins_of(res: dict, rec: Any) -> np.ndarray:
    m = {}
    for r in res["runs"]:
        for name, v in r["min_server_distance_over_margin"].items():
            m[name] = v
    # the margins themselves: the scene's (paper: 0.10 environment, 0.05 self pairs)
    return np.array([0.05 if not name.endswith(":environment") else 0.10 for name in rec.pairs])
