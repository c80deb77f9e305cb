"""PLY files through plyfile: the one PLY reader (and writer) of the project.

Scene-file meshes (``meshes.load_mesh``) and uploaded point files
(``scan.pointfiles``) both read PLY here. plyfile parses every PLY variant
(ASCII, binary little / big endian, any elements and properties, list
properties anywhere); this module keeps the vertex positions (and, for meshes,
the faces) and turns plyfile's parse errors into one line that names the file
and says what was expected.

Why plyfile rather than trimesh's PLY loader (both were tried on the same bad
files): trimesh silently returns the rows it found when an ASCII file is
short, and answers a bad header with IndexError / UnboundLocalError; plyfile
reports the element and row of every truncation and the header line at fault.
"""
from __future__ import annotations

import os

import numpy as np

from clearance.proto.errors import InvalidInput

#: The PLY encodings (the header's ``format`` line).
PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
#: Names of the face element's vertex list property (the spec's and a common variant).
_FACE_LISTS = ("vertex_indices", "vertex_index")


def _header_error(path: str, exc) -> InvalidInput:
    msg, line = exc.message, exc.line
    at = f" (line {line}: {msg})" if line else f" ({msg})"
    if "expected 'ply'" in msg:
        return InvalidInput(f"{path}: not a PLY file (it does not start with 'ply')")
    if "early end-of-file" in msg:
        return InvalidInput(f"{path}: no 'end_header' line: not a PLY file or a damaged header{at}")
    if "format" in msg:
        return InvalidInput(f"{path}: PLY format expected one of {', '.join(PLY_FORMATS)}{at}")
    return InvalidInput(f"{path}: bad PLY header{at}")


def _element_error(path: str, exc) -> InvalidInput:
    el = exc.element
    name = getattr(el, "name", "?")
    where = f"element {name!r}" + (f", row {exc.row}" if exc.row is not None else "")
    where += f", property {exc.prop.name!r}" if exc.prop is not None else ""
    if exc.message == "early end-of-file":
        what = "vertices" if name == "vertex" else "rows"
        return InvalidInput(f"{path}: PLY file truncated: the {name} element declares {getattr(el, 'count', '?')} "
                            f"{what}, the file ends at row {exc.row}")
    return InvalidInput(f"{path}: bad PLY data ({where}: {exc.message})")


def _parse(path: str):
    """The PlyData of ``path``; every failure an InvalidInput naming the file."""
    import plyfile

    if not os.path.isfile(path):
        raise InvalidInput(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            # No memory map: the file is closed before the arrays are used.
            return plyfile.PlyData.read(f, mmap=False)
    except plyfile.PlyHeaderParseError as exc:
        raise _header_error(path, exc) from None
    except plyfile.PlyElementParseError as exc:
        raise _element_error(path, exc) from None
    except OSError as exc:
        raise InvalidInput(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except (ValueError, UnicodeDecodeError, TypeError, IndexError, KeyError, MemoryError) as exc:
        raise InvalidInput(f"{path}: malformed PLY file ({type(exc).__name__}: {exc})") from None


def _vertices(path: str, ply) -> np.ndarray:
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise InvalidInput(f"{path}: PLY file has no 'vertex' element (elements: {names})")
    v = ply["vertex"]
    props = [p.name for p in v.properties]
    missing = [c for c in "xyz" if c not in props]
    if missing:
        raise InvalidInput(f"{path}: PLY vertex element lacks propert{'ies' if len(missing) > 1 else 'y'} {missing} "
                           f"(has {props})")
    if v.count == 0:
        raise InvalidInput(f"{path}: the file holds no points (vertex count 0)")
    # float64 from whatever the file stores (float32 stays what it was; big endian is swapped here)
    return np.column_stack([np.asarray(v[c], dtype=np.float64) for c in "xyz"])


def _faces(path: str, ply, n_vertices: int) -> np.ndarray | None:
    """(m, 3) int64 triangles (polygons fanned), or None when the file has no faces."""
    if "face" not in [e.name for e in ply.elements] or ply["face"].count == 0:
        return None
    face = ply["face"]
    prop = next((p for p in _FACE_LISTS if p in [q.name for q in face.properties]), None)
    if prop is None:
        raise InvalidInput(f"{path}: PLY face element lacks a {' or '.join(_FACE_LISTS)} list "
                           f"(has {[q.name for q in face.properties]})")
    polys = face[prop]
    lens = np.fromiter((len(f) for f in polys), dtype=np.int64, count=len(polys))
    if (lens < 3).any():
        row = int(np.flatnonzero(lens < 3)[0])
        raise InvalidInput(f"{path}: PLY face {row} has {lens[row]} vertices (expected 3 or more)")
    if (lens == 3).all():
        tris = np.vstack(polys).astype(np.int64)
    else:  # a fan per polygon: (v0, vk, vk+1)
        tris = np.array([(f[0], f[k], f[k + 1]) for f in polys for k in range(1, len(f) - 1)], dtype=np.int64)
    if tris.min() < 0 or tris.max() >= n_vertices:
        raise InvalidInput(f"{path}: PLY face indices expected in [0, {n_vertices}), got {int(tris.min())}..{int(tris.max())}")
    return tris


def read_ply_points(path: str | os.PathLike) -> np.ndarray:
    """The vertex positions of a PLY file: (n, 3) float64, n >= 1, the file's frame and units."""
    p = os.fspath(path)
    return _vertices(p, _parse(p))


def read_ply_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices (n, 3) float64, faces (m, 3) int64 or None for a file of vertices only)."""
    p = os.fspath(path)
    ply = _parse(p)
    verts = _vertices(p, ply)
    return verts, _faces(p, ply, len(verts))


def write_ply_points(path: str | os.PathLike, points: np.ndarray, *, binary: bool = True) -> str:
    """Write (n, 3) points as a PLY vertex element of doubles (binary little endian, or ASCII with exact digits)."""
    import plyfile

    p = os.fspath(path)
    pts = np.asarray(points, dtype=np.float64)
    rec = np.empty(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    rec["x"], rec["y"], rec["z"] = pts.T
    el = plyfile.PlyElement.describe(rec, "vertex")
    plyfile.PlyData([el], text=not binary, byte_order="<", comments=["clearance point cloud"]).write(p)
    return p
