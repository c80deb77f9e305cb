"""sensor_msgs/msg/PointCloud2 to points: x, y, z of any layout, checked, placed in the world by a frame table.

The message is any object with the PointCloud2 fields (a rosbags dataclass,
as deserialised from CDR): ``header`` (``stamp.sec``, ``stamp.nanosec``,
``frame_id``), ``height``, ``width``, ``fields`` (each ``name``, ``offset``,
``datatype``, ``count``), ``is_bigendian``, ``point_step``, ``row_step``,
``data`` (uint8 array or bytes), ``is_dense``. Nothing here imports ROS or
rosbags: the CDR is decoded by the caller.

Layout (REP / sensor_msgs doc): point (r, c) starts at byte
``r * row_step + c * point_step``; each field at ``offset`` within the point.
x, y and z must be FLOAT32 or FLOAT64 (any offsets, either byte order);
rows may be padded (``row_step >= width * point_step``), ``data`` must hold
exactly ``height * row_step`` bytes. Points with a non-finite coordinate
(NaN: no return) are dropped, whatever ``is_dense`` says.

Every refusal is a ``CloudMessageError`` (an InvalidInput) with a ``cause``
(one of CAUSES), so a stream of bad messages can be logged once per cause.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from clearance.proto.checks import MAX_COORD_M, check_pose
from clearance.proto.errors import InvalidInput

#: sensor_msgs/msg/PointField datatypes: code -> (name, size in bytes, numpy kind + size).
DATATYPES = {1: ("INT8", 1, "i1"), 2: ("UINT8", 1, "u1"), 3: ("INT16", 2, "i2"), 4: ("UINT16", 2, "u2"),
             5: ("INT32", 4, "i4"), 6: ("UINT32", 4, "u4"), 7: ("FLOAT32", 4, "f4"), 8: ("FLOAT64", 8, "f8")}
FLOAT32, FLOAT64 = 7, 8
#: Why a message was refused (CloudMessageError.cause).
CAUSES = ("fields", "layout", "row_step", "truncated", "frame", "empty", "coordinates")


class CloudMessageError(InvalidInput):
    """A PointCloud2 that cannot be used; ``cause`` is one of CAUSES."""

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause


def stamp_ns(msg: Any) -> int:
    """The header stamp, nanoseconds since the epoch of the sender's clock."""
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _xyz_fields(msg: Any) -> list[tuple[int, str]]:
    """[(offset, numpy dtype str)] of x, y, z; CloudMessageError('fields') otherwise."""
    by_name: dict[str, Any] = {}
    for f in msg.fields:
        if f.name in ("x", "y", "z"):
            if f.name in by_name:
                raise CloudMessageError("fields", f"PointCloud2: field {f.name!r} appears twice")
            by_name[f.name] = f
    missing = [c for c in "xyz" if c not in by_name]
    if missing:
        raise CloudMessageError("fields", f"PointCloud2: expected fields x, y, z, got {[f.name for f in msg.fields]} "
                                          f"(missing {', '.join(missing)})")
    order = ">" if msg.is_bigendian else "<"
    out = []
    for c in "xyz":
        f = by_name[c]
        if f.datatype not in (FLOAT32, FLOAT64):
            got = DATATYPES.get(f.datatype, (f"unknown code {f.datatype}",))[0]
            raise CloudMessageError("fields", f"PointCloud2: field {c!r}: expected datatype FLOAT32 (7) or FLOAT64 (8), "
                                              f"got {got}")
        if f.count != 1:
            raise CloudMessageError("fields", f"PointCloud2: field {c!r}: expected count 1, got {f.count}")
        out.append((int(f.offset), order + DATATYPES[f.datatype][2]))
    return out


def _as_bytes(data: Any) -> np.ndarray:
    arr = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else np.asarray(data)
    if arr.dtype != np.uint8 or arr.ndim != 1:
        raise CloudMessageError("layout", f"PointCloud2: data: expected a uint8 sequence, got {arr.dtype} of shape {arr.shape}")
    return arr


def finite_columns(msg: Any) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], int]:
    """((x, y, z) each (n,) float64 contiguous, in the message's frame, finite; the points dropped as non-finite).

    Raises CloudMessageError (cause "fields", "layout", "row_step", "truncated", "empty").
    """
    cols, finite, n_bad = _finite_columns(msg)
    return cols, n_bad


def _records(msg: Any) -> tuple[np.ndarray, int, int, int, int]:
    """(data (uint8), height, width, point_step, row_step) of a PointCloud2 whose layout holds x, y, z; checked."""
    fields = _xyz_fields(msg)
    h, w = int(msg.height), int(msg.width)
    step, row = int(msg.point_step), int(msg.row_step)
    data = _as_bytes(msg.data)
    if h * w == 0:
        raise CloudMessageError("empty", f"PointCloud2: no points (height {h}, width {w})")
    end = max(off + np.dtype(dt).itemsize for off, dt in fields)
    if step < end:
        raise CloudMessageError("layout", f"PointCloud2: point_step {step} is smaller than the x, y, z fields need "
                                          f"({end} bytes: offsets {[off for off, _ in fields]})")
    if row < w * step:
        raise CloudMessageError("row_step", f"PointCloud2: row_step {row} is inconsistent: expected at least width x "
                                            f"point_step = {w} x {step} = {w * step}")
    if len(data) != h * row:
        cause = "truncated" if len(data) < h * row else "layout"
        raise CloudMessageError(cause, f"PointCloud2: data: expected height x row_step = {h} x {row} = {h * row} bytes, "
                                       f"got {len(data)}{' (truncated)' if cause == 'truncated' else ''}")
    return data, h, w, step, row


def _finite_columns(msg: Any) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray | None, int]:
    """((x, y, z) finite, the finite mask over the records (None: all finite), the count dropped)."""
    data, h, w, step, row = _records(msg)
    fields = _xyz_fields(msg)
    # One strided view per coordinate over the records (any offsets, padding, byte order), each
    # converted to a contiguous float64 column in one pass: no per-point Python, no record copy.
    cols = [np.ndarray((h, w), dtype=dt, buffer=data, offset=off, strides=(row, step)).astype(np.float64).reshape(-1)
            for off, dt in fields]
    s = cols[0] + cols[1]
    s += cols[2]
    # NaN or inf in any coordinate makes the sum non-finite (float32 sums cannot overflow; float64
    # coordinates beyond ~6e307 would, and are dropped like no returns: far past any valid point anyway).
    finite = np.isfinite(s)
    n_bad = int(len(s) - np.count_nonzero(finite))
    if n_bad == len(s):
        raise CloudMessageError("empty", f"PointCloud2: all {h * w} points have non-finite coordinates (no returns)")
    if n_bad:
        cols = [c[finite] for c in cols]
    return (cols[0], cols[1], cols[2]), (finite if n_bad else None), n_bad


#: Per-point time fields, looked for in this order by time_field "auto" (Ouster, Velodyne, Hesai / others).
TIME_FIELDS = ("t", "time", "timestamp")


def point_times_ns(msg: Any, name: str, finite: np.ndarray | None) -> np.ndarray:
    """(n,) int64: each point's time relative to the header stamp, ns, for the points of ``finite`` (None: all).

    The field's datatype says its unit: an integer field counts nanoseconds since the stamp (Ouster ``t``), a
    FLOAT32 one seconds since the stamp (Velodyne ``time``, negative before it), a FLOAT64 one seconds since the
    stamp, or since the epoch when its values exceed 1e6 s (``timestamp``). CloudMessageError("fields") when the
    field is missing, repeated, of count > 1, or not finite.
    """
    data, h, w, step, row = _records(msg)
    got = [f for f in msg.fields if f.name == name]
    if len(got) != 1 or got[0].count != 1 or got[0].datatype not in DATATYPES:
        raise CloudMessageError("fields", f"PointCloud2: time field {name!r}: expected one field of count 1, got "
                                          f"{[(f.name, f.datatype, f.count) for f in got]}")
    f = got[0]
    _, size, kind = DATATYPES[f.datatype]
    if f.offset + size > step:
        raise CloudMessageError("layout", f"PointCloud2: time field {name!r} at offset {f.offset} is past point_step "
                                          f"{step}")
    dt = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    v = np.ndarray((h, w), dtype=dt, buffer=data, offset=f.offset, strides=(row, step)).reshape(-1)
    if finite is not None:
        v = v[finite]
    if kind[0] in "iu":
        return v.astype(np.int64)
    t = v.astype(np.float64)
    if not np.isfinite(t).all():
        raise CloudMessageError("fields", f"PointCloud2: time field {name!r} has non-finite values")
    if kind == "f8" and len(t) and np.abs(t).max() > 1e6:  # absolute seconds since the epoch
        return np.round(t * 1e9).astype(np.int64) - stamp_ns(msg)
    return np.round(t * 1e9).astype(np.int64)


def time_field_of(msg: Any, choice: str) -> str | None:
    """The per-point time field to use: ``choice`` itself, the first of TIME_FIELDS present for "auto", or None ("")."""
    if not choice:
        return None
    names = {f.name for f in msg.fields}
    if choice == "auto":
        return next((n for n in TIME_FIELDS if n in names), None)
    return choice


def xyz_local(msg: Any) -> tuple[np.ndarray, int]:
    """(points (n, 3) float64 in the message's frame, finite; the number of points dropped as non-finite).

    Raises CloudMessageError (cause "fields", "layout", "row_step", "truncated", "empty").
    """
    cols, n_bad = finite_columns(msg)
    return np.stack(cols, axis=1), n_bad


# ------------------------------------------------------------------ frames
def parse_frame_pose(text: str) -> tuple[str, np.ndarray]:
    """``FRAME=x,y,z`` or ``FRAME=x,y,z,qx,qy,qz,qw`` -> (frame, T_world_frame (4, 4)).

    Translation in metres, the rotation a unit quaternion, scalar last (ROS's order).
    """
    name, sep, rest = str(text).partition("=")
    if not sep or not name:
        raise InvalidInput(f"frame pose: expected FRAME=x,y,z[,qx,qy,qz,qw], got {text!r}")
    try:
        v = [float(x) for x in rest.split(",")]
    except ValueError:
        raise InvalidInput(f"frame pose {name!r}: expected 3 or 7 comma-separated numbers, got {rest!r}") from None
    if len(v) not in (3, 7) or not all(math.isfinite(x) for x in v):
        raise InvalidInput(f"frame pose {name!r}: expected 3 or 7 finite numbers (x,y,z[,qx,qy,qz,qw]), got {rest!r}")
    T = np.eye(4)
    T[:3, 3] = v[:3]
    if len(v) == 7:
        q = np.asarray(v[3:])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise InvalidInput(f"frame pose {name!r}: expected a unit quaternion qx,qy,qz,qw, got |q| = {norm:.6g}")
        T[:3, :3] = _quat_xyzw_matrix(q / norm)
    return name, check_pose(T, f"frame pose {name!r}")


def _quat_xyzw_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class FrameTable:
    """frame_id -> T_world_frame (4, 4), given by configuration; the world frame itself is the identity.

    world_frame : the frame_id that needs no transform ("world").
    poses : frame_id -> (4, 4) rigid transform, metres.
    """

    world_frame: str = "world"
    poses: Mapping[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def parse(cls, items: Iterable[str], world_frame: str = "world") -> "FrameTable":
        """From ``FRAME=x,y,z[,qx,qy,qz,qw]`` strings (the --frame-pose flags)."""
        poses: dict[str, np.ndarray] = {}
        for it in items:
            name, T = parse_frame_pose(it)
            if name in poses or name == world_frame:
                raise InvalidInput(f"frame pose {name!r}: given twice (or it is the world frame {world_frame!r})")
            poses[name] = T
        return cls(world_frame, poses)

    def T_world(self, frame_id: str) -> np.ndarray:
        """(4, 4) T_world_<frame_id>; CloudMessageError('frame') for a frame the table does not know."""
        key = frame_id.lstrip("/")  # tf2 refuses a leading slash; old drivers still send one
        if key == self.world_frame:
            return np.eye(4)
        T = self.poses.get(key)
        if T is None:
            raise CloudMessageError("frame", f"PointCloud2: unknown frame_id {frame_id!r}: expected {self.world_frame!r} "
                                             f"or one with a configured pose ({sorted(self.poses) or 'none given'})")
        return T


def transform_points(T_world_frame: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 3) world points of (n, 3) points in a frame: R p + t, row-wise."""
    return _transform_columns(T_world_frame, (points[:, 0], points[:, 1], points[:, 2]))


def _transform_columns(T: np.ndarray, cols: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """(n, 3) of R [x y z] + t from the columns x, y, z ((n,) each).

    Element-wise on the decoded columns: no (n, 3) array is built first, and no BLAS
    call (``points @ R.T``) starts threads that compete with the server's on a small machine.
    """
    R, t = T[:3, :3], T[:3, 3]
    x, y, z = cols
    out = np.empty((len(x), 3), dtype=np.float64)
    for k in range(3):
        c = x * R[k, 0]
        c += y * R[k, 1]
        c += z * R[k, 2]
        c += t[k]
        out[:, k] = c
    return out


def timed_columns(msg: Any, time_field: str | None) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], int,
                                                              np.ndarray | None]:
    """((x, y, z) finite (n,) each in the message's frame, the points dropped as non-finite, each point's time since
    the stamp ((n,) int64 ns) or None): a frame mounted on a robot link is placed after it is posed (scan/mounts.py)."""
    cols, finite, n_bad = _finite_columns(msg)
    return cols, n_bad, None if time_field is None else point_times_ns(msg, time_field, finite)


def timed_points_world(msg: Any, frames: FrameTable,
                       time_field: str | None) -> tuple[np.ndarray, int, np.ndarray | None]:
    """points_world and, when ``time_field`` names a field, each point's time since the header stamp ((n,) int64 ns)."""
    T = frames.T_world(str(msg.header.frame_id))
    cols, finite, n_bad = _finite_columns(msg)
    p = _placed(T, cols)
    return p, n_bad, None if time_field is None else point_times_ns(msg, time_field, finite)


def _placed(T: np.ndarray, cols: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    p = np.stack(cols, axis=1) if np.array_equal(T, np.eye(4)) else _transform_columns(T, cols)
    check_extent(p)
    return p


def check_extent(p: np.ndarray) -> None:
    """CloudMessageError("coordinates") for world points beyond +-1e6 m (the server's limit)."""
    extent = float(np.abs(p).max()) if len(p) else 0.0
    if extent > MAX_COORD_M:
        raise CloudMessageError("coordinates", f"PointCloud2: expected coordinates within +-{MAX_COORD_M:g} m of the "
                                               f"world origin, got |{extent:.6g}| m")


def transform_columns(T_world_frame: np.ndarray, cols: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """(n, 3) world points of the columns x, y, z ((n,) each) in a frame (see _transform_columns)."""
    return _transform_columns(T_world_frame, cols)


def points_world(msg: Any, frames: FrameTable) -> tuple[np.ndarray, int]:
    """(points (n, 3) float64 in the world frame, points dropped as non-finite) of a PointCloud2.

    The frame is checked first (an unknown frame costs no decoding). Raises
    CloudMessageError; coordinates beyond +-1e6 m (the server's limit) are cause "coordinates".
    """
    T = frames.T_world(str(msg.header.frame_id))
    cols, n_bad = finite_columns(msg)
    return _placed(T, cols), n_bad
