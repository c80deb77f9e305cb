"""The Python client of the collision server: typed requests, typed results, typed errors.

>>> with Client.open(TransportConfig.client("tcp/127.0.0.1:7447"), scene="paper") as c:
...     r = c.distance({"boom": T_world_boom}, margin_m=0.2)
...     r.min_distance_m

Results mirror the engine's (DistanceReply ~ QueryResult, PairResult ~
PairDistance). Timeouts are in seconds. Errors: ServerError (code, message),
RequestTimeout, NoServer, all ClientError.

Redundant servers: by default every request goes to every matching server
(``QueryTarget.ALL``, no consolidation). A read (distance, objects, stats, a
cloud get) takes the first reply and leaves the rest, so a dead or hung
server costs nothing while another answers; a write (cloud put / delete)
waits for every server's reply and succeeds only when all that answered
applied it. ``target="best_matching"`` sends each request to one server that
Zenoh picks instead (a hung one then times out until its lease expires).
"""
from __future__ import annotations

import time
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from clearance.proto import codec, keys
from clearance.proto.config import TransportConfig
from clearance.proto.messages import (
    CloudInfo,
    CloudReply,
    CloudRequest,
    DistanceReply,
    DistanceRequest,
    Empty,
    ObjectsReply,
    Pair,
    StatsReply,
)

from .errors import NoServer, RequestTimeout, ServerError

#: Default timeout of a request, seconds; puts of big clouds get PUT_TIMEOUT_S.
DEFAULT_TIMEOUT_S = 1.0
PUT_TIMEOUT_S = 30.0
#: Which servers a request goes to (see the module docstring).
TARGETS = ("all", "best_matching")


def zenoh_config(tc: TransportConfig, *, role: str = "client") -> Any:
    """A ``zenoh.Config`` from the transport flags (``--config FILE`` first, flags over it)."""
    import json

    import zenoh

    if tc.config_file:
        cfg = zenoh.Config.from_file(tc.config_file)
        for path, value in tc.zenoh_settings(role=role):
            cfg.insert_json5(path, json.dumps(value))
        return cfg
    return zenoh.Config.from_json5(tc.json5(role=role))


class Client:
    """A client of one scene's server.

    session : an open zenoh.Session to use (not closed by ``close``), or None
        to open one from ``transport``.
    scene : the scene name in the key expressions (``clearance/<scene>/v1/...``).
    timeout_s : default request timeout, seconds.
    fmt : codec.MSGPACK (default) or codec.JSON.
    use_querier : send distance queries through a declared Querier (steadier).
    target : "all" (default: every matching server; reads take the first
        reply, writes wait for all) or "best_matching" (one server Zenoh picks).
    """

    def __init__(
        self,
        session: Any = None,
        *,
        transport: TransportConfig | None = None,
        scene: str = "paper",
        timeout_s: float = DEFAULT_TIMEOUT_S,
        fmt: str = codec.MSGPACK,
        use_querier: bool = True,
        target: str = "all",
    ) -> None:
        import zenoh

        if target not in TARGETS:
            raise ValueError(f"target: expected one of {TARGETS}, got {target!r}")
        self.scene = keys.check_name(scene, "scene name")
        self.timeout_s = float(timeout_s)
        self.fmt = fmt
        self.target = target
        # No consolidation: with the default (AUTO = LATEST for plain keys) Zenoh
        # holds every reply until all servers have answered, i.e. until the
        # slowest (or a hung one's timeout).
        self._route = {
            "target": zenoh.QueryTarget.ALL if target == "all" else zenoh.QueryTarget.BEST_MATCHING,
            "consolidation": zenoh.ConsolidationMode.NONE,
        }
        self._own = session is None
        self.session = zenoh.open(zenoh_config(transport or TransportConfig(), role="client")) if session is None else session
        self._querier = (
            self.session.declare_querier(keys.distance(self.scene), timeout=self.timeout_s, **self._route)
            if use_querier else None
        )

    @classmethod
    def open(cls, transport: TransportConfig | None = None, **kw: Any) -> "Client":
        return cls(None, transport=transport, **kw)

    @classmethod
    def from_args(cls, args: Any, **kw: Any) -> "Client":
        """From the shared transport flags (``--scene-name`` picks the scene; default "paper")."""
        return cls(None, transport=TransportConfig.from_args(args), scene=args.scene_name or "paper", **kw)

    def close(self) -> None:
        if self._querier is not None:
            self._querier.undeclare()
            self._querier = None
        if self._own and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ requests
    def distance(
        self,
        poses: Mapping[str, Any] | None = None,
        *,
        robot: str | None = None,
        q: Sequence[float] | None = None,
        pairs: Iterable[tuple[str, str]] | None = None,
        margin_m: float | None = None,
        exact: bool = False,
        method: str | None = None,
        timeout_s: float | None = None,
    ) -> DistanceReply:
        """Shortest distance of every monitored pair (or of ``pairs``).

        poses : name -> T_world_<name>, (4, 4) float, metres (world-frame clouds may be omitted).
        robot, q : instead of (or besides) poses, a robot model of the server and
            its joint vector (rad / m).
        """
        req = DistanceRequest(
            {k: v if type(v) is np.ndarray and v.dtype == np.float64 else np.asarray(v, dtype=np.float64)
             for k, v in (poses or {}).items()},
            robot, None if q is None else tuple(float(x) for x in q),
            None if pairs is None else tuple((a, b) for a, b in pairs), margin_m, exact, method,
        )
        data = self._call(keys.distance(self.scene), req.encode(self.fmt), timeout_s,
                          self._querier if timeout_s is None else None)
        return DistanceReply.decode(data, self.fmt_of_reply)

    def put_cloud(self, name: str, points: Any, *, frame: str = "world", pairs: Iterable[Pair | tuple] = (),
                  timeout_s: float | None = PUT_TIMEOUT_S) -> CloudInfo:
        """Add or replace cloud ``name``: points (n, 3) metres in ``frame``; pairs (a, b, margin_m).

        Returns once the server has stored it durably.
        """
        ps = tuple(p if isinstance(p, Pair) else Pair(*p) for p in pairs)
        req = CloudRequest("put", np.asarray(points, dtype=np.float64), frame, ps)
        rep = CloudReply.decode(self._call(keys.cloud(self.scene, name), req.encode(self.fmt), timeout_s, write=True),
                                self.fmt_of_reply)
        assert rep.cloud is not None
        return rep.cloud

    def delete_cloud(self, name: str, *, timeout_s: float | None = None) -> int:
        """Remove cloud ``name`` and its pairs; returns the new scene version."""
        rep = CloudReply.decode(self._call(keys.cloud(self.scene, name), CloudRequest("delete").encode(self.fmt), timeout_s,
                                           write=True), self.fmt_of_reply)
        return rep.scene_version

    def get_cloud(self, name: str, *, timeout_s: float | None = PUT_TIMEOUT_S) -> tuple[CloudInfo, np.ndarray]:
        """The info and points_local ((n, 3) float64, metres, the cloud's frame) of cloud ``name``."""
        rep = CloudReply.decode(self._call(keys.cloud(self.scene, name), CloudRequest("get").encode(self.fmt), timeout_s), self.fmt_of_reply)
        assert rep.cloud is not None and rep.points is not None
        return rep.cloud, rep.points

    def objects(self, *, timeout_s: float | None = None) -> ObjectsReply:
        return ObjectsReply.decode(self._call(keys.objects(self.scene), Empty().encode(self.fmt), timeout_s), self.fmt_of_reply)

    def stats(self, *, timeout_s: float | None = None) -> StatsReply:
        return StatsReply.decode(self._call(keys.stats(self.scene), Empty().encode(self.fmt), timeout_s), self.fmt_of_reply)

    def server_alive(self, *, timeout_s: float = 1.0) -> bool:
        """True when a server of this scene holds its liveliness token."""
        replies = self.session.liveliness().get(keys.alive(self.scene), timeout=timeout_s)
        return any(r.ok is not None for r in replies)

    # ------------------------------------------------------------ plumbing
    @property
    def fmt_of_reply(self) -> str:
        return self.fmt  # the server answers in the request's encoding

    def _call(self, key: str, payload: bytes, timeout_s: float | None, querier: Any = None, *,
              write: bool = False) -> bytes:
        """The payload of the (first) success reply; raises the typed error otherwise.

        A read returns at the first reply. A write collects every server's reply
        (until Zenoh's final, or the timeout) and fails unless all that answered
        said yes.
        """
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        t0 = time.perf_counter()
        if querier is not None:
            replies = querier.get(payload=payload, encoding=self.fmt)
        else:
            replies = self.session.get(key, payload=payload, encoding=self.fmt, timeout=timeout, **self._route)
        if not write:
            for r in replies:
                ok = r.ok
                if ok is not None:
                    return ok.payload.to_bytes()
                raise _error_of(r.err, key, timeout, time.perf_counter() - t0)
            raise self._no_server(key)
        oks: list[bytes] = []
        errs: list[Exception] = []
        for r in replies:
            if r.ok is not None:
                oks.append(r.ok.payload.to_bytes())
            else:
                errs.append(_error_of(r.err, key, timeout, time.perf_counter() - t0))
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
            raise self._no_server(key)
        return oks[0]

    def _no_server(self, key: str) -> NoServer:
        return NoServer(
            f"no server answered on {key}: not running, wrong key (scene {self.scene!r}, protocol "
            f"v{keys.PROTOCOL_VERSION}), or denied by access control"
        )


def _error_of(err: Any, key: str, timeout_s: float, elapsed_s: float) -> Exception:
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
