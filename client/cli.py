"""The `clearance` command: one thin dispatcher over the subcommands of every package.

Each subcommand lives next to the code it drives and is registered here by
module name; only the chosen subcommand's module is imported, so `clearance
--help` does not import Zenoh or the engine. A subcommand module offers ``add_arguments(parser)`` and
``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from clearance.proto.config import LISTENING_COMMANDS, CommandParser, HelpFormatter, flag_hints

#: name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("clearance.server.bench.distance", "benchmark the distance methods on the paper's scenario"),
    "serve": ("clearance.server.service.daemon", "run the collision server daemon"),
    "query": ("clearance.client.query", "send one distance query to the server"),
    "plan": ("clearance.server.plan.cli", "plan a collision-free path of a scene's robot on the server's certified checks"),
    "info": ("clearance.client.info", "list the server's clouds, pairs, robots and stats"),
    "scan": ("clearance.server.scan.sweep", "simulate a rotating 2D laser scan; save, put or stream it"),
    "upload": ("clearance.server.ros2.bag_upload", "put a point file (PLY, PCD, XYZ, CSV, NPY, LAS / LAZ, E57) to the server as a cloud"),
    "serve-live": ("clearance.server.service.live_env", "run the server with a live environment rebuilt from streamed scans"),
    "scan-bench": ("clearance.server.bench.scan", "benchmark the scan pipeline and queries during live updates"),
    "sim": ("clearance.controller.sim.simulator", "run the simulator of the crane or a URDF arm (joints, ground truth, watchdog)"),
    "camera-sim": ("clearance.controller.sim.camera", "simulate a depth camera seeing the simulated arm and a walking person (ROS 2 Image over rmw_zenoh)"),
    "control": ("clearance.controller.loop", "run the 10 ms collision-avoidance controller"),
    "demo": ("clearance.controller.experiment.demo", "run the paper's experiment end to end and write a report"),
    "law-bench": ("clearance.controller.law_bench",
                  "benchmark: the law's step in process, crane and iiwa arm, every mode, by the number of near pairs"),
    "cycle-bench": ("clearance.controller.cycle_bench",
                    "benchmark: the control loop's own cost per cycle on the crane (pacing, checks, law, publishing)"),
    "view": ("clearance.client.view.app", "serve a live 3D view of a running server in the browser (the [view] extra)"),
    "view-bench": ("clearance.client.view.bench", "benchmark: the server's 100 Hz answers with and without a view open"),
    "router": ("clearance.server.ops.router", "run a Zenoh router (like zenohd) for server, controller and simulator on different hosts"),
    "load-bench": ("clearance.server.bench.load", "load test: N client processes at 100 Hz while the environment is replaced"),
    "stop-bench": ("clearance.server.bench.stops",
                   "benchmark: protective stops of serve + sim + control beside busy processes, per --realtime mode"),
    "secure-init": ("clearance.server.ops.secure", "write passwords, certificates and the access-controlled Zenoh configs"),
    "ros2": ("clearance.server.ros2.bridge", "bridge a ROS 2 graph over Zenoh (rmw_zenoh): point clouds and joint states in, distances and markers out"),
    "ros2-control": ("clearance.server.ros2.control_bridge",
                     "the controller's state, goal, command and status as ROS 2 topics (rmw_zenoh) for ros2_control"),
    "ros2-sim": ("clearance.server.ros2.robot_sim",
                 "a simulated robot behind ROS 2 (rmw_zenoh): joint states out, ros2_control's velocity or trajectory "
                 "commands in"),
    "ros2-bench": ("clearance.server.bench.ros2", "benchmark `clearance ros2`: a 300k-point PointCloud2 at 10 Hz against query latency"),
    "sense-bench": ("clearance.server.bench.sense", "benchmark sensing: the arm's self-filter, its accuracy at joint speeds, 30 Hz depth through `clearance ros2`"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, just that subcommand's module is imported."""
    parser = argparse.ArgumentParser(prog="clearance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CommandParser)
    for name, (module, help_) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=HelpFormatter,
                           listens=f"clearance {name}" in LISTENING_COMMANDS)
        p.set_defaults(_module=module)
        if only is None or name == only:
            importlib.import_module(module).add_arguments(p)
    return parser


def _subparser(parser: argparse.ArgumentParser, name: str) -> CommandParser:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices[name]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # Import only the chosen subcommand's module: `clearance serve` must not
    # load the simulator, and a broken optional module must not break the rest.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(chosen if chosen in SUBCOMMANDS else "")
    if chosen is not None and chosen not in SUBCOMMANDS:
        import difflib

        near = difflib.get_close_matches(chosen, list(SUBCOMMANDS), n=3)
        parser.error(f"unknown command {chosen!r}" + (f": did you mean {' or '.join(near)}?" if near else
                                                      f" (choose from {', '.join(SUBCOMMANDS)})"))
    # Unknown flags are the chosen command's error (its usage, the close flags), not the top level's.
    args, unknown = parser.parse_known_args(argv)
    if not getattr(args, "command", None):
        if unknown:
            parser.error(f"unrecognized arguments: {' '.join(unknown)} (a COMMAND comes first: clearance COMMAND --help)")
        parser.print_help()
        return 2
    if unknown:
        sub = _subparser(parser, args.command)
        sub.error(flag_hints(sub, unknown, listens=sub.listens))
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
