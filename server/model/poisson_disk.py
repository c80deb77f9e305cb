"""Even surface sampling with two guarantees: no two points closer than the spacing d, no gap wider than 1.1 d.

``poisson_disk_surface(triangles, d)`` returns points on the triangles such that

- every two points are at least ``d`` apart (a Poisson-disk set), and
- every point of the surface lies within ``(1 + fill) d`` of a point (``fill`` = 0.1
  by default: the covering radius is at most 1.1 d),

both by construction, not by luck of the draw:

1. *Greedy dart throwing*: dense area-weighted random candidates (``oversample / d²``
   per m²) are visited in random order; one is kept unless a kept point lies within
   d. This gives the even, blue-noise look; by itself it leaves rare holes (about
   1.1-1.2 d measured on the iiwa's meshes), because the candidates do not cover
   the surface exactly.
2. *Certified fill*: a triangle is done when ``r + δ(c) <= (1 + fill) d``, with c
   its centroid, r the distance from c to its farthest vertex (every point of the
   triangle lies within r of c) and δ(c) the distance from c to the nearest kept
   point. A triangle not yet done is split in two at the midpoint of its longest
   edge, down to ``r <= fill * d``; each such small triangle's centroid farther than d from
   every kept point is added (greedily, so the spacing d still holds), after
   which every centroid is within d of a point and every triangle's bound holds.

The count is about ``0.6 A / d²`` for area A. Reproducible: the same triangles,
spacing and seed give the same points.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput

#: Candidates per d² of area for the dart throwing (stage 1).
OVERSAMPLE = 20
#: The covering radius is at most (1 + FILL) * spacing.
FILL = 0.1


def triangle_areas(tri: np.ndarray) -> np.ndarray:
    """(m,) areas of triangles (m, 3, 3)."""
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def sample_triangles(tri: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniform over the area of triangles (m, 3, 3)."""
    area = triangle_areas(tri)
    cdf = np.cumsum(area)
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(tri) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0  # fold the unit square onto the triangle
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    t = tri[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def _dart_throwing(candidates: np.ndarray, spacing: float) -> np.ndarray:
    tree = cKDTree(candidates)
    alive = np.ones(len(candidates), dtype=bool)
    keep = []
    for i in range(len(candidates)):
        if alive[i]:
            keep.append(i)
            alive[tree.query_ball_point(candidates[i], spacing)] = False
    return candidates[keep]


def _bisect(tri: np.ndarray) -> np.ndarray:
    """Split each triangle in two at the midpoint of its longest edge (thin triangles do not stay thin)."""
    edge = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2)  # edge k runs from vertex k to k + 1
    k = np.argmax(edge, axis=1)
    t = tri[np.arange(len(tri))[:, None], (np.arange(3)[None, :] + k[:, None]) % 3]  # longest edge first
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    m = (a + b) / 2.0
    return np.concatenate([np.stack((a, m, c), axis=1), np.stack((m, b, c), axis=1)])


def _fill_holes(tri: np.ndarray, points: np.ndarray, spacing: float, fill: float) -> np.ndarray:
    """Add points until the certified covering bound (1 + fill) * spacing holds on every triangle."""
    bound = (1.0 + fill) * spacing
    tree = cKDTree(points)
    holes = []
    todo = tri
    while len(todo):
        centre = todo.mean(axis=1)
        reach = np.linalg.norm(todo - centre[:, None, :], axis=2).max(axis=1)  # every point of the triangle is this near its centre
        # beyond the bound the exact distance does not matter (inf: the triangle stays open)
        delta = tree.query(centre, distance_upper_bound=bound)[0]
        open_ = reach + delta > bound
        leaf = open_ & (reach <= fill * spacing)
        holes.append(centre[leaf & (delta > spacing)])
        todo = _bisect(todo[open_ & ~leaf])
    holes = np.concatenate(holes)
    if not len(holes):
        return points
    # each added centre is > spacing from every kept point and from the others: the spacing holds, and
    # every leaf centre is now within spacing of a point, so reach + delta <= fill * spacing + spacing
    return np.concatenate([points, _dart_throwing(holes, spacing)])


def poisson_disk_surface(
    triangles: np.ndarray, spacing_m: float, *, seed: int = 0, oversample: float = OVERSAMPLE, fill: float = FILL
) -> np.ndarray:
    """(k, 3) points on triangles (m, 3, 3): pairwise >= spacing_m apart, covering radius <= (1 + fill) spacing_m.

    Frame and units are those of the triangles. seed fixes the result.
    """
    if not (isinstance(spacing_m, (int, float)) and math.isfinite(spacing_m) and spacing_m > 0.0):
        raise InvalidInput(f"spacing_m: expected a positive number of metres, got {spacing_m!r}")
    if not 0.0 < fill <= 1.0:
        raise InvalidInput(f"fill: expected a number in (0, 1], got {fill!r}")
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3) or not np.isfinite(tri).all():
        raise InvalidInput(f"triangles: expected a finite (m, 3, 3) array, got shape {tri.shape}")
    area = triangle_areas(tri)
    tri = tri[area > 0.0]
    total = float(area.sum())
    if not len(tri) or not total > 0.0:
        raise InvalidInput("triangles: no surface to sample (no triangle has an area)")
    rng = np.random.default_rng(seed)
    n = math.ceil(oversample * total / spacing_m**2) + 16
    points = _dart_throwing(sample_triangles(tri, n, rng), spacing_m)
    return np.ascontiguousarray(_fill_holes(tri, points, float(spacing_m), fill))
