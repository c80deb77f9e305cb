"""The `clearance` command: one thin dispatcher over the subcommands of every package.

Each subcommand lives next to the code it drives and is registered here as
"module:attribute" so that `clearance --help` does not import Zenoh or the
engine. A subcommand module offers ``add_arguments(parser)`` and
``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

#: name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("clearance.server.bench", "benchmark the distance methods on the paper's scenario"),
    "serve": ("clearance.server.daemon", "run the collision server daemon"),
    "query": ("clearance.client.query", "send one distance query to the server"),
    "info": ("clearance.client.info", "list the server's clouds, pairs, robots and stats"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clearance", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
