"""The view's colours and its decimation of big clouds (client/view/colors.py, clouds.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.client.view.clouds import decimate, shown_cloud
from clearance.client.view.colors import (
    CLEAR,
    HEIGHT_STOPS,
    ROBOT_PALETTE,
    STATE_RGB,
    WITHIN_2X,
    WITHIN_MARGIN,
    height_colors,
    pair_state,
)


def test_height_colours_run_from_the_lowest_to_the_highest_stop():
    z = np.linspace(-1.0, 3.0, 401)
    c = height_colors(z)
    assert c.dtype == np.uint8 and c.shape == (401, 3)
    np.testing.assert_array_equal(c[0], HEIGHT_STOPS[0])
    np.testing.assert_array_equal(c[-1], HEIGHT_STOPS[-1])
    np.testing.assert_array_equal(c[200], HEIGHT_STOPS[2])  # the middle height: the middle stop
    # continuous: neighbouring heights never jump by more than one stop's step / 100
    steps = np.abs(np.diff(c.astype(int), axis=0)).max()
    assert steps <= np.abs(np.diff(HEIGHT_STOPS, axis=0)).max() / 100 * 4 + 1


def test_height_colours_over_a_given_range_clip_outside_it():
    c = height_colors(np.array([-5.0, 0.0, 1.0, 9.0]), 0.0, 1.0)
    np.testing.assert_array_equal(c[0], c[1])
    np.testing.assert_array_equal(c[2], c[3])
    assert height_colors(np.zeros(0)).shape == (0, 3)
    assert (height_colors(np.full(5, 2.0)) == HEIGHT_STOPS[0]).all()  # a flat cloud: no division by zero


def test_no_state_or_robot_colour_is_near_the_height_map():
    ramp = height_colors(np.linspace(0, 1, 1000)).astype(int)
    for rgb in (*STATE_RGB.values(), *ROBOT_PALETTE):
        assert np.abs(ramp - np.array(rgb)).max(axis=1).min() > 12, rgb


@pytest.mark.parametrize("d, margin, state", [
    (0.05, 0.1, WITHIN_MARGIN), (0.1, 0.1, WITHIN_MARGIN), (0.1000001, 0.1, WITHIN_2X), (0.2, 0.1, WITHIN_2X),
    (0.2000001, 0.1, CLEAR), (math.inf, 0.1, CLEAR), (0.0, 0.0, WITHIN_MARGIN), (1e-9, 0.0, CLEAR)])
def test_pair_states(d, margin, state):
    assert pair_state(d, margin) == state


def test_small_clouds_are_kept_whole_big_ones_decimated_evenly_and_reproducibly():
    rng = np.random.default_rng(0)
    small = rng.normal(size=(1000, 3))
    assert decimate(small, 1000) is small
    big = np.c_[rng.uniform(0, 10, 200_000), rng.uniform(0, 10, 200_000), np.zeros(200_000)]
    d = decimate(big, 20_000)
    assert d.shape == (20_000, 3)
    np.testing.assert_array_equal(d, decimate(big, 20_000))  # the same subset every time
    assert len(np.unique(d, axis=0)) == 20_000  # no point twice
    # even: every 1 m x 1 m cell keeps about a tenth of its points
    counts = np.histogram2d(d[:, 0], d[:, 1], bins=10, range=[[0, 10], [0, 10]])[0]
    assert counts.min() > 150 and counts.max() < 250


def test_shown_clouds_colour_static_clouds_by_height_and_posed_ones_by_palette():
    pts = np.c_[np.zeros(300), np.zeros(300), np.linspace(0.0, 3.0, 300)]
    s = shown_cloud("env", "world", pts, max_points=100, z_range=(0.0, 3.0))
    assert s.static and s.decimated and s.n_points == 300 and s.points_local.shape == (100, 3)
    assert s.points_local.dtype == np.float32
    np.testing.assert_array_equal(s.colors, height_colors(s.points_local[:, 2].astype(np.float64), 0.0, 3.0))
    link = shown_cloud("boom", "boom", pts, max_points=1000, index=2)
    assert not link.static and not link.decimated
    assert (link.colors == np.array(ROBOT_PALETTE[2], np.uint8)).all()
