"""The compiled dual-tree kernel (clearance.server.native._native) and methods.fast.

Oracle: brute force over the world-posed points (methods.brute.closest_pair,
scipy cdist). Exactness required: 1e-9 m.
"""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from helpers import random_pose
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from clearance.server.engine.methods import fast
from clearance.server.engine.methods.brute import closest_pair
from clearance.server.engine.methods.common import to_world
from clearance.server.native import _native

TOL = 1e-9


# ---------------------------------------------------------------- helpers
def pose(seed: int | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if seed is not None:
        T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = t
    return T


def run(trees_a, trees_b, Ta, Tb, cutoff, hints=None):
    m = len(trees_a)
    Ta = np.ascontiguousarray(np.reshape(Ta, (m, 4, 4)), dtype=np.float64)
    Tb = np.ascontiguousarray(np.reshape(Tb, (m, 4, 4)), dtype=np.float64)
    cut = np.ascontiguousarray(np.broadcast_to(np.asarray(cutoff, dtype=np.float64), (m,)))
    if hints is None:
        hints = np.full((m, 2), -1, dtype=np.int64)
    out = np.full((m, 11), 12345.0)
    assert _native.query_pairs(trees_a, trees_b, Ta, Tb, cut, hints, out) is None
    return out, hints


def query1(A, B, Ta, Tb, cutoff=math.inf, hint=(-1, -1), leaf_size=8):
    hints = np.array([hint], dtype=np.int64)
    out, hints = run([_native.Tree(A, leaf_size)], [_native.Tree(B, leaf_size)], Ta, Tb, cutoff, hints)
    return out[0], hints[0]


def check_row(row, hint, A, B, Ta, Tb, cutoff):
    """row/hint against brute force; returns the true distance."""
    pa, pb = to_world(Ta, A), to_world(Tb, B)
    _, _, d = closest_pair(pa, pb)
    if d <= cutoff:
        assert np.isfinite(row[0]), f"reported clear but true distance {d} <= cutoff {cutoff}"
        assert abs(row[0] - d) <= TOL, (row[0], d)
        assert row[1] == row[0]
        i, j = int(hint[0]), int(hint[1])
        assert 0 <= i < len(A) and 0 <= j < len(B)
        np.testing.assert_allclose(row[2:5], pa[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(row[5:8], pb[j], rtol=0, atol=1e-12)
        v = row[2:5] - row[5:8]
        assert abs(np.linalg.norm(v) - row[0]) <= 1e-12
        if row[0] > 0:
            np.testing.assert_allclose(row[8:11], v / row[0], rtol=0, atol=1e-12)
            assert abs(np.linalg.norm(row[8:11]) - 1.0) < 1e-12
        else:
            assert np.all(row[8:11] == 0.0)
    else:
        assert math.isinf(row[0]) and row[0] > 0
        assert cutoff < row[1] <= d + TOL, (cutoff, row[1], d)
        assert np.all(np.isnan(row[2:8]))
        assert np.all(row[8:11] == 0.0)
        assert tuple(hint) == (-1, -1)
    return d


def exact(A, B, Ta, Tb, cutoff=math.inf, hint=(-1, -1), leaf_size=8):
    row, h = query1(A, B, Ta, Tb, cutoff, hint, leaf_size)
    return check_row(row, h, A, B, Ta, Tb, cutoff), row


# ---------------------------------------------------------------- tree
def test_tree_attributes():
    rng = np.random.default_rng(0)
    t = _native.Tree(rng.random((1000, 3)))
    assert t.size == 1000 and t.leaf_size == 8
    assert t.node_count >= 2 * math.ceil(1000 / 8) - 1
    assert t.depth >= math.ceil(math.log2(1000 / 8))
    one = _native.Tree(np.zeros((1, 3)))
    assert (one.size, one.node_count, one.depth) == (1, 1, 1)
    assert _native.Tree(rng.random((100, 3)), leaf_size=1).node_count == 199
    assert "size=1000" in repr(t)


def tree_invariants(t: _native.Tree, P: np.ndarray) -> list[tuple]:
    """Check every node of t over the points P (n, 3): box and sphere hold its points, the children
    split its points (each >= a quarter), leaves <= leaf_size, the depth within log_{4/3}; returns the nodes."""
    nodes, order = t.nodes, np.asarray(t.order)
    assert len(nodes) == t.node_count and sorted(order.tolist()) == list(range(len(P)))
    slack = 1e-12 * (1.0 + np.abs(P).max())
    for i, (c, h, r, start, count, right, depth) in enumerate(nodes):
        pts = P[order[start:start + count]]
        assert np.all(np.abs(pts - c) <= np.asarray(h) + slack), i
        assert np.sqrt(((pts - c) ** 2).sum(1)).max() <= r + slack, i
        if right < 0:
            assert count <= t.leaf_size, i
            continue
        left = nodes[i + 1]
        assert left[3] == start and nodes[right][3] == start + left[4] and left[4] + nodes[right][4] == count, i
        assert min(left[4], nodes[right][4]) >= math.ceil(count / 4), i
        assert left[6] == nodes[right][6] == depth + 1
    assert t.depth <= 1 + math.ceil(math.log(max(len(P) / t.leaf_size, 1.0)) / math.log(4 / 3)) + 1
    return nodes


@pytest.mark.parametrize("leaf", [1, 4, 8, 16])
def test_tree_nodes_hold_their_points(leaf):
    rng = np.random.default_rng(leaf)
    for P in (rng.random((1000, 3)), rng.normal(size=(777, 3)) * [1.0, 0.01, 3.0], np.zeros((40, 3)),
              np.repeat(rng.random((5, 3)), 30, axis=0)):
        tree_invariants(_native.Tree(np.ascontiguousarray(P), leaf_size=leaf), P)


def test_tree_keeps_apart_what_lies_apart():
    """A post (30 % of the points) beside a table top (70 %): the root's children are the two, not
    halves by count that each hold some of both (boxes as large as the root's, which prune nothing)."""
    rng = np.random.default_rng(3)
    table = np.c_[rng.uniform(0.6, 1.5, 700), rng.uniform(-0.6, 0.6, 700), np.zeros(700)]
    post = np.c_[np.full(300, -0.35) + rng.normal(0, 0.01, 300), rng.normal(0.45, 0.01, 300), rng.uniform(-0.2, 1.2, 300)]
    P = np.ascontiguousarray(np.vstack([table, post]))
    t = _native.Tree(P, leaf_size=4)
    nodes = tree_invariants(t, P)
    order = np.asarray(t.order)
    root = nodes[0]
    for child in (nodes[1], nodes[root[5]]):
        idx = order[child[3]:child[3] + child[4]]
        assert np.all(idx < 700) or np.all(idx >= 700)


def test_tree_copies_points():
    A = np.random.default_rng(1).random((50, 3))
    B = np.array([[5.0, 5.0, 5.0]])
    t = _native.Tree(A)
    d0 = closest_pair(A, B)[2]
    A[:] = 100.0  # the tree holds its own copy
    out, _ = run([t], [_native.Tree(B)], np.eye(4), np.eye(4), math.inf)
    assert abs(out[0, 0] - d0) <= TOL


@pytest.mark.parametrize(
    "bad, exc, msg",
    [
        (np.zeros((5, 3), dtype=np.float32), TypeError, "float64"),
        (np.zeros((5, 3), dtype=np.int64), TypeError, "float64"),
        (np.zeros((5, 2)), ValueError, "(n, 3)"),
        (np.zeros(15), ValueError, "(n, 3)"),
        (np.zeros((5, 3, 1)), ValueError, "(n, 3)"),
        (np.zeros((0, 3)), ValueError, "at least one point"),
        (np.array([[0.0, 0.0, 0.0], [1.0, np.nan, 0.0]]), ValueError, "finite"),
        (np.array([[0.0, np.inf, 0.0]]), ValueError, "finite"),
        (np.zeros((5, 6))[:, ::2], TypeError, "C-contiguous"),
        ([[0.0, 0.0, 0.0]], TypeError, "C-contiguous"),
        ("abc", TypeError, "C-contiguous"),
    ],
)
def test_tree_rejects_bad_points(bad, exc, msg):
    with pytest.raises(exc, match=msg.replace("(", r"\(").replace(")", r"\)")):
        _native.Tree(bad)


def test_tree_rejects_bad_leaf_size():
    with pytest.raises(ValueError, match="leaf_size"):
        _native.Tree(np.zeros((3, 3)), leaf_size=0)
    with pytest.raises(TypeError):
        _native.Tree(np.zeros((3, 3)), leaf_size="8")


def test_tree_build_large_is_fast():
    import time

    P = np.random.default_rng(2).random((200_000, 3))
    t0 = time.perf_counter()
    t = _native.Tree(P)
    assert time.perf_counter() - t0 < 1.0
    assert t.size == 200_000


# ---------------------------------------------------------------- exactness
def _cloud(rng, n, kind):
    scale = rng.uniform(0.01, 2.0)
    if kind == "random":
        return rng.normal(size=(n, 3)) * scale
    if kind == "collinear":
        return np.outer(rng.normal(size=n), rng.normal(size=3)) * scale + rng.normal(size=3)
    if kind == "coplanar":
        P = rng.normal(size=(n, 3)) * scale
        P[:, 2] = 0.3
        return P
    if kind == "duplicates":
        base = rng.normal(size=(max(1, n // 4), 3)) * scale
        return base[rng.integers(0, len(base), n)]
    if kind == "identical":
        return np.tile(rng.normal(size=(1, 3)), (n, 1))
    if kind == "grid":
        return np.round(rng.normal(size=(n, 3)) * scale, 1)
    raise AssertionError(kind)


KINDS = ["random", "collinear", "coplanar", "duplicates", "identical", "grid"]


@settings(deadline=None, max_examples=600, suppress_health_check=[HealthCheck.too_slow])
@given(
    na=st.integers(1, 400),
    nb=st.integers(1, 400),
    kind_a=st.sampled_from(KINDS),
    kind_b=st.sampled_from(KINDS),
    seed=st.integers(0, 2**31 - 1),
    tscale=st.sampled_from([0.0, 0.05, 0.5, 3.0, 100.0]),
    leaf=st.sampled_from([1, 2, 8, 16, 33]),
)
def test_matches_brute_force(na, nb, kind_a, kind_b, seed, tscale, leaf):
    rng = np.random.default_rng(seed)
    A, B = _cloud(rng, na, kind_a), _cloud(rng, nb, kind_b)
    Ta = pose(seed, rng.normal(size=3) * tscale)
    Tb = pose(seed + 1, rng.normal(size=3) * tscale)
    exact(A, B, Ta, Tb, leaf_size=leaf)


@settings(deadline=None, max_examples=300)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), frac=st.floats(0.0, 1.0))
def test_cutoff_never_misses(seed, n, frac):
    """Random cutoffs around the true distance: within -> exact, beyond -> clear with a valid bound."""
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(n, 3)), rng.normal(size=(rng.integers(1, 300), 3))
    Ta, Tb = pose(seed, rng.normal(size=3)), pose(seed + 7, rng.normal(size=3) * 2)
    d = closest_pair(to_world(Ta, A), to_world(Tb, B))[2]
    cutoff = 2.0 * d * frac
    exact(A, B, Ta, Tb, cutoff)


@pytest.mark.parametrize("seed", range(20))
def test_cutoff_just_inside_and_outside(seed):
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(200, 3)), rng.normal(size=(150, 3)) + (0.0, 0.0, 3.0)
    Ta, Tb = pose(seed), pose(seed + 100, (0.1, 0.2, 0.3))
    d = closest_pair(to_world(Ta, A), to_world(Tb, B))[2]
    row, _ = query1(A, B, Ta, Tb, d + 1e-9)
    assert abs(row[0] - d) <= TOL
    row, _ = query1(A, B, Ta, Tb, d)  # exactly at the cutoff: reported, never "clear"
    assert abs(row[0] - d) <= TOL
    row, h = query1(A, B, Ta, Tb, d - 1e-6)
    assert math.isinf(row[0]) and d - 1e-6 < row[1] <= d + TOL and tuple(h) == (-1, -1)
    row, h = query1(A, B, Ta, Tb, d / 3)  # well beyond: the bound still holds
    assert math.isinf(row[0]) and d / 3 < row[1] <= d + TOL


def test_root_pruned_lower_bound():
    A = np.random.default_rng(3).random((100, 3))
    B = A + (10.0, 0.0, 0.0)
    d = closest_pair(A, B)[2]  # 10 - the x extent of A, just above 9
    row, h = query1(A, B, np.eye(4), np.eye(4), 1.0)
    assert math.isinf(row[0]) and 1.0 < row[1] <= d + TOL
    assert tuple(h) == (-1, -1)


def test_single_points():
    A, B = np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 0.0, 0.0]])
    d, row = exact(A, B, pose(1, (0.5, 0.0, 0.0)), pose(2, (0.0, 1.0, 0.0)))
    assert d > 0
    d, row = exact(A, A, np.eye(4), np.eye(4))
    assert row[0] == 0.0 and np.all(row[8:11] == 0.0)


@pytest.mark.parametrize("seed", range(10))
def test_touching_shared_point(seed):
    """A shared world point gives exactly 0, with zero direction."""
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(300, 3)), rng.normal(size=(250, 3)) + (4.0, 0.0, 0.0)
    Ta, Tb = pose(seed), pose(seed + 50, (0.3, -0.2, 0.1))
    # put B's point 17 at A's point 42 in the world
    pa42 = to_world(Ta, A[42:43])[0]
    B[17] = (np.linalg.inv(Tb) @ np.r_[pa42, 1.0])[:3]
    for cutoff in (math.inf, 1.0, 0.0):
        row, h = query1(A, B, Ta, Tb, cutoff)
        assert row[0] <= 1e-12 and row[1] == row[0]
        if row[0] == 0.0:
            assert np.all(row[8:11] == 0.0)
        check_row(row, h, A, B, Ta, Tb, max(cutoff, 1e-12))


def test_coincident_clouds():
    P = np.random.default_rng(4).normal(size=(500, 3))
    row, _ = query1(P, P.copy(), pose(5), pose(5))
    assert row[0] <= 1e-12
    row, _ = query1(P, P[::-1].copy(), np.eye(4), np.eye(4), 0.0)
    assert row[0] == 0.0 and np.all(row[8:11] == 0.0)


@pytest.mark.parametrize("seed", range(10))
def test_interpenetrating(seed):
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(400, 3)), rng.normal(size=(400, 3)) * 0.7
    exact(A, B, pose(seed, (0.1, 0.0, 0.0)), pose(seed + 1), 1.0)


def _grid(x0, x1, step, z=0.0):
    xs = np.arange(x0, x1 + 1e-9, step)
    X, Y = np.meshgrid(xs, xs)
    return np.c_[X.ravel(), Y.ravel(), np.full(X.size, z)]


@pytest.mark.parametrize("h", [0.2, 0.01, 0.0, -0.005])
def test_grabber_on_floor(h):
    """Both subsets large (grabber resting on / in a dense floor): still exact."""
    rng = np.random.default_rng(5)
    floor = _grid(-1.0, 1.0, 0.02)  # 10201 points
    g = rng.uniform(-0.5, 0.5, (1000, 3)) * (0.3, 0.3, 0.4)
    g[:, 2] = np.where(rng.random(1000) < 0.4, -0.2, g[:, 2])  # a dense flat bottom
    Tg = pose(None, (0.01, -0.02, 0.2 + h))
    Tg[:3, :3] = Rotation.from_euler("zyx", [0.3, 0.002, 0.001]).as_matrix()
    exact(g, floor, Tg, np.eye(4), 1.0)
    exact(floor, g, np.eye(4), Tg, math.inf)


def test_large_translations():
    rng = np.random.default_rng(6)
    A, B = rng.normal(size=(200, 3)), rng.normal(size=(200, 3))
    exact(A, B, pose(1, (1000.0, -2000.0, 500.0)), pose(2, (1003.0, -2000.0, 501.0)))


# ---------------------------------------------------------------- hints
def test_hints_garbage_and_out_of_range_are_harmless():
    """Out-of-range hint indices are ignored (documented), in-range ones only seed the bound."""
    rng = np.random.default_rng(7)
    A, B = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + (2.5, 0.0, 0.0)
    Ta, Tb = pose(8), pose(9)
    for hint in [(-1, -1), (0, 0), (299, 199), (17, 3), (300, 0), (0, 200), (-5, 3), (2**62, -(2**62)), (-1, 5)]:
        for cutoff in (math.inf, 0.5, 10.0):
            row, h = query1(A, B, Ta, Tb, cutoff, hint)
            check_row(row, h, A, B, Ta, Tb, cutoff)


def test_warm_start_sequence():
    """Hints carried between calls at slightly moved poses stay exact."""
    rng = np.random.default_rng(10)
    A, B = rng.normal(size=(400, 3)) * 0.2, rng.normal(size=(2000, 3))
    B[:, 2] = 0.0
    ta, tb = _native.Tree(A), _native.Tree(B)
    hints = np.full((1, 2), -1, dtype=np.int64)
    for k in range(60):
        Ta = pose(None, (0.01 * k, 0.0, 0.7 - 0.012 * k))
        Ta[:3, :3] = Rotation.from_euler("z", 0.05 * k).as_matrix()
        out, hints = run([ta], [tb], Ta, np.eye(4), 0.5, hints)
        check_row(out[0], hints[0], A, B, Ta, np.eye(4), 0.5)


def test_many_pairs_one_call():
    rng = np.random.default_rng(11)
    clouds = [rng.normal(size=(int(rng.integers(1, 400)), 3)) * rng.uniform(0.1, 1) for _ in range(5)]
    trees = [_native.Tree(c) for c in clouds]
    pairs = [(0, 1), (0, 2), (1, 2), (3, 4), (4, 0), (2, 3), (1, 1)]
    Ta = np.stack([pose(k, rng.normal(size=3)) for k in range(len(pairs))])
    Tb = np.stack([pose(k + 100, rng.normal(size=3)) for k in range(len(pairs))])
    cut = np.array([math.inf, 0.5, 2.0, 0.0, 1.0, 3.0, math.inf])
    out, hints = run(tuple(trees[a] for a, _ in pairs), [trees[b] for _, b in pairs], Ta, Tb, cut)
    for k, (a, b) in enumerate(pairs):
        check_row(out[k], hints[k], clouds[a], clouds[b], Ta[k], Tb[k], cut[k])


def test_empty_call():
    out = np.empty((0, 11))
    hints = np.empty((0, 2), dtype=np.int64)
    _native.query_pairs([], [], np.empty((0, 4, 4)), np.empty((0, 4, 4)), np.empty(0), hints, out)


def test_threads_share_trees():
    """The GIL is released in the kernel; concurrent calls on shared trees are correct."""
    rng = np.random.default_rng(12)
    A, B = rng.normal(size=(3000, 3)), rng.normal(size=(3000, 3)) + (3.0, 0.0, 0.0)
    ta, tb = _native.Tree(A), _native.Tree(B)
    d = closest_pair(A, B)[2]
    errors = []

    def work():
        try:
            for _ in range(50):
                out, _ = run([ta], [tb], np.eye(4), np.eye(4), math.inf)
                assert abs(out[0, 0] - d) <= TOL
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    ts = [threading.Thread(target=work) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors


# ---------------------------------------------------------------- bad input
def _good(m=2):
    t = _native.Tree(np.random.default_rng(0).random((20, 3)))
    return dict(
        trees_a=[t] * m,
        trees_b=[t] * m,
        Ta=np.tile(np.eye(4), (m, 1, 1)),
        Tb=np.tile(np.eye(4), (m, 1, 1)),
        cut=np.ones(m),
        hints=np.full((m, 2), -1, dtype=np.int64),
        out=np.empty((m, 11)),
    )


def _call(**kw):
    g = _good()
    g.update(kw)
    return _native.query_pairs(g["trees_a"], g["trees_b"], g["Ta"], g["Tb"], g["cut"], g["hints"], g["out"])


def test_good_call_runs():
    _call()


@pytest.mark.parametrize(
    "kw, exc, msg",
    [
        (dict(trees_b=[]), ValueError, "trees_b: expected 2 trees"),
        (dict(trees_a="ab"), TypeError, "lists or tuples"),
        (dict(trees_a=[None, None]), TypeError, r"trees_a\[0\]: expected an initialised Tree"),
        (dict(trees_b=[_good()["trees_a"][0], 3]), TypeError, r"trees_b\[1\]"),
        (dict(Ta=np.tile(np.eye(4), (3, 1, 1))), ValueError, r"T_world_a: expected shape \(2, 4, 4\)"),
        (dict(Tb=np.zeros((2, 3, 4))), ValueError, r"T_world_b: expected shape \(2, 4, 4\), got shape \(2, 3, 4\)"),
        (dict(Ta=np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))), TypeError, "T_world_a: expected float64"),
        (dict(Ta=np.tile(np.eye(4), (2, 1, 1)).transpose(0, 2, 1)), TypeError, "C-contiguous"),
        (dict(Ta=np.full((2, 4, 4), np.nan)), ValueError, "finite"),
        (dict(cut=np.ones(3)), ValueError, r"cutoff: expected shape \(2,\)"),
        (dict(cut=np.array([1.0, -1.0])), ValueError, r"cutoff\[1\]: expected a number >= 0"),
        (dict(cut=np.array([np.nan, 1.0])), ValueError, r"cutoff\[0\]"),
        (dict(hints=np.full((2, 2), -1, dtype=np.int32)), TypeError, "hints: expected int64"),
        (dict(hints=np.full((2, 3), -1, dtype=np.int64)), ValueError, r"hints: expected shape \(2, 2\)"),
        (dict(out=np.empty((2, 10))), ValueError, r"out: expected shape \(2, 11\)"),
        (dict(out=np.empty((2, 11), dtype=np.float32)), TypeError, "out: expected float64"),
        (dict(out=[[0.0] * 11] * 2), TypeError, "out: expected a C-contiguous writable"),
    ],
)
def test_query_rejects_bad_input(kw, exc, msg):
    with pytest.raises(exc, match=msg):
        _call(**kw)


def test_query_rejects_readonly_outputs():
    for name in ("hints", "out"):
        g = _good()
        g[name].flags.writeable = False
        with pytest.raises(TypeError, match=f"{name}: expected a C-contiguous writable"):
            _call(**{name: g[name]})


def test_uninitialised_tree_rejected():
    t = _native.Tree.__new__(_native.Tree)
    with pytest.raises(TypeError, match="initialised"):
        _call(trees_a=[t, t])


# ---------------------------------------------------------------- methods.fast and the engine
def test_fast_distances_matches_brute():
    from clearance.server.engine.cloud import Cloud
    from clearance.server.engine.methods import brute

    rng = np.random.default_rng(13)
    clouds = [Cloud(f"c{i}", rng.normal(size=(int(rng.integers(1, 400)), 3))) for i in range(4)]
    ca, cb = [clouds[0], clouds[1], clouds[2]], [clouds[3], clouds[3], clouds[0]]
    Ta = np.stack([pose(k, rng.normal(size=3)) for k in range(3)])
    Tb = np.stack([pose(k + 10, rng.normal(size=3)) for k in range(3)])
    cut = np.array([math.inf, 0.3, 5.0])
    hints = np.full((3, 2), -1, dtype=np.int64)
    out = fast.distances(ca, cb, Ta, Tb, cut, hints)
    ref = brute.distances(ca, cb, Ta, Tb, cut)
    for k in range(3):
        if math.isfinite(ref[k, 0]):
            assert abs(out[k, 0] - ref[k, 0]) <= TOL
        else:
            assert math.isinf(out[k, 0]) and cut[k] < out[k, 1] <= ref[k, 1] + TOL
    # the tree is built once per cloud and cached
    assert fast.tree_of(clouds[3]) is fast.tree_of(clouds[3])
    # lists instead of arrays and no hints (or the other methods' range_m) also work
    out2 = fast.distances(ca, cb, Ta.tolist(), Tb, list(cut), 1.0)
    np.testing.assert_array_equal(np.isinf(out2[:, 0]), np.isinf(out[:, 0]))
    with pytest.raises(ValueError, match="T_world_a"):
        fast.distances(ca, cb, Ta[:2], Tb, cut, hints)


def test_engine_fast_equals_brute():
    from clearance.server.engine import DistanceEngine

    rng = np.random.default_rng(14)
    eng = DistanceEngine(range_m=1.0)
    floor = _grid(-1.0, 1.0, 0.04)
    eng.put_cloud("env", np.vstack([floor, rng.uniform(0.2, 0.5, (300, 3))]))
    eng.put_cloud("grabber", rng.uniform(-0.1, 0.1, (500, 3)), frame="grabber")
    eng.put_cloud("link", rng.uniform(-0.05, 0.05, (300, 3)) * (1, 1, 8), frame="link")
    eng.set_pairs([("grabber", "env", 0.1), ("link", "env", 0.1), ("grabber", "link", 0.1)])
    for k in range(25):
        Tg = pose(None, (0.02 * k - 0.2, 0.0, 0.9 - 0.04 * k))
        Tg[:3, :3] = Rotation.from_euler("zyx", [0.1 * k, 0.02, 0.0]).as_matrix()
        Tl = pose(k, (-0.3, 0.1 * math.sin(k), 0.6))
        poses = {"grabber": Tg, "link": Tl}
        for exact_ in (False, True):
            rf = eng.query(poses, method="fast", exact=exact_)
            rb = eng.query(poses, method="brute", exact=exact_)
            for pf, pb in zip(rf.pairs, rb.pairs):
                assert (pf.a, pf.b) == (pb.a, pb.b)
                if math.isfinite(pb.distance_m):
                    assert abs(pf.distance_m - pb.distance_m) <= TOL
                    assert abs(np.linalg.norm(pf.point_a_world - pf.point_b_world) - pf.distance_m) <= 1e-12
                    assert pf.within_margin == pb.within_margin
                else:
                    assert pf.clear and eng.range_m < pf.lower_bound_m <= pb.lower_bound_m + TOL


def test_the_compiled_pose_check_agrees_with_check_pose():
    """Two rigid-transform checks (the engine's batched C pass, proto's check_pose at the boundary) are one rule."""
    from clearance.proto.checks import MAX_COORD_M, ORTHONORMAL_TOL, check_pose
    from clearance.proto.errors import InvalidInput

    rng = np.random.default_rng(5)
    cases = []
    for _ in range(400):
        T = random_pose(rng, 2.0)
        kind = rng.integers(0, 8)
        if kind == 1:
            T[:3, :3] *= 1.0 + rng.choice([-1, 1]) * rng.choice([0.2e-6, 0.8e-6, 2e-6, 1e-3])  # around the tolerance
        elif kind == 2:
            T[rng.integers(0, 4), rng.integers(0, 4)] = rng.choice([np.nan, np.inf, -np.inf])
        elif kind == 3:
            T[3, rng.integers(0, 4)] += rng.choice([1e-13, 1e-11, 1.0])
        elif kind == 4:
            T[:3, 0] *= -1.0  # a reflection: det -1
        elif kind == 5:
            T[rng.integers(0, 3), 3] = rng.choice([0.999999, 1.000001]) * MAX_COORD_M
        cases.append(T)
    bad_c = bad_py = 0
    for T in cases:
        c_bad = _native.check_rigid(np.ascontiguousarray(T[None]), 1, ORTHONORMAL_TOL, MAX_COORD_M) == 0
        try:
            check_pose(T)
            py_bad = False
        except InvalidInput:
            py_bad = True
        assert c_bad == py_bad, T
        bad_c += c_bad
        bad_py += py_bad
    assert 100 < bad_c < 350  # both kinds of case were there


# ---------------------------------------------------------------- KinTree
def _random_tree(rng, n: int = 12, dof: int = 5):
    """A random tree in topological order: types, origins, unit axes, q indices with multipliers and offsets."""
    parent = [-1] + [int(rng.integers(0, i)) for i in range(1, n)]
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        T[i, :3, 3] = rng.uniform(-0.5, 0.5, 3)
    jtype = [0] + [int(rng.integers(0, 3)) for _ in range(1, n)]
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    qidx = [-1 if t == 0 else int(rng.integers(0, dof)) for t in jtype]
    mult = rng.uniform(-2, 2, n)
    off = rng.uniform(-0.3, 0.3, n)
    lower, upper = -rng.uniform(1, 3, dof), rng.uniform(1, 3, dof)
    return parent, T, jtype, axis, qidx, mult, off, lower, upper


def _kintree(parent, T, jtype, axis, qidx, mult, off, lower, upper):
    return _native.KinTree(list(parent), T.reshape(-1).tolist(), list(jtype), axis.reshape(-1).tolist(), list(qidx),
                           mult.tolist(), off.tolist(), lower.tolist(), upper.tolist())


def test_kintree_frames_equal_the_composition_in_numpy():
    """F[i] = F[parent[i]] T[i] M_i(mult q[qidx] + off): written out here with scipy's rotation vectors."""
    rng = np.random.default_rng(16)
    for _ in range(20):
        parent, T, jtype, axis, qidx, mult, off, lower, upper = spec = _random_tree(rng)
        kt = _kintree(*spec)
        assert (kt.n_links, kt.dof) == (len(parent), len(lower))
        Q = rng.uniform(lower, upper, size=(10, len(lower)))
        batch = np.frombuffer(kt.frames_batch(Q), dtype=np.float64).reshape(10, len(parent), 4, 4)
        for b, q in enumerate(Q):
            ref = np.empty((len(parent), 4, 4))
            for i in range(len(parent)):
                v = mult[i] * q[qidx[i]] + off[i] if qidx[i] >= 0 else 0.0
                M = np.eye(4)
                if jtype[i] == 1:
                    M[:3, :3] = Rotation.from_rotvec(axis[i] * v).as_matrix()
                elif jtype[i] == 2:
                    M[:3, 3] = axis[i] * v
                ref[i] = (ref[parent[i]] if i else np.eye(4)) @ T[i] @ M
            one = np.frombuffer(kt.frames(q.tolist()), dtype=np.float64).reshape(-1, 4, 4)
            np.testing.assert_allclose(one, ref, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(batch[b], one)  # the batch is the same computation, bit for bit


@pytest.mark.parametrize("edit, exc, msg", [
    (lambda a: a.__setitem__(0, [0] + a[0][1:]), ValueError, r"parent\[0\]: expected -1"),
    (lambda a: a.__setitem__(0, [-1, 2, 0]), ValueError, r"parent\[1\]: expected an earlier link"),
    (lambda a: a.__setitem__(4, [-1, -1, 0]), ValueError, r"q_index\[1\]: expected -1 exactly for fixed joints"),
    (lambda a: a.__setitem__(4, [-1, 0, 5]), ValueError, r"q_index\[2\]: expected an integer in \[-1, 1\)"),
    (lambda a: a.__setitem__(3, [1.0, 0, 0] * 2 + [0, 0, 2.0]), ValueError, r"link 2: expected a unit axis"),
    (lambda a: a.__setitem__(1, a[1][:-1]), ValueError, r"T_parent_origin: expected 48 numbers, got 47"),
    (lambda a: a.__setitem__(1, a[1][:15] + [2.0] + a[1][16:]), ValueError, r"T_parent_origin\[0\].*last row"),
    (lambda a: a.__setitem__(7, [2.0]), ValueError, r"joint 0: expected lower <= upper"),
    (lambda a: a.__setitem__(2, [0, 1, 3]), ValueError, r"joint_type\[2\]"),
    (lambda a: a.__setitem__(5, ["x", 1, 1]), TypeError, "must be real number"),
])
def test_kintree_rejects_bad_arrays(edit, exc, msg):
    eye = np.eye(4).reshape(-1).tolist()
    args = [[-1, 0, 1], eye * 3, [0, 1, 2], [1.0, 0, 0] * 3, [-1, 0, 0], [1.0] * 3, [0.0] * 3, [-1.0], [1.0]]
    _native.KinTree(*args)  # valid
    edit(args)
    with pytest.raises(exc, match=msg):
        _native.KinTree(*args)


def test_kintree_frames_check_their_input():
    kt = _native.KinTree([-1, 0], np.eye(4).reshape(-1).tolist() * 2, [0, 1], [0, 0, 1.0] * 2, [-1, 0], [1.0, 1.0],
                         [0.0, 0.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match="expected 1 numbers"):
        kt.frames([0.1, 0.2])
    for bad in (np.zeros((3, 2)), np.zeros(3), np.zeros((3, 1), dtype=np.float32)):
        with pytest.raises(ValueError, match=r"Q: expected float64 of shape \(B, 1\)"):
            kt.frames_batch(bad)
    with pytest.raises(ValueError, match="not C-contiguous"):
        kt.frames_batch(np.zeros((4, 1))[::2])
    assert len(kt.frames_batch(np.zeros((0, 1)))) == 0
    with pytest.raises(RuntimeError, match="not initialised"):
        _native.KinTree.__new__(_native.KinTree).frames([0.0])


def test_set_tree_robot_checks_its_arguments():
    t = _native.Tree(np.zeros((1, 3)))
    hints = np.full((1, 2), -1, dtype=np.int64)
    kt = _native.KinTree([-1, 0], np.eye(4).reshape(-1).tolist() * 2, [0, 1], [0, 0, 1.0] * 2, [-1, 0], [1.0, 1.0],
                         [0.0, 0.0], [-1.0], [1.0])

    def plan():
        return _native.WirePlan(("a",), (), [t], [t], [0], [1], [1.0], hints, [0.1], ["a"], ["b"], 0, "fast", 1e-6, 1e6)

    with pytest.raises(ValueError, match=r"sources\[0\]: expected a link 0..1, got 2"):
        plan().set_tree_robot("r", kt, [2], 1e-9)
    with pytest.raises(ValueError, match="sources: expected 1"):
        plan().set_tree_robot("r", kt, [0, 1], 1e-9)
    with pytest.raises(TypeError):
        plan().set_tree_robot("r", "not a tree", [1], 1e-9)
    w = plan()
    w.set_tree_robot("r", kt, [1], 1e-9)
    assert w.robot == "r"
    with pytest.raises(RuntimeError, match="without a robot"):
        w.set_tree_robot("r", kt, [1], 1e-9)
