"""The benchmarks' poses and environments: seeded, within the limits, near and far as asked."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from clearance.server.bench.trajectories import random_configurations, scaled_environment
from clearance.server.model.kinematics import DEFAULT_CRANE, is_within_limits, link_poses
from clearance.server.model.scenario import environment_grid_cloud, grabber_cloud


@pytest.mark.parametrize("n", [55_000])
def test_scaled_environment(n):
    pts = scaled_environment(n)
    assert abs(len(pts) - n) / n < 0.05
    assert np.hypot(pts[:, 0], pts[:, 1]).min() >= 1.8 - 1e-9


def test_random_configurations():
    Q = random_configurations(DEFAULT_CRANE, 100, seed=5)
    assert Q.shape == (100, 4)
    assert all(is_within_limits(DEFAULT_CRANE, q) for q in Q)
    np.testing.assert_array_equal(Q, random_configurations(DEFAULT_CRANE, 100, seed=5))
    env, g = cKDTree(environment_grid_cloud()), grabber_cloud()
    d = []
    for q in Q:
        T = link_poses(DEFAULT_CRANE, q)["grabber"]
        d.append(env.query(g @ T[:3, :3].T + T[:3, 3])[0].min())
    d = np.array(d)
    assert (d <= 0.03).sum() >= 10  # touching
    assert (d <= 0.5).sum() >= 50  # near
    assert (d > 0.5).sum() >= 20  # far
