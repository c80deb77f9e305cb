"""The simulated rotating 2D scanner against analytic geometry, and the demo's environment cloud."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import DEFAULT_CRANE
from clearance.server.model.scenario import BoxObstacle, _segment_hits_box
from clearance.server.scan.cloudproc import Crop, SelfFilter
from clearance.server.scan.scanner import (
    Box,
    Mesh,
    Plane,
    RayCaster,
    ScannerParams,
    SimulatedScanner,
    SimulationParams,
    SimWorld,
    beam_directions_world,
    ranges_to_points,
    simulated_environment_cloud,
)

FLOOR_ONLY = SimWorld(boxes=(), crane=None)


def test_beam_geometry_follows_the_frames():
    T = ScannerParams(mount_xyz_m=(1.0, 2.0, 3.0)).T_world_mount
    d = beam_directions_world(T, 0.0, np.radians([0.0, 90.0]))
    assert np.allclose(d, [[1, 0, 0], [0, 1, 0]], atol=1e-12)  # along mount x, and the shaft axis y
    d = beam_directions_world(T, math.radians(30.0), np.array([0.0]))
    assert np.allclose(d, [[math.cos(math.radians(30)), 0.0, -0.5]])  # a positive encoder angle looks down
    p = ranges_to_points(np.array([2.0, np.nan]), np.radians([0.0, 10.0]), math.radians(90.0), T)
    assert np.allclose(p, [[1.0, 2.0, 1.0]])  # straight down 2 m; the NaN (no echo) is dropped


def test_params_are_the_papers():
    p = ScannerParams()
    assert p.n_beams == 761  # 190 deg at 0.25 deg
    assert p.encoder_step_rad == pytest.approx(math.radians(0.2))  # 5 deg/s at 25 Hz
    with pytest.raises(InvalidInput, match="scan_rate_hz"):
        ScannerParams(scan_rate_hz=0.0)


def test_points_on_a_plane_lie_on_it_within_the_noise():
    h, sigma = 2.0, 0.01
    sc = SimulatedScanner(ScannerParams(mount_xyz_m=(0.0, 0.0, h), range_noise_m=sigma), FLOOR_ONLY, seed=3)
    pts = sc.sweep_points()
    assert len(pts) > 50_000
    assert np.abs(pts[:, 2]).max() < 5 * sigma  # z error = range noise * |d_z| <= range noise
    assert 0.2 * sigma < pts[:, 2].std() < sigma
    # Noise-free: exactly on the plane; a tilted plane at a known distance too.
    exact = SimulatedScanner(ScannerParams(mount_xyz_m=(0.0, 0.0, h), range_noise_m=0.0), FLOOR_ONLY).sweep_points()
    assert np.abs(exact[:, 2]).max() < 1e-5  # ranges travel as float32
    n = np.array([-1.0, 0.0, 1.0]) / math.sqrt(2.0)
    t, _ = RayCaster([Plane(tuple(n), -1.5)]).cast(np.zeros(3), beam_directions_world(np.eye(4), 0.3, np.radians(np.arange(-40, 40.0))))
    hit = t[:, None] * beam_directions_world(np.eye(4), 0.3, np.radians(np.arange(-40, 40.0)))
    assert np.allclose(hit @ n, -1.5)


def test_box_occluded_faces_get_no_points():
    box = BoxObstacle()
    world = SimWorld(boxes=(box,), crane=None)
    params = ScannerParams()
    pts = SimulatedScanner(params, world, seed=0).sweep_points()
    lo, hi = box.lo, box.hi
    tol = 0.03  # 5 sigma of the range noise
    inside_yz = (pts[:, 1] > lo[1] + tol) & (pts[:, 1] < hi[1] - tol) & (pts[:, 2] > tol) & (pts[:, 2] < hi[2] - tol)
    front = inside_yz & (np.abs(pts[:, 0] - lo[0]) < tol)
    back = inside_yz & (np.abs(pts[:, 0] - hi[0]) < tol)
    assert front.sum() > 1000 and back.sum() == 0
    inside_xz = (pts[:, 0] > lo[0] + tol) & (pts[:, 0] < hi[0] - tol) & (pts[:, 2] > tol) & (pts[:, 2] < hi[2] - tol)
    far_side = inside_xz & (np.abs(pts[:, 1] - hi[1]) < tol)  # the scanner is at y = -0.5, inside the box's y range
    near_side = inside_xz & (np.abs(pts[:, 1] - lo[1]) < tol)
    assert far_side.sum() == 0 and near_side.sum() == 0
    top = (np.abs(pts[:, 2] - hi[2]) < tol) & (pts[:, 0] > lo[0]) & (pts[:, 0] < hi[0])
    assert top.sum() > 100
    # Floor in the box's shadow: no points; floor points all have a clear line of sight.
    floor = pts[np.abs(pts[:, 2]) < tol]
    s = np.asarray(params.mount_xyz_m)
    assert not _segment_hits_box(s, floor[:, :] * [1, 1, 0] + [0, 0, 1e-6], lo + 0.01, hi - 0.01).any()
    # ... while the same floor area without the box is seen.
    free = SimulatedScanner(params, FLOOR_ONLY, seed=0).sweep_points()
    shadow = _segment_hits_box(s, free * [1, 1, 0], lo, hi) & Crop().mask(free)
    assert shadow.sum() > 1000


def test_density_falls_with_distance():
    pts = SimulatedScanner(ScannerParams(), FLOOR_ONLY, seed=0).sweep_points()
    r = np.hypot(pts[:, 0], pts[:, 1] + 0.5)  # from the scanner's foot
    near = ((r > 2.0) & (r < 2.5)).sum() / (math.pi * (2.5**2 - 2.0**2))
    far = ((r > 5.0) & (r < 5.5)).sum() / (math.pi * (5.5**2 - 5.0**2))
    assert near > 3 * far


def test_line_by_line_equals_the_batched_sweep():
    params = ScannerParams(range_noise_m=0.0, encoder_end_rad=math.radians(20.0))
    sc = SimulatedScanner(params, SimWorld(crane=None))
    lines = list(sc.sweep())
    assert len(lines) == params.n_lines and all(len(l.ranges_m) == params.n_beams for l in lines)
    assert lines[1].t_s == pytest.approx(1.0 / 25.0)
    by_line = np.concatenate([l.points_world(params) for l in lines])
    assert np.allclose(by_line, sc.sweep_points(), atol=1e-5)  # float32 ranges


def test_mesh_caster_matches_the_box_slab_test():
    import trimesh

    rng = np.random.default_rng(0)
    m = trimesh.creation.box(extents=(0.4, 0.6, 0.8))
    T = np.eye(4)
    T[:3, 3] = (3.0, 0.2, 0.5)
    d = rng.normal(size=(4000, 3)) * [0.1, 0.2, 0.2] + [1.0, 0.0, 0.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.zeros(3)
    t_mesh, _ = RayCaster([Mesh(m.triangles, T)]).cast(o, d)
    t_box, _ = RayCaster([Box((2.8, -0.1, 0.1), (3.2, 0.5, 0.9))]).cast(o, d)
    assert np.isfinite(t_box).sum() > 500
    assert np.array_equal(np.isfinite(t_mesh), np.isfinite(t_box))
    assert np.allclose(t_mesh[np.isfinite(t_mesh)], t_box[np.isfinite(t_box)])


def test_crane_in_view_is_scanned_and_self_filtered():
    q = np.array([math.radians(-20.0), 0.3, -1.2, 0.3])  # the jib and grabber over the working area
    world = SimWorld(boxes=(), crane=DEFAULT_CRANE, crane_q=q)
    params = ScannerParams(range_noise_m=0.0)
    sc = SimulatedScanner(params, world)
    T = params.T_world_mount
    d = np.concatenate([beam_directions_world(T, float(e), params.scan_angles_rad) for e in sc.encoder_angles()])
    t, which = world.caster(q).cast(T[:3, 3], d)
    on_crane = which >= 2  # 0 = floor plane, then no boxes, then the links
    assert on_crane.sum() > 200, "the crane should be in view"
    pts = d * t[:, None] + T[:3, 3]
    ok = np.isfinite(t)
    sf = SelfFilter(DEFAULT_CRANE, padding_m=0.05)
    keep = sf.mask(pts[ok], q)
    assert not keep[on_crane[ok]].any(), "every point on the crane is removed"
    assert keep[~on_crane[ok]].mean() > 0.95, "the floor is kept, but for the padding around the links"


def test_simulated_environment_cloud():
    t0 = time.perf_counter()
    pts = simulated_environment_cloud(None, seed=0)
    assert time.perf_counter() - t0 < 3.0
    assert 3000 < len(pts) < 6000
    assert Crop().mask(pts).all()
    d, _ = cKDTree(pts).query(pts, k=2)
    assert d[:, 1].min() >= 0.03
    box = BoxObstacle()
    back = (np.abs(pts[:, 0] - box.hi[0]) < 0.03) & (pts[:, 2] > 0.05) & (pts[:, 2] < box.hi[2] - 0.05) & (np.abs(pts[:, 1]) < 0.55)
    assert back.sum() == 0 and (np.abs(pts[:, 0] - box.lo[0]) < 0.03).sum() > 200
    again = simulated_environment_cloud(SimulationParams(), seed=0)
    assert np.array_equal(pts, again)
    with pytest.raises(InvalidInput, match="scene_or_params"):
        simulated_environment_cloud(42)
