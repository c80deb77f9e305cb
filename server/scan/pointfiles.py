"""Point cloud files: read and write PLY (ASCII / binary), PCD (ASCII / binary), XYZ, CSV and NPY.

``read_points(path) -> (n, 3) float64`` picks the reader by suffix (or ``fmt``);
only the x, y, z coordinates are kept (other fields are skipped). Every
failure is a PointFileError (an InvalidInput) whose message names the file
and what is wrong with it. ``write_points`` writes the same formats (round
trips, test data, `clearance scan --out`).
"""
from __future__ import annotations

import io
import os
import re
from typing import Any

import numpy as np

from clearance.proto.checks import check_points
from clearance.proto.errors import InvalidInput

#: Suffix -> format name.
SUFFIXES = {".ply": "ply", ".pcd": "pcd", ".xyz": "xyz", ".txt": "xyz", ".pts": "xyz", ".csv": "csv", ".npy": "npy"}
FORMATS = ("ply", "pcd", "xyz", "csv", "npy")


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
    if suffix not in SUFFIXES:
        raise _fail(p, f"cannot tell the format from the suffix {suffix or '(none)'!r}; expected one of "
                       f"{sorted(SUFFIXES)} (or give the format)")
    return SUFFIXES[suffix]


def read_points(path: str | os.PathLike, fmt: str | None = None) -> np.ndarray:
    """points : (n, 3) float64, metres (as stored), the file's own frame; n >= 1, all finite."""
    p = os.fspath(path)
    kind = format_of(p, fmt)
    if not os.path.isfile(p):
        raise _fail(p, "no such file")
    try:
        with open(p, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise _fail(p, f"cannot read the file ({exc.strerror or exc})") from None
    reader = {"ply": _read_ply, "pcd": _read_pcd, "xyz": _read_xyz, "csv": _read_csv, "npy": _read_npy}[kind]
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
    try:
        return check_points(pts, f"{p}: points")
    except InvalidInput as exc:
        raise PointFileError(str(exc)) from None


# ------------------------------------------------------------------ PLY
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _header(data: bytes, end_marker: bytes, path: str, what: str, limit: int = 65536) -> tuple[list[str], int]:
    """The header lines (decoded) and the offset of the body."""
    i = data.find(end_marker, 0, limit)
    if i < 0:
        raise _fail(path, f"no {end_marker.decode().strip()!r} line within the first {limit} bytes: not a {what} file or a damaged header")
    j = data.find(b"\n", i)
    body = len(data) if j < 0 else j + 1
    return data[:body].decode("ascii", errors="replace").splitlines(), body


def _read_ply(data: bytes, path: str) -> np.ndarray:
    if not data.startswith(b"ply"):
        raise _fail(path, "not a PLY file (it does not start with 'ply')")
    lines, body = _header(data, b"end_header", path, "PLY")
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str, str | None]]]] = []  # name, count, [(name, type, list count type)]
    for ln in lines[1:]:
        t = ln.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format":
            fmt = t[1] if len(t) > 1 else ""
        elif t[0] == "element":
            if len(t) != 3:
                raise _fail(path, f"bad PLY header line {ln!r} (expected 'element NAME COUNT')")
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property":
            if not elements:
                raise _fail(path, f"PLY property before any element: {ln!r}")
            if len(t) >= 5 and t[1] == "list":
                elements[-1][2].append((t[4], t[3], t[2]))
            elif len(t) == 3:
                elements[-1][2].append((t[2], t[1], None))
            else:
                raise _fail(path, f"bad PLY header line {ln!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail(path, f"PLY format expected ascii, binary_little_endian or binary_big_endian, got {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise _fail(path, f"PLY file has no 'vertex' element (elements: {names})")
    for e_name, _, props in elements:
        for pn, pt, lt in props:
            if pt not in _PLY_TYPES or (lt is not None and lt not in _PLY_TYPES):
                raise _fail(path, f"PLY element {e_name!r} property {pn!r}: unknown type {lt or pt!r}")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    pnames = [p[0] for p in props]
    missing = [c for c in "xyz" if c not in pnames]
    if missing:
        raise _fail(path, f"PLY vertex element lacks propert{'ies' if len(missing) > 1 else 'y'} {missing} (has {pnames})")
    if any(p[2] is not None for p in props):
        raise _fail(path, "PLY vertex element with list properties is not supported")
    if n == 0:
        raise _fail(path, "the file holds no points (vertex count 0)")
    if fmt == "ascii":
        text = data[body:].decode("ascii").split("\n")
        line_no = sum(count for _, count, _ in elements[:vi])  # earlier elements: one line per item
        vals = text[line_no : line_no + n]
        if len(vals) < n:
            raise _fail(path, f"PLY vertex element declares {n} vertices, the file holds {len(vals)}")
        arr = np.loadtxt(io.StringIO("\n".join(vals)), dtype=np.float64, ndmin=2)
        if arr.shape != (n, len(props)):
            raise _fail(path, f"PLY vertex rows: expected {len(props)} values each, got shape {arr.shape}")
        return np.column_stack([arr[:, pnames.index(c)] for c in "xyz"])
    endian = "<" if fmt == "binary_little_endian" else ">"
    off = body
    for e_name, count, eprops in elements[:vi]:
        if any(p[2] is not None for p in eprops):
            raise _fail(path, f"PLY element {e_name!r} with list properties before the vertices is not supported")
        off += count * sum(np.dtype(_PLY_TYPES[p[1]]).itemsize for p in eprops)
    dt = np.dtype([(p[0], endian + _PLY_TYPES[p[1]]) for p in props])
    need = off + n * dt.itemsize
    if len(data) < need:
        raise _fail(path, f"PLY file truncated: {n} vertices of {dt.itemsize} bytes need {need} bytes, the file has {len(data)}")
    v = np.frombuffer(data, dtype=dt, count=n, offset=off)
    return np.column_stack([v[c].astype(np.float64) for c in "xyz"])


def _write_with_header(path: str, head: str, pts: np.ndarray, binary: bool) -> None:
    """An ASCII header, then the points as little-endian float64 rows or as text."""
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        if binary:
            f.write(np.ascontiguousarray(pts, dtype="<f8").tobytes())
        else:
            np.savetxt(f, pts, fmt="%.17g")


def _write_ply(path: str, pts: np.ndarray, binary: bool) -> None:
    head = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\ncomment clearance point cloud\n"
            f"element vertex {len(pts)}\nproperty double x\nproperty double y\nproperty double z\nend_header\n")
    _write_with_header(path, head, pts, binary)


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
    pts = check_points(points, "points")
    if kind == "ply":
        _write_ply(p, pts, binary)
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
