"""Brute force (numpy): every point of a against every point of b. The oracle."""
from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from clearance.server.engine.methods.common import empty_rows, to_world, write_row

#: Rows of a processed per block, to bound memory at |block| x |b| doubles.
_BLOCK = 2048


def closest_pair(pa_world: np.ndarray, pb_world: np.ndarray) -> tuple[int, int, float]:
    """Indices (i, j) and distance of the closest pair between two (n, 3) world sets.

    Uses cdist's direct sum of squared differences (not the expanded
    |a|^2 + |b|^2 - 2ab, which loses precision near contact).
    """
    best = (0, 0, np.inf)
    for s in range(0, len(pa_world), _BLOCK):
        d2 = cdist(pa_world[s : s + _BLOCK], pb_world, "sqeuclidean")
        k = int(np.argmin(d2))
        i, j = divmod(k, len(pb_world))
        if d2[i, j] < best[2]:
            best = (s + i, j, float(d2[i, j]))
    return best[0], best[1], float(np.sqrt(best[2]))


def distances(clouds_a, clouds_b, T_world_a, T_world_b, cutoff, range_m=None) -> np.ndarray:
    out = empty_rows(len(clouds_a), cutoff)
    for k, (ca, cb) in enumerate(zip(clouds_a, clouds_b)):
        pa = to_world(T_world_a[k], ca.points_local)
        pb = to_world(T_world_b[k], cb.points_local)
        i, j, d = closest_pair(pa, pb)
        if d <= cutoff[k]:
            write_row(out[k], pa[i], pb[j])
        else:
            out[k, 1] = d  # brute force knows the true distance: the tightest bound
    return out
