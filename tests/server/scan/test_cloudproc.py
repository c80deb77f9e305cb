"""Crop, the crane self-filter, minimum-spacing downsampling (spacing and coverage), streaming."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.bench.trajectories import scaled_environment
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.model.scenario import WorkingArea
from clearance.server.scan.cloudproc import (
    NO_CROP,
    Crop,
    ScanPipeline,
    SelfFilter,
    SpacingFilter,
    downsample,
    downsample_indices,
    process_chunks,
    process_points,
)
from clearance.server.scan.scanner import ScannerParams, SimulatedScanner, SimWorld


def assert_spacing_and_coverage(points: np.ndarray, kept: np.ndarray, s: float) -> None:
    assert len(kept) >= 1
    tree = cKDTree(kept)
    assert not tree.query_pairs(s * (1.0 - 1e-12)), "two kept points closer than the spacing"
    d, _ = tree.query(points)
    assert d.max() < s, f"an input point is {d.max()} m from every kept point"


def _clouds(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "uniform": rng.uniform(-0.5, 0.5, (5000, 3)),
        "plane": np.c_[rng.uniform(-1, 1, (8000, 2)), rng.normal(0, 0.003, 8000)],
        "clusters": np.concatenate([c + rng.normal(0, 0.01, (500, 3)) for c in rng.uniform(-1, 1, (10, 3))]),
        "duplicates": np.repeat(rng.uniform(0, 0.2, (300, 3)), 4, axis=0),
        "line": np.c_[np.linspace(0, 3, 4000), np.zeros(4000), np.zeros(4000)],
        "far": rng.uniform(-0.1, 0.1, (1000, 3)) + 1e4,
    }


@pytest.mark.parametrize("s", [0.01, 0.03, 0.1])
def test_downsample_guarantees_spacing_and_coverage(s):
    for name, pts in _clouds(np.random.default_rng(7)).items():
        kept = downsample(pts, s)
        assert_spacing_and_coverage(pts, kept, s)
        idx = downsample_indices(pts, s)
        assert np.all(np.diff(idx) > 0) and np.array_equal(pts[idx], kept), name


def test_downsample_on_a_line_packs_points_at_the_spacing():
    pts = np.c_[np.linspace(0, 3, 30001), np.zeros(30001), np.zeros(30001)]  # 0.1 mm apart
    kept = downsample(pts, 0.03)
    assert 85 <= len(kept) <= 101  # a sequential greedy packs 100; cell borders lose some


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.floats(0.005, 0.5), st.integers(0, 2**31 - 1), st.floats(0.01, 3.0))
def test_downsample_property(n, s, seed, scale):
    pts = np.random.default_rng(seed).normal(scale=scale, size=(n, 3))
    assert_spacing_and_coverage(pts, downsample(pts, s), s)


def test_spacing_filter_streaming_keeps_the_guarantees_over_everything_added():
    rng = np.random.default_rng(3)
    f = SpacingFilter(0.03)
    batches = [np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, 0.005, n)] for n in (1, 7, 300, 2000, 50, 5000)]
    for b in batches:
        new = f.add(b)
        assert len(new) <= len(b)
    assert_spacing_and_coverage(np.concatenate(batches), f.points(), 0.03)
    assert len(f) == len(f.points())


def test_process_chunks_crops_each_chunk_and_keeps_the_guarantees_over_all():
    rng = np.random.default_rng(11)
    pts = np.c_[rng.uniform(-3, 3, (30_000, 2)), rng.normal(0, 0.01, 30_000)]
    crop = Crop(area=None, box_lo_m=(-2.0, -2.0, -1.0), box_hi_m=(2.0, 1.0, 1.0))
    inside = crop.apply(pts)
    chunks = np.array_split(pts, 7)
    kept = process_chunks(iter(chunks), crop=crop, spacing_m=0.05)
    assert crop.mask(kept).all()
    assert_spacing_and_coverage(inside, kept, 0.05)
    # one chunk: exactly the whole-cloud answer; no spacing: every cropped point, in order
    np.testing.assert_array_equal(process_chunks([pts], crop=crop, spacing_m=0.05), downsample(inside, 0.05))
    np.testing.assert_array_equal(process_chunks(chunks, crop=crop, spacing_m=None), inside)
    assert process_chunks([], spacing_m=0.05).shape == (0, 3)


def test_bad_spacing():
    for bad in (0.0, -1.0, math.nan, math.inf, "3cm", True):
        with pytest.raises(InvalidInput, match="spacing_m"):
            downsample(np.zeros((3, 3)), bad)


def test_downsample_a_million_points_quickly():
    import time

    pts = scaled_environment(1_000_000) + np.random.default_rng(0).normal(0, 0.002, (1, 3))
    t0 = time.perf_counter()
    kept = downsample(pts, 0.03)
    assert time.perf_counter() - t0 < 10.0
    assert_spacing_and_coverage(pts[::7], kept, 0.03)


def test_crop():
    a = WorkingArea(1.0, 2.0, math.radians(30.0))
    pts = np.array([[1.5, 0, 0], [0.9, 0, 0], [2.1, 0, 0], [1.5 * math.cos(0.6), 1.5 * math.sin(0.6), 0],
                    [1.5, 0, -0.5], [1.5, 0, 5.0], [-1.5, 0, 0]])
    assert Crop(a).mask(pts).tolist() == [True, False, False, False, False, False, False]
    c = Crop(None, box_lo_m=(0, -1, -1), box_hi_m=(1, 1, 1))
    assert c.mask(np.array([[0.5, 0, 0], [1.5, 0, 0]])).tolist() == [True, False]
    assert NO_CROP.mask(pts).all()


def test_self_filter_removes_points_on_each_link_at_its_pose():
    q = np.array([0.3, 0.4, -1.0, 0.2])
    sf = SelfFilter(DEFAULT_CRANE, padding_m=0.05)
    from clearance.server.model.meshes import link_mesh, sample_surface_points

    poses = link_poses(DEFAULT_CRANE, q)
    on = []
    for link in ("boom", "jib", "telescope", "grabber"):
        p = sample_surface_points(link_mesh(DEFAULT_CRANE, link), 200, 0)
        T = poses[link]
        on.append(p @ T[:3, :3].T + T[:3, 3])
    on = np.concatenate(on)
    assert not sf.mask(on, q).any()
    # The same points are kept when the crane has moved away (the filter follows q).
    q2 = q + [2.5, 0, 0, 0]
    assert sf.mask(on, q2).mean() > 0.8
    far = np.random.default_rng(0).uniform(-3, 3, (1000, 3)) + [0, 0, -5]
    assert sf.mask(far, q).all()


def test_streaming_pipeline_equals_its_guarantees_and_counts():
    q = np.array([math.radians(-20.0), 0.3, -1.2, 0.3])
    params = ScannerParams()
    world = SimWorld(crane_q=q)
    lines = list(SimulatedScanner(params, world, seed=1).sweep())
    sf = SelfFilter(DEFAULT_CRANE)
    for batch in (1, 4096):
        pipe = ScanPipeline(params, Crop(), sf, 0.03, batch_points=batch)
        for ln in lines:  # one line at a time
            pipe.add_line(ln)
        cloud = pipe.cloud()
        st = pipe.stats
        assert st.lines == len(lines) and st.beams == len(lines) * params.n_beams
        assert st.echoes > st.cropped > st.filtered and st.kept == len(cloud)
        raw = np.concatenate([ln.points_world(params) for ln in lines])
        filtered = sf.apply(Crop().apply(raw), q)
        assert len(filtered) == st.filtered
        assert_spacing_and_coverage(filtered, cloud, 0.03)
        assert not (~sf.mask(cloud, q)).any()
    whole = process_points(raw, crop=Crop(), spacing_m=0.03, self_filter=sf, q=q)
    assert_spacing_and_coverage(filtered, whole, 0.03)
    assert abs(len(whole) - len(cloud)) < 0.1 * len(whole)


def test_pipeline_without_downsampling_keeps_every_point():
    params = ScannerParams(encoder_end_rad=math.radians(12.0))
    lines = list(SimulatedScanner(params, SimWorld(crane=None)).sweep())
    pipe = ScanPipeline(params, crop=None, spacing_m=None).add_lines(lines)
    assert len(pipe.cloud()) == pipe.stats.echoes
