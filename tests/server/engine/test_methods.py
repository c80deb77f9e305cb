"""Every distance method against brute force, through the engine's public query."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import random_pose
from hypothesis import given, settings
from hypothesis import strategies as st

from clearance.server.engine import DistanceEngine, PairSpec
from clearance.server.engine.methods.brute import closest_pair

RANGE_M = 0.5
KINDS = ["uniform", "plane", "line", "duplicates", "single", "clustered"]


def _cloud(kind: str, n: int, rng) -> np.ndarray:
    if kind == "single":
        return rng.normal(size=(1, 3)) * 0.1
    if kind == "plane":
        return np.c_[rng.uniform(-0.5, 0.5, (n, 2)), np.zeros(n)]
    if kind == "line":
        return np.outer(rng.uniform(-0.5, 0.5, n), [0.3, -0.2, 0.9])
    if kind == "duplicates":
        return np.repeat(rng.normal(size=(max(1, n // 5), 3)) * 0.3, 5, axis=0)
    if kind == "clustered":
        return rng.normal(size=(n, 3)) * 0.01
    return rng.uniform(-0.5, 0.5, (n, 3))


def _truth(engine, T_a, T_b):
    st_ = engine.state
    pa = st_.clouds["a"].points_local @ T_a[:3, :3].T + T_a[:3, 3]
    pb = st_.clouds["b"].points_local @ T_b[:3, :3].T + T_b[:3, 3]
    return closest_pair(pa, pb)[2]


def _engine(pts_a, pts_b, margin=0.2):
    e = DistanceEngine(range_m=RANGE_M)
    e.put_cloud("a", pts_a, frame="link_a")
    e.put_cloud("b", pts_b, frame="link_b")
    e.set_pairs([PairSpec("a", "b", margin)])
    return e


def _check(method, e, T_a, T_b, truth):
    r = e.query({"a": T_a, "b": T_b}, method=method).pairs[0]
    if truth <= RANGE_M:
        assert not r.clear, f"{method}: reported clear at true distance {truth}"
        assert abs(r.distance_m - truth) <= 1e-9, (method, r.distance_m, truth)
        assert r.within_margin == (truth <= r.margin_m) or abs(truth - r.margin_m) < 1e-12
        # the points are real points of the posed clouds, at the reported distance
        assert abs(np.linalg.norm(r.point_a_world - r.point_b_world) - r.distance_m) <= 1e-12
        if r.distance_m > 0:
            assert abs(np.linalg.norm(r.direction_world) - 1.0) < 1e-12
            np.testing.assert_allclose(r.point_b_world + r.distance_m * r.direction_world, r.point_a_world, atol=1e-12)
    else:
        if not r.clear:  # a method may still report the exact distance beyond the range
            assert abs(r.distance_m - truth) <= 1e-9
        else:
            assert RANGE_M <= r.lower_bound_m <= truth + 1e-9, (method, r.lower_bound_m, truth)
            assert not r.within_margin


@pytest.mark.parametrize("method", ["paper", "fast", "fcl"])
@settings(max_examples=60, deadline=None)
@given(
    ka=st.sampled_from(KINDS),
    kb=st.sampled_from(KINDS),
    na=st.integers(1, 300),
    nb=st.integers(1, 300),
    seed=st.integers(0, 2**31 - 1),
    spread=st.sampled_from([0.05, 0.3, 0.8, 2.0]),
)
def test_method_matches_brute_force(method, ka, kb, na, nb, seed, spread):
    rng = np.random.default_rng(seed)
    e = _engine(_cloud(ka, na, rng), _cloud(kb, nb, rng))
    for _ in range(3):
        T_a, T_b = random_pose(rng, spread), random_pose(rng, spread)
        _check(method, e, T_a, T_b, _truth(e, T_a, T_b))


@pytest.mark.parametrize("method", ["paper", "fast", "fcl", "brute"])
def test_touching_and_interpenetrating_clouds_are_zero(method):
    rng = np.random.default_rng(1)
    a = rng.uniform(-0.3, 0.3, (400, 3))
    b = np.vstack([rng.uniform(-0.3, 0.3, (399, 3)) + [0.2, 0, 0], a[17]])  # shares one point with a
    e = _engine(a, b)
    r = e.query({"a": np.eye(4), "b": np.eye(4)}, method=method).pairs[0]
    assert r.distance_m == 0.0 and r.within_margin
    assert np.array_equal(r.direction_world, np.zeros(3))


@pytest.mark.parametrize("method", ["paper", "fast"])
@pytest.mark.parametrize("gap", [0.2 - 1e-9, 0.2, 0.2 + 1e-9, RANGE_M - 1e-9, RANGE_M, RANGE_M + 1e-6])
def test_margin_and_range_boundaries(method, gap):
    # two single points `gap` apart along x: margin 0.2, range 0.5
    e = _engine(np.zeros((1, 3)), np.zeros((1, 3)), margin=0.2)
    T_b = np.eye(4)
    T_b[0, 3] = gap
    r = e.query({"a": np.eye(4), "b": T_b}, method=method).pairs[0]
    if gap <= RANGE_M:
        assert r.distance_m == pytest.approx(gap, abs=1e-15)
        assert r.within_margin == (gap <= 0.2)
    else:
        assert r.clear and r.lower_bound_m >= RANGE_M and not r.within_margin


@pytest.mark.parametrize("method", ["fast", "fcl", "brute"])
def test_exact_reports_far_pairs(method):
    rng = np.random.default_rng(2)
    e = _engine(rng.normal(size=(200, 3)) * 0.1, rng.normal(size=(300, 3)) * 0.1)
    T_b = np.eye(4)
    T_b[:3, 3] = [30.0, -4.0, 2.0]
    truth = _truth(e, np.eye(4), T_b)
    assert e.query({"a": np.eye(4), "b": T_b}, method=method).pairs[0].clear
    r = e.query({"a": np.eye(4), "b": T_b}, method=method, exact=True).pairs[0]
    assert abs(r.distance_m - truth) <= 1e-9 and not r.within_margin


def test_paper_scenario_all_methods_agree_with_brute_force():
    """The shipped scene, at reproducible configurations near and far: every pair checked."""
    from clearance.server.bench.trajectories import trajectory
    from clearance.server.scene import load_scene

    scene = load_scene(None)
    engine = DistanceEngine.of_scene(scene)
    robot = next(iter(scene.robots))
    qs = trajectory(scene.robots[robot], 24, seed=11, steps_per_leg=3)
    checked = 0
    for q in qs:
        poses = scene.poses_from_joints(robot, q)
        truth = engine.query(poses, method="brute", exact=True)
        for method in ("fast", "paper", "fcl"):
            got = engine.query(poses, method=method)
            for row, trow, spec in zip(got.table, truth.table, truth.specs):
                if trow[0] <= engine.range_m:
                    assert abs(row[0] - trow[0]) <= 1e-9, (method, spec, row[0], trow[0])
                    checked += 1
                else:
                    assert np.isinf(row[0]) or abs(row[0] - trow[0]) <= 1e-9
    assert checked > 50  # near pairs really were exercised
