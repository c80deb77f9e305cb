"""Link clouds: the sampler's two guarantees, every geometry kind with its origin and scale, names and frames."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from urdf_helpers import IIWA, PANDA, link, robot, write

from clearance.proto.errors import InvalidInput
from clearance.server.model.link_clouds import DEFAULT_LINK_SPACING_M, link_clouds
from clearance.server.model.link_geometry import PRIMITIVE_CHORD_M, link_meshes
from clearance.server.model.poisson_disk import FILL, poisson_disk_surface
from clearance.server.model.urdf import URDFError, load_urdf


def _reference(mesh: trimesh.Trimesh, n: int = 200_000) -> np.ndarray:
    """Dense points of the surface by trimesh's sampler (not ours), plus every vertex and edge midpoint (the corners)."""
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=12345)
    edges = mesh.vertices[mesh.edges_unique]
    return np.concatenate([pts, mesh.vertices, edges.mean(axis=1)])


def _spacing_and_cover(points: np.ndarray, mesh: trimesh.Trimesh) -> tuple[float, float]:
    tree = cKDTree(points)
    nearest_other = tree.query(points, k=2)[0][:, 1].min()
    cover = tree.query(_reference(mesh))[0].max()
    return float(nearest_other), float(cover)


MESHES = {
    "iiwa_link_0": lambda: link_meshes(load_urdf(IIWA))["lbr_iiwa_link_0"].mesh,
    "iiwa_link_7": lambda: link_meshes(load_urdf(IIWA))["lbr_iiwa_link_7"].mesh,  # three disconnected parts
    "panda_link6": lambda: link_meshes(load_urdf(PANDA))["panda_link6"].mesh,    # 17 objects in one OBJ
    "box": lambda: trimesh.creation.box(extents=(0.3, 0.05, 0.2)),                 # two big triangles per face
    "sliver": lambda: trimesh.Trimesh([[0, 0, 0], [0.5, 0, 0], [0.25, 0.002, 0]], [[0, 1, 2]]),  # a needle
    "cylinder": lambda: trimesh.creation.cylinder(radius=0.05, height=0.3, sections=128),          # fans of thin triangles
}


@pytest.mark.parametrize("name", sorted(MESHES))
@pytest.mark.parametrize("spacing", [0.009, 0.02])
def test_poisson_disk_spacing_and_covering_guarantees(name, spacing):
    mesh = MESHES[name]()
    pts = poisson_disk_surface(np.asarray(mesh.triangles), spacing, seed=3)
    nearest, cover = _spacing_and_cover(pts, mesh)
    assert nearest >= spacing * (1 - 1e-12), (nearest, spacing)
    assert cover <= (1 + FILL) * spacing, (cover / spacing)
    # every point lies on the surface
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[:: max(1, len(pts) // 300)])
    assert dist.max() < 1e-9


def test_poisson_disk_is_reproducible_and_seeded():
    tri = np.asarray(MESHES["iiwa_link_7"]().triangles)
    a, b, c = (poisson_disk_surface(tri, 0.01, seed=s) for s in (1, 1, 2))
    np.testing.assert_array_equal(a, b)
    assert len(a) != len(c) or not np.array_equal(a, c)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "1"])
def test_poisson_disk_refuses_bad_spacing(bad):
    with pytest.raises(InvalidInput, match="spacing_m"):
        poisson_disk_surface(np.asarray(MESHES["box"]().triangles), bad)


def test_default_spacing_gives_a_7dof_arm_about_1000_points_per_link():
    clouds = link_clouds(load_urdf(IIWA))
    counts = [len(c.points_link) for c in clouds.values()]
    assert len(counts) == 8 and 800 <= np.mean(counts) <= 1200, counts
    assert all(c.spacing_m == DEFAULT_LINK_SPACING_M for c in clouds.values())


def test_names_frames_and_links_without_geometry():
    r = load_urdf(PANDA)
    clouds = link_clouds(r, robot_name="arm", spacing_m=0.02)
    assert "panda_link8" not in clouds and "panda_grasptarget" not in clouds  # no geometry, no cloud
    assert list(clouds) == [n for n in r.link_names if r.link(n).collisions]
    for name, c in clouds.items():
        assert c.name == c.link == name and c.frame == f"arm.{name}" and c.source == "collision"
        assert c.points_link.dtype == np.float64 and not c.points_link.flags.writeable
    assert link_clouds(r, spacing_m=0.02)["panda_hand"].frame == "panda.panda_hand"


def test_clouds_are_reproducible_per_link():
    r = load_urdf(IIWA)
    a, b = link_clouds(r, spacing_m=0.02, seed=4), link_clouds(r, spacing_m=0.02, seed=4)
    for n in a:
        np.testing.assert_array_equal(a[n].points_link, b[n].points_link)
    c = link_clouds(r, spacing_m=0.02, seed=5)
    assert not np.array_equal(a["lbr_iiwa_link_3"].points_link, c["lbr_iiwa_link_3"].points_link)


def _in_frame(points, xyz, rpy):
    """Points of a link frame expressed in the frame of an <origin xyz rpy> inside it."""
    R = Rotation.from_euler("xyz", rpy).as_matrix()
    return (points - np.asarray(xyz)) @ R


def test_primitives_with_origins_lie_on_their_surfaces(tmp_path):
    o1, o2, o3 = ((0.1, -0.2, 0.3), (0.3, 0.2, 0.1)), ((0.0, 0.5, 0.0), (1.2, 0.0, -0.4)), ((0.2, 0.2, 0.2), (0.0, 0.0, 0.0))
    geo = (
        f'<collision><origin xyz="{" ".join(map(str, o1[0]))}" rpy="{" ".join(map(str, o1[1]))}"/><geometry><box size="0.2 0.1 0.4"/></geometry></collision>',
        f'<collision><origin xyz="{" ".join(map(str, o2[0]))}" rpy="{" ".join(map(str, o2[1]))}"/><geometry><cylinder radius="0.05" length="0.3"/></geometry></collision>',
        f'<collision><origin xyz="{" ".join(map(str, o3[0]))}"/><geometry><sphere radius="0.07"/></geometry></collision>',
    )
    r = load_urdf(write(tmp_path, robot(*(link(f"l{i}", g) for i, g in enumerate(geo)),
                                        '<joint name="a" type="fixed"><parent link="l0"/><child link="l1"/></joint>',
                                        '<joint name="b" type="fixed"><parent link="l0"/><child link="l2"/></joint>')))
    c = link_clouds(r, spacing_m=0.01)
    box = _in_frame(c["l0"].points_link, *o1)
    half = np.array([0.1, 0.05, 0.2])
    assert np.all(np.abs(box) <= half + 1e-12) and np.allclose(np.max(np.abs(box) / half, axis=1), 1.0)
    cyl = _in_frame(c["l1"].points_link, *o2)
    radial, z = np.linalg.norm(cyl[:, :2], axis=1), cyl[:, 2]
    on_side = np.abs(np.abs(z) - 0.15) > 1e-12
    assert np.all(radial <= 0.05 + 1e-12) and np.all(np.abs(z) <= 0.15 + 1e-12)
    assert np.all(radial[on_side] >= 0.05 - PRIMITIVE_CHORD_M)
    sph = np.linalg.norm(c["l2"].points_link - o3[0], axis=1)
    assert np.all(sph <= 0.07 + 1e-12) and np.all(sph >= 0.07 - PRIMITIVE_CHORD_M)
    # the areas are right: the count follows ~0.6 A / d^2 on each
    for name, area in (("l0", 2 * (0.02 + 0.08 + 0.04)), ("l1", 2 * np.pi * 0.05 * 0.3 + 2 * np.pi * 0.05**2), ("l2", 4 * np.pi * 0.07**2)):
        assert 0.5 < len(c[name].points_link) / (area / 0.01**2) < 0.7, name


@pytest.mark.parametrize("fmt", ["stl", "obj", "dae", "ply"])
def test_mesh_files_with_scale_and_origin(tmp_path, fmt):
    trimesh.creation.box(extents=(1.0, 1.0, 1.0)).export(tmp_path / f"cube.{fmt}")
    g = (f'<collision><origin xyz="0.5 0 0" rpy="0 0 1.5707963267948966"/>'
         f'<geometry><mesh filename="cube.{fmt}" scale="0.1 0.2 -0.3"/></geometry></collision>')
    c = link_clouds(load_urdf(write(tmp_path, robot(link("a", g)))), spacing_m=0.01)["a"]
    local = _in_frame(c.points_link, (0.5, 0.0, 0.0), (0.0, 0.0, 1.5707963267948966))
    np.testing.assert_allclose(local.min(axis=0), [-0.05, -0.1, -0.15], atol=1e-9)
    np.testing.assert_allclose(local.max(axis=0), [0.05, 0.1, 0.15], atol=1e-9)


def test_visual_geometry_stands_in_and_is_logged(tmp_path, caplog):
    vis = '<visual><geometry><sphere radius="0.1"/></geometry></visual>'
    both = vis + '<collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision>'
    r = load_urdf(write(tmp_path, robot(link("a", vis), link("b", both), '<joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint>')))
    with caplog.at_level(logging.INFO, logger="clearance.server.model.link_geometry"):
        c = link_clouds(r, spacing_m=0.02)
    assert c["a"].source == "visual" and c["b"].source == "collision"
    assert np.allclose(np.linalg.norm(c["a"].points_link, axis=1), 0.1, atol=PRIMITIVE_CHORD_M)
    assert np.all(np.abs(c["b"].points_link).max(axis=1) == pytest.approx(0.05))  # the collision box, not the sphere
    logged = [rec.getMessage() for rec in caplog.records]
    assert any("link 'a' has no <collision>" in m for m in logged) and not any("link 'b'" in m for m in logged)


def test_a_link_name_that_cannot_name_a_cloud(tmp_path):
    r = load_urdf(write(tmp_path, robot(link("arm/base", '<collision><geometry><sphere radius="0.1"/></geometry></collision>'))))
    with pytest.raises(URDFError, match=r"link 'arm/base': cannot name a cloud"):
        link_clouds(r)


def test_spacing_far_too_fine_is_refused_before_sampling(tmp_path):
    r = load_urdf(write(tmp_path, robot(link("a", '<collision><geometry><box size="10 10 10"/></geometry></collision>'))))
    with pytest.raises(URDFError, match="choose a larger spacing"):
        link_clouds(r, spacing_m=0.001)
    with pytest.raises(InvalidInput, match="spacing_m"):
        link_clouds(r, spacing_m=0)
