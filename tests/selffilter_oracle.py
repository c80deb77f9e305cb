"""Brute force for the self-filter: every point against every piece, no culling, other formulas than the C kernel's.

Containment: the exact distance to a sphere, a solid cylinder or a box (the closest point by clamping), or a hull's
largest plane excess, against the padding. Shadow: the piece's (padded) shape as a convex function f with f <= 0
inside (sphere |y| - R; cylinder max(rho - R, |z| - H); box max(|y_i| - e_i); hull max(n . y - d)); along the segment
from the origin to the point f is convex, so its minimum over the segment comes from a ternary search, and the
segment meets the shape when that minimum is <= 0. ``margin`` says how far each answer is from flipping, so a test
can leave out the points that float rounding may decide either way.
"""
from __future__ import annotations

import numpy as np

from clearance.server.scan.selffilter import BOX, CYLINDER, SPHERE


def _distance(piece, y: np.ndarray) -> np.ndarray:
    """(n,) the signed distance of piece-frame points to the piece (< 0 inside; a hull: its largest plane excess)."""
    inside = _implicit(piece, y, 0.0)
    return np.where(inside < 0, inside, _outside_distance(piece, y))


def _outside_distance(piece, y: np.ndarray) -> np.ndarray:
    """(n,) the distance of piece-frame points to the solid piece, 0 inside (a hull: its largest plane excess)."""
    a, b, c = piece.dims
    if piece.kind == SPHERE:
        return np.maximum(np.linalg.norm(y, axis=1) - a, 0.0)
    if piece.kind == CYLINDER:
        rho = np.hypot(y[:, 0], y[:, 1])
        scale = np.minimum(1.0, a / np.maximum(rho, 1e-300))
        closest = np.c_[y[:, 0] * scale, y[:, 1] * scale, np.clip(y[:, 2], -b, b)]
        return np.linalg.norm(y - closest, axis=1)
    if piece.kind == BOX:
        e = np.array([a, b, c])
        return np.linalg.norm(y - np.clip(y, -e, e), axis=1)
    return (y @ piece.planes[:, :3].T - piece.planes[:, 3]).max(axis=1)


def _implicit(piece, y: np.ndarray, pad: float) -> np.ndarray:
    """(..., ) a convex function of piece-frame points (..., 3), <= 0 inside the padded (superset) shape."""
    a, b, c = piece.dims
    if piece.kind == SPHERE:
        return np.linalg.norm(y, axis=-1) - (a + pad)
    if piece.kind == CYLINDER:
        return np.maximum(np.hypot(y[..., 0], y[..., 1]) - (a + pad), np.abs(y[..., 2]) - (b + pad))
    if piece.kind == BOX:
        return (np.abs(y) - (np.array([a, b, c]) + pad)).max(axis=-1)
    return (y @ piece.planes[:, :3].T - (piece.planes[:, 3] + pad)).max(axis=-1)


def _segment_min(piece, o: np.ndarray, y: np.ndarray, pad: float, iterations: int = 60) -> np.ndarray:
    """(n,) min over t in [0, 1] of the implicit function along o + t (y - o) (ternary search, all points at once)."""
    lo, hi = np.zeros(len(y)), np.ones(len(y))
    d = y - o
    f = lambda t: _implicit(piece, o + t[:, None] * d, pad)  # noqa: E731
    for _ in range(iterations):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = f(m1) <= f(m2)
        hi = np.where(left, m2, hi)
        lo = np.where(left, lo, m1)
    return np.minimum(np.minimum(f(lo), f(np.zeros(len(y)))), f(np.ones(len(y))))


def classify(sf, points_world: np.ndarray, q: np.ndarray, origin_world=None) -> tuple[np.ndarray, np.ndarray]:
    """(codes (n,) uint8 as SelfFilter.classify, margin (n,) how far the deciding answers are from flipping)."""
    F = sf.link_frames(np.asarray(q, float)[None])[0]
    n = len(points_world)
    contained = np.zeros(n, bool)
    shadowed = np.zeros(n, bool)
    margin = np.full(n, np.inf)
    for k, piece in enumerate(sf.pieces):
        T = F[sf.links.index(piece.link)] @ piece.T_link_piece
        R, t = T[:3, :3], T[:3, 3]
        y = (points_world - t) @ R
        pc, ps = sf.pad_of(piece.link)
        dist = _distance(piece, y) - pc
        contained |= dist <= 0
        margin = np.minimum(margin, np.abs(dist))
        if origin_world is None:
            continue
        o = (np.asarray(origin_world, float) - t) @ R
        if _distance(piece, o[None])[0] <= ps:
            continue  # the origin on or in the piece padded by the shadow padding: the kernel leaves the piece out
        fmin = _segment_min(piece, o, y, ps)
        shadowed |= fmin <= 0
        margin = np.minimum(margin, np.abs(fmin))
    codes = np.where(contained, 1, np.where(shadowed, 2, 0)).astype(np.uint8)
    return codes, margin



def distance_to_robot(sf, points_world: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(n,) each point's exact distance to the nearest of the robot's (unpadded) pieces at q, 0 inside; metres."""
    F = sf.link_frames(np.asarray(q, float)[None])[0]
    out = np.full(len(points_world), np.inf)
    for piece in sf.pieces:
        T = F[sf.links.index(piece.link)] @ piece.T_link_piece
        out = np.minimum(out, _outside_distance(piece, (points_world - T[:3, 3]) @ T[:3, :3]))
    return out
