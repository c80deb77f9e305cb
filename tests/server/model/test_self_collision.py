"""Self-collision pairs: MoveIt's steps on a robot built so that each reason must come out, the iiwa, and coal as the oracle."""
from __future__ import annotations

import json
import os

import coal
import numpy as np
import pytest
from urdf_helpers import IIWA, PANDA, random_configurations, write

import clearance.server.model.self_collision as sc
from clearance.proto.errors import InvalidInput
from clearance.server.model.link_geometry import link_meshes
from clearance.server.model.self_collision import (
    ADJACENT,
    ALWAYS,
    DEFAULT,
    NEVER,
    adjacent_pairs,
    compute_self_collision_pairs,
    default_configuration,
)
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf


def _box(size, xyz):
    return f'<collision><origin xyz="{xyz}"/><geometry><box size="{size}"/></geometry></collision>'


def _sphere(r, xyz):
    return f'<collision><origin xyz="{xyz}"/><geometry><sphere radius="{r}"/></geometry></collision>'


def _rev(name, parent, child, lo, hi):
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{lo}" upper="{hi}" effort="1" velocity="1"/></joint>')


def _fixed(name, parent, child):
    return f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/></joint>'


# Every link turns about the world z axis through the origin (or is fixed to the base; l3 hangs from l4, which is
# fixed to the base, so that base and l3 are not adjacent). The base's top face is
# z = 0.1 over y >= 0.02 only: a slot along y = 0. l2 (turning with j1, fixed to l1) straddles that face unless it is
# over the slot (|q1| < ~0.03): in contact in ~98 % of [-0.02, 3.0], but not at q = 0. l3 (j3) at radius 0.4: in
# contact for q3 > ~0.03 (half the range). l8 and l9 overlap only near q8 = 0. l7's sphere passes 0.05 m from l4's
# second sphere near q7 = 0, and l2 and l3 pass 0.08 m apart, neither ever touching.
DESIGNED = f"""<robot name="designed">
<link name="base">{_box("1 0.48 0.2", "0 0.26 0")}</link>
<link name="l1">{_sphere(0.05, "0 0 1")}</link>
<link name="l2">{_box("0.02 0.02 0.1", "0.3 0 0.1")}</link>
<link name="l3">{_box("0.02 0.02 0.1", "0.4 0 0.1")}</link>
<link name="l4">{_sphere(0.1, "0 0 3")}{_sphere(0.1, "0.6 0 2.25")}</link>
<link name="l5"/>
<link name="l6">{_sphere(0.1, "0 0 5")}</link>
<link name="l7">{_sphere(0.1, "0.6 0 2")}</link>
<link name="l8">{_box("0.04 0.04 0.04", "0.8 0 0.5")}</link>
<link name="l9">{_box("0.04 0.04 0.04", "0.8 0.01 0.51")}</link>
{_rev("j1", "base", "l1", -0.02, 3.0)}
{_fixed("j2", "l1", "l2")}
{_rev("j3", "l4", "l3", -1.5, 1.5)}
{_fixed("j4", "base", "l4")}
{_fixed("j5", "l3", "l5")}
{_fixed("j6", "l5", "l6")}
{_rev("j7", "base", "l7", -1, 1)}
{_rev("j8", "base", "l8", -1, 1)}
{_fixed("j9", "base", "l9")}
</robot>
"""


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    return load_urdf(write(tmp_path_factory.mktemp("designed"), DESIGNED))


def test_each_reason_comes_out_where_it_was_built_in(designed):
    res = compute_self_collision_pairs(designed, margin_m=0.0, samples=2000, seed=0)
    why = res.reason
    assert why("base", "l1") == ADJACENT and why("l1", "l2") == ADJACENT and why("base", "l4") == ADJACENT
    assert why("l3", "l4") == ADJACENT and why("l8", "base") == ADJACENT
    assert why("l3", "l6") == ADJACENT          # through the geometry-less l5
    assert why("base", "l6") == NEVER
    assert why("base", "l2") == ALWAYS          # straddles the top face except over the slot, where q = 0 is
    assert why("l8", "l9") == DEFAULT           # touch at q = 0 only (|q8| < ~0.05 of [-1, 1])
    assert why("base", "l3") is None            # over the face for q3 > ~0.05: sometimes, checked
    assert why("l1", "l4") == NEVER and why("l4", "l7") == NEVER and why("l2", "l3") == NEVER
    assert ("base", "l3") in res.checked and all(why(a, b) is None for a, b in res.checked)
    assert set(res.checked) | set(res.disabled) == {(a, b) for i, a in enumerate(designed.link_names)
                                                   for b in designed.link_names[i + 1:] if "l5" not in (a, b)}


def test_margin_keeps_pairs_that_come_near_without_touching(designed):
    res = compute_self_collision_pairs(designed, margin_m=0.1, samples=2000, seed=0)
    # l7's sphere passes 0.05 m from l4's second sphere near q7 = 0; l2 and l3 pass 0.08 m apart
    assert res.reason("l4", "l7") is None and res.reason("l2", "l3") is None
    assert res.reason("l1", "l4") == NEVER and res.reason("base", "l2") == ALWAYS


def test_a_pair_within_the_margin_in_every_sample_is_always():
    """With a margin, a pair within it in every configuration is disabled ("always"), as a pair always
    in contact is: the iiwa's link_5 and link_7 are 3.1 cm apart whatever the joints (never in contact)."""
    r = load_urdf(IIWA)
    meshes = link_meshes(r)
    pair = ("lbr_iiwa_link_5", "lbr_iiwa_link_7")
    assert compute_self_collision_pairs(r, margin_m=0.0, samples=300, seed=0, meshes=meshes).reason(*pair) == NEVER
    wide = compute_self_collision_pairs(r, margin_m=0.05, samples=300, seed=0, meshes=meshes)
    assert wide.reason(*pair) == ALWAYS
    assert ("lbr_iiwa_link_0", "lbr_iiwa_link_6") in wide.checked  # within 5 cm in a few samples only: kept


def test_adjacency_bridges_links_without_geometry():
    panda = load_urdf(PANDA)
    adj = adjacent_pairs(panda, set(link_meshes(panda)))
    assert ("panda_link7", "panda_hand") in adj or ("panda_hand", "panda_link7") in adj  # through panda_link8
    assert not any("panda_link8" in p for p in adj)


def test_default_configuration_is_zero_or_mid_range(tmp_path):
    from urdf_helpers import joint, link, robot

    text = robot(link("a"), link("b"), link("c"), link("d"), joint("j1", "a", "b", lo=-1.0, hi=2.0),
                 joint("j2", "b", "c", lo=0.5, hi=1.5), joint("j3", "c", "d", "prismatic", lo=-0.3, hi=-0.1))
    tree = KinematicTree.from_robot(load_urdf(write(tmp_path, text)))
    np.testing.assert_array_equal(default_configuration(tree), [0.0, 1.0, -0.2])


def _coal_bvh(mesh):
    b = coal.BVHModelOBBRSS()
    b.beginModel(len(mesh.faces), len(mesh.vertices))
    b.addVertices(np.ascontiguousarray(mesh.vertices, dtype=np.float64))
    b.addTriangles(np.ascontiguousarray(mesh.faces, dtype=np.int64))
    b.endModel()
    return b


@pytest.fixture(scope="module")
def iiwa():
    r = load_urdf(IIWA)
    return r, link_meshes(r), KinematicTree.from_robot(r)


def test_contact_tests_equal_coal_on_random_configurations(iiwa):
    r, meshes, tree = iiwa
    names = list(meshes)
    checker = sc._Checker(names, meshes, margin_m=0.0)
    bvh = {n: _coal_bvh(meshes[n].mesh) for n in names}
    F = tree.frames_batch(random_configurations(tree, 300, seed=9))
    hits = 0
    for b in range(len(F)):
        for i, a in enumerate(names):
            for c in names[i + 1:]:
                Ta, Tc = F[b, tree.link_index(a)], F[b, tree.link_index(c)]
                ours = checker.contact(a, c, Ta, Tc)
                theirs = coal.collide(bvh[a], coal.Transform3s(Ta[:3, :3], Ta[:3, 3]), bvh[c], coal.Transform3s(Tc[:3, :3], Tc[:3, 3]),
                                      coal.CollisionRequest(), coal.CollisionResult())
                assert ours == bool(theirs), (b, a, c)
                hits += ours
    assert hits > 300  # the adjacent pairs touch in most configurations: the comparison saw both answers


def test_iiwa_pairs_and_coal_agrees_on_fresh_configurations(iiwa):
    r, meshes, tree = iiwa
    res = compute_self_collision_pairs(r, margin_m=0.0, seed=0, meshes=meshes)  # the default: 10,000 samples
    links = r.link_names
    assert {p for p, why in res.disabled.items() if why == ADJACENT} == set(zip(links, links[1:]))
    assert len(res.checked) + len(res.disabled) == 28
    # the research prototype (its own FK, coal meshes, same steps) found these three over seeds 0, 1, 2
    assert set(res.checked) == {("lbr_iiwa_link_0", f"lbr_iiwa_link_{i}") for i in (5, 6, 7)}
    # on 5000 configurations it never drew, coal finds no contact in a "never" pair; what touches is checked
    bvh = {n: _coal_bvh(meshes[n].mesh) for n in links}
    F = tree.frames_batch(random_configurations(tree, 5000, seed=12345))
    touched = set()
    for a, c in list(res.checked) + [p for p, why in res.disabled.items() if why == NEVER]:
        for b in range(len(F)):
            Ta, Tc = F[b, tree.link_index(a)], F[b, tree.link_index(c)]
            if coal.collide(bvh[a], coal.Transform3s(Ta[:3, :3], Ta[:3, 3]), bvh[c], coal.Transform3s(Tc[:3, :3], Tc[:3, 3]),
                            coal.CollisionRequest(), coal.CollisionResult()):
                touched.add((a, c))
                break
    assert touched and touched <= set(res.checked), touched


def test_reproducible_for_a_seed(designed):
    a = compute_self_collision_pairs(designed, margin_m=0.05, samples=500, seed=3)
    b = compute_self_collision_pairs(designed, margin_m=0.05, samples=500, seed=3)
    assert a.checked == b.checked and a.disabled == b.disabled


def test_cache_by_content_and_parameters(designed, tmp_path, monkeypatch):
    first = compute_self_collision_pairs(designed, margin_m=0.0, samples=300, seed=1, cache_dir=tmp_path / "cache")
    (path,) = (tmp_path / "cache").iterdir()

    def fail(*a, **k):
        raise AssertionError("recomputed instead of read from the cache")

    real = sc._compute
    monkeypatch.setattr(sc, "_compute", fail)
    again = compute_self_collision_pairs(designed, margin_m=0.0, samples=300, seed=1, cache_dir=tmp_path / "cache")
    assert again.checked == first.checked and again.disabled == first.disabled and again.elapsed_s == first.elapsed_s
    with pytest.raises(AssertionError, match="recomputed"):  # another parameter is another key
        compute_self_collision_pairs(designed, margin_m=0.0, samples=301, seed=1, cache_dir=tmp_path / "cache")
    monkeypatch.setattr(sc, "_compute", real)
    data = json.loads(path.read_text())
    data["disabled"][0][2] = "bogus"
    path.write_text(json.dumps(data))  # a damaged entry is recomputed (and rewritten)
    fixed = compute_self_collision_pairs(designed, margin_m=0.0, samples=300, seed=1, cache_dir=tmp_path / "cache")
    assert fixed.disabled == first.disabled and "bogus" not in path.read_text()
    assert len(os.listdir(tmp_path / "cache")) == 1


@pytest.mark.parametrize("kw", [dict(samples=0), dict(samples=1.5), dict(margin_m=-0.1), dict(margin_m=float("nan")),
                                dict(always_fraction=0.0), dict(always_fraction=1.5)])
def test_bad_parameters(designed, kw):
    args = dict(margin_m=0.0, samples=10) | kw
    with pytest.raises(InvalidInput):
        compute_self_collision_pairs(designed, **args)


# ------------------------------------------------------------------ robots we did not ship
def _inside_robot(tmp_path):
    """A small sphere (ball) that swings inside a big one (head, r = 0.3) without ever touching its surface, a
    paddle that stays 1-3 cm from the base whatever its joint, and a finger whose rare contact needs a 2-joint chain."""
    text = f"""<robot name="inside">
<link name="base">{_box("0.2 0.2 0.02", "0 0 0")}</link>
<link name="head">{_sphere(0.3, "0 0 1")}</link>
<link name="ball">{_sphere(0.05, "0.1 0 1")}</link>
<link name="paddle">{_box("0.3 0.02 0.02", "0 0 0.03")}</link>
{_fixed("jh", "base", "head")}
{_rev("jb", "base", "ball", -3.1, 3.1)}
{_rev("jp", "base", "paddle", -3.1, 3.1)}
</robot>"""
    return load_urdf(write(tmp_path, text))


def test_a_link_wholly_inside_another_solid_is_in_contact(tmp_path):
    """Baxter's arm inside its head's sphere: no triangle touches, and MoveIt's test would call the pair "never"; the
    solid's containment makes it contact (here in every configuration, the default one first: "default")."""
    import fcl

    r = _inside_robot(tmp_path)
    res = compute_self_collision_pairs(r, margin_m=0.0, samples=500, seed=0)
    assert res.reason("head", "ball") == DEFAULT
    meshes = link_meshes(r)
    checker = sc._Checker(["head", "ball"], meshes, 0.0)
    T = np.eye(4)
    assert fcl.collide(checker._place("head", T), checker._place("ball", T), fcl.CollisionRequest(), fcl.CollisionResult()) == 0
    assert checker.contact("head", "ball", T, T)  # no triangle meets: the containment decides
    assert res.reason("head", "paddle") == NEVER  # far from the head's surface, outside it


def test_a_pair_always_within_the_monitoring_margin_gets_a_lowered_margin(tmp_path):
    """UR10's forearm x wrist_2: within the 5 cm margin in every configuration, never in contact -> "never" at MoveIt's
    contact test; a pair within the margin that does touch sometimes stays monitored at the distance it keeps in all
    but 5 % of configurations, listed in ``lowered`` and in the scene's generated pairs (reason "margin")."""
    from clearance.server.model.link_clouds import link_clouds

    text = f"""<robot name="close">
<link name="base">{_box("0.6 0.6 0.02", "0 0 0")}</link>
<link name="arm">{_box("0.04 0.04 0.04", "0.1 0 0.04")}</link>
{_rev("j", "base", "arm", -3.1, 3.1)}
<link name="tip">{_box("0.02 0.02 0.02", "0.25 0 0.02")}</link>
<joint name="jt" type="prismatic"><parent link="arm"/><child link="tip"/><origin xyz="0 0 0.03"/><axis xyz="0 0 1"/>
<limit lower="-0.031" upper="0.01" effort="1" velocity="1"/></joint>
</robot>"""
    # the tip's bottom 1 mm into the base plate (2.4 % of the stroke) up to 4 cm above it, whatever the turn
    r = load_urdf(write(tmp_path, text))
    meshes = link_meshes(r)
    clouds = {n: c.points_link for n, c in link_clouds(r, spacing_m=0.004, meshes=meshes).items()}
    plain = compute_self_collision_pairs(r, margin_m=0.0, samples=2000, seed=0, meshes=meshes)
    res = compute_self_collision_pairs(r, margin_m=0.0, samples=2000, seed=0, meshes=meshes, monitor_margin_m=0.05,
                                       clouds=clouds)
    assert plain.lowered == {} and plain.reason("base", "tip") is None  # touches sometimes: monitored
    assert res.checked == plain.checked and set(res.lowered) == {("base", "tip")} and set(res.lowered) <= set(res.checked)
    m = res.lowered[("base", "tip")]
    assert 0.0 <= m < 0.01 and m == round(m, 3)  # 5 % of the stroke: within 2 mm (+ the clouds' 2.2 x spacing)
    wide = compute_self_collision_pairs(r, margin_m=0.0, samples=2000, seed=0, meshes=meshes, monitor_margin_m=0.02,
                                        clouds=clouds)
    assert wide.lowered == {}  # within 2 cm in about half the configurations: kept at its margin
    from clearance.server.scene import parse_scene  # the scene monitors it at the lowered margin, says why

    scene = parse_scene({"name": "close", "robots": {"close": {"urdf": r.path, "spacing_m": 0.004,
                                                                "self_collision_samples": 2000}}})
    (pair,) = [p for p in scene.pairs if {p.a, p.b} == {"base", "tip"}]
    (gen,) = [g for g in scene.generated_pairs["close"] if {g.a, g.b} == {"base", "tip"}]
    assert pair.margin_m < 0.05 and gen.monitored and gen.reason == "margin"


def test_never_samples_until_the_chain_groups_settle(designed):
    res = compute_self_collision_pairs(designed, margin_m=0.0, samples=2000, seed=0)
    assert res.samples_drawn >= 2000 and not res.unsettled
    assert sc.chain_joints(KinematicTree.from_robot(designed), "l8", "l9") == frozenset({3})  # j8 only (q index)
    cut = compute_self_collision_pairs(designed, margin_m=0.0, samples=2000, seed=0, max_samples=2000)
    assert cut.samples_drawn == 2000


def test_the_start_up_line_says_monitored_and_disabled_apart(designed, caplog):
    with caplog.at_level("INFO", logger="clearance.server.model.self_collision"):
        res = compute_self_collision_pairs(designed, margin_m=0.0, samples=1000, seed=0)
    line = next(r.getMessage() for r in caplog.records if "link pairs:" in r.getMessage())
    n = len(res.checked) + len(res.disabled)
    assert f"{n} link pairs: {len(res.checked)} monitored, {len(res.disabled)} disabled (" in line
    assert "95 % confidence" in line and "checked" not in line
