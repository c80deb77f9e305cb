"""The arm report's path measures (controller.experiment.arm_report) against brute force."""
from __future__ import annotations

import numpy as np
import pytest

from clearance.controller.experiment.arm_report import path_deviation_m, polyline_distance


def _dense(Q, n=20000):
    t = np.linspace(0.0, 1.0, n)
    seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))]
    s = t * seg[-1]
    return np.column_stack([np.interp(s, seg, Q[:, k]) for k in range(3)])


def test_polyline_distance_equals_dense_sampling():
    rng = np.random.default_rng(0)
    Q = np.cumsum(rng.normal(size=(12, 3)), axis=0)
    P = rng.normal(size=(300, 3)) * 3
    d = polyline_distance(P, Q)
    D = _dense(Q)
    ref = np.array([np.linalg.norm(D - p, axis=1).min() for p in P])
    assert np.all(d <= ref + 1e-12) and np.abs(d - ref).max() < 1e-3


def test_path_deviation_of_a_shifted_path_is_the_shift():
    Q = np.column_stack([np.zeros(50), np.linspace(-0.5, 0.5, 50), np.full(50, 0.3)])
    assert path_deviation_m(Q, Q) == 0.0
    assert path_deviation_m(Q + [0.004, 0.0, 0.0], Q) == pytest.approx(0.004)
    bump = Q.copy()
    bump[25, 0] = 0.01
    assert path_deviation_m(bump, Q) == pytest.approx(0.01)
    # both ways: a path that stops short deviates by the part it leaves out (one-sided it would be 0)
    end = float(np.linalg.norm(Q[-1] - Q[39]))
    assert path_deviation_m(Q[:40], Q) == pytest.approx(end) and path_deviation_m(Q, Q[:40]) == pytest.approx(end)
