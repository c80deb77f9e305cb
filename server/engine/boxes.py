"""Oriented boxes for the paper's Table I: EOBBs, the separating axis test, overlap boxes.

An OBB here is (centre_world (3,), R_world_box (3, 3) whose columns are the box
axes, half_m (3,) half extents in metres). A cloud's EOBB is its local tight AABB
enlarged by the extension on every side, posed by T_world_local.
"""
from __future__ import annotations

import numpy as np

#: Added to |R| entries in the SAT: with (nearly) parallel edges the cross-product
#: axes degenerate to ~0 and rounding could report a false separation.
_SAT_EPS = 1e-9


def eobb(box_min_local: np.ndarray, box_max_local: np.ndarray, extension_m: float, T_world_local: np.ndarray):
    """The extended oriented bounding box (step 5): (centre_world, R_world_box, half_m)."""
    centre_local = 0.5 * (box_min_local + box_max_local)
    half = 0.5 * (box_max_local - box_min_local) + extension_m
    R = T_world_local[:3, :3]
    return R @ centre_local + T_world_local[:3, 3], R, half


def obbs_intersect(ca, Ra, ha, cb, Rb, hb) -> bool:
    """Separating axis test of two OBBs over all 15 axes (step 6).

    3 face axes of a, 3 of b and the 9 edge cross products (Gottschalk et al.,
    "OBBTree", 1996). True when no axis separates them (touching counts as
    intersecting).
    """
    R = Ra.T @ Rb  # b's axes in a's frame
    t = Ra.T @ (cb - ca)  # b's centre in a's frame
    absR = np.abs(R) + _SAT_EPS
    # a's face axes
    if np.any(np.abs(t) > ha + absR @ hb):
        return False
    # b's face axes
    if np.any(np.abs(t @ R) > absR.T @ ha + hb):
        return False
    # edge-edge axes A_i x B_j
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = ha[i1] * absR[i2, j] + ha[i2] * absR[i1, j]
            rb = hb[j1] * absR[i, j2] + hb[j2] * absR[i, j1]
            if abs(t[i2] * R[i1, j] - t[i1] * R[i2, j]) > ra + rb:
                return False
    return True


def overlap_box_local(ca, Ra, ha, cb, Rb, hb) -> tuple[np.ndarray, np.ndarray]:
    """The part of box a that lies within box b, as an AABB in a's box frame.

    Steps 7-8 of Table I: b's OBB expressed in a's axes is bounded by an AABB of
    half extents |R| hb; intersecting that with a's own extents gives a box that
    contains a ∩ b (conservative, as the exactness argument allows). Returned as
    (lo, hi) offsets from a's centre along a's axes; lo > hi on some axis means empty.
    """
    R = Ra.T @ Rb
    t = Ra.T @ (cb - ca)
    ext = np.abs(R) @ hb
    lo = np.maximum(-ha, t - ext)
    hi = np.minimum(ha, t + ext)
    return lo, hi
