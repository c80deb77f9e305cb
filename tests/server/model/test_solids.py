"""World solids (server.model.solids): surface clouds, the inside test, scene-table parsing."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.model.solids import BOX, CYLINDER, Solid, parse_solids, solids_cloud

BOX_S = Solid(BOX, (0.5, -0.2, 0.15), size_m=(0.2, 0.3, 0.3), yaw_rad=math.radians(30))
CYL = Solid(CYLINDER, (0.0, 0.4, 0.5), radius_m=0.05, height_m=1.0)


def _surface_distance(s: Solid, P: np.ndarray) -> np.ndarray:
    T = s.T_world_solid
    L = (P - T[:3, 3]) @ T[:3, :3]
    if s.kind == BOX:
        q = np.abs(L) - np.asarray(s.size_m) / 2
        return np.abs(np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0))
    d = np.column_stack([np.hypot(L[:, 0], L[:, 1]) - s.radius_m, np.abs(L[:, 2]) - s.height_m / 2])
    return np.abs(np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0))


@pytest.mark.parametrize("s", [BOX_S, CYL])
def test_surface_points_lie_on_the_surface_and_cover_it(s):
    spacing = 0.01
    pts = s.surface_points(spacing)
    assert np.abs(_surface_distance(s, pts)).max() < 1e-12
    # covering: every point of the true surface (densely sampled) has a cloud point within the grid's diagonal
    import trimesh

    T = s.T_world_solid
    m = trimesh.creation.box(extents=s.size_m) if s.kind == BOX else trimesh.creation.cylinder(
        radius=s.radius_m, height=s.height_m, sections=256)
    m.apply_transform(T)
    dense = np.asarray(m.sample(20000, seed=1))
    d, _ = cKDTree(pts).query(dense)
    assert d.max() < spacing * 0.75
    # and no two cloud points closer than a tenth of the spacing (no duplicated edges)
    dd, _ = cKDTree(pts).query(pts, k=2)
    assert dd[:, 1].min() > 0.1 * spacing * (0.5 if s.kind == CYLINDER else 1.0)


def test_points_inside_another_solid_are_dropped():
    table = Solid(BOX, (0.0, 0.0, -0.02), size_m=(1.0, 1.0, 0.04))
    post = Solid(CYLINDER, (0.0, 0.0, 0.5), radius_m=0.05, height_m=1.0)
    both = solids_cloud([table, post], 0.01)
    alone = np.vstack([table.surface_points(0.01), post.surface_points(0.01)])
    assert len(both) < len(alone)
    assert not post.contains(both).any() and not table.contains(both).any()
    # the table's top under the post's foot is gone, the rest of the top is there
    top = both[np.abs(both[:, 2]) < 1e-9]
    r = np.hypot(top[:, 0], top[:, 1])
    assert r.min() >= 0.05 - 1e-9 and (r < 0.2).any()


def test_contains_is_strict():
    assert BOX_S.contains(np.array([BOX_S.centre_m])).all()
    assert not BOX_S.contains(BOX_S.surface_points(0.05)).any()
    assert not CYL.contains(np.array([[0.0, 0.4, 1.01], [0.06, 0.4, 0.5]])).any()


def test_parse_solids_from_a_scene_table():
    s = parse_solids([{"kind": "box", "name": "b", "centre_m": [1, 2, 3], "size_m": [0.1, 0.2, 0.3], "yaw_deg": 90},
                      {"kind": "cylinder", "centre_m": [0, 0, 0.5], "radius_m": 0.1, "height_m": 1.0}], "clouds.x.solids")
    assert s[0].kind == BOX and s[0].yaw_rad == pytest.approx(math.pi / 2) and s[0].name == "b"
    assert s[1].kind == CYLINDER and s[1].radius_m == 0.1


@pytest.mark.parametrize("items,msg", [
    ([], r"clouds\.x\.solids: expected a non-empty list"),
    ([{"kind": "sphere", "centre_m": [0, 0, 0]}], r"clouds\.x\.solids\[0\]\.kind: expected one of \('box', 'cylinder'\)"),
    ([{"kind": "box", "centre_m": [0, 0, 0], "size_m": [1, -1, 1]}], r"clouds\.x\.solids\[0\]\.size_m: expected 3 finite numbers > 0"),
    ([{"kind": "box", "centre_m": [0, 0], "size_m": [1, 1, 1]}], r"clouds\.x\.solids\[0\]\.centre_m"),
    ([{"kind": "cylinder", "centre_m": [0, 0, 0], "radius_m": 0.1}], r"clouds\.x\.solids\[0\]\.height_m: missing"),
    ([{"kind": "box", "centre_m": [0, 0, 0], "size_m": [1, 1, 1], "colour": "red"}], r"unknown field\(s\) \['colour'\]"),
])
def test_bad_solids_name_the_field(items, msg):
    with pytest.raises(InvalidInput, match=msg):
        parse_solids(items, "clouds.x.solids")


def test_a_spacing_too_fine_is_refused():
    with pytest.raises(InvalidInput, match=r"spacing_m: expected >= 0.002 m"):
        solids_cloud([BOX_S], 0.0001)
