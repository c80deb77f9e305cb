"""The paper's building blocks against brute force: octree range query, SAT, overlap box."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import random_pose
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from clearance.server.engine.boxes import eobb, obbs_intersect, overlap_box_local
from clearance.server.engine.octree import Octree


def _box_constraints(c, R, h):
    # x in box  <=>  -h <= R^T (x - c) <= h
    A = np.vstack([R.T, -R.T])
    b = np.concatenate([h + R.T @ c, h - R.T @ c])
    return A, b


def _boxes_intersect_lp(a, b) -> bool:
    """Oracle: is the intersection of two OBBs non-empty (a linear feasibility problem)?"""
    A1, b1 = _box_constraints(*a)
    A2, b2 = _box_constraints(*b)
    res = linprog(np.zeros(3), A_ub=np.vstack([A1, A2]), b_ub=np.concatenate([b1, b2]), bounds=[(None, None)] * 3)
    return res.status == 0


def _random_box(rng, scale=1.0):
    T = random_pose(rng, scale)
    half = rng.uniform(0.05, 1.0, size=3)
    return T[:3, 3], T[:3, :3], half


@pytest.mark.parametrize("seed", range(400))
def test_sat_agrees_with_linear_feasibility(seed):
    rng = np.random.default_rng(seed)
    a, b = _random_box(rng), _random_box(rng, 1.5)
    lp = _boxes_intersect_lp(a, b)
    sat = obbs_intersect(*a, *b)
    if lp:
        assert sat, "SAT reported separation of intersecting boxes"
    else:
        # SAT is exact up to its epsilon; a false "intersect" would only cost time
        assert not sat or _boxes_intersect_lp((a[0], a[1], a[2] + 1e-6), b)


def test_sat_parallel_and_identical_boxes():
    c, R, h = np.zeros(3), np.eye(3), np.ones(3)
    assert obbs_intersect(c, R, h, c, R, h)
    assert obbs_intersect(c, R, h, c + [2.0, 0, 0], R, h)  # touching faces
    assert not obbs_intersect(c, R, h, c + [2.0 + 1e-6, 0, 0], R, h)


@pytest.mark.parametrize("seed", range(50))
def test_overlap_box_contains_intersection(seed):
    rng = np.random.default_rng(seed)
    a, b = _random_box(rng, 0.5), _random_box(rng, 0.5)
    lo, hi = overlap_box_local(*a, *b)
    # points of a that lie in b must lie in the overlap box (in a's axes)
    u = rng.uniform(-1, 1, size=(20000, 3)) * a[2]
    x = a[0] + u @ a[1].T
    in_b = (np.abs((x - b[0]) @ b[1]) <= b[2]).all(axis=1)
    assert ((u[in_b] >= lo - 1e-12) & (u[in_b] <= hi + 1e-12)).all()
    if in_b.any():
        assert (lo <= hi).all()


def test_eobb_encloses_posed_cloud_with_extension():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(500, 3))
    T = random_pose(rng)
    c, R, h = eobb(pts.min(0), pts.max(0), 0.25, T)
    world = pts @ T[:3, :3].T + T[:3, 3]
    u = (world - c) @ R
    assert (np.abs(u) <= h - 0.25 + 1e-12).all()


clouds = st.sampled_from(["uniform", "plane", "line", "duplicates", "single", "clustered"])


def _cloud(kind: str, n: int, rng) -> np.ndarray:
    if kind == "single":
        return rng.normal(size=(1, 3))
    if kind == "plane":
        return np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]
    if kind == "line":
        return np.outer(rng.uniform(-1, 1, n), [0.3, -0.2, 0.9])
    if kind == "duplicates":
        return np.repeat(rng.normal(size=(max(1, n // 10), 3)), 10, axis=0)
    if kind == "clustered":
        return rng.normal(size=(n, 3)) * 0.01 + rng.normal(size=(1, 3))
    return rng.uniform(-1, 1, (n, 3))


@settings(max_examples=150, deadline=None)
@given(kind=clouds, n=st.integers(1, 3000), seed=st.integers(0, 2**31 - 1), leaf=st.integers(1, 40))
def test_octree_range_query_equals_mask(kind, n, seed, leaf):
    rng = np.random.default_rng(seed)
    pts = _cloud(kind, n, rng)
    tree = Octree.build(pts, leaf_size=leaf)
    for _ in range(5):
        a, b = rng.uniform(-1.2, 1.2, size=(2, 3))
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        got = np.sort(tree.query_box(lo, hi))
        want = np.flatnonzero(((pts >= lo) & (pts <= hi)).all(axis=1))
        np.testing.assert_array_equal(got, want)
    # the whole box returns everything; the root holds every point exactly once
    assert np.array_equal(np.sort(tree.query_box(pts.min(0), pts.max(0))), np.arange(len(pts)))
    assert np.array_equal(np.sort(tree.order), np.arange(len(pts)))


def test_octree_query_visits_few_nodes_for_a_small_box():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (100_000, 3))
    tree = Octree.build(pts)
    # a real tree: a small box touches a small share of the nodes
    lo, hi = np.full(3, 0.5), np.full(3, 0.55)
    visited = 0
    stack = [0]
    while stack:
        k = stack.pop()
        visited += 1
        if (tree.node_lo[k] > hi).any() or (tree.node_hi[k] < lo).any():
            continue
        stack.extend(int(c) for c in tree.node_child[k] if c >= 0)
    assert visited < tree.node_count / 20
