"""The paper's method (Table I), faithfully: EOBBs, SAT, overlap boxes, octree range query.

Per pair: pose each cloud's enlarged AABB as an EOBB (step 5), intersect the
two with the 15-axis separating axis test (step 6), bound the part of each box
that lies inside the other and express it in that cloud's local frame (steps
7-8), range-query each cloud's octree with it (step 9), pose the found points
(step 10) and find their shortest distance with a KD-tree of one subset queried
by the other (step 11; never an |A| x |B| loop).

Exact for every pair whose distance is <= the extension delta (= the engine
range): the closest pair, if d <= delta apart, lies in both enlarged boxes,
hence in their overlap and in the boxes queried (the README gives the
argument in full). Beyond it the pair is
clear, with the proven lower bound: 2 delta when the EOBBs are separated (the
tight boxes are then more than 2 delta apart), delta otherwise.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from clearance.server.engine.boxes import eobb, obbs_intersect, overlap_box_local
from clearance.server.engine.methods.common import empty_rows, to_world, write_row
from clearance.server.engine.octree import Octree


def _octree(cloud) -> Octree:
    return cloud.index("octree", Octree.build)


def pair_distance(ca, cb, Ta: np.ndarray, Tb: np.ndarray, delta_m: float, out_row: np.ndarray) -> None:
    """Table I for one pair; writes a result row (see methods/__init__)."""
    box_a = eobb(ca.box_min_local, ca.box_max_local, delta_m, Ta)
    box_b = eobb(cb.box_min_local, cb.box_max_local, delta_m, Tb)
    if not obbs_intersect(*box_a, *box_b):
        out_row[1] = 2.0 * delta_m
        return
    idx = []
    for cloud, mine, other in ((ca, box_a, box_b), (cb, box_b, box_a)):
        lo, hi = overlap_box_local(*mine, *other)
        if (lo > hi).any():
            return  # the conservative overlap is empty on some axis: no risk
        centre_local = 0.5 * (cloud.box_min_local + cloud.box_max_local)
        found = _octree(cloud).query_box(centre_local + lo, centre_local + hi)
        if found.size == 0:
            return
        idx.append(found)
    pa = to_world(Ta, ca.points_local[idx[0]])
    pb = to_world(Tb, cb.points_local[idx[1]])
    # Index the larger subset, query with the smaller one.
    swap = len(pa) < len(pb)
    big, small = (pa, pb) if swap else (pb, pa)
    d, j = cKDTree(big).query(small, k=1, distance_upper_bound=delta_m * (1.0 + 1e-12) + 1e-12)
    i = int(np.argmin(d))
    if not np.isfinite(d[i]):
        return
    if swap:
        write_row(out_row, pa[int(j[i])], pb[i])
    else:
        write_row(out_row, pa[i], pb[int(j[i])])
    if out_row[0] > delta_m:  # found points, but farther than the method can vouch for
        out_row[:] = empty_rows(1, np.array([delta_m]))[0]


def distances(clouds_a, clouds_b, T_world_a, T_world_b, cutoff, range_m) -> np.ndarray:
    """Table I for every pair; the extension delta is the engine range."""
    out = empty_rows(len(clouds_a), np.full(len(clouds_a), range_m))
    for k, (ca, cb) in enumerate(zip(clouds_a, clouds_b)):
        pair_distance(ca, cb, T_world_a[k], T_world_b[k], range_m, out[k])
    return out
