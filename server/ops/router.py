"""`clearance router`: a Zenoh router (what `zenohd` does) for server, controller and simulator on different hosts.

A Python session opened in ``router`` mode is a full Zenoh router: it listens
on its endpoints, routes queries, replies, puts and liveliness between the
sessions connected to it, and (with ``--config``) enforces that config's
authentication and access-control list for everything passing through it.
Behind a router every other process runs in **client** mode and connects to
it (two peer-mode sessions that only share a router cannot talk, since Zenoh
1.9). Multicast scouting stays off: endpoints are explicit.

    clearance router --listen tcp/0.0.0.0:7447
    clearance serve  --mode client --connect tcp/ROUTER:7447
    clearance control --mode client --connect tcp/ROUTER:7447 ...

The handlers of SIGINT / SIGTERM only set a flag; the main loop then closes
the session and exits 0.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from typing import Any

from clearance.proto.config import (
    DEFAULT_ENDPOINT,
    TransportConfig,
    add_log_level_argument,
    add_transport_arguments,
    command_main,
)
from clearance.proto.lifecycle import Lifecycle, configure_logging

log = logging.getLogger("clearance.router")


def router_transport(args: argparse.Namespace) -> TransportConfig:
    """The transport flags, in router mode; listen on DEFAULT_ENDPOINT and connect nowhere unless told."""
    tc = TransportConfig.from_args(args)
    from_file = tc.config_file is not None
    listen = tc.listen if tc.listen is not None or from_file else (DEFAULT_ENDPOINT,)
    connect = tc.connect if tc.connect is not None or from_file else ()
    return TransportConfig(mode="router", listen=listen, connect=connect, config_file=tc.config_file,
                           scouting=tc.scouting)


class Router(Lifecycle):
    """A router-mode Zenoh session on the shared lifecycle: a start-up line, serve until a signal, a clean stop."""

    process_name = "clearance router"
    _log = log

    def __init__(self, transport: TransportConfig) -> None:
        self.transport = transport
        self.session: Any = None
        self.should_exit = threading.Event()

    def startup(self) -> None:
        from clearance.proto.session import build_config, open_session
        from clearance.proto.sessionlog import watch_refusals, watch_sessions

        watch_refusals(build_config(self.transport, role="server"), log)
        self.session = open_session(self.transport, role="server")
        self._sessions = watch_sessions(self.session, log)
        settings = dict(self.transport.zenoh_settings(role="server"))
        listen = settings.get("listen/endpoints")
        where = ", ".join(listen) if listen else f"the endpoints of {self.transport.config_file}"
        connect = settings.get("connect/endpoints") or []
        log.info("clearance router: zid %s listening on %s%s, pid %d", self.session.info.zid(), where,
                 f", connected to {', '.join(connect)}" if connect else "", os.getpid())

    def serve_forever(self) -> None:
        while not self.should_exit.wait(0.5):
            pass

    def shutdown(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_log_level_argument(parser)
    add_transport_arguments(parser)  # --mode is ignored: always router


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    if args.mode not in (None, "router"):
        log.warning("clearance router: --mode %s ignored (always router)", args.mode)
    return Router(router_transport(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance router", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
