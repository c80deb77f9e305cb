"""python-fcl BVH distance over the same clouds: the comparison baseline.

Each cloud becomes a BVHModel of degenerate triangles (p, p, p), so FCL's
triangle-triangle distance is the exact point-to-point distance.
"""
from __future__ import annotations

import fcl
import numpy as np

from clearance.server.engine.methods.common import empty_rows, write_row


def build_model(points_local: np.ndarray) -> fcl.BVHModel:
    n = len(points_local)
    model = fcl.BVHModel()
    model.beginModel(n, n)
    model.addSubModel(points_local, np.repeat(np.arange(n, dtype=np.int64)[:, None], 3, axis=1))
    model.endModel()
    return model


def _model(cloud) -> fcl.BVHModel:
    return cloud.index("fcl", build_model)


def distances(clouds_a, clouds_b, T_world_a, T_world_b, cutoff, range_m=None) -> np.ndarray:
    out = empty_rows(len(clouds_a), cutoff)
    request = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=False)
    for k, (ca, cb) in enumerate(zip(clouds_a, clouds_b)):
        oa = fcl.CollisionObject(_model(ca), fcl.Transform(T_world_a[k][:3, :3], T_world_a[k][:3, 3]))
        ob = fcl.CollisionObject(_model(cb), fcl.Transform(T_world_b[k][:3, :3], T_world_b[k][:3, 3]))
        result = fcl.DistanceResult()
        d = fcl.distance(oa, ob, request, result)
        if d <= cutoff[k]:
            write_row(out[k], np.asarray(result.nearest_points[0], float), np.asarray(result.nearest_points[1], float))
        else:
            out[k, 1] = d
    return out
