"""A point octree with axis-aligned box range queries (the paper's Table I, step 2 and 9).

Built once per cloud in its local frame. Points are sorted along a Morton
(Z-order) curve so that every node owns one contiguous range of the sorted
points; a range query visits only nodes whose tight bounds overlap the box,
takes whole ranges of nodes that lie inside it, and tests single points only in
leaves that straddle its boundary.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Grid bits per axis for the Morton codes (depth limit of the tree).
_BITS = 10


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits (for 3-D Morton codes)."""
    v = v.astype(np.uint64) & np.uint64(0x3FF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
    return v


@dataclass(frozen=True, eq=False)
class Octree:
    """Octree over points_local (n, 3), metres, in the cloud's local frame.

    order : (n,) int64, original index of each sorted point.
    points_sorted : (n, 3) the points in Morton order.
    node_lo, node_hi : (k, 3) tight bounds of each node's points.
    node_start, node_end : (k,) its range in the sorted points.
    node_child : (k, 8) child node ids, -1 where absent (all -1: a leaf).
    """

    order: np.ndarray
    points_sorted: np.ndarray
    node_lo: np.ndarray
    node_hi: np.ndarray
    node_start: np.ndarray
    node_end: np.ndarray
    node_child: np.ndarray

    @classmethod
    def build(cls, points_local: np.ndarray, leaf_size: int = 16) -> "Octree":
        pts = np.asarray(points_local, dtype=np.float64)
        lo = pts.min(axis=0)
        span = float((pts.max(axis=0) - lo).max()) or 1.0
        cells = np.minimum(((pts - lo) / span * (1 << _BITS)).astype(np.int64), (1 << _BITS) - 1)
        codes = (_spread_bits(cells[:, 0]) << np.uint64(2)) | (_spread_bits(cells[:, 1]) << np.uint64(1)) | _spread_bits(cells[:, 2])
        order = np.argsort(codes, kind="stable")
        codes = codes[order]
        sorted_pts = np.ascontiguousarray(pts[order])

        starts: list[int] = []
        ends: list[int] = []
        children: list[list[int]] = []
        # Explicit stack of (node id, start, end, depth); a node covers codes
        # [prefix << s, (prefix + 1) << s) with s = 3 * (_BITS - depth).
        starts.append(0)
        ends.append(len(pts))
        children.append([-1] * 8)
        stack = [(0, 0, len(pts), 0)]
        while stack:
            node, s, e, depth = stack.pop()
            if e - s <= leaf_size or depth == _BITS:
                continue
            shift = np.uint64(3 * (_BITS - depth - 1))
            child_code = (codes[s:e] >> shift) & np.uint64(7)
            bounds = s + np.searchsorted(child_code, np.arange(9, dtype=np.uint64))
            for octant in range(8):
                cs, ce = int(bounds[octant]), int(bounds[octant + 1])
                if ce > cs:
                    cid = len(starts)
                    starts.append(cs)
                    ends.append(ce)
                    children.append([-1] * 8)
                    children[node][octant] = cid
                    stack.append((cid, cs, ce, depth + 1))
        node_start = np.asarray(starts, dtype=np.int64)
        node_end = np.asarray(ends, dtype=np.int64)
        node_lo = np.empty((len(starts), 3))
        node_hi = np.empty((len(starts), 3))
        for k, (s, e) in enumerate(zip(starts, ends)):
            node_lo[k] = sorted_pts[s:e].min(axis=0)
            node_hi[k] = sorted_pts[s:e].max(axis=0)
        return cls(order, sorted_pts, node_lo, node_hi, node_start, node_end, np.asarray(children, dtype=np.int64))

    @property
    def node_count(self) -> int:
        return int(self.node_start.shape[0])

    def query_box(self, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
        """Original indices of the points inside [box_lo, box_hi] (local frame, inclusive)."""
        lo_n, hi_n, child = self.node_lo, self.node_hi, self.node_child
        ranges: list[tuple[int, int]] = []
        partial: list[np.ndarray] = []
        stack = [0]
        while stack:
            k = stack.pop()
            if (lo_n[k] > box_hi).any() or (hi_n[k] < box_lo).any():
                continue  # disjoint
            s, e = int(self.node_start[k]), int(self.node_end[k])
            if (lo_n[k] >= box_lo).all() and (hi_n[k] <= box_hi).all():
                ranges.append((s, e))  # wholly inside: take the range untested
                continue
            kids = child[k][child[k] >= 0]
            if kids.size:
                stack.extend(kids.tolist())
            else:
                p = self.points_sorted[s:e]
                inside = ((p >= box_lo) & (p <= box_hi)).all(axis=1)
                partial.append(s + np.flatnonzero(inside))
        parts = [np.arange(s, e) for s, e in ranges] + partial
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return self.order[np.concatenate(parts)]
