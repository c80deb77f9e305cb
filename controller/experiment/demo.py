"""`clearance demo`: the paper's experiment end to end (server, simulator, controller) with a report.

The crane's demo (controller.experiment.crane_demo) on the paper's scene, or the
arm's (controller.experiment.arm_demo) on a scene whose ``[demo]`` table names a
URDF robot (``--scene iiwa_table``). Both write a report folder: report.md (the
legs table, the acceptance list, the timing by cause, the pictures),
metrics.json, the PNG pictures, recording.npz and the processes' logs. The
command exits with 3 when an acceptance criterion fails (``--no-strict``: 0
once the report is written), 1 when the demo could not run.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from clearance.controller.experiment.arm_demo import is_arm_scene, run_arm_demo
from clearance.controller.experiment.base.config import DemoConfig
from clearance.controller.experiment.base.processes import Proc, free_port
from clearance.controller.experiment.crane_demo import run_demo, scenario_of
from clearance.proto.config import command_main

__all__ = ["DemoConfig", "Proc", "add_arguments", "exit_code", "free_port", "main", "run", "run_arm_demo", "run_demo",
           "scenario_of"]

#: The exit code of a demo whose acceptance failed (with --strict, the default).
EXIT_ACCEPTANCE_FAILED = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="report", help="report folder (default ./report)")
    parser.add_argument("--scene", metavar="SCENE_FILE", default=None,
                        help="scene TOML, or a shipped scene's name (default the paper scene: the crane; iiwa_table: "
                             "the 7-DOF arm at a table, controller/experiment/arm_demo.py)")
    parser.add_argument("--environment", choices=("scan", "grid"), default="scan",
                        help="the server's environment cloud: a simulated laser scan (default) or the scene file's own")
    parser.add_argument("--quick", action="store_true",
                        help="short run for CI: 0.5 s holds, no conventional return leg")
    parser.add_argument("--radius-m", type=float, default=2.5, help="start/goal TCP radius (default 2.5 m)")
    parser.add_argument("--slew-deg", type=float, default=30.0, help="start slew +deg, goal -deg (default 30)")
    parser.add_argument("--height-m", type=float, default=1.0, help="start/goal TCP height (default 1.0 m)")
    parser.add_argument("--hold-s", type=float, default=None, help="hold at each end (default 2 s, quick 0.5 s)")
    parser.add_argument("--leg-timeout-s", type=float, default=45.0, help="give a leg up after this (default 45 s)")
    parser.add_argument("--realtime", choices=("auto", "on", "off"), default="auto",
                        help="SCHED_FIFO priorities for server, simulator and controller (default auto: if permitted)")
    parser.add_argument("--no-plots", action="store_true", help="metrics only")
    parser.add_argument("--strict", dest="strict", action="store_true", default=True,
                        help=f"exit with code {EXIT_ACCEPTANCE_FAILED} when an acceptance criterion fails (the "
                             "default; the flag is kept for scripts that pass it)")
    parser.add_argument("--no-strict", dest="strict", action="store_false",
                        help="exit with 0 once the report is written, whatever the acceptance (default: strict)")
    parser.add_argument("--law", choices=("avoid", "cbf", "paper"), default="avoid",
                        help="law of the avoidance legs (default avoid: the full APF law; see README)")
    parser.add_argument("--comparison", choices=("full", "quick", "off"), default=None,
                        help="the laws side by side in lockstep after the real-time legs: every scenario and the "
                             "ablation (full, the default), three modes on one leg (quick, the default with --quick), "
                             "off")
    parser.add_argument("--view", action="store_true",
                        help="open the live 3D view in the browser during the legs (`clearance view`; prints the URL)")
    parser.add_argument("--view-port", type=int, default=8080, help="port of the view's page (0: any free one)")
    parser.add_argument("--view-wait-s", type=float, default=0.0,
                        help="with --view: wait this long after printing the URL before the first leg")
    parser.add_argument("--control-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `clearance control` (e.g. --control-arg=--gain=k_v=1.0)")


def config_of(args: argparse.Namespace, command: str = "") -> DemoConfig:
    """The DemoConfig of the parsed flags."""
    hold = args.hold_s if args.hold_s is not None else (0.5 if args.quick else 2.0)
    return DemoConfig(out_dir=args.out, scene_path=args.scene, environment=args.environment, radius_m=args.radius_m,
                      slew_deg=args.slew_deg, height_m=args.height_m, hold_s=hold, leg_timeout_s=args.leg_timeout_s,
                      quick=args.quick, realtime=args.realtime, plots=not args.no_plots,
                      extra_control_args=tuple(args.control_arg), law=args.law,
                      comparison=args.comparison or ("quick" if args.quick else "full"),
                      view_port=args.view_port if args.view else None, view_wait_s=args.view_wait_s, command=command)


def exit_code(metrics: dict, strict: bool) -> int:
    """0 when the acceptance passed (or not strict), EXIT_ACCEPTANCE_FAILED when it failed."""
    return EXIT_ACCEPTANCE_FAILED if strict and not metrics["acceptance"]["pass"] else 0


def failed_message(metrics: dict, strict: bool) -> str:
    """The stderr line of a failed acceptance: which criteria, and what the exit code means."""
    failed = [c["criterion"] for c in metrics["acceptance"]["criteria"] if not c["pass"]]
    tail = (f"exit {EXIT_ACCEPTANCE_FAILED} (--no-strict: exit 0 once the report is written)" if strict
            else "exit 0 (--no-strict)")
    return f"clearance demo: acceptance failed ({len(failed)} of {len(metrics['acceptance']['criteria'])} " \
           f"criteria: {'; '.join(failed)}); {tail}"


def command_line(argv: list[str] | None = None) -> str:
    """The command that ran the demo, as `clearance demo ...` (argv: the demo's own flags; default sys.argv's)."""
    if argv is None:
        argv = sys.argv[2:] if Path(sys.argv[0]).name == "clearance" else sys.argv[1:]
    return shlex.join(["clearance", "demo", *argv])


def run(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    cfg = config_of(args, command_line(argv))
    try:
        metrics = run_arm_demo(cfg) if is_arm_scene(cfg.scene_path) else run_demo(cfg)
    except RuntimeError as exc:
        print(f"clearance demo: {exc}", file=sys.stderr)
        return 1
    if not metrics["acceptance"]["pass"]:
        print(failed_message(metrics, args.strict), file=sys.stderr)
    return exit_code(metrics, args.strict)


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance demo", __doc__, add_arguments, lambda a: run(a, argv), argv)


if __name__ == "__main__":
    sys.exit(main())
