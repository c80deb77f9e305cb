"""The compiled dual-tree method (``clearance.server.native._native``): exact, warm-started.

Each cloud gets a bounding-volume tree (box + sphere per node) built once and
cached on the Cloud (``Cloud.index("native", ...)``). A query runs every pair in
one call into C, with the GIL released: branch and bound over node pairs of the
two trees, seeded with the previous closest pair (``hints``) evaluated at the
new poses. Distances are exact (they equal brute force to rounding) up to the
cutoff; beyond it a pair is "clear" with a proven lower bound > cutoff.

``hints`` : (m, 2) int64, read and written in place: original point indices
(i in a, j in b) of each pair's last closest pair, -1 = none. Indices that are
out of range for the cloud are ignored (treated as no hint).
"""
from __future__ import annotations

import numpy as np

from clearance.server.engine.methods.common import N_COLS
from clearance.server.native import _native

#: The Cloud.index kind under which the tree is cached.
INDEX_KIND = "native"
#: Leaf size of the trees by cloud size. Small (robot-part) clouds get small
#: leaves: their tight leaf boxes prune the points of a dense environment one
#: by one, which is where a near-tie case (a link parallel to a 1M-point floor)
#: spends its time: p99 of the 1M-point scaling run 1.1 ms with 16, 0.78 ms
#: with 4; the paper scenario's p99 0.09 -> 0.11 ms. Large clouds keep 16.
SMALL_CLOUD_POINTS = 50_000
LEAF_SIZE_SMALL = 4
LEAF_SIZE = 16

_Tree = _native.Tree
_query_pairs = _native.query_pairs
_empty = np.empty
_full = np.full
_int64 = np.int64
_f64 = np.float64


def build_tree(points: np.ndarray, leaf_size: int | None = None) -> _native.Tree:
    """The tree of one (n, 3) float64 C-contiguous point set (local frame)."""
    if leaf_size is None:
        leaf_size = LEAF_SIZE_SMALL if len(points) <= SMALL_CLOUD_POINTS else LEAF_SIZE
    return _Tree(points, leaf_size)


def tree_of(cloud) -> _native.Tree:
    """The cached tree of ``cloud`` (built on first use, thread-safe), carrying the cloud's solid if it has one."""
    solid = getattr(cloud, "solid", None)
    if solid is None:
        return cloud.index(INDEX_KIND, build_tree)

    def build(points: np.ndarray) -> _native.Tree:
        tree = build_tree(points)
        tree.set_solid(solid.parts, solid.planes)
        return tree

    return cloud.index(INDEX_KIND, build)


def _c64(x) -> np.ndarray:
    # Fast path: the engine already passes C-contiguous float64 arrays.
    if type(x) is np.ndarray and x.dtype == _f64 and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(x, dtype=_f64)


def prepare(clouds_a, clouds_b) -> tuple[list, list]:
    """The tree lists of a fixed pair selection (the engine caches them per plan)."""
    return [tree_of(c) for c in clouds_a], [tree_of(c) for c in clouds_b]


def distances_prepared(trees, T_world_a, T_world_b, cutoff, hints) -> np.ndarray:
    """``distances`` for trees from ``prepare`` and engine-made C-contiguous float64 arrays."""
    out = _empty((len(trees[0]), N_COLS))
    _query_pairs(trees[0], trees[1], T_world_a, T_world_b, cutoff, hints, out)
    return out


def distances(clouds_a, clouds_b, T_world_a, T_world_b, cutoff, hints=None, *rest) -> np.ndarray:
    """(m, 11) result rows (see ``methods/__init__``); updates ``hints`` in place.

    hints : (m, 2) int64 C-contiguous warm starts, or None (no warm start); a
        non-array here (the range_m the other methods take) also means none.
    """
    m = len(clouds_a)
    trees_a = [tree_of(c) for c in clouds_a]
    trees_b = [tree_of(c) for c in clouds_b]
    if type(hints) is not np.ndarray:
        # None, or the range_m float the other methods take in this position
        hints = _full((m, 2), -1, dtype=_int64)
    out = _empty((m, N_COLS))
    try:  # the engine passes C-contiguous float64 arrays: no conversion
        _query_pairs(trees_a, trees_b, T_world_a, T_world_b, cutoff, hints, out)
    except (TypeError, ValueError):
        # lists, other dtypes, non-contiguous views; a genuinely bad input
        # raises again with the kernel's message
        _query_pairs(trees_a, trees_b, _c64(T_world_a), _c64(T_world_b), _c64(cutoff), hints, out)
    return out
