"""Point cloud files: PLY, PCD, XYZ, CSV, NPY (read and written), LAS / LAZ, E57 and ROS 2 bags (read).

``open_points(path) -> PointStream`` yields (m, 3) float64 chunks of the file's
points; ``read_points(path) -> (n, 3) float64`` is all of them at once. The
reader is picked by suffix (or ``fmt``); only the x, y, z coordinates are kept
(other fields are skipped). LAS / LAZ and E57 are read chunk by chunk
(surveyfiles.py), the other formats whole, as one chunk. A ROS 2 bag (rosbag2:
a folder with metadata.yaml, or one .mcap / .db3 file) gives the points of one
sensor_msgs/msg/PointCloud2 message of a topic (rosbag.py; ``topic``,
``message`` and ``frames`` pick and place it).

Survey coordinates (UTM eastings ~1e5-1e6 m, northings up to 1e7 m) are moved
to the site's frame by an origin subtracted in float64 before anything else:
``offset_m`` (3,) given, or ``origin="auto"`` (the file's bounding box: x, y
centre and z minimum, rounded to whole metres; for LAS / LAZ from the header,
for the other formats from the first chunk read). ``las_classes`` keeps only
the LAS points of those classification codes.

Every failure is a PointFileError (an InvalidInput) whose message names the
file and what is wrong with it. ``write_points`` writes the first five
formats (round trips, test data, `clearance scan --out`).
"""
from __future__ import annotations

import io
import math
import os
import re
from typing import Any, Iterable, Iterator

import numpy as np

from clearance.proto.checks import MAX_COORD_M, check_points
from clearance.proto.errors import InvalidInput
from clearance.server.model.ply import read_ply_points, write_ply_points

#: Suffix -> format name.
SUFFIXES = {".ply": "ply", ".pcd": "pcd", ".xyz": "xyz", ".txt": "xyz", ".pts": "xyz", ".csv": "csv", ".npy": "npy",
            ".las": "las", ".laz": "las", ".e57": "e57", ".mcap": "rosbag", ".db3": "rosbag"}
FORMATS = ("ply", "pcd", "xyz", "csv", "npy", "las", "e57", "rosbag")
#: The formats write_points writes.
WRITE_FORMATS = ("ply", "pcd", "xyz", "csv", "npy")
#: The formats read chunk by chunk (the others are read whole).
STREAMED_FORMATS = ("las", "e57")
#: Points per chunk of the streamed formats: ~100 MB of working memory at most.
CHUNK_POINTS = 1_000_000
#: ``origin=`` value that picks the origin from the file's bounding box.
ORIGIN_AUTO = "auto"


class PointFileError(InvalidInput):
    """A point file is missing, of an unknown type, or malformed (the message names the file)."""


def _fail(path: str, what: str) -> PointFileError:
    return PointFileError(f"{path}: {what}")


def format_of(path: str | os.PathLike, fmt: str | None = None) -> str:
    p = os.fspath(path)
    if fmt is not None:
        if fmt not in FORMATS:
            raise PointFileError(f"{p}: format expected one of {FORMATS}, got {fmt!r}")
        return fmt
    suffix = os.path.splitext(p)[1].lower()
    if os.path.isdir(p) and os.path.isfile(os.path.join(p, "metadata.yaml")):
        return "rosbag"
    if suffix not in SUFFIXES:
        raise _fail(p, f"cannot tell the format from the suffix {suffix or '(none)'!r}; expected one of "
                       f"{sorted(SUFFIXES)} (or give the format)")
    return SUFFIXES[suffix]


def auto_origin(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The ``origin="auto"`` of a bounding box (lo, hi (3,)): x, y centre and z minimum, whole metres, (3,) float64."""
    return np.array([round((lo[0] + hi[0]) / 2.0), round((lo[1] + hi[1]) / 2.0), math.floor(lo[2])], dtype=np.float64)


def _check_classes(classes: Iterable[int] | None) -> frozenset[int] | None:
    if classes is None:
        return None
    out = frozenset(classes)
    if not out or any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c <= 255 for c in out):
        raise InvalidInput(f"LAS classes: expected integer codes 0-255, got {sorted(out, key=str)}")
    return frozenset(int(c) for c in out)


def _check_offset(offset_m: Any) -> np.ndarray:
    try:
        v = np.asarray(offset_m, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInput(f"offset: expected 3 numbers (x, y, z), got {offset_m!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InvalidInput(f"offset: expected 3 finite numbers (x, y, z), got {offset_m!r}")
    return v


class PointStream:
    """One point file's points as (m, 3) float64 chunks in local coordinates (file minus ``origin_m``).

    Iterate once (``with open_points(...) as s: for chunk in s: ...``). After the
    first chunk: ``origin_m`` (3,) the origin subtracted (zeros when none was
    asked). After the last: ``n_read`` the points read (before the class filter),
    ``n_points`` the points yielded (n_points >= 1, or the iteration raised).
    Chunks may be empty (every point of a chunk filtered out).
    """

    def __init__(self, path: str | os.PathLike, fmt: str | None = None, *, offset_m: Any = None,
                 origin: str | None = None, las_classes: Iterable[int] | None = None,
                 chunk_points: int = CHUNK_POINTS, topic: str | None = None, message: int = 0,
                 frames: Any = None) -> None:
        p = os.fspath(path)
        self.path, self.fmt = p, format_of(p, fmt)
        if offset_m is not None and origin is not None:
            raise _fail(p, "give an offset or origin='auto', not both")
        if origin not in (None, ORIGIN_AUTO):
            raise _fail(p, f"origin: expected {ORIGIN_AUTO!r} or None, got {origin!r}")
        try:
            self.classes = _check_classes(las_classes)
            self._offset = None if offset_m is None else _check_offset(offset_m)
        except InvalidInput as exc:
            raise _fail(p, str(exc)) from None
        if self.classes is not None and self.fmt != "las":
            raise _fail(p, f"a LAS classification filter applies to LAS / LAZ files, not {self.fmt.upper()}")
        self.auto = origin == ORIGIN_AUTO
        self.origin_m: np.ndarray | None = self._offset
        self.n_read = self.n_points = 0
        self.n_declared: int | None = None
        self._source: Any = None
        if (topic is not None or message or frames is not None) and self.fmt != "rosbag":
            raise _fail(p, f"a topic, message index or frame pose applies to ROS 2 bags, not {self.fmt.upper()} files")
        if not (os.path.isfile(p) or (self.fmt == "rosbag" and os.path.isdir(p))):
            raise _fail(p, "no such file")
        if self.fmt == "las":
            from clearance.server.scan.surveyfiles import LasSource

            self._source = LasSource(p, lambda what: _fail(p, what), self.classes, chunk_points)
            if self.auto:
                box = self._source.bounds()
                if box is not None:
                    self.origin_m = auto_origin(*box)
        elif self.fmt == "e57":
            from clearance.server.scan.surveyfiles import E57Source

            self._source = E57Source(p, lambda what: _fail(p, what), chunk_points)
        elif self.fmt == "rosbag":
            from clearance.server.scan.rosbag import BagSource

            self._source = BagSource(p, lambda what: _fail(p, what), topic, message, frames)
        if self._source is not None:
            self.n_declared = self._source.n_declared

    def __enter__(self) -> "PointStream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self._source is not None:
            self._source.close()

    def _raw(self) -> Iterator[np.ndarray]:
        """Chunks minus self.origin_m when it is known at the start, else as in the file."""
        if self._source is not None:
            yield from self._source.chunks(self.origin_m if self.origin_m is not None else np.zeros(3))
            self.n_read = self._source.n_read
            return
        pts = _read_whole(self.path, self.fmt)
        self.n_read = len(pts)
        yield pts if self.origin_m is None else pts - self.origin_m

    def __iter__(self) -> Iterator[np.ndarray]:
        # origin="auto" without a header box: found from the first chunk, which (like
        # the rest) then comes unshifted and is shifted here, still in float64.
        late = self.origin_m is None and self.auto
        if self.origin_m is None and not self.auto:
            self.origin_m = np.zeros(3)
        for chunk in self._raw():
            if late:
                if self.origin_m is None and len(chunk):
                    self.origin_m = auto_origin(chunk.min(axis=0), chunk.max(axis=0))
                if self.origin_m is not None:
                    chunk = chunk - self.origin_m
            chunk = self._checked(chunk)
            self.n_points += len(chunk)
            yield chunk
        if self.n_points == 0:
            raise self._empty()

    def _checked(self, p: np.ndarray) -> np.ndarray:
        if not len(p):
            return p
        fin = np.isfinite(p).all(axis=1)
        if not fin.all():
            bad = int(np.flatnonzero(~fin)[0])
            raise _fail(self.path, f"points: expected finite coordinates, got {p[bad].tolist()} at row "
                                   f"{self.n_points + bad}")
        extent = float(np.abs(p).max())
        if extent > MAX_COORD_M:
            raise _fail(self.path, f"points: expected coordinates within +-{MAX_COORD_M:g} m, got |{extent:.6g}| m: "
                                   "survey (e.g. UTM) coordinates need moving to the site's frame with an offset "
                                   "(upload --offset X,Y,Z or --origin auto; offset_m in a scene file)")
        return p

    def _empty(self) -> PointFileError:
        if self.classes is not None and self.n_read:
            return _fail(self.path, f"no points of class(es) {sorted(self.classes)} among the {self.n_read} read "
                                    f"(the file's classes and counts: {self._source.present_classes()})")
        return _fail(self.path, "the file holds no points")


def open_points(path: str | os.PathLike, fmt: str | None = None, **options: Any) -> PointStream:
    """A PointStream over ``path`` (options: offset_m, origin, las_classes, chunk_points)."""
    return PointStream(path, fmt, **options)


def read_points(path: str | os.PathLike, fmt: str | None = None, **options: Any) -> np.ndarray:
    """points : (n, 3) float64, metres (as stored, minus the origin), the file's own frame; n >= 1, all finite.

    options: offset_m, origin, las_classes (see PointStream).
    """
    with open_points(path, fmt, **options) as s:
        chunks = [c for c in s if len(c)]
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks)


def _read_whole(p: str, kind: str) -> np.ndarray:
    """A file of one of the formats read whole: (n, 3) float64, n >= 1."""
    if kind == "ply":
        try:
            pts = read_ply_points(p)
        except InvalidInput as exc:
            raise PointFileError(str(exc)) from None
    else:
        try:
            with open(p, "rb") as f:
                data = f.read()
        except OSError as exc:
            raise _fail(p, f"cannot read the file ({exc.strerror or exc})") from None
        reader = {"pcd": _read_pcd, "xyz": _read_xyz, "csv": _read_csv, "npy": _read_npy}[kind]
        try:
            pts = reader(data, p)
        except PointFileError:
            raise
        except (ValueError, IndexError, TypeError, UnicodeDecodeError) as exc:
            raise _fail(p, f"malformed {kind.upper()} file ({type(exc).__name__}: {exc})") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise _fail(p, f"expected x, y, z columns, got shape {pts.shape}")
    if len(pts) == 0:
        raise _fail(p, "the file holds no points")
    return np.ascontiguousarray(pts, dtype=np.float64)


def _write_with_header(path: str, head: str, pts: np.ndarray, binary: bool) -> None:
    """An ASCII header, then the points as little-endian float64 rows or as text."""
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        if binary:
            f.write(np.ascontiguousarray(pts, dtype="<f8").tobytes())
        else:
            np.savetxt(f, pts, fmt="%.17g")


# ------------------------------------------------------------------ PCD
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(data: bytes, path: str) -> np.ndarray:
    m = re.search(rb"^DATA[ \t]+(\S+)[^\n]*\n?", data[:65536], re.M)
    if m is None:
        raise _fail(path, "no 'DATA' line in the first 64 KiB: not a PCD file or a damaged header")
    head = data[: m.start()].decode("ascii", errors="replace").splitlines()
    mode = m.group(1).decode("ascii", errors="replace")
    body = m.end()
    h: dict[str, list[str]] = {}
    for ln in head:
        t = ln.split()
        if t and not t[0].startswith("#"):
            h[t[0].upper()] = t[1:]
    for k in ("FIELDS", "SIZE", "TYPE"):
        if k not in h:
            raise _fail(path, f"PCD header lacks {k}")
    fields = h["FIELDS"]
    sizes = [int(x) for x in h["SIZE"]]
    types = h["TYPE"]
    counts = [int(x) for x in h.get("COUNT", ["1"] * len(fields))]
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise _fail(path, f"PCD header: FIELDS, SIZE, TYPE and COUNT differ in length ({len(fields)}, {len(sizes)}, "
                          f"{len(types)}, {len(counts)})")
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise _fail(path, f"PCD file lacks field(s) {missing} (has {fields})")
    if "POINTS" in h:
        n = int(h["POINTS"][0])
    elif "WIDTH" in h and "HEIGHT" in h:
        n = int(h["WIDTH"][0]) * int(h["HEIGHT"][0])
    else:
        raise _fail(path, "PCD header lacks POINTS (and WIDTH / HEIGHT)")
    cols = []
    for f, s, t, c in zip(fields, sizes, types, counts):
        if (t, s) not in _PCD_TYPES:
            raise _fail(path, f"PCD field {f!r}: unsupported TYPE {t} SIZE {s}")
        cols.append((f, _PCD_TYPES[(t, s)], c))
    if mode == "ascii":
        text = data[body:].decode("ascii")
        arr = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
        width = sum(c for _, _, c in cols)
        if arr.shape[0] < n or arr.shape[1] != width:
            raise _fail(path, f"PCD ascii data: expected {n} rows of {width} values, got shape {arr.shape}")
        arr = arr[:n]
        off, idx = 0, {}
        for f, _, c in cols:
            idx[f] = off
            off += c
        return np.column_stack([arr[:, idx[c]] for c in "xyz"])
    if mode == "binary":
        dt = np.dtype([(f, "<" + t, (c,)) if c > 1 else (f, "<" + t) for f, t, c in cols])
        need = body + n * dt.itemsize
        if len(data) < need:
            raise _fail(path, f"PCD binary data truncated: {n} points of {dt.itemsize} bytes need {need} bytes, the file has {len(data)}")
        v = np.frombuffer(data, dtype=dt, count=n, offset=body)
        return np.column_stack([v[c].astype(np.float64) for c in "xyz"])
    if mode == "binary_compressed":
        raise _fail(path, "PCD 'binary_compressed' data is not supported; save it as ascii or binary "
                          "(e.g. pcl_convert_pcd_ascii_binary IN OUT 1)")
    raise _fail(path, f"PCD DATA expected ascii or binary, got {mode!r}")


def _write_pcd(path: str, pts: np.ndarray, binary: bool) -> None:
    n = len(pts)
    head = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\n"
            f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n")
    _write_with_header(path, head, pts, binary)


# ------------------------------------------------------------------ XYZ / CSV
def _text_table(text: str, path: str, delimiter: str | None, what: str) -> np.ndarray:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith(("#", "//"))]
    if not lines:
        raise _fail(path, f"the {what} file holds no points")
    cols = None
    first = lines[0].split(delimiter) if delimiter else lines[0].split()
    try:
        [float(x) for x in first]
    except ValueError:  # a header line: find x, y, z by name
        names = [x.strip().strip('"').lower() for x in first]
        if not all(c in names for c in "xyz"):
            raise _fail(path, f"{what} header {lines[0].strip()!r}: expected columns named x, y, z, or numbers only") from None
        cols = [names.index(c) for c in "xyz"]
        lines = lines[1:]
        if not lines:
            raise _fail(path, f"the {what} file holds a header but no points")
    try:
        arr = np.loadtxt(io.StringIO("\n".join(lines)), dtype=np.float64, delimiter=delimiter, ndmin=2)
    except ValueError as exc:
        raise _fail(path, f"malformed {what} row ({exc})") from None
    if cols is None:
        if arr.shape[1] < 3:
            raise _fail(path, f"{what} rows: expected at least 3 numbers (x y z), got {arr.shape[1]}")
        cols = [0, 1, 2]
    return arr[:, cols]


def _read_xyz(data: bytes, path: str) -> np.ndarray:
    return _text_table(data.decode("utf-8"), path, None, "XYZ")


def _read_csv(data: bytes, path: str) -> np.ndarray:
    text = data.decode("utf-8-sig")
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    delim = ";" if first.count(";") > first.count(",") else ","
    return _text_table(text, path, delim, "CSV")


# ------------------------------------------------------------------ NPY
def _read_npy(data: bytes, path: str) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:  # pickled object arrays, bad magic
        raise _fail(path, f"cannot read the .npy file ({exc})") from None
    if arr.dtype.names:
        missing = [c for c in "xyz" if c not in arr.dtype.names]
        if missing:
            raise _fail(path, f".npy structured array lacks field(s) {missing} (has {list(arr.dtype.names)})")
        return np.column_stack([arr[c].astype(np.float64).ravel() for c in "xyz"])
    if arr.dtype.kind not in "fiu":
        raise _fail(path, f".npy: expected numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise _fail(path, f".npy: expected an (n, 3) array (extra columns are ignored), got shape {arr.shape}")
    return arr[:, :3].astype(np.float64)


# ------------------------------------------------------------------ writing
def write_points(path: str | os.PathLike, points: Any, fmt: str | None = None, *, binary: bool = True) -> str:
    """Write (n, 3) points to ``path`` (format by suffix or ``fmt``); PLY / PCD binary unless binary=False.

    Returns the path written.
    """
    p = os.fspath(path)
    kind = format_of(p, fmt)
    if kind not in WRITE_FORMATS:
        raise _fail(p, f"writing {kind.upper()} is not supported; write one of {WRITE_FORMATS}")
    pts = check_points(points, "points")
    if kind == "ply":
        write_ply_points(p, pts, binary=binary)
    elif kind == "pcd":
        _write_pcd(p, pts, binary)
    elif kind == "xyz":
        np.savetxt(p, pts, fmt="%.17g")
    elif kind == "csv":
        np.savetxt(p, pts, fmt="%.17g", delimiter=",", header="x,y,z", comments="")
    else:
        with open(p, "wb") as f:
            np.save(f, pts, allow_pickle=False)
    return p
