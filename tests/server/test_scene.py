"""Scene files, the paper's scenario generators, and mesh sampling / loading."""
from __future__ import annotations

import importlib.resources
import math
import time

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.engine import DistanceEngine
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.model.meshes import load_mesh_cloud, sample_surface_points
from clearance.server.model.scenario import (
    PAPER_PAIRS,
    environment_grid_cloud,
)
from clearance.server.scene import SceneError, load_scene

PAPER_TOML = importlib.resources.files("clearance.server").joinpath("scenes", "paper.toml").read_text()


@pytest.fixture(scope="module")
def paper():
    return load_scene(None)


def write_scene(tmp_path, text: str, name: str = "scene.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------ the shipped scene
def test_paper_scene_loads_and_builds(paper):
    assert paper.name == "paper" and paper.range_m == 1.0
    assert set(paper.robots) == {"crane"} and paper.robots["crane"] == DEFAULT_CRANE
    sizes = {n: len(c.points_local) for n, c in paper.clouds.items()}
    assert sizes["grabber"] == 1000 and sizes["boom"] == 1000 and sizes["base"] == 500
    assert 5000 <= sizes["environment"] <= 6000
    assert paper.clouds["environment"].frame == "world"
    assert paper.clouds["jib"].frame == "crane.jib"
    assert paper.pairs == PAPER_PAIRS
    e = DistanceEngine.of_scene(paper)
    assert set(e.state.clouds) == set(paper.clouds)
    assert e.state.pairs == PAPER_PAIRS
    assert e.state.version == len(paper.clouds) + 1


def test_paper_scene_is_reproducible_and_fast():
    t0 = time.perf_counter()
    a = load_scene(None)
    assert time.perf_counter() - t0 < 2.0
    b = load_scene(None)
    for n in a.clouds:
        np.testing.assert_array_equal(a.clouds[n].points_local, b.clouds[n].points_local)


def test_brute_query_through_the_engine(paper):
    e = DistanceEngine.of_scene(paper)
    q = np.array([math.radians(40.0), 0.1, -0.9, 0.3])
    poses = paper.poses_from_joints("crane", q)
    assert set(poses) == {"grabber", "base", "column", "boom", "jib", "telescope"}
    r = e.query(poses, method="brute", exact=True)
    assert len(r.pairs) == len(PAPER_PAIRS)
    # the oracle: transform and compare directly
    T = link_poses(paper.robots["crane"], q)
    g = paper.clouds["grabber"].points_local @ T["grabber"][:3, :3].T + T["grabber"][:3, 3]
    d = cKDTree(paper.clouds["environment"].points_local).query(g)[0].min()
    assert r.pair("grabber", "environment").distance_m == pytest.approx(d, abs=1e-12)


def test_poses_from_joints_unknown_robot(paper):
    with pytest.raises(KeyError, match="no robot named 'arm'"):
        paper.poses_from_joints("arm", np.zeros(4))
    with pytest.raises(InvalidInput):
        paper.poses_from_joints("crane", np.zeros(3))


# ------------------------------------------------------------------ environment
def test_environment_geometry():
    env = environment_grid_cloud()
    r = np.hypot(env[:, 0], env[:, 1])
    assert r.min() >= 1.8 - 1e-9  # the crane's base area is cropped out
    floor = env[env[:, 2] == 0.0]
    box = env[env[:, 2] > 0.0]
    assert np.all((box[:, 0] >= 2.2 - 1e-9) & (box[:, 0] <= 2.6 + 1e-9) & (np.abs(box[:, 1]) <= 0.6 + 1e-9))
    assert np.isclose(box[:, 2].max(), 1.3)
    assert np.any(np.isclose(box[:, 0], 2.2))  # front face seen
    assert not np.any(np.isclose(box[:, 0], 2.6) & (box[:, 2] < 1.3 - 1e-9))  # back face occluded
    behind = (floor[:, 0] > 2.6) & (np.abs(floor[:, 1]) < 0.5)
    assert not behind.any()  # the scanner's shadow behind the box
    # grid spacing: nearest neighbours about 3 cm apart
    nn = cKDTree(env).query(env, k=2)[0][:, 1]
    assert np.median(nn) == pytest.approx(0.03, abs=0.003)
    full = environment_grid_cloud(scanner_xyz_m=None)
    assert len(full) > len(env)


# ------------------------------------------------------------------ sampling and mesh files
@pytest.mark.parametrize("n", [1, 37, 1000, 5000])
def test_sampling_gives_exactly_n_on_the_surface(n):
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.5))
    pts = sample_surface_points(box, n, seed=3)
    assert pts.shape == (n, 3)
    # on the surface of the axis-aligned box: the largest scaled coordinate is 1
    np.testing.assert_allclose(np.abs(pts / [0.2, 0.15, 0.25]).max(axis=1), 1.0, atol=1e-9)
    np.testing.assert_array_equal(pts, sample_surface_points(box, n, seed=3))
    if n > 1:
        assert not np.array_equal(pts, sample_surface_points(box, n, seed=4))


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_load_mesh_cloud(tmp_path, suffix):
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    p = tmp_path / f"box{suffix}"
    box.export(p)
    pts = load_mesh_cloud(p, 300, seed=1)
    assert pts.shape == (300, 3)
    np.testing.assert_allclose(np.abs(pts).max(axis=0), [0.5, 1.0, 1.5], atol=1e-6)


def test_load_mesh_cloud_errors(tmp_path):
    with pytest.raises(InvalidInput, match="missing.stl: no such mesh file"):
        load_mesh_cloud(tmp_path / "missing.stl", 10, 0)
    bad = tmp_path / "garbage.ply"
    bad.write_bytes(b"this is not a ply file\x00\x01")
    with pytest.raises(InvalidInput, match="garbage.ply"):
        load_mesh_cloud(bad, 10, 0)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(InvalidInput, match="empty.obj"):
        load_mesh_cloud(empty, 10, 0)
    with pytest.raises(InvalidInput, match="expected a mesh file"):
        load_mesh_cloud(tmp_path / "x.dae", 10, 0)


# ------------------------------------------------------------------ scene files
def test_relative_file_clouds(tmp_path, monkeypatch):
    (tmp_path / "parts").mkdir()
    trimesh.creation.box(extents=(0.5, 0.5, 0.5)).export(tmp_path / "parts" / "crate.stl")
    np.save(tmp_path / "parts" / "scan.npy", np.random.default_rng(0).normal(size=(800, 3)))
    text = PAPER_TOML + """
[clouds.crate]
file = "parts/crate.stl"
points = 400
seed = 2
frame = "world"

[clouds.scan]
file = "parts/scan.npy"
points = 500

[clouds.hook]
file = "parts/crate.stl"
points = 100
robot = "crane"
link = "grabber"
"""
    p = write_scene(tmp_path, text)
    monkeypatch.chdir("/")
    s = load_scene(p)
    assert s.clouds["crate"].points_local.shape == (400, 3)
    assert s.clouds["scan"].points_local.shape == (500, 3)
    assert s.clouds["hook"].frame == "crane.grabber"
    assert "hook" in s.poses_from_joints("crane", np.zeros(4))
    DistanceEngine.of_scene(s)


def test_survey_point_files_in_a_scene(tmp_path):
    """A LAS (classes, offset, spacing) and an E57 named by a scene; checked against the points written."""
    import laspy
    import pye57

    utm = np.array([389_512.0, 6_700_345.0, 112.0])
    rng = np.random.default_rng(9)
    local = rng.uniform([1.8, -1.0, 0.0], [2.8, 1.0, 1.0], (4000, 3))
    cls = rng.choice(np.array([2, 5, 6], dtype=np.uint8), len(local))
    h = laspy.LasHeader(point_format=6, version="1.4")
    h.scales, h.offsets = np.array([0.001] * 3), np.array([389_000.0, 6_700_000.0, 100.0])
    las = laspy.LasData(h)
    las.x, las.y, las.z = (utm + local).T
    las.classification = cls
    las.write(str(tmp_path / "site.laz"))
    q, t = np.array([np.cos(0.4), 0.0, 0.0, np.sin(0.4)]), utm + [0.5, 0.0, 0.0]
    with pye57.E57(str(tmp_path / "station.e57"), mode="w") as e:
        e.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2]},
                         rotation=q, translation=t)
    text = PAPER_TOML + f"""
[clouds.site]
file = "site.laz"
offset_m = [{utm[0]}, {utm[1]}, {utm[2]}]
las_classes = [2, 6]
spacing_m = 0.05

[clouds.station]
file = "station.e57"
offset_m = [{utm[0]}, {utm[1]}, {utm[2]}]
"""
    sc = load_scene(write_scene(tmp_path, text))
    site = sc.clouds["site"].points_local
    want = local[np.isin(cls, [2, 6])]
    tree = cKDTree(site)
    assert not tree.query_pairs(0.05 * (1 - 1e-12))
    assert tree.query(want)[0].max() < 0.05 + 0.001  # covered (0.5 mm quantisation)
    c, s_ = math.cos(0.8), math.sin(0.8)  # the quaternion's rotation: 0.8 rad about z
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(sc.clouds["station"].points_local,
                               local.astype(np.float32).astype(np.float64) @ R.T + t - utm, rtol=0, atol=1e-6)
    bad = text.replace("las_classes = [2, 6]", "las_classes = [2, 600]")
    with pytest.raises(SceneError, match=r"clouds\.site\.las_classes: expected a list of classification codes"):
        load_scene(write_scene(tmp_path, bad, "bad.toml"))
    far = text.replace(f"offset_m = [{utm[0]}, {utm[1]}, {utm[2]}]\nlas_classes", "las_classes")
    with pytest.raises(SceneError, match=r"clouds\.site\.file: .*site\.laz: points: expected coordinates within"):
        load_scene(write_scene(tmp_path, far, "far.toml"))


@pytest.mark.parametrize(
    "old, new, match",
    [
        # missing field
        ('name = "paper"', "", r"name: missing"),
        ('type = "prismatic"', "", r"robots\.crane\.joints\[3\]\.type"),
        ("[[pairs]]\na = \"grabber\"\nb = \"environment\"\nmargin_m = 0.10", "[[pairs]]\na = \"grabber\"\nmargin_m = 0.1",
         r"pairs\[0\]\.b: missing"),
        # unknown generator
        ('generate = "environment_grid"', 'generate = "laser_scan"', r"clouds\.environment\.generate: unknown generator 'laser_scan'"),
        # bad numbers
        ("range_m = 1.0", 'range_m = "one"', r"range_m: expected a finite number > 0"),
        ("range_m = 1.0", "range_m = -1.0", r"range_m: expected a finite number > 0"),
        ("spacing_m = 0.03", "spacing_m = 0", r"clouds\.environment\.spacing_m: expected a finite number > 0"),
        ("points = 1000\nseed = 1", "points = 10.5\nseed = 1", r"clouds\.grabber\.points: expected an integer"),
        ("margin_m = 0.05", "margin_m = 2.0", r"margin_m: expected <= range_m"),
        # a pair's own range: within [its margin, the scene's range]
        ("margin_m = 0.05", "margin_m = 0.05\nrange_m = 1.5",
         r"pairs\[4\]\.range_m: expected <= range_m = 1\.0 m \(the engine computes no farther\), got 1\.5"),
        ("margin_m = 0.05", "margin_m = 0.05\nrange_m = 0.04",
         r"pairs\[4\]\.range_m: expected >= margin_m = 0\.05 m .*got 0\.04"),
        ("margin_m = 0.05", "margin_m = 0.05\nrange_m = 'far'", r"pairs\[4\]\.range_m: expected a finite number > 0"),
        ("a_m = 1.50", 'a_m = "long"', r"joints\[1\]\.a_m: expected a finite number"),
        # unknown link / cloud / robot
        ('generate = "link:jib"', 'generate = "link:arm"', r"clouds\.jib\.generate: robot 'crane' has no link 'arm'"),
        ('link = "grabber"\npoints', 'link = "hook"\npoints', r"clouds\.grabber\.link: robot 'crane' has no link 'hook'"),
        ('a = "jib"', 'a = "stick"', r"pairs\[2\]\.a: no cloud named 'stick'"),
        ('robot = "crane"\npoints = 500', 'robot = "hiab"\npoints = 500', r"clouds\.base\.robot: no robot named 'hiab'"),
        ('name = "paper"', 'name = "pa/per"', r"name: expected 1-64 characters"),
        ("jib = 3", "jib = 7", r"robots\.crane\.links\.jib: expected a DH frame index"),
        ("seed = 6", "seed = 6\ncolour = 'red'", r"clouds\.telescope: unknown field"),
    ],
)
def test_bad_scene_files(tmp_path, old, new, match):
    assert old in PAPER_TOML, old
    p = write_scene(tmp_path, PAPER_TOML.replace(old, new, 1), "bad_scene.toml")
    with pytest.raises(SceneError, match=match) as info:
        load_scene(p)
    assert "bad_scene.toml" in str(info.value)
    assert isinstance(info.value, InvalidInput)


def test_a_shipped_scene_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no file of that name here: the shipped one
    assert load_scene("paper").name == load_scene(None).name == "paper"
    assert load_scene("paper.toml").name == "paper"
    with pytest.raises(SceneError, match=r"nope: no such scene file \(nor a shipped scene of that name: .*paper"):
        load_scene("nope")
    (tmp_path / "paper").write_text('name = "local"\n[clouds.c]\ngenerate = "environment_grid"\n')
    assert load_scene("paper").name == "local"  # a file of that name wins


def test_unreadable_scene_files(tmp_path):
    with pytest.raises(SceneError, match="nope.toml: no such scene file"):
        load_scene(tmp_path / "nope.toml")
    p = write_scene(tmp_path, "name = [unclosed", "broken.toml")
    with pytest.raises(SceneError, match="broken.toml: not valid TOML"):
        load_scene(p)
    with pytest.raises(SceneError, match="cannot read"):
        load_scene(tmp_path)  # a directory
    p = write_scene(tmp_path, PAPER_TOML + '\n[clouds.crate]\nfile = "gone.stl"\npoints = 10\n', "withfile.toml")
    with pytest.raises(SceneError, match=r"withfile.toml: clouds\.crate\.file: .*gone.stl: no such mesh file"):
        load_scene(p)


def test_a_pair_range_in_the_scene_file_reaches_the_engine(tmp_path, paper):
    """[[pairs]] range_m: the engine computes that pair out to it only (clear beyond, proven
    beyond it), the others out to the scene's range; without one, nothing changes."""
    assert paper.pair_ranges == () and DistanceEngine.of_scene(paper).state.ranges == {}
    text = PAPER_TOML.replace('a = "telescope"\nb = "environment"\nmargin_m = 0.10',
                              'a = "telescope"\nb = "environment"\nmargin_m = 0.10\nrange_m = 0.4', 1)
    s = load_scene(write_scene(tmp_path, text))
    assert s.pair_ranges == (("telescope", "environment", 0.4),)
    eng, full = DistanceEngine.of_scene(s), DistanceEngine.of_scene(paper)
    assert eng.state.ranges == {("telescope", "environment"): 0.4}
    rng = np.random.default_rng(3)
    seen = {"near": 0, "between": 0}
    for _ in range(60):
        q = DEFAULT_CRANE.lower + rng.random(4) * (DEFAULT_CRANE.upper - DEFAULT_CRANE.lower)
        poses = s.poses_from_joints("crane", q)
        ref = full.query(poses, method="brute")
        for got in (eng.query(poses, method="brute"), eng.query(poses)):
            _same_but_beyond_the_pair_range(got, ref, seen)
    assert seen["between"] > 0 and seen["near"] > 0


def _same_but_beyond_the_pair_range(got, ref, seen):
    for p in ref.pairs:
        g = got.pair(p.a, p.b)
        if (p.a, p.b) != ("telescope", "environment"):
            assert g.distance_m == pytest.approx(p.distance_m, abs=1e-12)
        elif p.distance_m <= 0.4:
            seen["near"] += 1
            assert g.distance_m == pytest.approx(p.distance_m, abs=1e-12)
        else:
            seen["between"] += p.distance_m <= 1.0
            assert math.isinf(g.distance_m) and 0.4 <= g.lower_bound_m <= p.distance_m
