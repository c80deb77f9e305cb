"""The message schema: every request and reply, declared once as a msgspec Struct.

Conventions (written down once, mirrored in the README, "Wire protocol"):

- Units are SI (metres, seconds, radians); frames are in the field names.
- ``T_world_<obj>`` maps object coordinates to world coordinates; a pose is
  ``{"T": 4x4 row-major}`` or ``{"quat_xyzw": [x, y, z, w], "t": [x, y, z]}``.
- Results are in the world frame. A clear pair (nothing within the server's
  range) has ``distance_m = inf`` (``null`` in JSON) and NaN points (``null``).
- Decoders ignore unknown fields (newer clients / servers may add some) and
  refuse wrong types with InvalidInput naming the field.

A Struct's fields are its wire fields, in wire order, with their types and
defaults; its ``__post_init__`` holds the checks msgspec's types cannot say
(names, finite and non-negative numbers, array shapes), so they run on
every decode and every construction alike. ``msg.encode(fmt) -> bytes`` and
``Cls.decode(data, fmt) -> Cls`` are the codec's (proto.codec), for
codec.MSGPACK or codec.JSON. The server's compiled hot path writes and reads
the distance messages byte for byte as these do (tests/server/service/test_hotpath.py
holds it to the schema).
"""
from __future__ import annotations

import math
from typing import Any, ClassVar, Mapping, Optional

import numpy as np
from msgspec import UNSET, Struct, UnsetType
from msgspec.structs import force_setattr

from clearance.proto import codec
from clearance.proto.checks import (
    check_distance,
    check_joint_values,
    check_name,
    check_points,
    check_pose,
    check_request_id,
    check_speed,
)
from clearance.proto.errors import InvalidInput, UnknownObject

#: Tolerance on |q| - 1 of a pose quaternion; within it the quaternion is normalized.
QUAT_NORM_TOL = 1e-3
#: The frame of static clouds: their points are world coordinates, they need no pose.
WORLD_FRAME = "world"
#: A server's range unless its scene says otherwise (the paper's box extension
#: delta): distances up to it are exact, a pair farther apart is clear (inf).
DEFAULT_RANGE_M = 1.0
#: The distance methods a request may name (DistanceRequest.method); "fast" is every server's default.
METHODS = ("fast", "paper", "fcl", "brute")
#: A server's cap on a request's payload unless configured otherwise, bytes.
DEFAULT_MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
#: The speed bound of a sensor's live layer unless declared otherwise, m/s: ISO 13855's walking speed
#: (serve-live's environment, the ROS 2 bridge's cloud, a world cloud replaced without a declared bound).
LIVE_SPEED_BOUND_M_S = 1.6


class Message(Struct, frozen=True):
    """Base of every message: ``encode`` / ``decode`` through proto.codec."""

    def encode(self, fmt: str = codec.MSGPACK) -> bytes:
        return codec.encode(self, fmt)

    @classmethod
    def decode(cls, data: bytes, fmt: str = codec.MSGPACK):
        return codec.decode(data, cls, fmt)


def _finite(v: float, what: str) -> float:
    if not math.isfinite(v):
        raise InvalidInput(f"{what}: expected a finite number, got {v!r}")
    return v


def _nan_if_none(v: float | None) -> float:
    return math.nan if v is None else v


# ---------------------------------------------------------------------- poses
def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion given as (x, y, z, w)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class Pose(Message, frozen=True, omit_defaults=True):
    """``T_world_<obj>``: ``T`` (4, 4) float64 row-major (16 numbers), or a unit
    quaternion ``quat_xyzw`` with a translation ``t`` (metres).

    After construction (and decode) ``T`` always holds the matrix; a quaternion
    within QUAT_NORM_TOL of unit length is normalized. Rigidity and the extent
    are the engine's check (one batched pass over every pose of a query).
    """

    T: Optional[np.ndarray] = None
    quat_xyzw: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if self.T is not None:
            arr = self.T
            if arr.shape == (16,):
                arr = arr.reshape(4, 4)
            if arr.shape != (4, 4) or arr.dtype.kind != "f":
                raise InvalidInput(f"T: expected 16 floats (4x4 row-major), got shape {arr.shape} of {arr.dtype}")
            if arr is not self.T:
                force_setattr(self, "T", arr)
            return
        if self.quat_xyzw is None:
            raise InvalidInput("expected a map with 'T' (4x4 row-major) or 'quat_xyzw' and 't'")
        if self.t is None:
            raise InvalidInput("missing field 't' (with 'quat_xyzw')")
        q = np.asarray(self.quat_xyzw, dtype=np.float64).reshape(-1)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if q.shape != (4,) or t.shape != (3,):
            raise InvalidInput(f"expected quat_xyzw of 4 and t of 3 numbers, got {q.shape[0]} and {t.shape[0]}")
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise InvalidInput(f"expected finite quat_xyzw and t, got {q.tolist()}, {t.tolist()}")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise InvalidInput(f"quat_xyzw: expected a unit quaternion (|q| = 1 +- {QUAT_NORM_TOL}), got |q| = {norm:.6g}")
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(q / norm)
        T[:3, 3] = t
        force_setattr(self, "T", T)
        force_setattr(self, "quat_xyzw", None)
        force_setattr(self, "t", None)


def pose_from_wire(v: Any, what: str = "pose") -> np.ndarray:
    """``T_world_obj`` (4, 4) float64 of a pose map (``{"T"}`` or ``{"quat_xyzw", "t"}``), checked as a Pose."""
    if not isinstance(v, dict):
        raise InvalidInput(f"{what}: expected a map, got {type(v).__name__}")
    try:
        return codec.convert(v, Pose).T
    except InvalidInput as exc:
        raise InvalidInput(f"{what}: {exc}") from None


# ------------------------------------------------------------------- messages
class Pair(Message, frozen=True):
    """A monitored pair: clouds a and b, within_margin when distance <= margin_m (metres)."""

    a: str
    b: str
    margin_m: float = 0.1

    def __post_init__(self) -> None:
        check_name(self.a, "a")
        check_name(self.b, "b")
        check_distance(self.margin_m, "margin_m")

    @property
    def key(self) -> tuple[str, str]:
        return (self.a, self.b)


class DistanceRequest(Message, frozen=True, omit_defaults=True):
    """Key ``.../distance``. Poses by object name, or the joints of a robot the server holds.

    poses : name -> Pose (``T_world_<name>``, metres); clouds in the "world"
        frame may be omitted. A construction may give (4, 4) arrays: they
        become Poses. ``pose_matrices()`` gives name -> (4, 4).
    robot, q : a robot model of the server and its joint vector: (dof,) float64
        in the robot's joint order (radians / metres), or a map joint name ->
        value naming every joint (kept as a dict[str, float]); the
        server turns it into poses of the clouds attached to the robot's links
        (frame ``<robot>.<link>``). May be combined with ``poses`` for other objects.
    pairs : optional subset of the monitored pairs, as (a, b).
    margin_m : overrides every selected pair's margin (metres).
    exact : true distance however far apart (no range cutoff; slower).
    method : "fast" | "paper" | "fcl" | "brute"; None = the server's default.
    with_poses : the reply also carries ``poses``: T_world of every posed cloud the
        query used (the given poses and those of the robot's joints), e.g. for a
        viewer that draws the robot; such requests take the server's Python path.
    request_id : an integer 0 .. 2**64 - 1 (a controller: its cycle's sequence number);
        the reply echoes it and carries ``inputs_sha256`` (proto.digest). None: no echo.
    state_stamp_s : the stamp of the joint state the request was made from (seconds, the
        controller's clock); echoed as it came. None: not echoed.
    """

    poses: dict[str, Pose] | UnsetType = UNSET
    robot: Optional[str] = None
    # A list / array of numbers, or a map joint name -> number. Typed Any: msgspec refuses a union
    # of the array type (decoded by a hook) with a map; _q_from_wire checks either form.
    q: Any = None
    pairs: Optional[tuple[tuple[str, str], ...]] = None
    margin_m: Optional[float] = None
    exact: bool = False
    method: Optional[str] = None
    with_poses: bool = False
    request_id: Optional[int] = None
    state_stamp_s: Optional[float] = None

    def __post_init__(self) -> None:
        if self.request_id is not None:
            force_setattr(self, "request_id", check_request_id(self.request_id))
        if self.state_stamp_s is not None:
            force_setattr(self, "state_stamp_s", _finite(float(self.state_stamp_s), "state_stamp_s"))
        if self.poses is UNSET:
            if self.robot is None:
                raise InvalidInput("distance request: expected 'poses' (name -> pose) or 'robot' and 'q', got neither")
            force_setattr(self, "poses", {})
        poses = {}
        for name, p in self.poses.items():
            poses[check_name(name, "poses: object name")] = p if isinstance(p, Pose) else Pose(np.asarray(p, dtype=np.float64))
        force_setattr(self, "poses", poses)
        if self.robot is not None:
            check_name(self.robot, "robot")
            if self.q is None:
                raise InvalidInput("distance request with 'robot': missing field 'q'")
        if self.q is not None:
            force_setattr(self, "q", _q_from_wire(self.q))
        if self.margin_m is not None:
            check_distance(self.margin_m, "margin_m")

    def pose_matrices(self) -> dict[str, np.ndarray]:
        """name -> T_world_<name>, (4, 4) float64."""
        return {k: p.T for k, p in self.poses.items()}


def _q_from_wire(v: Any, field: str = "q") -> np.ndarray | dict[str, float]:
    """A joint vector: (dof,) float64 from a list or an array map; or a dict joint name -> float from a name map."""
    if isinstance(v, dict) and not (set(v) == {"dtype", "shape", "data"} and isinstance(v["data"], (bytes, bytearray))):
        out = {}
        for name, x in v.items():
            if not isinstance(name, str) or not name:
                raise InvalidInput(f"{field}: expected joint names as keys of the map, got {name!r}")
            if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
                raise InvalidInput(f"{field}: joint {name!r}: expected a number (int or float), got {type(x).__name__} {x!r}")
            if not math.isfinite(x):
                raise InvalidInput(f"{field}: joint {name!r}: expected a finite number, got {x!r}")
            out[name] = float(x)
        return out
    if isinstance(v, dict):
        v = codec.array_from_wire(v, field)
        v = v.reshape(-1) if v.ndim == 0 else v
    elif not isinstance(v, (list, tuple, np.ndarray)):
        raise InvalidInput(f"{field}: expected a list of joint positions or a map joint name -> position, got {type(v).__name__}")
    return check_joint_values(v, field)  # numbers only: "0.1", b"0.1", true are refused, naming the index


class PairResult(Message, frozen=True):
    """The distance of one pair; the engine's result type too (engine.PairDistance).

    distance_m : metres; inf when clear (nothing within the server's range).
    lower_bound_m : = distance_m when finite, else a proven bound >= the range.
    point_a_world, point_b_world : (3,) float64 closest points, world frame; NaN when clear.
    direction_world : (3,) unit vector from point_b to point_a; zeros when clear or touching.
    obstacle_speed_m_s : a bound on how fast the distance can shrink from motion the request did
        not pose: the sum of the speed bounds (CloudInfo.speed_bound_m_s) of the pair's clouds that
        the request's poses / robot joints do not pose, m/s (0.0 from a server that does not say). For a
        cross pair (a link of another robot, posed at that robot's latest state): that robot's link speed bound.
    obstacle_state_age_s : only on a cross pair: the age of the other robot's state it was posed at, seconds
        on the server's clock since the state arrived; inf (JSON null) when that robot has no state yet -- then
        the pair is not computed: distance_m = lower_bound_m = 0, NaN points, within_margin (never clear).
    """

    a: str
    b: str
    distance_m: Optional[float]  # JSON null = inf
    lower_bound_m: Optional[float]
    point_a_world: np.ndarray
    point_b_world: np.ndarray
    direction_world: np.ndarray
    margin_m: float
    within_margin: bool
    obstacle_speed_m_s: float = 0.0
    obstacle_state_age_s: Optional[float] | UnsetType = UNSET

    def __post_init__(self) -> None:
        if self.obstacle_state_age_s is None:
            force_setattr(self, "obstacle_state_age_s", math.inf)
        if self.distance_m is None:
            force_setattr(self, "distance_m", math.inf)
        if self.lower_bound_m is None:
            force_setattr(self, "lower_bound_m", math.inf)

    @property
    def clear(self) -> bool:
        return math.isinf(self.distance_m)

    def mirrored(self) -> "PairResult":
        """The same answer seen from b: a and b, their points swapped, the direction reversed."""
        return PairResult(self.b, self.a, self.distance_m, self.lower_bound_m, self.point_b_world, self.point_a_world,
                          -self.direction_world + 0.0, self.margin_m, self.within_margin,  # + 0.0: no -0.0
                          self.obstacle_speed_m_s, self.obstacle_state_age_s)


def find_pair(pairs: Any, a: str, b: str) -> PairResult:
    """The result of pair (a, b) among ``pairs`` (a reply's or the engine's), in either order: a pair is
    unordered, and (b, a) of a result for (a, b) is its mirror. UnknownObject if absent."""
    for p in pairs:
        if p.a == a and p.b == b:
            return p
    for p in pairs:
        if p.a == b and p.b == a:
            return p.mirrored()
    raise UnknownObject(f"no pair ({a!r}, {b!r}) in this result, in either order")


class DistanceReply(Message, frozen=True):
    """Reply of ``.../distance`` (mirrors clearance.server.engine.QueryResult).

    scene_version : the scene snapshot every pair came from (one per reply).
    compute_s : engine time in seconds; server_s : decode + compute + encode, seconds.
    min_distance_m : the smallest distance_m of the pairs (inf: none, or all clear);
        computed when not given.
    request_id, inputs_sha256 : only when the request had a ``request_id``: it, echoed, and the
        hex sha256 of the inputs the server used (proto.digest); otherwise unset, not on the wire.
    state_stamp_s : only when the request had one: the joint state's stamp, echoed.
    poses : only when the request asked ``with_poses``: name -> Pose (``T_world_<name>``)
        of every posed cloud the query used; otherwise unset and not on the wire.
    """

    pairs: tuple[PairResult, ...]
    scene_version: int
    compute_s: float = 0.0
    server_s: float = 0.0
    method: str = ""
    min_distance_m: Optional[float] = None
    request_id: int | UnsetType = UNSET
    state_stamp_s: float | UnsetType = UNSET
    inputs_sha256: str | UnsetType = UNSET
    poses: dict[str, Pose] | UnsetType = UNSET

    def __post_init__(self) -> None:
        if self.min_distance_m is None:
            force_setattr(self, "min_distance_m", min((p.distance_m for p in self.pairs), default=math.inf))

    def pair(self, a: str, b: str) -> PairResult:
        return find_pair(self.pairs, a, b)

    def pose_matrices(self) -> dict[str, np.ndarray]:
        """name -> T_world_<name>, (4, 4) float64, of a ``with_poses`` reply ({} otherwise)."""
        return {} if self.poses is UNSET else {k: p.T for k, p in self.poses.items()}

    @classmethod
    def from_result(cls, result: Any, server_s: float = 0.0) -> "DistanceReply":
        """From an engine QueryResult (duck-typed; fields are the same)."""
        return cls(tuple(result.pairs), result.scene_version, result.compute_s, server_s, result.method)

    @classmethod
    def from_table(cls, specs: Any, table: np.ndarray, scene_version: int, compute_s: float, method: str,
                   server_s: float, poses: Any = None, *, speeds: Any = None,
                   echo: Mapping[str, Any] | None = None) -> "DistanceReply":
        """From the engine's compact result: specs (m pairs: a, b, margin_m), table (m, 11)
        float64 rows [distance_m, lower_bound_m, point_a_world (3), point_b_world (3),
        direction_world (3)]. The server's Python path. poses : name -> (4, 4) T_world for a
        ``with_poses`` reply, or None. speeds : (m,) obstacle_speed_m_s per pair (None: 0.0).
        echo : the fields answering the request's id and stamp (``echo_of``), or None."""
        rows = list(table[:, 2:11].reshape(-1, 3))  # (3,) rows: point_a, point_b, direction per pair
        v = [0.0] * len(specs) if speeds is None else [float(x) for x in speeds]
        pairs = tuple(
            PairResult(p.a, p.b, float(d), float(lb), rows[3 * i], rows[3 * i + 1], rows[3 * i + 2], p.margin_m,
                       bool(d <= p.margin_m), v[i])
            for i, (p, d, lb) in enumerate(zip(specs, table[:, 0].tolist(), table[:, 1].tolist()))
        )
        posed: Any = UNSET if poses is None else {k: Pose(np.asarray(T, dtype=np.float64)) for k, T in poses.items()}
        return cls(pairs, int(scene_version), float(compute_s), float(server_s), method, None, poses=posed,
                   **(echo or {}))


def echo_of(req: DistanceRequest) -> dict[str, Any]:
    """The reply fields that tie a reply to ``req``: request_id and inputs_sha256 (proto.digest) when it has an
    id, state_stamp_s when it has a stamp; {} for a request with neither (an older client's)."""
    from clearance.proto.digest import request_sha256

    out: dict[str, Any] = {}
    if req.request_id is not None:
        out["request_id"] = req.request_id
    if req.state_stamp_s is not None:
        out["state_stamp_s"] = req.state_stamp_s
    if req.request_id is not None:
        out["inputs_sha256"] = request_sha256(req)
    return out


class DistanceBatchRequest(Message, frozen=True, omit_defaults=True):
    """Key ``.../distance_batch``: k configurations in one request, answered in one compiled call.

    robot, q : a robot of the server and a (k, dof) array of joint vectors (rad / m).
    poses_batch : name -> (k, 4, 4) ``T_world_<name>`` arrays, one pose per configuration.
    poses : name -> Pose, the same in every configuration (as DistanceRequest's).
    At least one of q / poses_batch; every batched field has the same k >= 1.
    pairs, margin_m, exact : as DistanceRequest's (the method is always "fast").
    points : also answer the closest points and directions ((k, m, 3) each).
    range_m : compute only up to this (never below a pair's margin, never above the
        server's range): a planner asking whether pairs keep their margins sends them.
    """

    robot: Optional[str] = None
    # (k, dof): an array map or a list of lists of numbers. Typed Any so that the values arrive as sent
    # (an ndarray hook would turn "0.1" and true into floats) and check_joint_values sees their types.
    q: Any = None
    poses_batch: dict[str, np.ndarray] = {}
    poses: dict[str, Pose] = {}
    pairs: Optional[tuple[tuple[str, str], ...]] = None
    margin_m: Optional[float] = None
    exact: bool = False
    points: bool = False
    range_m: Optional[float] = None
    #: True: only "is every pair beyond its margin?" per configuration (ValidityBatchReply): no distance is
    #: computed, a configuration stops at its first pair proven within its margin (penetration included).
    validity: bool = False

    def __post_init__(self) -> None:
        ks: dict[str, tuple] = {}
        if self.robot is not None:
            check_name(self.robot, "robot")
            if self.q is None:
                raise InvalidInput("distance batch with 'robot': missing field 'q' (a (k, dof) array)")
        if self.q is not None:
            if self.robot is None:
                raise InvalidInput("q: a batch of joint vectors needs 'robot'")
            q = codec.array_from_wire(self.q, "q") if isinstance(self.q, dict) else self.q
            q = check_joint_values(q, "q", ndim=2)  # (k, dof) numbers only, finite
            force_setattr(self, "q", q)
            ks["q"] = q.shape
        batch = {}
        for name, T in self.poses_batch.items():
            a = np.asarray(T, dtype=np.float64)
            if a.ndim != 3 or a.shape[1:] != (4, 4):
                raise InvalidInput(f"poses_batch[{check_name(name, 'poses_batch: object name')!r}]: "
                                   f"expected shape (k, 4, 4), got {a.shape}")
            batch[name] = a
            ks[f"poses_batch[{name!r}]"] = a.shape
        force_setattr(self, "poses_batch", batch)
        force_setattr(self, "poses", {check_name(n, "poses: object name"): p if isinstance(p, Pose)
                                      else Pose(np.asarray(p, dtype=np.float64)) for n, p in self.poses.items()})
        if not ks:
            raise InvalidInput("distance batch: expected 'q' (a (k, dof) array, with 'robot') or 'poses_batch', got neither")
        k = {s[0] for s in ks.values()}
        if len(k) > 1:
            raise InvalidInput("distance batch: expected one batch size k in every batched field, got "
                               + ", ".join(f"{n} {s}" for n, s in ks.items()))
        if k.pop() < 1:
            raise InvalidInput("distance batch: expected a batch of k >= 1 configurations, got "
                               + ", ".join(f"{n} {s}" for n, s in ks.items()))
        if self.margin_m is not None:
            check_distance(self.margin_m, "margin_m")
        if self.range_m is not None:
            check_distance(self.range_m, "range_m", allow_zero=False)
        if self.validity and (self.points or self.exact or self.range_m is not None):
            raise InvalidInput("distance batch with 'validity': 'points', 'exact' and 'range_m' ask for distances; "
                               "a validity batch computes none (leave them out)")

    def pose_matrices_shared(self) -> dict[str, np.ndarray]:
        """name -> T_world_<name> (4, 4) of the poses shared by every configuration."""
        return {n: p.T for n, p in self.poses.items()}

    @property
    def k(self) -> int:
        """The number of configurations."""
        return len(self.q) if self.q is not None else len(next(iter(self.poses_batch.values())))


class DistanceBatchReply(Message, frozen=True, omit_defaults=True):
    """Reply of ``.../distance_batch``: (k, m) arrays, configuration c, pair p at [c, p].

    pairs : the m pairs (a, b), in the order asked (all monitored: their order);
    margin_m : (m,). distance_m : (k, m) metres, inf where clear (null in JSON);
    lower_bound_m : (k, m) proven bounds; min_distance_m : (k,) the smallest per
    configuration. point_a_world, point_b_world, direction_world : (k, m, 3)
    when asked for (``points``), NaN where clear. obstacle_speed_m_s : (m,) per pair, as
    PairResult's (the same posed clouds in every configuration); () from older servers.
    """

    pairs: tuple[tuple[str, str], ...]
    margin_m: tuple[float, ...]
    distance_m: np.ndarray
    lower_bound_m: np.ndarray
    min_distance_m: np.ndarray
    scene_version: int
    compute_s: float = 0.0
    server_s: float = 0.0
    point_a_world: Optional[np.ndarray] = None
    point_b_world: Optional[np.ndarray] = None
    direction_world: Optional[np.ndarray] = None
    obstacle_speed_m_s: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for f in ("distance_m", "lower_bound_m", "min_distance_m"):  # JSON's null: inf (distances are never NaN)
            v = np.asarray(getattr(self, f), dtype=np.float64)
            if np.isnan(v).any():
                v = np.where(np.isnan(v), math.inf, v)
            force_setattr(self, f, v)

    @property
    def within_margin(self) -> np.ndarray:
        """(k, m) bool: each pair within its margin."""
        return self.distance_m <= np.asarray(self.margin_m)

    @classmethod
    def from_result(cls, res: Any, server_s: float = 0.0, speeds: Any = None) -> "DistanceBatchReply":
        """From an engine BatchResult (duck-typed); speeds : (m,) obstacle_speed_m_s per pair (None: 0.0)."""
        pts = res.table.shape[2] == 11
        d = np.ascontiguousarray(res.table[:, :, 0])
        v = tuple(0.0 for _ in res.specs) if speeds is None else tuple(float(x) for x in speeds)
        return cls(tuple((p.a, p.b) for p in res.specs), tuple(p.margin_m for p in res.specs), d,
                   np.ascontiguousarray(res.table[:, :, 1]),
                   d.min(axis=1) if d.shape[1] else np.full(len(d), math.inf), int(res.scene_version),
                   float(res.compute_s), float(server_s),
                   *(np.ascontiguousarray(res.table[:, :, c:c + 3]) if pts else None for c in (2, 5, 8)), v)


class ValidityBatchReply(Message, frozen=True, omit_defaults=True):
    """Reply of ``.../distance_batch`` with ``validity``: one answer per configuration.

    pairs : the m pairs checked (a, b); margin_m : (m,). pair_index : (k,) int64, -1 where every pair is
    beyond its margin (distance_m > margin_m; a penetration is within), else the index into ``pairs`` of a
    pair proven within its margin there (one such pair, not necessarily the first). ``valid`` : (k,) bool.
    obstacle_speed_m_s : (m,) per pair, as DistanceBatchReply's: the answers hold for the clouds as they are;
    a pair's clouds the configurations do not pose may move this fast (m/s). () from older servers.
    """

    pairs: tuple[tuple[str, str], ...]
    margin_m: tuple[float, ...]
    pair_index: np.ndarray
    scene_version: int
    compute_s: float = 0.0
    server_s: float = 0.0
    obstacle_speed_m_s: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        a = np.asarray(self.pair_index)  # JSON's lists arrive as floats
        whole = a.dtype.kind in "iu" or (a.dtype.kind == "f" and bool(np.all(np.isfinite(a) & (a == np.round(a)))))
        if a.ndim != 1 or not whole or (a.size and (a.min() < -1 or a.max() >= len(self.pairs))):
            raise InvalidInput(f"validity reply: pair_index: expected (k,) integers in -1..{len(self.pairs) - 1}, "
                               f"got shape {a.shape} of {a.dtype}")
        force_setattr(self, "pair_index", a.astype(np.int64))

    @property
    def valid(self) -> np.ndarray:
        """(k,) bool: every pair beyond its margin."""
        return self.pair_index < 0

    @classmethod
    def from_result(cls, res: Any, server_s: float = 0.0, speeds: Any = None) -> "ValidityBatchReply":
        """From an engine ValidityResult (duck-typed); speeds : (m,) obstacle_speed_m_s per pair (None: 0.0)."""
        v = tuple(0.0 for _ in res.specs) if speeds is None else tuple(float(x) for x in speeds)
        return cls(tuple((p.a, p.b) for p in res.specs), tuple(p.margin_m for p in res.specs),
                   np.ascontiguousarray(res.pair_index), int(res.scene_version), float(res.compute_s), float(server_s),
                   v)


#: The most distance evaluations one motion check may take (each a pair at one configuration).
MOTION_CHECK_MAX_EVALUATIONS = 20_000


class MotionCheckRequest(Message, frozen=True, omit_defaults=True):
    """Key ``.../motion_check``: does the straight joint-space segment q0 -> q1 of a robot of the
    server keep every pair above its margin? Proven by conservative advancement, not sampled
    (server.engine.motion).

    robot : a robot model of the server; q0, q1 : (dof,) joint vectors (rad / m) or maps
        joint name -> value, each within the joint limits.
    pairs : optional subset of the monitored pairs, as (a, b); margin_m : overrides every
        selected pair's margin (metres).
    resolution : in (0, 1]: a pair whose clearance is too thin to advance by this much of the
        segment is sampled at this step there and the verdict is "undecided", not "safe".
    max_evaluations : at most this many distance evaluations (<= MOTION_CHECK_MAX_EVALUATIONS);
        beyond: invalid_argument (a finer resolution or a shorter segment is asked for).
    """

    robot: str
    q0: Any
    q1: Any
    pairs: Optional[tuple[tuple[str, str], ...]] = None
    margin_m: Optional[float] = None
    resolution: float = 1e-3
    max_evaluations: int = MOTION_CHECK_MAX_EVALUATIONS
    #: True: a planner's yes / no -- stop at the first violation found (``t_unsafe`` is then a violating t,
    #: not necessarily the earliest); the verdict safe / not safe is the same.
    validity: bool = False

    def __post_init__(self) -> None:
        check_name(self.robot, "robot")
        if self.margin_m is not None:
            check_distance(self.margin_m, "margin_m")
        if not (isinstance(self.resolution, (int, float)) and 0.0 < self.resolution <= 1.0):
            raise InvalidInput(f"resolution: expected a number in (0, 1], got {self.resolution!r}")
        if not 1 <= self.max_evaluations <= MOTION_CHECK_MAX_EVALUATIONS:
            raise InvalidInput(f"max_evaluations: expected 1 to {MOTION_CHECK_MAX_EVALUATIONS}, got {self.max_evaluations}")
        for f in ("q0", "q1"):
            force_setattr(self, f, _q_from_wire(getattr(self, f), f))


class MotionCheckReply(Message, frozen=True, omit_defaults=True):
    """Reply of ``.../motion_check``; t values are the segment parameter in [0, 1] (q0 + t (q1 - q0)).

    status : "safe" (every pair proven above its margin on all of [0, 1]), "unsafe" (the
        configuration at ``t_unsafe`` has ``pair`` at ``distance_m`` <= its margin; every t
        before it proven clear unless ``t_undecided`` is earlier), or "undecided" (no
        violation found; a pair's clearance too thin to prove from ``t_undecided`` on).
    evaluations : distance evaluations (pair-configurations) it took.
    pairs : the pairs checked, as (a, b) (the request's subset, or the default: every pair of
        a cloud the robot's joints pose against the world or the robot itself).
    obstacle_speed_m_s : per pair of ``pairs``, as PairResult's: the verdict holds for the clouds
        as they are; a pair's clouds the joints do not pose may move this fast (m/s). () from
        older servers.
    """

    status: str
    scene_version: int
    evaluations: int
    pairs: tuple[tuple[str, str], ...] = ()
    t_unsafe: Optional[float] = None
    pair: Optional[tuple[str, str]] = None
    distance_m: Optional[float] = None
    t_undecided: Optional[float] = None
    server_s: float = 0.0
    obstacle_speed_m_s: tuple[float, ...] = ()

    @property
    def safe(self) -> bool:
        return self.status == "safe"


class CloudRequest(Message, frozen=True, omit_defaults=True):
    """Key ``.../cloud/<name>``: the one request union of that key, told apart by ``op``.

    op "put" : add or atomically replace cloud <name> with ``points`` ((n, 3),
        float64, metres, in frame ``frame``; "world" = static); ``pairs`` are
        added / replaced (each must name this cloud). Replied only after the store write.
        ``speed_bound_m_s`` : how fast the cloud's points can move (m/s, finite, >= 0); None:
        the server's rule (CloudInfo.speed_bound_m_s).
    op "delete" : remove the cloud and every pair naming it.
    op "get" : the cloud's points and info.
    The cloud's name is the last part of the key, not a payload field.
    """

    OPS: ClassVar[tuple[str, ...]] = ("put", "delete", "get")

    op: str
    points: Optional[np.ndarray] = None
    frame: str = WORLD_FRAME
    pairs: tuple[Pair, ...] = ()
    speed_bound_m_s: Optional[float] = None

    def __post_init__(self) -> None:
        if self.op not in self.OPS:
            raise InvalidInput(f"op: expected one of {self.OPS}, got {self.op!r}")
        if self.op != "put":
            return
        if self.speed_bound_m_s is not None:
            force_setattr(self, "speed_bound_m_s", check_speed(self.speed_bound_m_s, "speed_bound_m_s"))
        if self.points is None:
            raise InvalidInput("cloud put: missing field 'points'")
        force_setattr(self, "points", check_points(self.points, "points"))
        check_name(self.frame, "frame")


class CloudInfo(Message, frozen=True):
    """One cloud: name, frame, point count, version (bumped on replace), sha256 of its points.

    sha256 : hex digest of the points as little-endian float64, C order ((n, 3) row-major).
    centre_local_m, radius_m : a sphere in the cloud's own frame holding every point, and the cloud's
        solid when it samples one (centre: the middle of the points' bounding box), metres; None from a
        server that does not say (a controller uses it to bound how far a link can move while an
        answer is late, and to check that a pair's closest point lies on its link).
    speed_bound_m_s : how fast the cloud's points can move unposed, m/s: declared (a scene file, a
        put, a live layer), else 0 for a static cloud and LIVE_SPEED_BOUND_M_S for a world cloud
        replaced without a declared bound; None from a server that does not say.
    """

    name: str
    frame: str
    n_points: int
    version: int
    sha256: str
    centre_local_m: Optional[tuple[float, float, float]] = None
    radius_m: Optional[float] = None
    speed_bound_m_s: Optional[float] = None


class CloudReply(Message, frozen=True):
    """Reply of ``.../cloud/<name>``: the cloud after the op (None after delete),
    the scene version, and for op "get" its points ((n, 3) float64, local frame)."""

    op: str
    name: str
    scene_version: int
    cloud: Optional[CloudInfo] = None
    points: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if self.points is not None and self.points.dtype != np.float64:
            force_setattr(self, "points", np.asarray(self.points, dtype=np.float64))


class Empty(Message, frozen=True):
    """Request of ``.../objects`` and ``.../stats``: an empty map (or no payload)."""


class JointInfo(Message, frozen=True):
    """One joint of a robot, in the order of q: its type (revolute, continuous, prismatic), position limits
    (rad or m) and velocity / acceleration / effort limits (SI); None (null) where there is none."""

    name: str
    type: str
    lower: Optional[float] = None
    upper: Optional[float] = None
    velocity_max: Optional[float] = None
    acceleration_max: Optional[float] = None
    effort_max: Optional[float] = None


#: The version of the JointState message (its ``version`` field); a server refuses any other.
JOINT_STATE_VERSION = 1


class JointState(Message, frozen=True):
    """Zenoh put on ``.../joint_state/<robot>``: a robot's latest joints, for the cross pairs of the other robots.

    q : (dof,) float64 in the robot's joint order (rad / m), or a map joint name -> value naming every joint;
        checked by the robot model (its joint count and limits) on arrival.
    stamp_s : the state's stamp on the sender's clock (seconds), kept with it; None: none.
    version : JOINT_STATE_VERSION (a server refuses another).
    """

    q: Any
    stamp_s: Optional[float] = None
    version: int = JOINT_STATE_VERSION

    def __post_init__(self) -> None:
        if self.version != JOINT_STATE_VERSION:
            raise InvalidInput(f"joint_state: expected version {JOINT_STATE_VERSION}, got {self.version!r}")
        if self.stamp_s is not None:
            force_setattr(self, "stamp_s", _finite(float(self.stamp_s), "stamp_s"))
        if self.q is None:
            raise InvalidInput("joint_state: missing field 'q'")
        force_setattr(self, "q", _q_from_wire(self.q))


class GeneratedPair(Message, frozen=True):
    """A collision pair the server generated for a URDF robot: clouds a and b, ``kind`` "self" (two links)
    or "environment" (a link and a world cloud) or "cross" (links of two robots), monitored or not; ``reason`` why not (empty when monitored):
    "adjacent", "default", "always", "never" (MoveIt's steps), "scene" (the scene file disabled it),
    "fixed" (a link fixed to the base: its distance to the world never changes)."""

    a: str
    b: str
    kind: str
    monitored: bool
    reason: str = ""


class RobotInfo(Message, frozen=True):
    """A robot model the server holds: its joints and the clouds it poses.

    kind : "dh" (a standard-DH crane) or "urdf". joints : in the order of q.
    clouds : the clouds its joints pose now (frame ``<robot>.<link>``, run-time ones too).
    links : every link a cloud may be attached to. generated_pairs : URDF robots' generated pairs.
    source : the URDF file. Fields after ``clouds`` were added later (defaults: older servers).
    """

    name: str
    n_joints: int = 0
    clouds: tuple[str, ...] = ()
    kind: str = ""
    joints: tuple[JointInfo, ...] = ()
    links: tuple[str, ...] = ()
    generated_pairs: tuple[GeneratedPair, ...] = ()
    source: str = ""


class PairRange(Message, frozen=True):
    """A monitored pair's own range (metres, <= the server's range_m, >= its margin): the pair's distance is
    computed up to it; farther apart the pair is clear with a lower bound of at least range_m."""

    a: str
    b: str
    range_m: float


class ObjectsReply(Message, frozen=True):
    """Reply of ``.../objects``: clouds, pairs and robots of the current scene snapshot.

    range_m : distances up to this are exact; beyond it a pair is clear (inf).
    pair_ranges : the pairs with a range of their own, below range_m (absent from older servers:
        every pair at range_m).
    """

    scene: str
    scene_version: int
    range_m: float
    default_method: str = ""
    clouds: tuple[CloudInfo, ...] = ()
    pairs: tuple[Pair, ...] = ()
    robots: tuple[RobotInfo, ...] = ()
    protocol_version: int = 1
    pair_ranges: tuple[PairRange, ...] = ()

    def range_of(self, a: str, b: str) -> float:
        """The range pair (a, b) (either order) is computed to: its own, else range_m."""
        for p in self.pair_ranges:
            if (p.a, p.b) in ((a, b), (b, a)):
                return p.range_m
        return self.range_m


class StatsReply(Message, frozen=True):
    """Reply of ``.../stats``.

    requests : operation ("distance", "cloud", "objects", "stats") -> count answered.
    errors : error code -> count of error replies.
    distance_p50_s, distance_p99_s, distance_max_s : server-side time of a
        distance request (decode + compute + encode), seconds, over the last
        ``window`` requests (``window_n`` of them present); NaN (null) when none.
    """

    uptime_s: float
    scene_version: int
    requests: dict[str, int] = {}
    errors: dict[str, int] = {}
    window_n: int = 0
    distance_p50_s: Optional[float] = None
    distance_p99_s: Optional[float] = None
    distance_max_s: Optional[float] = None

    def __post_init__(self) -> None:
        for f in ("distance_p50_s", "distance_p99_s", "distance_max_s"):
            force_setattr(self, f, _nan_if_none(getattr(self, f)))


class ErrorReply(Message, frozen=True):
    """Payload of every ``reply_err``: a stable ``code`` (see proto.errors.CODES) and a message."""

    code: str = "error"
    message: str = ""


# ------------------------------------------------------------------ scan lines
class ScanLineMessage(Message, frozen=True, omit_defaults=True):
    """Key ``.../scan/<cloud>`` (a Zenoh put, not a query): one line of a scanner.

    t_s : time stamp of the line, seconds (any epoch, monotonic per scanner).
    encoder_rad : the shaft's encoder angle of the line.
    ranges_m : (n_beams,) float32 (float64 after a JSON decode), metres along
        each beam, NaN = no echo (null in JSON); beam i is at scan angle
        ``scan_min_rad + i * scan_step_rad`` in the scanner frame.
    T_world_mount : (4, 4) the scanner mount's pose (scanner.py's frames).
    robot, q : the robot whose points are filtered out, and its joint state at
        t_s ((dof,), rad / m); None = no self-filter.
    points_world : instead of ranges, (m, 3) float64 world points of the line
        (for scanners that deliver Cartesian points); then the angles and the
        mount pose are ignored.
    """

    t_s: float
    encoder_rad: float
    ranges_m: Optional[np.ndarray] = None
    scan_min_rad: float = 0.0
    scan_step_rad: float = 0.0
    T_world_mount: Optional[np.ndarray] = None
    robot: Optional[str] = None
    q: Optional[tuple[float, ...]] = None
    points_world: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        _finite(self.t_s, "scan line: t_s")
        _finite(self.encoder_rad, "scan line: encoder_rad")
        if self.robot is not None:
            check_name(self.robot, "scan line: robot")
            q = tuple(float(x) for x in (self.q or ()))
            if not all(math.isfinite(x) for x in q):
                raise InvalidInput(f"scan line: q: expected finite joint values, got {list(q)}")
            force_setattr(self, "q", q)
        if self.points_world is not None:
            force_setattr(self, "points_world", check_points(self.points_world, "scan line: points_world",
                                                             allow_empty=True))
            return
        if self.ranges_m is None:
            raise InvalidInput("scan line: expected 'ranges_m' (with scan_min_rad, scan_step_rad, T_world_mount) "
                               "or 'points_world'")
        r = np.asarray(self.ranges_m)
        if r.ndim != 1 or r.dtype.kind != "f":
            raise InvalidInput(f"scan line: ranges_m: expected shape (n_beams,) of floats, got {r.shape} of {r.dtype}")
        _finite(self.scan_min_rad, "scan line: scan_min_rad")
        if not (self.scan_step_rad > 0.0 and math.isfinite(self.scan_step_rad)):
            raise InvalidInput(f"scan line: scan_step_rad: expected > 0, got {self.scan_step_rad}")
        if self.T_world_mount is None:
            raise InvalidInput("scan line: T_world_mount: missing (the mount pose, 4x4 row-major)")
        Ta = np.asarray(self.T_world_mount)
        if Ta.size != 16:
            raise InvalidInput(f"scan line: T_world_mount: expected 16 numbers (4x4 row-major), got shape {Ta.shape}")
        force_setattr(self, "T_world_mount", check_pose(Ta.reshape(4, 4), "scan line: T_world_mount"))


# ------------------------------------------------------------------ planning
#: The planners a PlanRequest may name: OMPL's RRT-Connect (the first path, fast) and two asymptotically
#: optimal ones that spend the whole time budget shortening it.
PLANNERS = ("rrt_connect", "bitstar", "rrtstar")
#: The longest planning time budget one request may ask for, seconds.
PLAN_MAX_TIME_S = 60.0


class PlanRequest(Message, frozen=True, omit_defaults=True):
    """Key ``.../plan``: a collision-free joint-space path of a robot of the server from q_start to q_goal,
    planned on the server's own certified checks (every segment proven clear of every pair's margin), shortcut,
    and time-parameterised within the joint limits.

    robot : a robot of the server; q_start, q_goal : (dof,) joint vectors (rad / m) or maps joint name ->
        value, within the limits. planner : one of PLANNERS. time_limit_s : the planning budget (RRT-Connect
        stops at its first path; the optimising planners use all of it). pairs, margin_m : as MotionCheckRequest's.
    simplify : shortcut the path (OMPL's PathSimplifier, every new segment certified again).
    velocity_scale, acceleration_scale : in (0, 1], fractions of the joint limits the trajectory may use.
    sample_dt_s : the trajectory's sample period (0.01: a 100 Hz controller's), > 0.
    tcp_link : the link whose origin the TCP positions give (default: the robot's tool point, the crane's TCP
        frame or the URDF's last link).
    """

    robot: str
    q_start: Any
    q_goal: Any
    planner: str = "rrt_connect"
    time_limit_s: float = 1.0
    pairs: Optional[tuple[tuple[str, str], ...]] = None
    margin_m: Optional[float] = None
    simplify: bool = True
    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    sample_dt_s: float = 0.01
    tcp_link: Optional[str] = None

    def __post_init__(self) -> None:
        check_name(self.robot, "robot")
        if self.planner not in PLANNERS:
            raise InvalidInput(f"planner: expected one of {PLANNERS}, got {self.planner!r}")
        if not (isinstance(self.time_limit_s, (int, float)) and 0.0 < self.time_limit_s <= PLAN_MAX_TIME_S):
            raise InvalidInput(f"time_limit_s: expected a number in (0, {PLAN_MAX_TIME_S}], got {self.time_limit_s!r}")
        for f in ("velocity_scale", "acceleration_scale"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and 0.0 < v <= 1.0):
                raise InvalidInput(f"{f}: expected a number in (0, 1], got {v!r}")
        if not (isinstance(self.sample_dt_s, (int, float)) and 0.0 < self.sample_dt_s <= 1.0):
            raise InvalidInput(f"sample_dt_s: expected a number in (0, 1], got {self.sample_dt_s!r}")
        if self.margin_m is not None:
            check_distance(self.margin_m, "margin_m")
        if self.tcp_link is not None:
            check_name(self.tcp_link, "tcp_link")
        for f in ("q_start", "q_goal"):
            force_setattr(self, f, _q_from_wire(getattr(self, f), f))


class PlanReply(Message, frozen=True, omit_defaults=True):
    """Reply of ``.../plan``: the path as via points a controller can follow, and its sampled trajectory.

    status : "solved" (a path, every segment certified clear: ``certified``), "failed" (none within the time
        budget; the robot should hold), "invalid_start" / "invalid_goal" (a pair within its margin there:
        ``pair``). message : a sentence saying why, when not solved.
    joint_names : the order of every joint vector. waypoints_q : (n, dof) the via points, rad / m, q_start
        first and q_goal last; each straight segment between two is certified clear. waypoints_t_s : (n,) the
        time the trajectory passes each (it stops at each: the straight segments are kept exactly).
        waypoints_tcp_world : (n, 3) the TCP position at each, world frame, metres.
    t_s : (T,) sample times, sample_dt_s apart, 0 to duration_s; q, qd : (T, dof) positions and velocities
        there, on the segments; tcp_world : (T, 3) the TCP there.
    duration_s, length_rad : the trajectory's duration and the path's joint-space length (sum of |dq|_2).
    planning_s, simplify_s, timing_s : the time each stage took. states_checked, motions_checked : validity
        calls of the planner and the shortcutting. tcp_link : the link the TCP positions are of.
    """

    status: str
    scene_version: int
    planner: str
    joint_names: tuple[str, ...] = ()
    message: str = ""
    certified: bool = False
    pair: Optional[tuple[str, str]] = None
    waypoints_q: Optional[np.ndarray] = None
    waypoints_t_s: Optional[np.ndarray] = None
    waypoints_tcp_world: Optional[np.ndarray] = None
    t_s: Optional[np.ndarray] = None
    q: Optional[np.ndarray] = None
    qd: Optional[np.ndarray] = None
    tcp_world: Optional[np.ndarray] = None
    tcp_link: Optional[str] = None
    duration_s: float = 0.0
    length_rad: float = 0.0
    planning_s: float = 0.0
    simplify_s: float = 0.0
    timing_s: float = 0.0
    states_checked: int = 0
    motions_checked: int = 0
    server_s: float = 0.0

    @property
    def solved(self) -> bool:
        return self.status == "solved"
