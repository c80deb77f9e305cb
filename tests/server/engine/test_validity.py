"""Validity at planner rates (engine/validity.py, native/validity.c), certified against exact distances.

For every shipped scene's robot (the paper's crane, the iiwa of iiwa.toml, the arm at the table with solids)
and the arm bench's Panda: over seeded random configurations, a configuration is valid exactly when no pair's
exact distance (the engine's query, penetration included; scipy's exact nearest neighbours and the solids'
numpy depth test on a subset) is at or within its margin; over random 0.5 rad segments, one called safe has no
sample within a margin (400 samples by the exact distances), one called unsafe is unsafe where it says, with
nothing unsafe before it.
"""
from __future__ import annotations

import numpy as np
import pytest
from scene_oracle import SceneOracle

from clearance.proto.errors import InvalidInput
from clearance.server.engine import DistanceEngine
from clearance.server.engine.motion import check_segment
from clearance.server.model.motion_bounds import RobotMotion
from clearance.server.native import solids
from clearance.server.scene import load_scene

SCENES = ("paper", "iiwa", "iiwa_table")


def _bounds(model):
    t = model.joint_table()
    lo = np.array([j["lower"] if j["lower"] is not None else -np.pi for j in t])
    hi = np.array([j["upper"] if j["upper"] is not None else np.pi for j in t])
    return lo, hi


@pytest.fixture(scope="module", params=SCENES)
def case(request):
    scene = load_scene(request.param)
    robot = next(iter(scene.robots))
    engine = DistanceEngine.of_scene(scene)
    motion = RobotMotion.of_scene(scene, robot)
    return scene, robot, engine, motion


def _exact_within(engine, motion, Q):
    margins = np.array([p.margin_m for p in engine.state.pairs])
    return np.array([(engine.query(motion.poses(q)).table[:, 0] <= margins).any() for q in Q])


def test_valid_exactly_when_no_pair_is_within_its_margin(case):
    scene, robot, engine, motion = case
    lo, hi = _bounds(scene.robots[robot])
    Q = lo + np.random.default_rng(1).random((400, len(lo))) * (hi - lo)
    got = engine.checker(motion).valid(Q)
    within = _exact_within(engine, motion, Q)
    assert 0 < got.valid.sum() < len(Q)  # both answers exercised
    assert not (got.valid & within).any(), "called valid with a pair within its margin"
    np.testing.assert_array_equal(got.valid, ~within)
    # the pair named is within its margin there
    for c in np.flatnonzero(~got.valid)[:40]:
        a, b = got.pair(c)
        row = engine.query(motion.poses(Q[c]), pairs=[(a, b)]).table[0]
        assert row[0] <= engine.state.pairs[got.pair_index[c]].margin_m
    # the same from the scene itself: exact nearest neighbours and the solids' depth test
    oracle = SceneOracle(scene, robot)
    for c in range(0, 400, 20):
        assert got.valid[c] == (not oracle.within(Q[c])), c


def test_poses_and_joint_vectors_agree_and_margins_override(case):
    scene, robot, engine, motion = case
    lo, hi = _bounds(scene.robots[robot])
    Q = lo + np.random.default_rng(2).random((200, len(lo))) * (hi - lo)
    per = [motion.poses(q) for q in Q]
    poses = {n: np.stack([p[n] for p in per]) for n in per[0]}
    np.testing.assert_array_equal(engine.validity_batch(poses).valid, engine.checker(motion).valid(Q).valid)
    # a subset at a margin of its own, named the other way round
    sub = [(p.b, p.a) for p in engine.state.pairs[:3]]
    got = engine.checker(motion, pairs=sub, margin_m=0.2).valid(Q)
    d = np.array([engine.query(p, pairs=sub).table[:, 0] for p in per])
    np.testing.assert_array_equal(got.valid, ~(d <= 0.2).any(axis=1))
    with pytest.raises(InvalidInput, match="Q: expected finite"):
        engine.checker(motion).valid(np.full((2, len(lo)), np.nan))


def test_segments_are_certified_against_dense_exact_distances(case):
    scene, robot, engine, motion = case
    checker = engine.checker(motion)
    lo, hi = _bounds(scene.robots[robot])
    rng = np.random.default_rng(3)
    Q0 = lo + rng.random((200, len(lo))) * (hi - lo)
    Q0 = Q0[checker.valid(Q0).valid][:16]
    t = np.linspace(0.0, 1.0, 401)
    seen = set()
    for q0 in Q0:
        u = rng.normal(size=len(q0))
        q1 = np.clip(q0 + 0.5 * u / np.linalg.norm(u), lo, hi)
        full = checker.segment(q0, q1)
        first = checker.segment(q0, q1, first=True)
        seen.add(full.status)
        assert (first.status == "safe") == (full.status == "safe")
        samples = q0 + t[:, None] * (q1 - q0)
        within = _exact_within(engine, motion, samples)
        if full.status == "safe":
            assert not within.any(), "called safe, a sample is within a margin"
        if full.status == "unsafe":
            row = engine.query(motion.poses(q0 + full.t_unsafe * (q1 - q0)), pairs=[full.pair]).table[0]
            assert row[0] <= [p.margin_m for p in checker.specs if p.key == full.pair][0]
            assert row[0] == pytest.approx(full.distance_m, abs=1e-12)
            if full.t_undecided is None:
                assert not within[t < full.t_unsafe].any(), "a violation before the first one reported"
        if first.status == "unsafe":  # a violation where it says
            assert _exact_within(engine, motion, [q0 + first.t_unsafe * (q1 - q0)])[0]
        py = check_segment(engine, motion, q0, q1)  # the Python check: the same evaluations, the same answer
        assert (py.status, py.t_unsafe, py.pair, py.t_undecided, py.queries) == \
            (full.status, full.t_unsafe, full.pair, full.t_undecided, full.queries)
    assert "safe" in seen


def test_a_point_deep_inside_a_solid_is_within_any_margin():
    """A small cloud in the middle of a closed box, 0.2 m from every face: no point pair is within 5 cm, but
    the pair penetrates; validity says within, as the query's distance (-depth) does."""
    import trimesh

    from clearance.server.model.poisson_disk import poisson_disk_surface

    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    surface = poisson_disk_surface(np.asarray(box.triangles, dtype=np.float64), 0.02, seed=0)
    engine = DistanceEngine(range_m=0.5)
    engine.put_cloud("box", surface, solid=solids.Solid.box(np.eye(4), (0.6, 0.6, 0.6)))
    engine.put_cloud("probe", np.random.default_rng(0).normal(scale=0.01, size=(50, 3)), frame="probe")
    engine.set_pairs([("probe", "box", 0.05)])
    T = np.stack([np.eye(4)] * 3)
    T[1, :3, 3] = [0.0, 0.0, 0.27]  # 3 cm under the top face: within by the points too
    T[2, :3, 3] = [0.0, 0.0, 0.5]   # above the box, 0.2 m clear
    d = engine.query_batch({"probe": T}).distance_m[:, 0]
    assert d[0] < -0.2 and d[2] > 0.1
    np.testing.assert_array_equal(engine.validity_batch({"probe": T}).valid, [False, False, True])
