"""LAS / LAZ and E57 point files written by laspy and pye57, read back and checked against numpy.

The oracle of every test is the coordinates the test wrote, moved by numpy
(scales / offsets, the scan pose, the origin), never the reader under test.
"""
from __future__ import annotations

import os
import subprocess
import sys
import uuid

import laspy
import numpy as np
import pye57
import pytest
from pye57 import libe57
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.scan.pointfiles import PointFileError, open_points, read_points

#: A survey origin in UTM (easting, northing, height), metres: northings this large
#: leave float32 a 0.5 m step.
UTM = np.array([389_512.0, 6_700_345.0, 112.0])


def _site(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) UTM points of a 30 m site, (n,) classification codes in {1, 2, 5, 6}."""
    rng = np.random.default_rng(seed)
    local = rng.uniform([-15.0, -15.0, -1.0], [15.0, 15.0, 9.0], (n, 3))
    return UTM + local, rng.choice(np.array([1, 2, 5, 6], dtype=np.uint8), n)


def write_las(path, xyz, classes, *, version="1.4", point_format=6, scales=(0.001, 0.001, 0.001),
              offsets=(389_000.0, 6_700_000.0, 100.0)) -> str:
    h = laspy.LasHeader(point_format=point_format, version=version)
    h.scales, h.offsets = np.array(scales), np.array(offsets)
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz.T
    las.classification = classes
    las.write(str(path))
    return str(path)


def _quat_matrix(q) -> np.ndarray:
    """Rotation matrix of the unit quaternion (w, x, y, z), by the textbook formula."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ------------------------------------------------------------------ LAS / LAZ
@pytest.mark.parametrize("version,point_format", [("1.2", 3), ("1.3", 1), ("1.4", 6)])
def test_las_scales_offsets_and_origin(tmp_path, version, point_format):
    xyz, cls = _site(3000)
    scales = (0.00025, 0.0005, 0.001)
    path = write_las(tmp_path / "site.las", xyz, cls, version=version, point_format=point_format, scales=scales)
    offset = UTM + [0.5, -0.25, 0.0]
    got = read_points(path, offset_m=offset)
    # brute force against what was written: quantised to the scale, then moved by numpy
    want = xyz - offset
    assert got.shape == want.shape and got.dtype == np.float64
    assert (np.abs(got - want) <= np.array(scales) / 2 + 1e-9).all()
    # and against laspy's own scaled float64 coordinates, moved by numpy
    las = laspy.read(path)
    ref = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]) - offset
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    # the same file without an offset: survey coordinates, beyond what the server takes
    with pytest.raises(PointFileError, match="within \\+-1e\\+06 m, got \\|6.70036e\\+06\\| m"):
        read_points(path)


def test_northing_of_6_7e6_m_keeps_millimetres(tmp_path):
    # Points 1 mm apart, far up a UTM northing; a float32 step anywhere would merge them.
    base = np.array([389_500.0, 6_700_000.0, 100.0])
    frac = np.array([[0.123, 0.456, 0.789], [0.124, 0.457, 0.790], [0.125, 0.458, 0.791], [7.001, 3.002, 1.003]])
    path = write_las(tmp_path / "mm.las", base + frac, np.full(4, 2, dtype=np.uint8),
                     offsets=(389_000.0, 6_699_000.0, 0.0))
    got = read_points(path, offset_m=base)
    np.testing.assert_allclose(got, frac, rtol=0, atol=1e-6)  # micrometres: far inside the millimetre
    assert len(np.unique(got[:3, 1])) == 3
    assert np.float32(6_700_000.457) == np.float32(6_700_000.458)  # what float32 would have done here
    # the same through `--origin auto`: the header box, rounded to metres, comes off first
    with open_points(path, origin="auto") as s:
        auto = np.concatenate(list(s))
    lo, hi = (base + frac).min(axis=0), (base + frac).max(axis=0)
    origin = np.array([round((lo[0] + hi[0]) / 2), round((lo[1] + hi[1]) / 2), np.floor(lo[2])])
    np.testing.assert_array_equal(s.origin_m, origin)
    np.testing.assert_allclose(auto, base + frac - origin, rtol=0, atol=1e-6)


def test_las_classification_filter_and_chunks(tmp_path):
    xyz, cls = _site(5000, seed=1)
    path = write_las(tmp_path / "c.las", xyz, cls)
    with open_points(path, offset_m=UTM, las_classes={2, 6}, chunk_points=700) as s:
        chunks = list(s)
    assert len(chunks) == 8  # 5000 / 700, rounded up
    got = np.concatenate(chunks)
    keep = np.isin(cls, [2, 6])
    assert s.n_read == 5000 and s.n_points == int(keep.sum())
    assert (np.abs(got - (xyz[keep] - UTM)) <= 0.0005 + 1e-9).all()  # same order as written
    with pytest.raises(PointFileError) as exc:
        read_points(path, las_classes=[9])
    msg = str(exc.value)
    assert path in msg and "no points of class(es) [9]" in msg and "2:" in msg, msg


def test_laz_reads_like_the_las(tmp_path):
    xyz, cls = _site(4000, seed=2)
    las = write_las(tmp_path / "a.las", xyz, cls)
    laz = write_las(tmp_path / "a.laz", xyz, cls)
    with laspy.open(laz) as r:
        assert r.header.are_points_compressed
    assert os.path.getsize(laz) < os.path.getsize(las) / 2
    a = read_points(las, offset_m=UTM, las_classes=[1, 5])
    b = read_points(laz, offset_m=UTM, las_classes=[1, 5])
    np.testing.assert_array_equal(a, b)
    keep = np.isin(cls, [1, 5])
    assert (np.abs(b - (xyz[keep] - UTM)) <= 0.0005 + 1e-9).all()
    # chunked decompression gives the same points
    with open_points(laz, offset_m=UTM, chunk_points=333) as s:
        np.testing.assert_array_equal(np.concatenate(list(s)), read_points(las, offset_m=UTM))


def test_truncated_las_and_laz(tmp_path):
    xyz, cls = _site(2000, seed=3)
    for name in ("t.las", "t.laz"):
        full = write_las(tmp_path / ("full_" + name), xyz, cls)
        data = open(full, "rb").read()
        p = tmp_path / name
        p.write_bytes(data[: len(data) * 2 // 3])
        with pytest.raises(PointFileError) as exc:
            read_points(p)
        msg = str(exc.value)
        assert str(p) in msg and "truncated" in msg and "\n" not in msg, msg
        head = tmp_path / ("head_" + name)
        head.write_bytes(data[:150])
        with pytest.raises(PointFileError, match="not a readable LAS / LAZ file"):
            read_points(head)


# ------------------------------------------------------------------ E57
def test_two_scan_e57_each_by_its_pose(tmp_path):
    rng = np.random.default_rng(4)
    path = str(tmp_path / "two.e57")
    scans = []
    with pye57.E57(path, mode="w") as e:
        for i, (angle, axis) in enumerate([(0.7, (0.0, 0.0, 1.0)), (2.1, (0.3, -0.2, 0.9))]):
            axis = np.asarray(axis) / np.linalg.norm(axis)
            q = np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]
            t = UTM + [3.0 * i, -2.0 * i, 0.5 * i]
            local = rng.uniform(-20.0, 20.0, (1500 + 500 * i, 3))
            invalid = (rng.uniform(size=len(local)) < 0.1).astype(np.int8) * 2  # 2: no point (E57)
            e.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
                              "cartesianInvalidState": invalid}, name=f"station {i}", rotation=q, translation=t)
            scans.append((local, invalid, q, t))
    offset = UTM + [1.0, 1.0, 0.0]
    with open_points(path, offset_m=offset, chunk_points=400) as s:
        got = np.concatenate(list(s))
    # pye57 stores the coordinates as float32 in the scan's frame: the oracle poses those values
    want = np.concatenate([(local.astype(np.float32).astype(np.float64) @ _quat_matrix(q).T + t - offset)[inv == 0]
                           for local, inv, q, t in scans])
    assert got.shape == want.shape and s.n_points == len(want)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # origin auto: the first chunk's box, rounded to metres, then the same points
    with open_points(path, origin="auto", chunk_points=400) as s2:
        auto = np.concatenate(list(s2))
    assert (s2.origin_m == np.round(s2.origin_m)).all() and np.abs(s2.origin_m - UTM).max() < 40
    np.testing.assert_allclose(auto + s2.origin_m - offset, got, rtol=0, atol=1e-6)
    # each scan really moved: without poses the two would not match
    assert np.abs(got[: (scans[0][1] == 0).sum()] - (scans[0][0][scans[0][1] == 0] - offset)).max() > 1.0


def _raw_scan(e: pye57.E57, fields: dict[str, np.ndarray], pose=None, ints: tuple[str, ...] = (),
              scaled: dict[str, float] | None = None) -> None:
    """A scan with exactly these point fields (doubles; ``ints`` as integers; ``scaled`` as scaled integers of
    that scale, as many scanners store coordinates), written with libE57Format's nodes."""
    imf = e.image_file
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
    scan.set("name", libe57.StringNode(imf, "raw"))
    if pose is not None:
        node, rot, tr = libe57.StructureNode(imf), libe57.StructureNode(imf), libe57.StructureNode(imf)
        for k, v in zip("wxyz", pose[0]):
            rot.set(k, libe57.FloatNode(imf, float(v)))
        for k, v in zip("xyz", pose[1]):
            tr.set(k, libe57.FloatNode(imf, float(v)))
        node.set("rotation", rot)
        node.set("translation", tr)
        scan.set("pose", node)
    proto = libe57.StructureNode(imf)
    for name, arr in fields.items():
        if name in (scaled or {}):
            k = scaled[name]
            proto.set(name, libe57.ScaledIntegerNode(imf, 0, int(np.floor(arr.min() / k)) - 1,
                                                     int(np.ceil(arr.max() / k)) + 1, k, 0.0))
        elif name in ints:
            proto.set(name, libe57.IntegerNode(imf, 0, int(arr.min()), int(arr.max())))
        else:
            proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE))
    points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    scan.set("points", points)
    e.data3d.append(scan)
    n = len(next(iter(fields.values())))
    arrays, buffers = e.make_buffers(list(fields), n)
    for k, v in fields.items():
        arrays[k][:] = v
    w = points.writer(buffers)
    w.write(n)
    w.close()


def test_spherical_e57_scan(tmp_path):
    rng = np.random.default_rng(5)
    n = 800
    r, az, el = rng.uniform(1.0, 30.0, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.2, 1.2, n)
    q, t = np.array([0.9, 0.1, -0.3, 0.2]), UTM + [5.0, 6.0, 1.5]  # a quaternion not of unit length
    path = str(tmp_path / "sph.e57")
    with pye57.E57(path, mode="w") as e:
        _raw_scan(e, {"sphericalRange": r, "sphericalAzimuth": az, "sphericalElevation": el}, pose=(q, t))
    local = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    np.testing.assert_allclose(read_points(path, offset_m=UTM), local @ _quat_matrix(q).T + t - UTM, rtol=0, atol=1e-9)


def test_scaled_integer_e57_scan_with_invalid_points(tmp_path):
    rng = np.random.default_rng(7)
    k = 1e-4  # 0.1 mm steps, as scanners store them
    xyz = np.round(rng.uniform(-30.0, 30.0, (1200, 3)) / k) * k
    state = rng.choice(np.array([0, 0, 0, 1, 2]), len(xyz))  # 1: direction only, 2: no point
    path = str(tmp_path / "scaled.e57")
    q, t = np.array([np.cos(1.0), np.sin(1.0), 0.0, 0.0]), UTM
    with pye57.E57(path, mode="w") as e:
        _raw_scan(e, {"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
                      "cartesianInvalidState": state}, pose=(q, t), ints=("cartesianInvalidState",),
                  scaled={"cartesianX": k, "cartesianY": k, "cartesianZ": k})
    got = read_points(path, offset_m=UTM)
    np.testing.assert_allclose(got, (xyz @ _quat_matrix(q).T + t - UTM)[state == 0], rtol=0, atol=1e-9)


def test_bad_e57_files(tmp_path):
    no_xyz = str(tmp_path / "noxyz.e57")
    with pye57.E57(no_xyz, mode="w") as e:
        _raw_scan(e, {"intensity": np.linspace(0, 1, 50), "rowIndex": np.arange(50)}, ints=("rowIndex",))
    empty = str(tmp_path / "empty.e57")
    pye57.E57(empty, mode="w").close()
    good = str(tmp_path / "good.e57")
    with pye57.E57(good, mode="w") as e:
        p = np.random.default_rng(6).uniform(-5, 5, (3000, 3))
        e.write_scan_raw({"cartesianX": p[:, 0], "cartesianY": p[:, 1], "cartesianZ": p[:, 2]})
    cut = tmp_path / "cut.e57"
    cut.write_bytes(open(good, "rb").read()[:4000])
    cases = {no_xyz: "scan 0 ('raw') has no Cartesian coordinates", empty: "holds no scans",
             str(cut): "not a readable E57 file"}
    for path, msg in cases.items():
        with pytest.raises(PointFileError) as exc:
            read_points(path)
        assert str(exc.value).startswith(path + ": ") and msg in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


# ------------------------------------------------------------------ options
def test_option_errors(tmp_path):
    xyz, cls = _site(10)
    las = write_las(tmp_path / "a.las", xyz, cls)
    np.save(tmp_path / "a.npy", xyz - UTM)
    with pytest.raises(PointFileError, match=r"a.npy: a LAS classification filter applies to LAS / LAZ files"):
        read_points(tmp_path / "a.npy", las_classes=[2])
    with pytest.raises(PointFileError, match="not both"):
        read_points(las, offset_m=UTM, origin="auto")
    with pytest.raises(PointFileError, match="integer codes 0-255"):
        read_points(las, las_classes=[300])
    with pytest.raises(PointFileError, match="3 finite numbers"):
        read_points(las, offset_m=[1.0, np.nan, 0.0])
    # survey coordinates without an offset are refused with the way out in the message
    np.save(tmp_path / "utm.npy", xyz)
    with pytest.raises(PointFileError, match=r"utm.npy: points: expected coordinates within \+-1e\+06 m.*--offset"):
        read_points(tmp_path / "utm.npy")
    # origin auto on a format read whole: its own bounding box
    with open_points(tmp_path / "utm.npy", origin="auto") as s:
        got = np.concatenate(list(s))
    np.testing.assert_array_equal(got, xyz - s.origin_m)
    assert np.abs(s.origin_m - UTM).max() < 16 and (s.origin_m == np.round(s.origin_m)).all()
    assert isinstance(PointFileError("x"), InvalidInput)


# ------------------------------------------------------------------ the command
def _upload(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "clearance.client.cli", "upload", *args, "--as", "site", "--dry-run"],
                          capture_output=True, text=True, timeout=120, env=env)


def test_upload_streams_a_laz_to_a_guaranteed_spacing(tmp_path):
    xyz, cls = _site(60_000, seed=7)
    laz = write_las(tmp_path / "site.laz", xyz, cls)
    out = tmp_path / "out.npy"
    s = 0.25
    r = _upload(laz, "--offset", ",".join(f"{v:.3f}" for v in UTM), "--las-classes", "2,6", "--spacing-m", str(s),
                "--crop-box=-10,-10,-1,10,10,9", "--z-range=-0.5,8", "--out", str(out))
    assert r.returncode == 0, r.stderr
    keep = np.isin(cls, [2, 6])
    local = xyz[keep] - UTM
    inside = local[(np.abs(local[:, :2]) <= 10).all(axis=1) & (local[:, 2] >= -0.5) & (local[:, 2] <= 8)]
    assert f"{int(keep.sum())} points read ({len(xyz)} before the class filter)" in r.stdout, r.stdout
    kept = np.load(out)
    assert (np.abs(kept[:, :2]) <= 10).all() and (kept[:, 2] >= -0.5).all() and (kept[:, 2] <= 8).all()
    d, _ = cKDTree(kept).query(kept, k=2)
    assert d[:, 1].min() >= s  # spacing
    d, _ = cKDTree(kept).query(inside, k=1)
    assert d.max() <= s + 0.001  # coverage of every cropped input point (0.5 mm quantisation)


def test_upload_origin_auto_prints_the_offset(tmp_path):
    xyz, cls = _site(20_000, seed=9)
    las = write_las(tmp_path / "site.las", xyz, cls)
    out = tmp_path / "out.npy"
    r = _upload(las, "--origin", "auto", "--spacing-m", "0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    # the header box of a uniform 30 m site about UTM: centre within 0.5 m of UTM, bottom 1 m under it
    assert "origin auto: subtracted 389512,6700345,111 (reuse with --offset 389512,6700345,111)" in r.stdout, r.stdout
    assert (np.abs(np.load(out) - (xyz - [389512.0, 6700345.0, 111.0])) <= 0.0005 + 1e-9).all()


def test_upload_one_line_errors(tmp_path):
    xyz, cls = _site(3000, seed=8)
    laz = write_las(tmp_path / "site.laz", xyz, cls)
    las = write_las(tmp_path / "site.las", xyz, cls)
    cut = tmp_path / "cut.las"
    cut.write_bytes(open(las, "rb").read()[:20_000])
    r = _upload(str(cut))
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and str(cut) in r.stderr and "truncated" in r.stderr, r.stderr
    # A machine without a LAZ backend: lazrs (and laszip) made unimportable for this process only,
    # as when they are not installed; laspy itself is untouched.
    hide = tmp_path / "hide"
    for mod in ("lazrs", "laszip"):
        (hide / mod).mkdir(parents=True)
        (hide / mod / "__init__.py").write_text(f'raise ModuleNotFoundError("No module named {mod!r}")\n')
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hide), os.environ.get("PYTHONPATH", "")])}
    probe = subprocess.run([sys.executable, "-c", "import laspy; print(laspy.LazBackend.detect_available())"],
                           capture_output=True, text=True, env=env, timeout=60)
    assert probe.stdout.strip() == "()", probe
    r = _upload(laz, "--offset", "389512,6700345,112", env=env)
    assert r.returncode == 1 and r.stderr.count("\n") == 1, r.stderr
    assert laz in r.stderr and "no LAZ backend" in r.stderr and "pip install lazrs" in r.stderr, r.stderr
    r = _upload(las, "--offset", "389512,6700345,112", env=env)  # plain LAS needs no backend
    assert r.returncode == 0 and "3000 points read" in r.stdout, r.stderr
    r = _upload(las)  # UTM without an offset: refused before anything is sent
    assert r.returncode == 1 and "--offset" in r.stderr and r.stderr.count("\n") == 1, r.stderr
