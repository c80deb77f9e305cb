"""Point files: round trips for every format, other fields skipped, clear errors for bad files."""
from __future__ import annotations

import numpy as np
import pytest

from clearance.proto.errors import InvalidInput
from clearance.server.scan.pointfiles import PointFileError, read_points, write_points


@pytest.fixture
def pts():
    return np.random.default_rng(5).normal(scale=3.0, size=(257, 3))


@pytest.mark.parametrize("name,binary", [("a.ply", True), ("a.ply", False), ("a.pcd", True), ("a.pcd", False),
                                         ("a.xyz", False), ("a.csv", False), ("a.npy", True), ("a.txt", False)])
def test_round_trip(tmp_path, pts, name, binary):
    p = write_points(tmp_path / name, pts, binary=binary)
    got = read_points(p)
    assert got.dtype == np.float64 and got.shape == pts.shape
    assert np.array_equal(got, pts)  # %.17g text and float64 binary are exact


def test_ply_with_other_elements_and_fields(tmp_path, pts):
    n = len(pts)
    rec = np.zeros(n, dtype=[("nx", "<f4"), ("x", "<f4"), ("red", "u1"), ("y", "<f4"), ("z", "<f4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    head = (f"ply\nformat binary_little_endian 1.0\ncomment made by a scanner\nelement camera 1\nproperty float k\n"
            f"element vertex {n}\nproperty float nx\nproperty float x\nproperty uchar red\nproperty float y\n"
            "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    p = tmp_path / "b.ply"
    p.write_bytes(head.encode() + np.float32(1.0).tobytes() + rec.tobytes())
    assert np.allclose(read_points(p), pts.astype(np.float32))
    # ASCII, big endian
    q = tmp_path / "c.ply"
    rows = "\n".join(f"{x} 7 {y} {z}" for x, y, z in pts)
    q.write_text(f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty double x\nproperty int i\nproperty double y\n"
                 f"property double z\nend_header\n{rows}\n")
    assert np.allclose(read_points(q), pts)
    be = tmp_path / "d.ply"
    be.write_bytes(f"ply\nformat binary_big_endian 1.0\nelement vertex {n}\nproperty double x\nproperty double y\n"
                   f"property double z\nend_header\n".encode() + pts.astype(">f8").tobytes())
    assert np.array_equal(read_points(be), pts)


def test_pcd_with_other_fields(tmp_path, pts):
    n = len(pts)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
    rec["x"], rec["y"], rec["z"] = pts.T
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    p = tmp_path / "b.pcd"
    p.write_bytes(head.encode() + rec.tobytes())
    assert np.allclose(read_points(p), pts.astype(np.float32))
    rows = "\n".join(f"{x} {y} {z} 0.5 3" for x, y, z in pts)
    q = tmp_path / "a.pcd"
    q.write_text(head.replace("DATA binary", "DATA ascii") + rows + "\n")
    assert np.allclose(read_points(q), pts)


def test_csv_header_and_columns(tmp_path, pts):
    p = tmp_path / "a.csv"
    p.write_text("intensity,Z,x,y\n" + "\n".join(f"1,{z},{x},{y}" for x, y, z in pts))
    assert np.allclose(read_points(p), pts)
    s = tmp_path / "b.csv"
    s.write_text("x;y;z\n" + "\n".join(f"{x};{y};{z}" for x, y, z in pts))
    assert np.allclose(read_points(s), pts)
    x = tmp_path / "c.xyz"
    x.write_text("# comment\n" + "\n".join(f"{x} {y} {z} 10 20 30" for x, y, z in pts))
    assert np.allclose(read_points(x), pts)
    st = tmp_path / "s.npy"
    rec = np.zeros(len(pts), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("i", "f4")])
    rec["x"], rec["y"], rec["z"] = pts.T
    np.save(st, rec)
    assert np.array_equal(read_points(st), pts)


BAD = {
    "missing.ply": (None, "no such file"),
    "notply.ply": (b"hello\n", "does not start with 'ply'"),
    "noend.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\n", "end_header"),
    "novertex.ply": (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex' element"),
    "noz.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", "lacks property ['z']"),
    "trunc.ply": (b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty double x\nproperty double y\n"
                  b"property double z\nend_header\n" + bytes(40), "truncated"),
    "short.ply": (b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
                  b"end_header\n1 2 3\n", "declares 5 vertices"),
    "fmt.ply": (b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n", "PLY format expected"),
    "empty.ply": (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
                  "no points"),
    "nodata.pcd": (b"VERSION 0.7\nFIELDS x y z\n", "no 'DATA' line"),
    "noz.pcd": (b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "lacks field(s) ['z']"),
    "comp.pcd": (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n", "binary_compressed"),
    "trunc.pcd": (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 9\nDATA binary\n" + bytes(12), "truncated"),
    "bad.csv": (b"x,y,z\n1,2,3\n4,five,6\n", "malformed CSV row"),
    "hdr.csv": (b"a,b,c\n1,2,3\n", "expected columns named x, y, z"),
    "two.xyz": (b"1 2\n3 4\n", "at least 3 numbers"),
    "nan.xyz": (b"1 2 3\nnan 0 0\n", "finite coordinates"),
    "empty.xyz": (b"", "no points"),
    "obj.npy": (None, "cannot read the .npy"),
    "shape.npy": (None, "expected an (n, 3) array"),
    "junk.npy": (b"not numpy", "cannot read the .npy"),
    "a.ptx": (b"1 2 3\n", "cannot tell the format"),
    "a.las": (b"LASF", "not a readable LAS / LAZ file"),
    "a.e57": (b"ASTM-E57" + bytes(100), "not a readable E57 file"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_give_clear_errors(tmp_path, name):
    data, msg = BAD[name]
    p = tmp_path / name
    if name == "obj.npy":
        np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif name == "shape.npy":
        np.save(p, np.zeros((4, 2)))
    elif data is not None:
        p.write_bytes(data)
    with pytest.raises(PointFileError) as exc:
        read_points(p)
    assert str(p) in str(exc.value) and msg in str(exc.value), str(exc.value)
    assert isinstance(exc.value, InvalidInput)


def test_explicit_format(tmp_path, pts):
    p = write_points(tmp_path / "cloud.dat", pts, fmt="xyz")
    assert np.array_equal(read_points(p, fmt="xyz"), pts)
    with pytest.raises(PointFileError, match="format expected one of"):
        read_points(p, fmt="ptx")
