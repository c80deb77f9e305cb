"""The self-filter (server/scan/selffilter.py, server/native/bodyfilter.c) against brute force and the true geometry."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from selffilter_oracle import classify as oracle
from urdf_helpers import joint, link, random_configurations, robot, write

from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import DEFAULT_CRANE
from clearance.server.model.link_geometry import link_meshes
from clearance.server.model.urdf_robot import build_urdf_robot
from clearance.server.scan.selffilter import CONTAINED, KEPT, POLYTOPE, SHADOWED, SelfFilter
from clearance.server.scene import load_scene, resolve_scene_path


@pytest.fixture(scope="module")
def iiwa():
    return load_scene(resolve_scene_path("iiwa_table")).robots["iiwa"]


@pytest.fixture(scope="module")
def mesh_robot(tmp_path_factory):
    """A URDF of every kind of geometry: two separate boxes in one STL (two hull pieces), a rotated box, a rotated
    cylinder, a sphere off its link's origin, an icosphere mesh scaled unevenly."""
    tmp = tmp_path_factory.mktemp("meshbot")
    two = trimesh.util.concatenate([trimesh.creation.box((0.1, 0.2, 0.05)),
                                    trimesh.creation.box((0.06, 0.06, 0.3)).apply_translation((0.2, 0.0, 0.1))])
    two.export(tmp / "two.stl")
    trimesh.creation.icosphere(subdivisions=3, radius=0.05).export(tmp / "ball.stl")

    def geom(body: str, xyz: str = "0 0 0", rpy: str = "0 0 0") -> str:
        return f'<collision><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{body}</geometry></collision>'

    text = robot(
        link("base", geom('<mesh filename="two.stl"/>', "0 0 0.05")),
        link("arm", geom('<box size="0.3 0.08 0.05"/>', "0.15 0 0", "0.3 0.2 0.1")
             + geom('<cylinder radius="0.04" length="0.25"/>', "0.3 0 0.1", "1.2 0 0.4")),
        link("hand", geom('<sphere radius="0.06"/>', "0.05 0.02 0")
             + geom('<mesh filename="ball.stl" scale="1.5 0.7 1.0"/>', "0 0 0.12")),
        joint("j1", "base", "arm", xyz="0 0 0.3", axis="0 0 1", lo=-3, hi=3),
        joint("j2", "arm", "hand", xyz="0.4 0 0", axis="0 1 0", lo=-2, hi=2),
        name="meshbot")
    return build_urdf_robot(write(tmp, text), self_collision_samples=200)


def points_near(sf, q, rng, n_per_piece=300, n_far=1000):
    """Points in and around every placed piece (its bounding ball, 1.3 x), and a far field."""
    _, sphere = sf.placed(np.asarray(q, float)[None])
    parts = []
    for c in sphere[0]:
        d = rng.normal(size=(n_per_piece, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        parts.append(c[:3] + d * (1.3 * c[3] * rng.random((n_per_piece, 1)) ** (1 / 3)))
    lo, hi = sphere[0, :, :3].min(axis=0) - 1.0, sphere[0, :, :3].max(axis=0) + 1.0
    parts.append(rng.uniform(lo, hi, (n_far, 3)))
    return np.vstack(parts)


def assert_matches_oracle(sf, pts, q, origin=None):
    got = sf.classify(pts, q, origin_world=origin)
    want, margin = oracle(sf, pts, q, origin)
    sure = margin > 1e-7  # float rounding may decide a point this close to a boundary either way
    assert sure.mean() > 0.99
    bad = np.flatnonzero(sure & (got != want))
    assert not len(bad), (bad[:5], got[bad[:5]], want[bad[:5]])
    assert sf.last_counts == (int((got == CONTAINED).sum()), int((got == SHADOWED).sum()))
    return got


@pytest.mark.parametrize("which", ["iiwa", "mesh_robot", "crane"])
def test_every_point_is_classified_as_brute_force_says(which, request):
    model = DEFAULT_CRANE if which == "crane" else request.getfixturevalue(which)
    rng = np.random.default_rng(7)
    pads = {"iiwa": {"iiwa_link_7": 0.06}, "mesh_robot": {"hand": 0.0}, "crane": {"grabber": 0.2}}[which]
    sf = SelfFilter(model, padding_m=0.03, link_padding_m=pads, shadow_padding_m=0.02)
    if which == "crane":
        Q = rng.uniform(model.lower, model.upper, (2, model.dof))
    else:
        Q = random_configurations(model.tree, 2, seed=3)
    seen = np.zeros(3, int)
    for q in Q:
        pts = points_near(sf, q, rng)
        origin = rng.normal(size=3)
        origin = pts.mean(axis=0) + 2.0 * origin / np.linalg.norm(origin)
        for o in (None, origin):
            got = assert_matches_oracle(sf, pts, q, o)
            seen += np.bincount(got, minlength=3)
    assert seen.min() > 100  # every outcome was exercised


def test_a_sensor_inside_a_link_leaves_that_link_out_of_the_shadow_test(iiwa):
    q = np.deg2rad([0, 30, 0, -80, 0, 70, 0])
    sf = SelfFilter(iiwa, padding_m=0.02)
    F = sf.link_frames(q[None])[0]
    origin = F[sf.links.index("iiwa_link_7")][:3, 3] + F[sf.links.index("iiwa_link_7")][:3, 2] * 0.02  # in link 7
    pts = points_near(sf, q, np.random.default_rng(1))
    got = assert_matches_oracle(sf, pts, q, origin)
    assert any("iiwa_link_7" in s for s in sf.origin_inside)  # (and link 6: its padded sphere reaches it)
    assert (got == SHADOWED).any()  # the other links still shadow


def test_groups_pose_each_point_at_its_own_joint_state(iiwa):
    sf = SelfFilter(iiwa, padding_m=0.03)
    Q = random_configurations(iiwa.tree, 5, seed=11)
    rng = np.random.default_rng(2)
    pts = np.vstack([points_near(sf, q, rng, 200, 200) for q in Q])
    group = rng.integers(0, len(Q), len(pts))
    origin = np.array([1.5, 0.5, 1.2])
    got = sf.classify(pts, Q, origin_world=origin, group=group)
    for g, q in enumerate(Q):
        mine = group == g
        assert np.array_equal(got[mine], sf.classify(pts[mine], q, origin_world=origin))
    assert (got == CONTAINED).sum() > 100 and (got == SHADOWED).sum() > 100


def _distance_to_convex_parts(parts, pts, upto_m):
    """(n,) the distance of points to the union of convex watertight meshes (0 inside one), exact up to upto_m."""
    out = np.full(len(pts), np.inf)
    for part in parts:
        c = part.bounds.mean(axis=0)
        reach = np.linalg.norm(part.vertices - c, axis=1).max() + upto_m
        near = np.flatnonzero(np.linalg.norm(pts - c, axis=1) <= reach)
        if not len(near):
            continue
        p = pts[near]
        excess = (p @ part.face_normals.T - np.einsum("ij,ij->i", part.face_normals, part.triangles[:, 0])).max(axis=1)
        d = np.zeros(len(p))
        out_of = excess > 0
        d[out_of] = trimesh.proximity.closest_point(part, p[out_of])[1]
        out[near] = np.minimum(out[near], d)
    return out


def test_the_true_surface_is_removed_and_what_is_farther_than_the_padding_kept(iiwa, mesh_robot):
    """The links' own shapes (link_geometry's meshes, as the link clouds are sampled) at random poses."""
    rng = np.random.default_rng(5)
    for model in (iiwa, mesh_robot):
        meshes = link_meshes(model.robot)
        sf = SelfFilter(model, padding_m=0.02)
        for q in random_configurations(model.tree, 2, seed=int(rng.integers(1 << 30))):
            poses = model.link_poses(q)
            surface, envelope, parts = [], [], []
            for name, lm in meshes.items():
                T = poses[name]
                for part in lm.mesh.split(only_watertight=False):  # each primitive / each STL body: convex here
                    p, faces = trimesh.sample.sample_surface(part, 150, seed=int(rng.integers(1 << 30)))
                    surface.append(p @ T[:3, :3].T + T[:3, 3])
                    # 3 cm out along the face normals: 1 cm beyond the padding, unless another part is nearer
                    envelope.append((p + 0.03 * part.face_normals[faces]) @ T[:3, :3].T + T[:3, 3])
                    parts.append(part.copy().apply_transform(T))
            surface, envelope = np.vstack(surface), np.vstack(envelope)
            assert (sf.classify(surface, q) == CONTAINED).all()
            far = envelope[_distance_to_convex_parts(parts, envelope, 0.05) >= 0.03 - 1e-6]
            assert len(far) > 0.3 * len(envelope)
            kept = sf.classify(far, q) == KEPT
            if model is iiwa:  # exact primitives: every one
                assert kept.all()
            else:  # hulls: their planes moved out by the padding remove more at the edges
                assert kept.mean() > 0.7


def test_hull_pieces_hold_their_mesh_and_have_few_planes(mesh_robot):
    sf = SelfFilter(mesh_robot, padding_m=0.0)
    hulls = [p for p in sf.pieces if p.kind == POLYTOPE]
    assert [p.link for p in hulls] == ["base", "base", "hand"]  # the STL's two boxes apart, the ball as one
    for p in hulls:
        assert len(p.planes) <= 32
        assert np.allclose(np.linalg.norm(p.planes[:, :3], axis=1), 1.0)
    ball = next(p for p in hulls if p.link == "hand")
    from clearance.server.model.link_geometry import geometry_mesh

    v = geometry_mesh(mesh_robot.robot.link("hand").collisions[1], mesh_robot.robot.path).vertices
    assert (v @ ball.planes[:, :3].T - ball.planes[:, 3]).max() <= 1e-9  # every vertex inside


def test_bad_arguments_say_what_was_expected(iiwa):
    with pytest.raises(InvalidInput, match="no link with geometry named 'iiwa_link_9'"):
        SelfFilter(iiwa, link_padding_m={"iiwa_link_9": 0.1})
    with pytest.raises(InvalidInput, match="expected a finite number of metres >= 0"):
        SelfFilter(iiwa, padding_m=-0.1)
    sf = SelfFilter(iiwa)
    with pytest.raises(InvalidInput, match=r"expected \(7,\) or \(G, 7\)"):
        sf.classify(np.zeros((3, 3)), np.zeros(6))
    with pytest.raises(InvalidInput, match=r"expected 3 group numbers in \[0, 2\)"):
        sf.classify(np.zeros((3, 3)), np.zeros((2, 7)), group=[0, 1, 2])
    assert sf.classify(np.zeros((0, 3)), np.zeros(7)).shape == (0,)


def test_the_crane_filter_keeps_its_old_promises():
    """What cloudproc's box filter promised, kept by the hulls: the moving links' surfaces removed at their pose, the
    same points kept once the crane slewed away, far points kept."""
    from clearance.server.model.kinematics import link_poses
    from clearance.server.model.meshes import link_mesh, sample_surface_points

    q = np.array([0.3, 0.4, -1.0, 0.2])
    sf = SelfFilter(DEFAULT_CRANE, padding_m=0.05)
    poses = link_poses(DEFAULT_CRANE, q)
    on = np.concatenate([sample_surface_points(link_mesh(DEFAULT_CRANE, k), 200, 0) @ poses[k][:3, :3].T
                         + poses[k][:3, 3] for k in ("boom", "jib", "telescope", "grabber")])
    assert not sf.mask(on, q).any()
    assert sf.mask(on, q + [2.5, 0, 0, 0]).mean() > 0.8
    far = np.random.default_rng(0).uniform(-3, 3, (1000, 3)) + [0, 0, -5]
    assert sf.mask(far, q).all()
    assert math.isclose(sf.padding_m, 0.05)
