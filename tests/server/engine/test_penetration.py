"""Links inside solids answer as penetrating, against coal's signed distance on the URDF's own geometry.

A small URDF of our own with every kind of closed shape (a sphere, a box, a cylinder, a closed convex mesh)
and an open mesh, two arms that swing through each other: over seeded random configurations, every pair coal
reports penetrating is answered within its margin, with distance <= 0 once the penetration is deeper than the
clouds' sampling can hide (covering radius 1.1 x spacing on each side), never deeper than coal's depth, and with
point_a - point_b = distance x direction, the direction pointing out (from the point inside to the surface).
The compiled kernel's rows equal the numpy path's (method "brute": every point against the solid).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from coal_oracle import link_shapes, signed_distance
from urdf_helpers import joint, link, random_configurations, robot, write

from clearance.server.engine import DistanceEngine
from clearance.server.model.link_clouds import link_clouds
from clearance.server.model.link_geometry import link_meshes
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

SPACING_M = 0.008
MARGIN_M = 0.05


def _geom(body: str, xyz: str = "0 0 0", rpy: str = "0 0 0") -> str:
    return f'<collision><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{body}</geometry></collision>'


@pytest.fixture(scope="module")
def two_arms(tmp_path_factory):
    d = tmp_path_factory.mktemp("two_arms")
    trimesh.creation.icosphere(subdivisions=2, radius=0.07).export(d / "ball.stl")  # closed and convex
    open_box = trimesh.creation.box(extents=(0.08, 0.08, 0.08))
    open_box.update_faces(np.arange(len(open_box.faces)) >= 2)  # one face off: an open surface
    open_box.export(d / "open.stl")
    text = robot(
        link("base", _geom('<box size="0.1 0.1 0.05"/>')),
        link("a1", _geom('<cylinder radius="0.05" length="0.3"/>', xyz="0.15 0 0", rpy="0 1.5707963 0")),
        link("a2", _geom('<mesh filename="ball.stl"/>', xyz="0.1 0 0") + _geom('<box size="0.06 0.06 0.06"/>', xyz="0.2 0 0")),
        link("b1", _geom('<sphere radius="0.09"/>', xyz="0.12 0 0")),
        link("b2", _geom('<box size="0.2 0.05 0.07"/>', xyz="0.1 0 0")),
        link("b3", _geom('<mesh filename="open.stl"/>')),
        joint("ja1", "base", "a1", xyz="0 -0.2 0.1", axis="0 0 1", lo=-3.0, hi=3.0),
        joint("ja2", "a1", "a2", xyz="0.3 0 0", axis="0 1 0", lo=-2.5, hi=2.5),
        joint("jb1", "base", "b1", xyz="0 0.2 0.1", axis="0 0 1", lo=-3.0, hi=3.0),
        joint("jb2", "b1", "b2", xyz="0.2 0 0", axis="0 1 0", lo=-2.5, hi=2.5),
        joint("jb3", "b2", "b3", "fixed", xyz="0.3 0 0"),
        name="two_arms",
    )
    r = load_urdf(write(d, text))
    meshes = link_meshes(r)
    clouds = link_clouds(r, spacing_m=SPACING_M, meshes=meshes)
    engine = DistanceEngine(range_m=1.0)
    for c in clouds.values():
        engine.put_cloud(c.name, c.points_link, frame=c.frame, solid=c.solid)
    pairs = [(a, b, MARGIN_M) for a in ("a1", "a2") for b in ("b1", "b2")] + [("a2", "base", MARGIN_M), ("b2", "base", MARGIN_M)]
    engine.set_pairs(pairs)
    return r, KinematicTree.from_robot(r), clouds, engine, link_shapes(r, meshes)


def test_which_links_are_solids(two_arms):
    clouds = two_arms[2]
    parts = {n: (0 if c.solid is None else len(c.solid.parts)) for n, c in clouds.items()}
    # b3's open mesh is no solid; a2's closed convex ball is one part (its hull's planes), its box another
    assert parts == {"base": 1, "a1": 1, "a2": 2, "b1": 1, "b2": 1, "b3": 0}
    assert clouds["a2"].solid.parts[0, 0] == 3 and len(clouds["a2"].solid.planes) >= 20


def test_penetration_against_coal(two_arms):
    _, tree, clouds, engine, shapes = two_arms
    Q = random_configurations(tree, 200, seed=25)
    cover = 2 * 1.1 * SPACING_M  # deeper than this, a sample of one side lies inside the other's solid
    seen = {"penetrating": 0, "deep": 0, "separate": 0}
    for k, q in enumerate(Q):
        F = tree.frames_batch(q[None], check_limits=False)[0]
        poses = {n: F[tree.link_index(n)] for n in clouds}
        fast = engine.query(poses)
        brute = engine.query(poses, method="brute" if k % 4 == 0 else "fast")  # brute force is slow: every 4th
        for p, pb in zip(fast.pairs, brute.pairs):
            sd = signed_distance(shapes[p.a], poses[p.a], shapes[p.b], poses[p.b])
            d = p.distance_m
            if math.isfinite(d):  # the kernel's row equals numpy's (both sides, every point)
                assert d == pytest.approx(pb.distance_m, abs=1e-12), (p.a, p.b, q)
                gap = p.point_a_world - p.point_b_world
                np.testing.assert_allclose(gap, d * p.direction_world, atol=1e-5)
            if sd < 0.0:
                seen["penetrating"] += 1
                assert p.within_margin, (p.a, p.b, sd, d)
                assert d >= sd - 1e-9, (p.a, p.b, sd, d)  # a point's depth never exceeds coal's (convex parts)
                if sd < -cover:
                    seen["deep"] += 1
                    assert d < 0.0, (p.a, p.b, sd, d)
                    _assert_outward(p, clouds, poses)
            elif sd > cover:
                seen["separate"] += 1
                assert d > 0.0, (p.a, p.b, sd, d)
    print(seen)
    assert seen["deep"] >= 30 and seen["separate"] >= 300, seen  # the configurations exercise both


def _assert_outward(p, clouds, poses):
    """The point inside lies |d| deep in the other side's solid, and its partner is on that solid's surface:
    the direction (from point_a to point_b, a's way out when d < 0) leads out of the contact."""
    for inside, surface, other in ((p.point_a_world, p.point_b_world, p.b), (p.point_b_world, p.point_a_world, p.a)):
        solid, T = clouds[other].solid, poses[other]
        if solid is None:
            continue
        T_other_world = np.linalg.inv(T)
        depth = solid.depth((T_other_world @ np.append(inside, 1.0))[:3][None])[0][0]
        on = solid.depth((T_other_world @ np.append(surface, 1.0))[:3][None])[0][0]
        if depth == pytest.approx(-p.distance_m, abs=1e-9) and on < 1e-9:
            return
    raise AssertionError(f"neither point of {p.a, p.b} lies inside the other's solid")


def test_a_cloud_wholly_inside_a_solid(two_arms):
    """The issue's case (all of Baxter's forearm inside the head's sphere): answered by its depth, not by the
    distance to the sphere's samples (which reads clear of the margin)."""
    clouds = two_arms[2]
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("b1", clouds["b1"].points_link, frame="b1", solid=clouds["b1"].solid)
    small = clouds["b1"].points_link * 0.2  # a small ball, open (no solid), at b1's sphere centre
    e.put_cloud("probe", small, frame="probe")
    e.set_pairs([("probe", "b1", MARGIN_M)])
    T = np.eye(4)
    T[:3, 3] = (0.12 + 0.01, 0.0, 0.0)
    for method in ("fast", "brute"):
        p = e.query({"b1": np.eye(4), "probe": T}, method=method).pairs[0]
        r_probe = float(np.linalg.norm(small - small.mean(axis=0), axis=1).max())
        assert p.within_margin and p.distance_m < -(0.09 - 0.01 - r_probe) + 1e-3, (method, p.distance_m)
        assert p.distance_m == pytest.approx(-(0.09 - float(np.linalg.norm(p.point_a_world - [0.12, 0, 0]))), abs=1e-12)
