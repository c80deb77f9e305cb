"""One request over Zenoh: sent to every matching server, answered by a typed reply or a typed error.

The request plumbing every requesting process shares -- the Client, the
upload and scan commands, the benchmarks -- so that they route, time out and
report errors alike.

Redundant servers: by default a request goes to every matching server
(``QueryTarget.ALL``, no consolidation). A read (distance, objects, stats, a
cloud get) takes the first reply and leaves the rest, so a dead or hung
server costs nothing while another answers; a write (cloud put / delete)
waits for every server's reply and succeeds only when all that answered
applied it. ``target="best_matching"`` sends each request to one server that
Zenoh picks instead (a hung one then times out until its lease expires).

Fairness: every request carries this requester's client id as the selector
parameter ``client=<id>`` (README "Wire protocol"); the server queues distance
queries per id, so another client's flood never drops this one's queries.
"""
from __future__ import annotations

import os
import secrets
import time
from typing import Any

from clearance.proto import codec, keys
from clearance.proto.config import TransportConfig
from clearance.proto.errors import NoServer, RequestTimeout, ServerError
from clearance.proto.messages import Empty
from clearance.proto.session import AUTH_OR_UNREACHABLE, connect_endpoints, connected_to_no_one, open_session

#: Default timeout of a request, seconds; puts of big clouds get PUT_TIMEOUT_S.
DEFAULT_TIMEOUT_S = 1.0
PUT_TIMEOUT_S = 30.0
#: Which servers a request goes to (see the module docstring).
TARGETS = ("all", "best_matching")


class Requester:
    """Requests of one scene over one Zenoh session.

    session : an open zenoh.Session to use (not closed by ``close``), or None
        to open one from ``transport``.
    scene : the scene name in the key expressions (``clearance/<scene>/v1/...``).
    timeout_s : default request timeout, seconds.
    fmt : codec.MSGPACK (default) or codec.JSON; the server answers in it.
    target : "all" or "best_matching" (see the module docstring).
    client_id : the id the server's fair queue knows this requester by (1-64 of
        ``[A-Za-z0-9_.-]``); None: a new one, ``<pid>-<8 hex digits>``.
    """

    def __init__(self, session: Any = None, *, transport: TransportConfig | None = None, scene: str = "paper",
                 timeout_s: float = DEFAULT_TIMEOUT_S, fmt: str = codec.MSGPACK, target: str = "all",
                 client_id: str | None = None) -> None:
        import zenoh

        if target not in TARGETS:
            raise ValueError(f"target: expected one of {TARGETS}, got {target!r}")
        self.scene = keys.check_name(scene, "scene name")
        self.client_id = keys.check_name(client_id if client_id is not None else new_client_id(), "client id")
        #: the selector parameters every request carries
        self.parameters = f"{keys.CLIENT_PARAMETER}={self.client_id}"
        self.timeout_s = float(timeout_s)
        self.fmt = fmt
        self.target = target
        # No consolidation: with the default (AUTO = LATEST for plain keys) Zenoh
        # holds every reply until all servers have answered, i.e. until the
        # slowest (or a hung one's timeout).
        self.route = {
            "target": zenoh.QueryTarget.ALL if target == "all" else zenoh.QueryTarget.BEST_MATCHING,
            "consolidation": zenoh.ConsolidationMode.NONE,
        }
        self._own = session is None
        tc = transport or TransportConfig()
        self._endpoints = ", ".join(connect_endpoints(tc)) if session is None else ""
        self.session = open_session(tc, role="client") if session is None else session

    def declare_querier(self, key: str) -> Any:
        """A declared, reusable query on ``key`` with this requester's route and timeout (steadier latency)."""
        return self.session.declare_querier(key, timeout=self.timeout_s, **self.route)

    def close(self) -> None:
        if self._own and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> "Requester":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def call(self, key: str, payload: bytes, timeout_s: float | None = None, querier: Any = None, *,
             write: bool = False) -> bytes:
        """The payload of the (first) success reply; raises the typed error otherwise.

        A read returns at the first success; an error reply is raised only when
        no server answered with one (a redundant server's answer is not lost to
        another's ``busy``). A write collects every server's reply (until
        Zenoh's final, or the timeout) and fails unless all that answered said
        yes. ``querier`` (from ``declare_querier``) replaces the session's get.
        """
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        t0 = time.perf_counter()
        if querier is not None:
            replies = querier.get(payload=payload, encoding=self.fmt, parameters=self.parameters)
        else:
            replies = self.session.get(f"{key}?{self.parameters}", payload=payload, encoding=self.fmt, timeout=timeout,
                                       **self.route)
        if not write:
            first_err = None
            for r in replies:
                ok = r.ok
                if ok is not None:
                    return ok.payload.to_bytes()
                if first_err is None:
                    first_err = error_of(r.err, key, timeout, time.perf_counter() - t0)
            if first_err is not None:
                raise first_err
            raise self.no_server(key)
        oks: list[bytes] = []
        errs: list[Exception] = []
        for r in replies:
            if r.ok is not None:
                oks.append(r.ok.payload.to_bytes())
            else:
                errs.append(error_of(r.err, key, timeout, time.perf_counter() - t0))
        if errs:
            first = next((e for e in errs if isinstance(e, ServerError)), errs[0])
            if oks:  # some servers applied it, another refused or did not answer: say so
                note = f" ({len(oks)} server(s) applied it, {len(errs)} did not: the servers now differ; retry)"
                if isinstance(first, ServerError):
                    err = ServerError(first.code, first.message + note)
                else:
                    err = type(first)(str(first) + note)
                raise err
            raise first
        if not oks:
            raise self.no_server(key)
        return oks[0]

    def wait_for_server(self, within_s: float = 60.0, *, alive: Any = None) -> None:
        """Return once a server of this scene answers ``objects`` (a fresh one builds its indexes first).

        alive : a callable, false once the server process being waited for has
            exited (then its NoServer is raised at once).
        """
        deadline = time.monotonic() + within_s
        while True:
            try:
                self.call(keys.objects(self.scene), Empty().encode(self.fmt), timeout_s=min(2.0, within_s))
                return
            except NoServer:
                if time.monotonic() > deadline or (alive is not None and not alive()):
                    raise
                time.sleep(0.1)

    def no_server(self, key: str) -> NoServer:
        if connected_to_no_one(self.session):  # a wrong password looks like this in peer mode
            where = f": {self._endpoints}" if self._endpoints else ""
            return NoServer(f"no server answered on {key}: this session is connected to no Zenoh node "
                            f"({AUTH_OR_UNREACHABLE}{where})")
        return NoServer(
            f"no server answered on {key}: not running, wrong key (scene {self.scene!r}, protocol "
            f"v{keys.PROTOCOL_VERSION}), or denied by access control"
        )


def new_client_id() -> str:
    """A fresh client id: ``<pid>-<8 hex digits>`` (unique per requester in practice)."""
    return f"{os.getpid()}-{secrets.token_hex(4)}"


def error_of(err: Any, key: str, timeout_s: float, elapsed_s: float) -> Exception:
    """The typed error of a Zenoh ReplyError: the server's error reply, a timeout, or raw text."""
    raw = err.payload.to_bytes()
    try:
        d = codec.loads(raw, codec.format_of(err.encoding))
        if "code" in d:
            return ServerError(str(d.get("code")), str(d.get("message", "")))
    except Exception:
        pass
    if raw == b"Timeout":
        return RequestTimeout(f"no reply on {key} within {timeout_s:g} s (waited {elapsed_s:.3f} s)")
    return ServerError("error", raw.decode("utf-8", "replace"))
