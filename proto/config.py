"""Transport flags shared by every `clearance` command, and the Zenoh config they make.

``zenoh_settings()`` gives (key path, value) pairs; ``zenoh_config()`` puts them
into a ``zenoh.Config`` (from ``--config FILE`` or a default config) -- the one
place every process builds its session config. Zenoh is imported only there.
Every flag can also come from an environment variable ``CLEARANCE_<FLAG>``
(e.g. ``CLEARANCE_CONNECT=tcp/10.0.0.2:7447``).
"""
from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from typing import Any

#: Where the server listens, and the client connects, unless told otherwise.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
ENV_PREFIX = "CLEARANCE_"


#: The choices of every long-running command's --log-level.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def env(name: str, default: str | None = None) -> str | None:
    """The environment's value of flag ``--<name>``: ``CLEARANCE_<NAME>`` (dashes as underscores), or ``default``."""
    return os.environ.get(ENV_PREFIX + name.upper().replace("-", "_"), default)


def _env_list(name: str) -> list[str] | None:
    v = env(name)
    return [e for e in v.split(",") if e] if v else None


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every flag's help says its default: appended unless the text already says it ("default ...");
    a required flag says "(required)" instead."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.required and action.option_strings:
            return text if "required" in text else f"{text} (required)".strip()
        if "default" in text or action.default is argparse.SUPPRESS or not action.option_strings:
            return text
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            return f"{text} (default: {'on' if action.default else 'off'})".strip()
        if action.default is None or action.default == []:
            return f"{text} (default: none)".strip()
        return f"{text} (default: %(default)s)".strip()


#: Flags people reach for that are spelled otherwise here: an endpoint is --listen (where a process
#: listens) or --connect (where it connects), each a whole <protocol>/<host>:<port>.
ENDPOINT_WORDS = ("--port", "--host", "--bind", "--address", "--addr", "--endpoint", "--server", "--router", "--url",
                  "--peer")


def flag_hints(parser: argparse.ArgumentParser, unknown: list[str], *, listens: bool) -> str:
    """``unrecognized arguments: --port 7447 (--port: did you mean --listen?)``: the close flags of
    ``parser`` for each unknown flag. listens : the command listens by default (a server), so an
    endpoint word means --listen first; else --connect."""
    import difflib

    known = [o for a in parser._actions for o in a.option_strings if o.startswith("--")]
    hints = []
    for word in unknown:
        flag = word.split("=", 1)[0]
        if not flag.startswith("--"):
            continue
        near = difflib.get_close_matches(flag, known, n=1, cutoff=0.6)
        if flag in ENDPOINT_WORDS:
            near = [f for f in (("--listen", "--connect") if listens else ("--connect", "--listen")) if f in known][:1]
        if near:
            hints.append(f"{flag}: did you mean {' or '.join(near)}?")
    text = f"unrecognized arguments: {' '.join(unknown)}"
    return f"{text} ({'; '.join(hints)})" if hints else text


class CommandParser(argparse.ArgumentParser):
    """The parser of one command: an unknown flag is refused with this command's usage and the close
    flags (``--port: did you mean --listen?``), not just "unrecognized arguments".

    listens : the command listens by default (a server): endpoint words point to --listen.
    """

    def __init__(self, *a: Any, listens: bool = False, **kw: Any) -> None:
        kw.setdefault("formatter_class", HelpFormatter)
        super().__init__(*a, **kw)
        self.listens = listens

    def parse_args(self, args: Any = None, namespace: Any = None) -> argparse.Namespace:  # type: ignore[override]
        ns, unknown = self.parse_known_args(args, namespace)
        if unknown:
            self.error(flag_hints(self, unknown, listens=self.listens))
        return ns


def floats_arg(text: str, n: int | None, flag: str) -> tuple[float, ...]:
    """A flag's comma-separated finite numbers (``n`` of them, or any count when None); SystemExit saying which flag."""
    import math

    want = f"{n} " if n is not None else ""
    try:
        v = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise SystemExit(f"{flag}: expected {want}comma-separated numbers, got {text!r}") from None
    if (n is not None and len(v) != n) or not all(math.isfinite(x) for x in v):
        raise SystemExit(f"{flag}: expected {want}comma-separated finite numbers, got {text!r}")
    return v


#: The commands that listen by default (servers): an endpoint word (--port) means --listen there.
LISTENING_COMMANDS = ("clearance serve", "clearance serve-live", "clearance router")


def command_main(prog: str, doc: str | None, add_arguments: Any, run: Any, argv: list[str] | None = None) -> int:
    """``main(argv)`` of a command module run on its own (``python -m ...``): the parser ``clearance <command>`` builds."""
    parser = CommandParser(prog=prog, description=(doc or prog).strip().splitlines()[0],
                           listens=prog in LISTENING_COMMANDS)
    add_arguments(parser)
    return int(run(parser.parse_args(argv)) or 0)


def add_log_level_argument(parser: argparse.ArgumentParser, default: str = "INFO") -> None:
    """--log-level [env CLEARANCE_LOG_LEVEL]."""
    parser.add_argument("--log-level", default=env("log-level", default), choices=LOG_LEVELS,
                        help=f"log threshold (default {default}) [env CLEARANCE_LOG_LEVEL]")


def add_transport_arguments(parser: argparse.ArgumentParser) -> None:
    """--mode / --listen / --connect / --config / --scouting (the zenoh-python example set)."""
    g = parser.add_argument_group("Zenoh transport")
    g.add_argument("--mode", choices=MODES, default=env("mode"),
                   help="Zenoh session mode (default peer) [env CLEARANCE_MODE]")
    g.add_argument("--listen", "-l", action="append", metavar="ENDPOINT", default=None,
                   help=f"endpoint to listen on, repeatable (server default {DEFAULT_ENDPOINT}; "
                        "clients listen nowhere) [env CLEARANCE_LISTEN, comma-separated]")
    g.add_argument("--connect", "-e", action="append", metavar="ENDPOINT", default=None,
                   help=f"endpoint to connect to, repeatable (client default {DEFAULT_ENDPOINT}; "
                        "the server connects nowhere) [env CLEARANCE_CONNECT, comma-separated]")
    g.add_argument("--config", "-c", metavar="FILE", default=env("config"),
                   help="Zenoh JSON5 config file; the flags above override it [env CLEARANCE_CONFIG]")
    g.add_argument("--scouting", action="store_true", default=bool(env("scouting")),
                   help="enable multicast scouting (off by default: explicit endpoints only)")
    g.add_argument("--scene-name", metavar="NAME", default=env("scene-name"),
                   help="scene name in the key expressions (serve, sim, control: default the scene's own name "
                        "(--empty: empty); one-shot clients such as query, info, upload: the one scene whose server "
                        "answers on the network) [env CLEARANCE_SCENE_NAME]")


@dataclass(frozen=True)
class TransportConfig:
    """What the transport flags say. None = not given (role defaults apply)."""

    mode: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    config_file: str | None = None
    scouting: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "TransportConfig":
        listen = args.listen if args.listen is not None else _env_list("LISTEN")
        connect = args.connect if args.connect is not None else _env_list("CONNECT")
        return cls(
            mode=args.mode,
            listen=None if listen is None else tuple(listen),
            connect=None if connect is None else tuple(connect),
            config_file=args.config,
            scouting=bool(args.scouting),
        )

    @classmethod
    def server(cls, listen: str = DEFAULT_ENDPOINT) -> "TransportConfig":
        return cls(listen=(listen,), connect=())

    @classmethod
    def client(cls, connect: str = DEFAULT_ENDPOINT) -> "TransportConfig":
        return cls(listen=(), connect=(connect,))

    def zenoh_settings(self, *, role: str) -> list[tuple[str, Any]]:
        """(config key path, value) pairs for a ``role`` of "server" or "client".

        With a config file, only what a flag says explicitly (plus scouting off
        unless --scouting) overrides it; without one the role defaults apply.
        """
        out: list[tuple[str, Any]] = []
        from_file = self.config_file is not None
        if self.mode is not None or not from_file:
            out.append(("mode", self.mode or "peer"))
        listen = self.listen
        if listen is None and not from_file:
            listen = (DEFAULT_ENDPOINT,) if role == "server" else ()
        if listen is not None:
            out.append(("listen/endpoints", list(listen)))
        connect = self.connect
        if connect is None and not from_file:
            connect = () if role == "server" else (DEFAULT_ENDPOINT,)
        if connect is not None:
            out.append(("connect/endpoints", list(connect)))
        if not self.scouting:
            out.append(("scouting/multicast/enabled", False))
        if True:  # also over a config file: a correctness workaround, not a tunable
            # zenoh #2628: under CPU load a query sent through shared memory can be
            # dropped silently; keep SHM for puts (large clouds) only.
            out.append(("transport/shared_memory/transport_optimization/messages", ["put"]))
        return out

    def json5(self, *, role: str) -> str:
        """The whole config as JSON5 text (nested objects), for ``zenoh.Config.from_json5``."""
        root: dict[str, Any] = {}
        for path, value in self.zenoh_settings(role=role):
            node = root
            parts = path.split("/")
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = value
        return json.dumps(root)


#: How a session retries an endpoint it lost (or never reached), unless a --config file says
#: otherwise: every 0.1 s at first, at most every 0.5 s (Zenoh's default backs off from 1 s to
#: 4 s, so a controller resumed up to 4 s after its restarted server was up again).
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


def zenoh_config(tc: TransportConfig, *, role: str = "client") -> Any:
    """A ``zenoh.Config`` from the transport flags (``--config FILE`` first, flags over it).

    role : "server" (listens on the default endpoint unless told otherwise) or
        "client" (connects to it).
    """
    import zenoh

    if tc.config_file:
        cfg = zenoh.Config.from_file(tc.config_file)
        for path, value in tc.zenoh_settings(role=role):
            cfg.insert_json5(path, json.dumps(value))
    else:
        cfg = zenoh.Config.from_json5(tc.json5(role=role))
    if cfg.get_json("connect/retry") in (None, "null"):
        cfg.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return cfg
