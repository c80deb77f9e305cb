"""The minimum-spacing downsample (server/native/spacing.c) against a brute-force sequential greedy, both grids."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clearance.proto.errors import InvalidInput
from clearance.server.scan.cloudproc import SpacingFilter, downsample_indices


def greedy_oracle(points: np.ndarray, s: float, prior: np.ndarray | None = None) -> np.ndarray:
    """Indices kept by the sequential greedy in input order: each point against every point kept before (no grid)."""
    kept = [] if prior is None else list(prior)
    out = []
    for i, p in enumerate(points):
        if not kept or np.min(np.sum((np.asarray(kept) - p) ** 2, axis=1)) >= s * s:
            kept.append(p)
            out.append(i)
    return np.asarray(out, dtype=np.int64)


def _clouds(rng: np.random.Generator) -> dict[str, np.ndarray]:
    u, v = np.meshgrid(np.arange(40), np.arange(30))
    return {
        "uniform": rng.uniform(-0.3, 0.3, (1500, 3)),
        "scan_rows": np.c_[u.ravel() * 0.004, v.ravel() * 0.004, rng.normal(0, 0.003, u.size)],
        "clusters": np.concatenate([c + rng.normal(0, 0.01, (150, 3)) for c in rng.uniform(-1, 1, (6, 3))]),
        "duplicates": np.repeat(rng.uniform(0, 0.2, (200, 3)), 3, axis=0),
        # far apart: the bounding box holds too many cells for the dense grid (the hash table's case)
        "far_apart": np.concatenate([rng.uniform(-0.1, 0.1, (400, 3)), rng.uniform(-0.1, 0.1, (400, 3)) + 1e4]),
        "negative_and_on_cell_borders": np.round(rng.uniform(-0.3, 0.3, (1200, 3)) / 0.03) * 0.03
        + rng.choice([0.0, 1e-12, -1e-12], (1200, 3)),
    }


@pytest.mark.parametrize("s", [0.01, 0.03, 0.1])
def test_the_kernel_is_the_sequential_greedy_point_for_point(s):
    # both grids: at 0.1 m every cloud but far_apart fits the dense one (<= 32 cells a point); at 0.01 m the
    # uniform and the clustered clouds' boxes hold too many cells and take the hash table
    for name, pts in _clouds(np.random.default_rng(5)).items():
        got = downsample_indices(pts, s)
        np.testing.assert_array_equal(got, greedy_oracle(pts, s), err_msg=name)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 300), st.floats(0.005, 0.5), st.integers(0, 2**31 - 1), st.floats(0.01, 3.0))
def test_the_greedy_property(n, s, seed, scale):
    pts = np.random.default_rng(seed).normal(scale=scale, size=(n, 3))
    np.testing.assert_array_equal(downsample_indices(pts, s), greedy_oracle(pts, s))


def test_batches_are_greedy_against_everything_kept_before():
    rng = np.random.default_rng(9)
    batches = [rng.uniform(-0.3, 0.3, (k, 3)) for k in (1, 50, 400, 7, 900)]
    f = SpacingFilter(0.05)
    prior = np.zeros((0, 3))
    for b in batches:
        new = f.add(b)
        want = b[greedy_oracle(b, 0.05, prior)]
        np.testing.assert_array_equal(new, want)
        prior = np.concatenate([prior, want])
    np.testing.assert_array_equal(f.points(), prior)


def test_a_line_packs_one_point_per_spacing():
    pts = np.c_[np.linspace(0, 3, 30001), np.zeros(30001), np.zeros(30001)]  # 0.1 mm apart
    kept = pts[downsample_indices(pts, 0.03)]
    gaps = np.diff(kept[:, 0])  # the greedy takes the first point at or past one spacing from the last kept
    assert gaps.min() >= 0.03 and gaps.max() <= 0.03 + 1.01e-4
    assert len(kept) == 100  # 3 m / (3 cm + up to a 0.1 mm step)


def test_coordinates_it_cannot_grid_are_refused_with_the_point():
    with pytest.raises(InvalidInput, match=r"expected finite coordinates .* got nan at point 1"):
        downsample_indices(np.array([[0, 0, 0], [0, np.nan, 0]], float), 0.03)
    with pytest.raises(InvalidInput, match=r"got 1e\+09 at point 0"):
        downsample_indices(np.array([[1e9, 0, 0]], float), 0.03)
    assert downsample_indices(np.array([[1e6, -1e6, 3.0]]), 0.001).tolist() == [0]  # the server's extent is fine
    assert downsample_indices(np.zeros((0, 3)), 0.03).shape == (0,)
