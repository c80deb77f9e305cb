"""The Python client of the collision server: typed requests, typed results, typed errors.

>>> with Client.open(TransportConfig.client("tcp/127.0.0.1:7447"), scene="paper") as c:
...     r = c.distance({"boom": T_world_boom}, margin_m=0.2)
...     r.min_distance_m

Results mirror the engine's (DistanceReply ~ QueryResult, PairResult ~
PairDistance). Timeouts are in seconds. Errors: ServerError (code, message),
RequestTimeout, NoServer, ReplyMismatch, all ClientError.

Every distance request carries a request id (increasing per Client, or the
caller's: a controller's cycle number) and the reply must echo it, with the
joint state's stamp when one was given and the sha256 of the inputs
(proto.digest); otherwise ``distance`` raises ReplyMismatch. ``tie_replies=False``
sends no id and checks nothing (for servers older than this client).

Routing (``clearance.proto.rpc``): by default every request goes to every
matching server; a read takes the first reply, a write waits for every
server's and succeeds only when all that answered applied it.
``target="best_matching"`` sends each request to one server that Zenoh picks.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from msgspec import UNSET

from clearance.proto import codec, keys
from clearance.proto.config import TransportConfig
from clearance.proto.digest import request_sha256
from clearance.proto.errors import ReplyMismatch
from clearance.proto.messages import (
    MOTION_CHECK_MAX_EVALUATIONS,
    CloudInfo,
    CloudReply,
    CloudRequest,
    DistanceBatchReply,
    DistanceBatchRequest,
    DistanceReply,
    DistanceRequest,
    Empty,
    MotionCheckReply,
    MotionCheckRequest,
    ObjectsReply,
    Pair,
    Pose,
    StatsReply,
)
from clearance.proto.rpc import DEFAULT_TIMEOUT_S, PUT_TIMEOUT_S, Requester

#: Default timeout of a batch request, seconds (10,000 arm configurations take about 1 s).
BATCH_TIMEOUT_S = 10.0


def check_tied(req: DistanceRequest, reply: DistanceReply) -> None:
    """ReplyMismatch unless ``reply`` echoes ``req``'s request_id, its state_stamp_s (when it had one) and the
    sha256 of its inputs (proto.digest); a reply without the echo is from a server that does not tie replies."""
    want = {"request_id": req.request_id, "inputs_sha256": request_sha256(req)}
    if req.state_stamp_s is not None:
        want["state_stamp_s"] = req.state_stamp_s
    for field, v in want.items():
        got = getattr(reply, field)
        if got is UNSET:
            raise ReplyMismatch(f"distance reply: no {field} echoed (expected {v!r}): the server does not tie replies "
                                "to requests (older than this client? Client(tie_replies=False) accepts that)")
        if got != v:
            raise ReplyMismatch(f"distance reply: {field} {got!r} is not the request's {v!r} (an answer to "
                                "another question)")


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
    client_id : the id the server's fair queue knows this client by (README
        "Fair service"; 1-64 of ``[A-Za-z0-9_.-]``); None: a new one per Client.
    tie_replies : send a request id with every distance request and check that the reply
        echoes it (module docstring); False: neither (servers older than this client).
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
        client_id: str | None = None,
        tie_replies: bool = True,
    ) -> None:
        self.tie_replies = tie_replies
        self._last_id = 0  # the last request id this client made up
        self._rpc = Requester(session, transport=transport, scene=scene, timeout_s=timeout_s, fmt=fmt, target=target,
                              client_id=client_id)
        self.client_id = self._rpc.client_id
        self.scene, self.timeout_s, self.fmt, self.target = self._rpc.scene, self._rpc.timeout_s, fmt, target
        self.session = self._rpc.session
        self._querier = self._rpc.declare_querier(keys.distance(self.scene)) if use_querier else None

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
        self._rpc.close()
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
        q: Sequence[float] | Mapping[str, float] | None = None,
        pairs: Iterable[tuple[str, str]] | None = None,
        margin_m: float | None = None,
        exact: bool = False,
        method: str | None = None,
        timeout_s: float | None = None,
        with_poses: bool = False,
        request_id: int | None = None,
        state_stamp_s: float | None = None,
    ) -> DistanceReply:
        """Shortest distance of every monitored pair (or of ``pairs``).

        poses : name -> T_world_<name>, (4, 4) float, metres (world-frame clouds may be omitted).
        robot, q : instead of (or besides) poses, a robot model of the server and
            its joint vector (rad / m): in the robot's joint order, or a map joint name -> value.
        with_poses : the reply also carries the poses the server used (``reply.pose_matrices()``:
            the robot's link clouds posed from ``q``); off the server's compiled path.
        request_id : the id to send (0 .. 2**64 - 1; a controller: its cycle's sequence number);
            None: the next of this client's own, increasing ids. state_stamp_s : the stamp of
            the joint state the request is made from (seconds), echoed by the reply.
        Raises ReplyMismatch when the reply does not echo the id, the stamp or the inputs' sha256
        (unless ``tie_replies`` is off).
        """
        if self.tie_replies and request_id is None:
            self._last_id += 1
            request_id = self._last_id
        req = DistanceRequest(
            {k: Pose(v if type(v) is np.ndarray and v.dtype == np.float64 else np.asarray(v, dtype=np.float64))
             for k, v in (poses or {}).items()},
            robot, None if q is None else dict(q) if isinstance(q, Mapping) else np.asarray(q, dtype=np.float64),
            None if pairs is None else tuple((a, b) for a, b in pairs), margin_m, exact, method, with_poses,
            request_id if self.tie_replies else None, state_stamp_s if self.tie_replies else None,
        )
        data = self._call(keys.distance(self.scene), req.encode(self.fmt), timeout_s,
                          self._querier if timeout_s is None else None)
        reply = DistanceReply.decode(data, self.fmt_of_reply)
        if self.tie_replies:
            check_tied(req, reply)
        return reply

    def distance_batch(
        self,
        *,
        robot: str | None = None,
        q: Any = None,
        poses_batch: Mapping[str, Any] | None = None,
        poses: Mapping[str, Any] | None = None,
        pairs: Iterable[tuple[str, str]] | None = None,
        margin_m: float | None = None,
        exact: bool = False,
        points: bool = False,
        range_m: float | None = None,
        timeout_s: float | None = BATCH_TIMEOUT_S,
    ) -> DistanceBatchReply:
        """Every pair at k configurations in one request (planners, model-predictive control).

        robot, q : a robot of the server and a (k, dof) array of joint vectors (rad / m); and / or
        poses_batch : name -> (k, 4, 4) T_world_<name>. poses : name -> (4, 4), the same in all k.
        points : also the closest points ((k, m, 3) each). range_m : compute only up to this
        (>= each pair's margin). Returns (k, m) arrays: ``distance_m[c, p]``.
        """
        req = DistanceBatchRequest(
            robot, None if q is None else np.asarray(q, dtype=np.float64),
            {k: np.asarray(v, dtype=np.float64) for k, v in (poses_batch or {}).items()},
            {k: Pose(np.asarray(v, dtype=np.float64)) for k, v in (poses or {}).items()},
            None if pairs is None else tuple((a, b) for a, b in pairs), margin_m, exact, points, range_m,
        )
        data = self._call(keys.distance_batch(self.scene), req.encode(self.fmt), timeout_s)
        return DistanceBatchReply.decode(data, self.fmt_of_reply)

    def motion_check(
        self,
        robot: str,
        q0: Sequence[float] | Mapping[str, float],
        q1: Sequence[float] | Mapping[str, float],
        *,
        pairs: Iterable[tuple[str, str]] | None = None,
        margin_m: float | None = None,
        resolution: float = 1e-3,
        max_evaluations: int = MOTION_CHECK_MAX_EVALUATIONS,
        timeout_s: float | None = BATCH_TIMEOUT_S,
    ) -> MotionCheckReply:
        """Is the straight joint-space segment q0 -> q1 of ``robot`` clear of every pair's margin, proven?

        q0, q1 : (dof,) joint vectors (rad / m) or maps joint name -> value, within the limits.
        Returns ``status`` "safe" | "unsafe" (``t_unsafe``, ``pair``, ``distance_m``) | "undecided"
        (``t_undecided``: a clearance too thin to prove at ``resolution``), t in [0, 1].
        """
        def wire(q: Any) -> Any:
            return dict(q) if isinstance(q, Mapping) else np.asarray(q, dtype=np.float64)

        req = MotionCheckRequest(robot, wire(q0), wire(q1), None if pairs is None else tuple((a, b) for a, b in pairs),
                                 margin_m, resolution, max_evaluations)
        data = self._call(keys.motion_check(self.scene), req.encode(self.fmt), timeout_s)
        return MotionCheckReply.decode(data, self.fmt_of_reply)

    def put_cloud(self, name: str, points: Any, *, frame: str = "world", pairs: Iterable[Pair | tuple] = (),
                  speed_bound_m_s: float | None = None, timeout_s: float | None = PUT_TIMEOUT_S) -> CloudInfo:
        """Add or replace cloud ``name``: points (n, 3) metres in ``frame``; pairs (a, b, margin_m).

        speed_bound_m_s : how fast its points can move (m/s; a tracked obstacle's, a sensor's); None: the
            server's rule (0 for a new cloud, the live default for a world cloud it replaces).
        Returns once the server has stored it durably.
        """
        ps = tuple(p if isinstance(p, Pair) else Pair(*p) for p in pairs)
        req = CloudRequest("put", np.asarray(points, dtype=np.float64), frame, ps, speed_bound_m_s)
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

    def wait_for_server(self, within_s: float = 60.0) -> None:
        """Return once a server answers (a freshly started one builds its indexes first); NoServer after ``within_s``."""
        self._rpc.wait_for_server(within_s)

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
        return self._rpc.call(key, payload, timeout_s, querier, write=write)
