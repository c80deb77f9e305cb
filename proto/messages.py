"""Request and reply messages: small frozen dataclasses, one encode/decode pair each.

Conventions (written down once, mirrored in the README, "Wire protocol"):

- Units are SI (metres, seconds, radians); frames are in the field names.
- ``T_world_<obj>`` maps object coordinates to world coordinates; a pose is
  ``{"T": 4x4 row-major}`` or ``{"quat_xyzw": [x, y, z, w], "t": [x, y, z]}``.
- Results are in the world frame. A clear pair (nothing within the server's
  range) has ``distance_m = inf`` (``null`` in JSON) and NaN points (``null``).
- Decoders ignore unknown fields (newer clients / servers may add some) and
  refuse wrong types with InvalidInput naming the field.

``msg.encode(fmt) -> bytes`` and ``Cls.decode(data, fmt) -> Cls``; ``fmt`` is
codec.MSGPACK or codec.JSON. ``to_wire`` / ``from_wire`` do the same on maps.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

from clearance.proto import codec
from clearance.proto.checks import check_distance, check_name, check_points, check_pose
from clearance.proto.errors import InvalidInput, UnknownObject

try:  # the compiled reply reader (built with the package); the Python decoder is the fallback
    from clearance.server.native._native import parse_reply as _parse_reply
except ImportError:  # pragma: no cover - a source tree without the built extension
    _parse_reply = None

#: Tolerance on |q| - 1 of a pose quaternion; within it the quaternion is normalized.
QUAT_NORM_TOL = 1e-3
#: The frame of static clouds: their points are world coordinates, they need no pose.
WORLD_FRAME = "world"
#: A server's range unless its scene says otherwise (the paper's box extension
#: delta): distances up to it are exact, a pair farther apart is clear (inf).
DEFAULT_RANGE_M = 1.0


# --------------------------------------------------------------------- fields
def _field(d: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in d:
        raise InvalidInput(f"{what}: missing field {key!r}")
    return d[key]


def _str(v: Any, what: str) -> str:
    if not isinstance(v, str):
        raise InvalidInput(f"{what}: expected a string, got {type(v).__name__}")
    return v


def _bool(v: Any, what: str) -> bool:
    if not isinstance(v, bool):
        raise InvalidInput(f"{what}: expected true or false, got {type(v).__name__}")
    return v


def _float(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InvalidInput(f"{what}: expected a number, got {type(v).__name__}")
    return float(v)


def _int(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise InvalidInput(f"{what}: expected an integer, got {type(v).__name__}")
    return v


def _opt_float(v: Any, what: str) -> float:
    """A float that may be null (meaning inf / NaN, as JSON writes them)."""
    return math.nan if v is None else _float(v, what)


def _vec3(v: Any, what: str) -> np.ndarray:
    if isinstance(v, list) and len(v) == 3:
        return np.array([math.nan if x is None else x for x in v], dtype=np.float64)
    arr = codec.array_from_wire(v, what).astype(np.float64).reshape(-1)
    if arr.shape != (3,):
        raise InvalidInput(f"{what}: expected 3 numbers, got shape {arr.shape}")
    return arr


def _list(v: Any, what: str) -> list:
    if not isinstance(v, list):
        raise InvalidInput(f"{what}: expected a list, got {type(v).__name__}")
    return v


def _map(v: Any, what: str) -> dict:
    if not isinstance(v, dict):
        raise InvalidInput(f"{what}: expected a map, got {type(v).__name__}")
    return v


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


def pose_from_wire(v: Any, what: str) -> np.ndarray:
    """``T_world_obj`` (4, 4) float64 from ``{"T": ...}`` or ``{"quat_xyzw", "t"}``."""
    v = _map(v, what)
    if "T" in v:
        m = v["T"]
        # The hot path of every distance request: a 4x4 little-endian float64 array map.
        if type(m) is dict and m.get("dtype") == "<f8" and m.get("shape") == [4, 4]:
            data = m.get("data")
            if type(data) is bytes and len(data) == 128:
                return np.frombuffer(data, dtype="<f8").reshape(4, 4)
        arr = codec.array_from_wire(m, f"{what}.T")
        if arr.shape == (16,):
            arr = arr.reshape(4, 4)
        if arr.shape != (4, 4) or arr.dtype.kind != "f":
            raise InvalidInput(f"{what}.T: expected 16 floats (4x4 row-major), got shape {arr.shape} of {arr.dtype}")
        # Rigidity and finiteness are checked by the engine in one batched pass.
        return arr
    if "quat_xyzw" in v:
        q = codec.array_from_wire(v["quat_xyzw"], f"{what}.quat_xyzw").astype(np.float64).reshape(-1)
        t = codec.array_from_wire(_field(v, "t", what), f"{what}.t").astype(np.float64).reshape(-1)
        if q.shape != (4,) or t.shape != (3,):
            raise InvalidInput(f"{what}: expected quat_xyzw of 4 and t of 3 numbers, got {q.shape[0]} and {t.shape[0]}")
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise InvalidInput(f"{what}: expected finite quat_xyzw and t, got {q.tolist()}, {t.tolist()}")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise InvalidInput(f"{what}.quat_xyzw: expected a unit quaternion (|q| = 1 +- {QUAT_NORM_TOL}), got |q| = {norm:.6g}")
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(q / norm)
        T[:3, 3] = t
        return T
    raise InvalidInput(f"{what}: expected a map with 'T' (4x4 row-major) or 'quat_xyzw' and 't', got keys {sorted(v)}")


_LITTLE = sys.byteorder == "little"


def pose_to_wire(T: np.ndarray, fmt: str) -> dict:
    # The hot path of every distance request: a float64 (4, 4) C array, msgpack, one numpy call.
    if (_LITTLE and fmt != codec.JSON and type(T) is np.ndarray and T.dtype == np.float64 and T.shape == (4, 4)
            and T.flags.c_contiguous):
        return {"T": {"dtype": "<f8", "shape": [4, 4], "data": T.tobytes()}}
    return {"T": codec.array_to_wire(np.asarray(T, dtype=np.float64).reshape(4, 4), fmt)}


# ------------------------------------------------------------------- messages
class _Message:
    """encode / decode on top of each class's to_wire / from_wire."""

    def encode(self, fmt: str = codec.MSGPACK) -> bytes:
        return codec.dumps(self.to_wire(fmt), fmt)  # type: ignore[attr-defined]

    @classmethod
    def decode(cls, data: bytes, fmt: str = codec.MSGPACK):
        return cls.from_wire(codec.loads(data, fmt))  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Pair(_Message):
    """A monitored pair: clouds a and b, within_margin when distance <= margin_m (metres)."""

    a: str
    b: str
    margin_m: float = 0.1

    @property
    def key(self) -> tuple[str, str]:
        return (self.a, self.b)

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {"a": self.a, "b": self.b, "margin_m": self.margin_m}

    @classmethod
    def from_wire(cls, d: Any, what: str = "pair") -> "Pair":
        d = _map(d, what)
        a = check_name(_field(d, "a", what), f"{what}.a")
        b = check_name(_field(d, "b", what), f"{what}.b")
        m = check_distance(_float(d.get("margin_m", 0.1), f"{what}.margin_m"), f"{what}.margin_m")
        return cls(a, b, m)


@dataclass(frozen=True, eq=False)
class DistanceRequest(_Message):
    """Key ``.../distance``. Poses by object name, or the joints of a robot the server holds.

    poses : name -> T_world_<name> (4, 4) float64, metres; clouds in the "world"
        frame may be omitted.
    robot, q : a robot model of the server and its joint vector (radians /
        metres); the server turns it into poses of the robot's clouds. May be
        combined with ``poses`` for other objects.
    pairs : optional subset of the monitored pairs, as (a, b).
    margin_m : overrides every selected pair's margin (metres).
    exact : true distance however far apart (no range cutoff; slower).
    method : "fast" | "paper" | "fcl" | "brute"; None = the server's default.
    """

    poses: Mapping[str, np.ndarray] = field(default_factory=dict)
    robot: str | None = None
    q: tuple[float, ...] | None = None
    pairs: tuple[tuple[str, str], ...] | None = None
    margin_m: float | None = None
    exact: bool = False
    method: str | None = None

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        d: dict[str, Any] = {"poses": {k: pose_to_wire(T, fmt) for k, T in self.poses.items()}}
        if self.robot is not None:
            d["robot"] = self.robot
            d["q"] = [float(x) for x in (self.q or ())]
        if self.pairs is not None:
            d["pairs"] = [[a, b] for a, b in self.pairs]
        if self.margin_m is not None:
            d["margin_m"] = self.margin_m
        if self.exact:
            d["exact"] = True
        if self.method is not None:
            d["method"] = self.method
        return d

    @classmethod
    def from_wire(cls, d: dict) -> "DistanceRequest":
        raw = _map(d.get("poses", {}), "poses")
        poses = {}
        for name, v in raw.items():
            poses[check_name(name, "poses: object name")] = pose_from_wire(v, f"poses[{name!r}]")
        robot = q = None
        if d.get("robot") is not None:
            robot = check_name(d["robot"], "robot")
            qv = codec.array_from_wire(_field(d, "q", "distance request with 'robot'"), "q")
            qv = np.asarray(qv, dtype=np.float64).reshape(-1) if qv.ndim <= 1 else qv
            if qv.ndim != 1 or not np.isfinite(qv).all():
                raise InvalidInput(f"q: expected a list of finite joint positions, got {qv.tolist()}")
            q = tuple(float(x) for x in qv)
        elif not poses and "poses" not in d:
            raise InvalidInput("distance request: expected 'poses' (name -> pose) or 'robot' and 'q', got neither")
        pairs = None
        if d.get("pairs") is not None:
            pairs = []
            for i, p in enumerate(_list(d["pairs"], "pairs")):
                if not (isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)):
                    raise InvalidInput(f"pairs[{i}]: expected [a, b] (two names), got {p!r}")
                pairs.append((p[0], p[1]))
            pairs = tuple(pairs)
        margin = d.get("margin_m")
        if margin is not None:
            margin = check_distance(_float(margin, "margin_m"), "margin_m")
        exact = _bool(d.get("exact", False), "exact")
        method = d.get("method")
        if method is not None:
            method = _str(method, "method")
        return cls(poses, robot, q, pairs, margin, exact, method)


@dataclass(frozen=True, eq=False)
class PairResult:
    """The distance of one pair; the engine's result type too (engine.PairDistance).

    distance_m : metres; inf when clear (nothing within the server's range).
    lower_bound_m : = distance_m when finite, else a proven bound >= the range.
    point_a_world, point_b_world : (3,) float64 closest points, world frame; NaN when clear.
    direction_world : (3,) unit vector from point_b to point_a; zeros when clear or touching.
    """

    a: str
    b: str
    distance_m: float
    lower_bound_m: float
    point_a_world: np.ndarray
    point_b_world: np.ndarray
    direction_world: np.ndarray
    margin_m: float
    within_margin: bool

    @property
    def clear(self) -> bool:
        return math.isinf(self.distance_m)

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {
            "a": self.a,
            "b": self.b,
            "distance_m": float(self.distance_m),
            "lower_bound_m": float(self.lower_bound_m),
            "point_a_world": np.asarray(self.point_a_world, dtype=float).tolist(),
            "point_b_world": np.asarray(self.point_b_world, dtype=float).tolist(),
            "direction_world": np.asarray(self.direction_world, dtype=float).tolist(),
            "margin_m": float(self.margin_m),
            "within_margin": bool(self.within_margin),
        }

    @classmethod
    def from_wire(cls, d: Any, what: str = "pair result") -> "PairResult":
        d = _map(d, what)
        dist = d.get("distance_m", None)
        vecs = [d.get("point_a_world"), d.get("point_b_world"), d.get("direction_world")]
        try:  # the common case in one go: three lists of 3 numbers (None = NaN, JSON's)
            V = np.array(vecs, dtype=np.float64)
            if V.shape != (3, 3):
                raise ValueError
        except (TypeError, ValueError):
            V = np.stack([_vec3(_field(d, k, what), f"{what}.{k}") for k in ("point_a_world", "point_b_world", "direction_world")])
        return cls(
            a=_str(_field(d, "a", what), f"{what}.a"),
            b=_str(_field(d, "b", what), f"{what}.b"),
            distance_m=math.inf if dist is None else _float(dist, f"{what}.distance_m"),
            lower_bound_m=_opt_float(d.get("lower_bound_m"), f"{what}.lower_bound_m"),
            point_a_world=V[0],
            point_b_world=V[1],
            direction_world=V[2],
            margin_m=_float(_field(d, "margin_m", what), f"{what}.margin_m"),
            within_margin=_bool(_field(d, "within_margin", what), f"{what}.within_margin"),
        )


def find_pair(pairs: Any, a: str, b: str) -> PairResult:
    """The result of pair (a, b) among ``pairs`` (a reply's or the engine's); UnknownObject if absent."""
    for p in pairs:
        if p.a == a and p.b == b:
            return p
    raise UnknownObject(f"no pair ({a!r}, {b!r}) in this result")


@dataclass(frozen=True, eq=False)
class DistanceReply(_Message):
    """Reply of ``.../distance`` (mirrors clearance.server.engine.QueryResult).

    scene_version : the scene snapshot every pair came from (one per reply).
    compute_s : engine time in seconds; server_s : decode + compute + encode, seconds.
    """

    pairs: tuple[PairResult, ...]
    scene_version: int
    compute_s: float
    method: str
    server_s: float = 0.0

    def pair(self, a: str, b: str) -> PairResult:
        return find_pair(self.pairs, a, b)

    @property
    def min_distance_m(self) -> float:
        return min((p.distance_m for p in self.pairs), default=math.inf)

    @classmethod
    def from_result(cls, result: Any, server_s: float = 0.0) -> "DistanceReply":
        """From an engine QueryResult (duck-typed; fields are the same)."""
        return cls(tuple(result.pairs), result.scene_version, result.compute_s, result.method, server_s)  # type: ignore[arg-type]

    @staticmethod
    def wire_from_table(specs: Any, table: np.ndarray, scene_version: int, compute_s: float, method: str,
                        server_s: float) -> dict:
        """The same wire map as ``to_wire``, straight from the engine's compact result.

        specs : m pair specs (a, b, margin_m); table : (m, 11) float64 rows
        [distance_m, lower_bound_m, point_a_world (3), point_b_world (3), direction_world (3)].
        The server's hot path: no per-pair objects.
        """
        rows = table.tolist()
        pairs = []
        dmin = math.inf
        for p, r in zip(specs, rows):
            d = r[0]
            if d < dmin:
                dmin = d
            pairs.append({
                "a": p.a, "b": p.b, "distance_m": d, "lower_bound_m": r[1],
                "point_a_world": r[2:5], "point_b_world": r[5:8], "direction_world": r[8:11],
                "margin_m": p.margin_m, "within_margin": d <= p.margin_m,
            })
        return {"pairs": pairs, "scene_version": int(scene_version), "compute_s": float(compute_s),
                "server_s": float(server_s), "method": method, "min_distance_m": dmin}

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {
            "pairs": [PairResult.to_wire(p, fmt) for p in self.pairs],
            "scene_version": int(self.scene_version),
            "compute_s": float(self.compute_s),
            "server_s": float(self.server_s),
            "method": self.method,
            "min_distance_m": float(self.min_distance_m),
        }

    @classmethod
    def decode(cls, data: bytes, fmt: str = codec.MSGPACK) -> "DistanceReply":
        """The client's hot path: a reply in this server's own msgpack layout is read by
        one compiled call (``_native.parse_reply``); anything else by ``from_wire``."""
        if fmt == codec.MSGPACK and _parse_reply is not None and type(data) is bytes:
            got = _parse_reply(data)
            if got is not None:
                return cls._from_rows(*got)
        return cls.from_wire(codec.loads(data, fmt))

    @classmethod
    def _from_rows(cls, names_a: tuple, names_b: tuple, rows: bytearray, scene_version: int, compute_s: float,
                   server_s: float, method: str) -> "DistanceReply":
        """From parse_reply's output: rows (m, 13) [distance, lower_bound, point_a (3),
        point_b (3), direction (3), margin, within]."""
        m = len(names_a)
        T = np.frombuffer(rows, dtype=np.float64).reshape(m, 13)  # writable: a bytearray
        vecs = list(T[:, 2:11].reshape(3 * m, 3))  # (3,) rows of one copy: point_a, point_b, direction per pair
        pairs = []
        new = object.__new__
        # Few numpy calls on purpose: at 100 Hz each costs ~20 us with cold caches.
        for i, r in enumerate(T.tolist()):
            p = new(PairResult)  # the fields straight into the frozen instance (its __init__ only sets them)
            p.__dict__.update(a=names_a[i], b=names_b[i], distance_m=r[0], lower_bound_m=r[1],
                              point_a_world=vecs[3 * i], point_b_world=vecs[3 * i + 1], direction_world=vecs[3 * i + 2],
                              margin_m=r[11], within_margin=r[12] != 0.0)
            pairs.append(p)
        return cls(tuple(pairs), scene_version, compute_s, method, server_s)

    @classmethod
    def from_wire(cls, d: dict) -> "DistanceReply":
        pairs = tuple(PairResult.from_wire(p, f"pairs[{i}]") for i, p in enumerate(_list(_field(d, "pairs", "distance reply"), "pairs")))
        return cls(
            pairs,
            _int(_field(d, "scene_version", "distance reply"), "scene_version"),
            _float(d.get("compute_s", 0.0), "compute_s"),
            _str(d.get("method", ""), "method"),
            _float(d.get("server_s", 0.0), "server_s"),
        )


@dataclass(frozen=True, eq=False)
class CloudRequest(_Message):
    """Key ``.../cloud/<name>``: the one request union of that key, told apart by ``op``.

    op "put" : add or atomically replace cloud <name> with ``points`` ((n, 3),
        metres, in frame ``frame``; "world" = static); ``pairs`` are added /
        replaced (each must name this cloud). Replied only after the store write.
    op "delete" : remove the cloud and every pair naming it.
    op "get" : the cloud's points and info.
    The cloud's name is the last part of the key, not a payload field.
    """

    OPS: ClassVar[tuple[str, ...]] = ("put", "delete", "get")

    op: str
    points: np.ndarray | None = None
    frame: str = "world"
    pairs: tuple[Pair, ...] = ()

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        d: dict[str, Any] = {"op": self.op}
        if self.op == "put":
            d["points"] = codec.array_to_wire(np.asarray(self.points, dtype=np.float64), fmt)
            d["frame"] = self.frame
            d["pairs"] = [p.to_wire(fmt) for p in self.pairs]
        return d

    @classmethod
    def from_wire(cls, d: dict) -> "CloudRequest":
        op = _str(_field(d, "op", "cloud request"), "op")
        if op not in cls.OPS:
            raise InvalidInput(f"op: expected one of {cls.OPS}, got {op!r}")
        if op != "put":
            return cls(op)
        pts = check_points(codec.array_from_wire(_field(d, "points", "cloud put"), "points"), "points")
        frame = check_name(d.get("frame", "world"), "frame")
        pairs = tuple(Pair.from_wire(p, f"pairs[{i}]") for i, p in enumerate(_list(d.get("pairs", []), "pairs")))
        return cls(op, pts, frame, pairs)


@dataclass(frozen=True)
class CloudInfo(_Message):
    """One cloud: name, frame, point count, version (bumped on replace), sha256 of its points.

    sha256 : hex digest of the points as little-endian float64, C order ((n, 3) row-major).
    """

    name: str
    frame: str
    n_points: int
    version: int
    sha256: str

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {"name": self.name, "frame": self.frame, "n_points": self.n_points, "version": self.version, "sha256": self.sha256}

    @classmethod
    def from_wire(cls, d: Any, what: str = "cloud info") -> "CloudInfo":
        d = _map(d, what)
        return cls(
            _str(_field(d, "name", what), f"{what}.name"),
            _str(_field(d, "frame", what), f"{what}.frame"),
            _int(_field(d, "n_points", what), f"{what}.n_points"),
            _int(_field(d, "version", what), f"{what}.version"),
            _str(_field(d, "sha256", what), f"{what}.sha256"),
        )


@dataclass(frozen=True, eq=False)
class CloudReply(_Message):
    """Reply of ``.../cloud/<name>``: the cloud after the op (None after delete),
    the scene version, and for op "get" its points ((n, 3) float64, local frame)."""

    op: str
    name: str
    scene_version: int
    cloud: CloudInfo | None = None
    points: np.ndarray | None = None

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        d: dict[str, Any] = {"op": self.op, "name": self.name, "scene_version": self.scene_version,
                             "cloud": None if self.cloud is None else self.cloud.to_wire(fmt)}
        if self.points is not None:
            d["points"] = codec.array_to_wire(self.points, fmt)
        return d

    @classmethod
    def from_wire(cls, d: dict) -> "CloudReply":
        cloud = d.get("cloud")
        pts = d.get("points")
        return cls(
            _str(_field(d, "op", "cloud reply"), "op"),
            _str(_field(d, "name", "cloud reply"), "name"),
            _int(_field(d, "scene_version", "cloud reply"), "scene_version"),
            None if cloud is None else CloudInfo.from_wire(cloud),
            None if pts is None else np.asarray(codec.array_from_wire(pts, "points"), dtype=np.float64),
        )


@dataclass(frozen=True)
class Empty(_Message):
    """Request of ``.../objects`` and ``.../stats``: an empty map (or no payload)."""

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {}

    @classmethod
    def from_wire(cls, d: dict) -> "Empty":
        return cls()


@dataclass(frozen=True)
class RobotInfo(_Message):
    """A robot model the server holds: its joint count and the clouds it poses."""

    name: str
    n_joints: int
    clouds: tuple[str, ...] = ()

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {"name": self.name, "n_joints": self.n_joints, "clouds": list(self.clouds)}

    @classmethod
    def from_wire(cls, d: Any, what: str = "robot") -> "RobotInfo":
        d = _map(d, what)
        return cls(_str(_field(d, "name", what), f"{what}.name"), _int(d.get("n_joints", 0), f"{what}.n_joints"),
                   tuple(_str(c, f"{what}.clouds") for c in _list(d.get("clouds", []), f"{what}.clouds")))


@dataclass(frozen=True)
class ObjectsReply(_Message):
    """Reply of ``.../objects``: clouds, pairs and robots of the current scene snapshot.

    range_m : distances up to this are exact; beyond it a pair is clear (inf).
    """

    scene: str
    scene_version: int
    range_m: float
    default_method: str
    clouds: tuple[CloudInfo, ...] = ()
    pairs: tuple[Pair, ...] = ()
    robots: tuple[RobotInfo, ...] = ()
    protocol_version: int = 1

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {
            "scene": self.scene,
            "scene_version": self.scene_version,
            "range_m": self.range_m,
            "default_method": self.default_method,
            "protocol_version": self.protocol_version,
            "clouds": [c.to_wire(fmt) for c in self.clouds],
            "pairs": [p.to_wire(fmt) for p in self.pairs],
            "robots": [r.to_wire(fmt) for r in self.robots],
        }

    @classmethod
    def from_wire(cls, d: dict) -> "ObjectsReply":
        w = "objects reply"
        return cls(
            _str(_field(d, "scene", w), "scene"),
            _int(_field(d, "scene_version", w), "scene_version"),
            _float(_field(d, "range_m", w), "range_m"),
            _str(d.get("default_method", ""), "default_method"),
            tuple(CloudInfo.from_wire(c, f"clouds[{i}]") for i, c in enumerate(_list(d.get("clouds", []), "clouds"))),
            tuple(Pair.from_wire(p, f"pairs[{i}]") for i, p in enumerate(_list(d.get("pairs", []), "pairs"))),
            tuple(RobotInfo.from_wire(r, f"robots[{i}]") for i, r in enumerate(_list(d.get("robots", []), "robots"))),
            _int(d.get("protocol_version", 1), "protocol_version"),
        )


@dataclass(frozen=True)
class StatsReply(_Message):
    """Reply of ``.../stats``.

    requests : operation ("distance", "cloud", "objects", "stats") -> count answered.
    errors : error code -> count of error replies.
    distance_p50_s, distance_p99_s, distance_max_s : server-side time of a
        distance request (decode + compute + encode), seconds, over the last
        ``window`` requests (``window_n`` of them present); NaN (null) when none.
    """

    uptime_s: float
    scene_version: int
    requests: Mapping[str, int]
    errors: Mapping[str, int]
    window_n: int
    distance_p50_s: float
    distance_p99_s: float
    distance_max_s: float

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {
            "uptime_s": self.uptime_s, "scene_version": self.scene_version,
            "requests": dict(self.requests), "errors": dict(self.errors),
            "window_n": self.window_n, "distance_p50_s": self.distance_p50_s,
            "distance_p99_s": self.distance_p99_s, "distance_max_s": self.distance_max_s,
        }

    @classmethod
    def from_wire(cls, d: dict) -> "StatsReply":
        w = "stats reply"
        return cls(
            _float(_field(d, "uptime_s", w), "uptime_s"),
            _int(_field(d, "scene_version", w), "scene_version"),
            {_str(k, "requests"): _int(v, f"requests[{k}]") for k, v in _map(d.get("requests", {}), "requests").items()},
            {_str(k, "errors"): _int(v, f"errors[{k}]") for k, v in _map(d.get("errors", {}), "errors").items()},
            _int(d.get("window_n", 0), "window_n"),
            _opt_float(d.get("distance_p50_s"), "distance_p50_s"),
            _opt_float(d.get("distance_p99_s"), "distance_p99_s"),
            _opt_float(d.get("distance_max_s"), "distance_max_s"),
        )


@dataclass(frozen=True)
class ErrorReply(_Message):
    """Payload of every ``reply_err``: a stable ``code`` (see proto.errors.CODES) and a message."""

    code: str
    message: str

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        return {"code": self.code, "message": self.message}

    @classmethod
    def from_wire(cls, d: dict) -> "ErrorReply":
        return cls(_str(d.get("code", "error"), "code"), _str(d.get("message", ""), "message"))


# ------------------------------------------------------------------ scan lines
def _line_float(d: Mapping[str, Any], k: str, default: float | None = None) -> float:
    v = d.get(k, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InvalidInput(f"scan line: {k}: expected a finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True, eq=False)
class ScanLineMessage:
    """Key ``.../scan/<cloud>`` (a Zenoh put, not a query): one line of a scanner.

    t_s : time stamp of the line, seconds (any epoch, monotonic per scanner).
    encoder_rad : the shaft's encoder angle of the line.
    ranges_m : (n_beams,) float32, metres along each beam, NaN = no echo; beam i
        is at scan angle ``scan_min_rad + i * scan_step_rad`` in the scanner frame.
    T_world_mount : (4, 4) the scanner mount's pose (scanner.py's frames).
    robot, q : the robot whose points are filtered out, and its joint state at
        t_s ((dof,), rad / m); None = no self-filter.
    points_world : instead of ranges, (m, 3) float64 world points of the line
        (for scanners that deliver Cartesian points); then the angles and the
        mount pose are ignored.
    """

    t_s: float
    encoder_rad: float
    ranges_m: np.ndarray | None = None
    scan_min_rad: float = 0.0
    scan_step_rad: float = 0.0
    T_world_mount: np.ndarray | None = None
    robot: str | None = None
    q: tuple[float, ...] | None = None
    points_world: np.ndarray | None = None

    def to_wire(self, fmt: str = codec.MSGPACK) -> dict:
        d: dict[str, Any] = {"t_s": float(self.t_s), "encoder_rad": float(self.encoder_rad)}
        if self.points_world is not None:
            d["points_world"] = codec.array_to_wire(np.asarray(self.points_world, dtype=np.float64), fmt)
        else:
            r = np.asarray(self.ranges_m, dtype=np.float32)
            d["ranges_m"] = codec.array_to_wire(r, fmt) if fmt != codec.JSON else [None if not math.isfinite(x) else x for x in r.tolist()]
            d["scan_min_rad"] = float(self.scan_min_rad)
            d["scan_step_rad"] = float(self.scan_step_rad)
            d["T_world_mount"] = codec.array_to_wire(np.asarray(self.T_world_mount, dtype=np.float64).reshape(4, 4), fmt)
        if self.robot is not None:
            d["robot"] = self.robot
            d["q"] = [float(x) for x in (self.q or ())]
        return d

    def encode(self, fmt: str = codec.MSGPACK) -> bytes:
        return codec.dumps(self.to_wire(fmt), fmt)

    @classmethod
    def decode(cls, data: bytes, fmt: str = codec.MSGPACK) -> "ScanLineMessage":
        d = codec.loads(data, fmt)
        t_s, enc = _line_float(d, "t_s"), _line_float(d, "encoder_rad")
        robot = q = None
        if d.get("robot") is not None:
            robot = check_name(d["robot"], "scan line: robot")
            qv = np.asarray(codec.array_from_wire(d.get("q", []), "scan line: q"), dtype=np.float64).reshape(-1)
            if not np.isfinite(qv).all():
                raise InvalidInput(f"scan line: q: expected finite joint values, got {qv.tolist()}")
            q = tuple(qv.tolist())
        if "points_world" in d:
            pts = check_points(codec.array_from_wire(d["points_world"], "scan line: points_world"),
                               "scan line: points_world", allow_empty=True)
            return cls(t_s, enc, robot=robot, q=q, points_world=pts)
        if "ranges_m" not in d:
            raise InvalidInput("scan line: expected 'ranges_m' (with scan_min_rad, scan_step_rad, T_world_mount) or 'points_world'")
        raw = d["ranges_m"]
        if isinstance(raw, list):
            raw = [math.nan if x is None else x for x in raw]
        r = np.asarray(codec.array_from_wire(raw, "scan line: ranges_m"), dtype=np.float64)
        if r.ndim != 1:
            raise InvalidInput(f"scan line: ranges_m: expected shape (n_beams,), got {r.shape}")
        step = _line_float(d, "scan_step_rad")
        if step <= 0.0:
            raise InvalidInput(f"scan line: scan_step_rad: expected > 0, got {step}")
        if d.get("T_world_mount") is None:
            raise InvalidInput("scan line: T_world_mount: missing (the mount pose, 4x4 row-major)")
        Ta = codec.array_from_wire(d["T_world_mount"], "scan line: T_world_mount")
        if Ta.size != 16:
            raise InvalidInput(f"scan line: T_world_mount: expected 16 numbers (4x4 row-major), got shape {Ta.shape}")
        T = check_pose(Ta.reshape(4, 4), "scan line: T_world_mount")
        return cls(t_s, enc, r, _line_float(d, "scan_min_rad"), step, T, robot, q)
