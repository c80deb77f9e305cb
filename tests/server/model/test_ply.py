"""The one PLY reader (plyfile): meshes of any encoding and polygon size, vertex-only files, clear errors."""
from __future__ import annotations

import numpy as np
import plyfile
import pytest
import trimesh

from clearance.proto.errors import InvalidInput
from clearance.server.model.meshes import load_mesh, load_mesh_cloud
from clearance.server.model.ply import read_ply_mesh
from clearance.server.scan.pointfiles import read_points

#: A 2 x 3 x 4 box centred at the origin: 8 corners, 6 quads (outward, counter-clockwise).
_CORNERS = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.5, 1.5) for z in (-2.0, 2.0)])
_QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def _write_box(path, *, text: bool, byte_order: str = "<", extra: bool = False) -> None:
    vdt = [("x", "f8"), ("y", "f8"), ("z", "f8")] + ([("nx", "f4"), ("red", "u1")] if extra else [])
    v = np.zeros(len(_CORNERS), dtype=vdt)
    v["x"], v["y"], v["z"] = _CORNERS.T
    f = np.empty(len(_QUADS), dtype=[("vertex_indices", "i4", (4,))])
    f["vertex_indices"] = _QUADS
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(f, "face")],
                    text=text, byte_order=byte_order).write(str(path))


@pytest.mark.parametrize("text,byte_order,extra", [(True, "<", True), (False, "<", False), (False, ">", True)])
def test_quad_mesh_in_every_encoding(tmp_path, text, byte_order, extra):
    p = tmp_path / "box.ply"
    _write_box(p, text=text, byte_order=byte_order, extra=extra)
    mesh = load_mesh(p)
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) == 12  # each quad fanned into two triangles
    assert mesh.area == pytest.approx(2 * (2 * 3 + 2 * 4 + 3 * 4))
    assert mesh.is_watertight and mesh.volume == pytest.approx(24.0)
    pts = load_mesh_cloud(p, 500, seed=0)
    assert pts.shape == (500, 3)
    np.testing.assert_allclose(np.abs(pts / [1.0, 1.5, 2.0]).max(axis=1), 1.0, atol=1e-9)  # on the surface
    # the point-file reader reads the same file through the same code: the 8 corners
    np.testing.assert_array_equal(read_points(p), _CORNERS)


def test_vertex_only_ply_is_a_point_cloud_for_both_readers(tmp_path):
    pts = np.random.default_rng(1).normal(size=(300, 3))
    v = np.zeros(len(pts), dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")])
    v["x"], v["y"], v["z"] = pts.T
    p = tmp_path / "cloud.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], byte_order=">").write(str(p))
    geom = load_mesh(p)
    assert isinstance(geom, trimesh.PointCloud)
    np.testing.assert_array_equal(np.asarray(geom.vertices), pts.astype(np.float32))
    np.testing.assert_array_equal(read_points(p), pts.astype(np.float32))
    assert read_ply_mesh(p)[1] is None


def test_bad_faces_name_the_file(tmp_path):
    head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    verts = "0 0 0\n1 0 0\n0 1 0\n"
    cases = {
        "index.ply": (head + "element face 1\nproperty list uchar int vertex_indices\nend_header\n" + verts + "3 0 1 7\n",
                      "face indices expected in [0, 3)"),
        "two.ply": (head + "element face 1\nproperty list uchar int vertex_indices\nend_header\n" + verts + "2 0 1\n",
                    "face 0 has 2 vertices"),
        "noidx.ply": (head + "element face 1\nproperty int colour\nend_header\n" + verts + "5\n",
                      "lacks a vertex_indices or vertex_index list"),
        "short.ply": (head + "element face 2\nproperty list uchar int vertex_indices\nend_header\n" + verts + "3 0 1 2\n",
                      "truncated: the face element declares 2 rows"),
    }
    for name, (text, msg) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(InvalidInput) as exc:
            load_mesh(p)
        assert str(p) in str(exc.value) and msg in str(exc.value), str(exc.value)
