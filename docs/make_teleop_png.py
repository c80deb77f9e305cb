"""Make docs/teleop_paths.png and print the table of docs/controller.md "Teleoperation": the lockstep runs of
tests/controller/test_teleop_scenarios.py (the crane and the iiwa pushed past an obstacle, along a wall, into a
corner, under avoid, cbf and servo-halt), the TCP's path seen from above with the obstacles' footprints.

    .venv/bin/python docs/make_teleop_png.py [OUT.png]
"""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.controller.test_teleop_scenarios import CASES, LAWS, push_of, run, test_table  # noqa: E402

COLOURS = {"avoid": "tab:blue", "cbf": "tab:green", "servo-halt": "tab:red"}
#: The scenes' own obstacles near the pushes (x, y centre, x, y size, m): the iiwa_table scene's box.
SCENE_BOXES = {"crane": [], "iiwa": [((0.58, 0.0), (0.16, 0.20))]}


def main(out: Path) -> None:
    fig, axes = plt.subplots(2, 3, figsize=(13, 8.5))
    for ax, (robot, scenario) in zip(axes.ravel(), CASES):
        push = push_of(robot, scenario)
        boxes = [((m.start_m[0], m.start_m[1]), m.size_m[:2]) for m in push.obstacles] + SCENE_BOXES[robot]
        for (cx, cy), (sx, sy) in boxes:
            ax.add_patch(Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, color="0.6"))
        end = np.asarray(push.start) + np.asarray(push.twist) * push.duration_s
        ax.plot([push.start[0], end[0]], [push.start[1], end[1]], "k--", lw=1, label="commanded")
        for mode in LAWS:
            rec, f = run(robot, scenario, mode)
            tcp = np.asarray(rec.tcp)
            ax.plot(tcp[:, 0], tcp[:, 1], color=COLOURS[mode], lw=2,
                    label=f"{mode}: {100 * f['achieved']:.0f} %, {f['worst_over_margin']:.2f}x")
        ax.plot(*push.start[:2], "ko")
        ax.set_title(f"{robot}: {scenario}")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("TCP paths under a constant operator twist (from above; grey: obstacles; achieved, min clearance / "
                 "safety distance)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    test_table()


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("teleop_paths.png"))
