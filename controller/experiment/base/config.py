"""What `clearance demo` is told: one configuration for the crane's demo and the arm's."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DemoConfig:
    """What `clearance demo` is told.

    radius_m, slew_deg, height_m : the crane's start TCP (r, +slew, z); the goal is at -slew.
    hold_s : hold at each end. leg_timeout_s : a leg that has not reached its
    goal by then is reported as not reached. realtime : "auto" (SCHED_FIFO for
    the processes if permitted), "on" (required), "off".
    command : the command line that ran the demo, for the report's page ("" when not known).
    """

    out_dir: str = "report"
    scene_path: str | None = None
    scene_name: str = "paper"
    radius_m: float = 2.5
    slew_deg: float = 30.0
    height_m: float = 1.0
    hold_s: float = 2.0
    leg_timeout_s: float = 45.0
    quick: bool = False
    realtime: str = "auto"
    plots: bool = True
    progress: bool = True
    extra_control_args: tuple[str, ...] = ()
    #: the law of the avoidance legs (controller.law modes: avoid, cbf, paper)
    law: str = "avoid"
    #: after the real-time legs, the laws side by side in lockstep (experiment.comparison):
    #: "full" (every scenario, the ablation), "quick" (three modes, one leg), "off"
    comparison: str = "full"
    #: "scan": the environment cloud the server uses is a simulated laser scan
    #: (server/scan/scanner.py: real occlusion, density falling with distance),
    #: put to the server before the run; "grid": the scene file's own cloud.
    environment: str = "scan"
    #: the live view in the browser (`clearance view`) during the real-time legs: its port
    #: (0: any free one), or None for no view
    view_port: int | None = None
    #: with the view: seconds to wait after printing its URL before the first leg (time to open the page)
    view_wait_s: float = 0.0
    command: str = ""


def say(cfg: DemoConfig, text: str) -> None:
    """Print a progress line (unless cfg.progress is off)."""
    if cfg.progress:
        print(text, flush=True)


def run_info(cfg: DemoConfig, realtime: bool, wall_s: float, probes: dict | None,
             load_at_start: tuple[float, ...] | None) -> dict:
    """metrics.json's "run": how and where the demo ran (CPUs, load average at its start and end, SCHED_FIFO,
    the law, the command) and the scheduler probes' reports (None: that probe did not report)."""
    import os

    probes = probes or {}
    return {"quick": cfg.quick, "hold_s": cfg.hold_s, "realtime_sched_fifo": realtime, "wall_s": wall_s,
            "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0),
            "load_average_at_start_1_5_15": list(load_at_start) if load_at_start else None,
            "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "law": cfg.law, "command": cfg.command,
            "scheduler_probe": probes.get("probe"), "scheduler_probe_server_priority": probes.get("probe_server")}
