"""Depth images to points (server/scan/depth_image.py) and the crop (server/native/framecrop.c) against numpy oracles.

Oracles: the pinhole model written out per pixel in numpy (another formula than the kernels'), and the crop's
region as numpy comparisons with the working area's angle by arctan2 (the kernel tests x >= cos(half) |(x, y)|).
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.server.model.scenario import WorkingArea
from clearance.server.scan.cloudproc import NO_CROP, Crop
from clearance.server.scan.depth_image import Camera, DepthImageError, depth_points, depth_points_world
from clearance.server.scan.depth_render import look_at

CAM = Camera(64, 48, 50.0, 52.0, 31.5, 23.0, "cam")
T_WORLD_CAM = look_at([1.5, 0.8, 1.2], [0.3, 0.0, 0.3])


def crop_oracle(crop: Crop, p: np.ndarray) -> np.ndarray:
    keep = (p[:, 2] >= crop.z_min_m) & (p[:, 2] <= crop.z_max_m) & ~np.isnan(p).any(axis=1)
    if crop.area is not None:
        a = crop.area
        r2 = p[:, 0] ** 2 + p[:, 1] ** 2
        keep &= (r2 >= a.r_min_m**2) & (r2 <= a.r_max_m**2) & (np.abs(np.arctan2(p[:, 1], p[:, 0])) <= a.half_angle_rad)
    if crop.box_lo_m is not None:
        keep &= (p >= np.asarray(crop.box_lo_m)).all(axis=1) & (p <= np.asarray(crop.box_hi_m)).all(axis=1)
    return keep


def near_border(crop: Crop, p: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(n,) points within eps of one of the region's faces (where rounding may decide either way)."""
    with np.errstate(invalid="ignore"):
        return _near_border(crop, p, eps)


def _near_border(crop: Crop, p: np.ndarray, eps: float) -> np.ndarray:
    near = (np.abs(p[:, 2] - crop.z_min_m) < eps) | (np.abs(p[:, 2] - crop.z_max_m) < eps)
    if crop.area is not None:
        a, r = crop.area, np.hypot(p[:, 0], p[:, 1])
        near |= (np.abs(r - a.r_min_m) < eps) | (np.abs(r - a.r_max_m) < eps)
        near |= np.abs(np.abs(np.arctan2(p[:, 1], p[:, 0])) - a.half_angle_rad) * np.maximum(r, 1.0) < eps
    if crop.box_lo_m is not None:
        near |= (np.abs(p - np.asarray(crop.box_lo_m)) < eps).any(axis=1)
        near |= (np.abs(p - np.asarray(crop.box_hi_m)) < eps).any(axis=1)
    return near


CROPS = [
    Crop(),  # the paper's working area (a sector of +-half angle about +x), z band
    Crop(area=WorkingArea(0.5, 2.0, math.radians(100.0)), box_lo_m=(-1.0, -1.5, -0.2), box_hi_m=(1.5, 1.0, 1.0)),
    Crop(area=WorkingArea(0.0, 3.0, math.pi), z_min_m=0.1, z_max_m=0.9),  # the whole circle: no angle test
    Crop(area=None, box_lo_m=(-0.5, -1.0, -0.1), box_hi_m=(1.2, 1.0, 1.6)),
    NO_CROP,
]


@pytest.mark.parametrize("k", range(len(CROPS)))
def test_the_crop_is_the_regions_numpy_oracle(k):
    crop = CROPS[k]
    rng = np.random.default_rng(k)
    p = rng.uniform(-4.0, 4.0, (200_000, 3))
    p[:5] = [[math.nan, 0, 0], [0, math.nan, 1], [1, 0, math.inf], [0, 0, 0], [-1, 0, 0.5]]
    got = crop.mask(p)
    want = crop_oracle(crop, p)
    sure = ~near_border(crop, p)
    assert np.array_equal(got[sure], want[sure])
    assert not got[:2].any()  # NaN is outside (NO_CROP too)
    assert 0 < got.sum() < len(p) or crop is NO_CROP


def image(depth: np.ndarray, encoding: str, *, big: bool = False, pad: int = 0) -> SimpleNamespace:
    """A sensor_msgs/msg/Image stand-in (the fields the decoder reads), rows padded by pad bytes."""
    h, w = depth.shape
    if encoding == "16UC1":
        px = np.round(np.nan_to_num(depth, nan=0.0) * 1000).astype(">u2" if big else "<u2")
    else:
        px = depth.astype(">f4" if big else "<f4")
    rows = px.view(np.uint8).reshape(h, -1)
    data = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1).tobytes()
    return SimpleNamespace(encoding=encoding, width=w, height=h, step=rows.shape[1] + pad, data=data,
                           is_bigendian=int(big), header=SimpleNamespace(frame_id="cam"))


def depth_oracle(depth_m: np.ndarray) -> np.ndarray:
    """(n, 3) camera-frame points of the pixels with a return, row-major, pixel by pixel."""
    out = []
    for v in range(depth_m.shape[0]):
        for u in range(depth_m.shape[1]):
            z = float(depth_m[v, u])
            if math.isfinite(z) and z > 0:
                out.append(((u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z))
    return np.asarray(out).reshape(-1, 3)


def scene_depth(rng: np.random.Generator) -> np.ndarray:
    d = rng.uniform(0.3, 4.0, (CAM.height, CAM.width)).astype(np.float32)
    d[rng.random(d.shape) < 0.1] = np.nan  # no return
    return d


@pytest.mark.parametrize("encoding,big,pad", [("16UC1", False, 0), ("16UC1", True, 6), ("32FC1", False, 0),
                                              ("32FC1", True, 4)])
def test_depth_pixels_become_the_pinhole_points_and_placed_and_cropped_in_one_pass(encoding, big, pad):
    rng = np.random.default_rng(3)
    depth = scene_depth(rng)
    if encoding == "32FC1":
        depth[0, :4] = [math.inf, -1.0, 0.0, -math.inf]  # no return either
    img = image(depth, encoding, big=big, pad=pad)
    want_depth = np.round(np.nan_to_num(depth, nan=0.0) * 1000).astype(np.float32) * np.float32(0.001) \
        if encoding == "16UC1" else depth
    p_cam = depth_oracle(want_depth)
    (x, y, z), dropped = depth_points(img, CAM)
    np.testing.assert_allclose(np.c_[x, y, z], p_cam, rtol=0, atol=1e-12)
    assert dropped == depth.size - len(p_cam)
    p_world = p_cam @ T_WORLD_CAM[:3, :3].T + T_WORLD_CAM[:3, 3]
    for crop in (CROPS[1], CROPS[3], NO_CROP):
        got = depth_points_world(img, CAM, T_WORLD_CAM, crop.region())
        inside = crop_oracle(crop, p_world)
        sure = ~near_border(crop, p_world)
        assert sure.all()  # random depths: no point within 1e-9 m of a face
        np.testing.assert_allclose(got.points_world, p_world[inside], rtol=0, atol=1e-12)
        assert (got.no_return, got.outside) == (dropped, int((~inside).sum()))
        assert got.extent_m == pytest.approx(np.abs(p_world[inside]).max(), abs=1e-12)


def test_the_one_pass_path_is_the_numpy_path_bit_for_bit():
    """The bridge's fused kernel and depth_points + the frame transform (scan/pointcloud2.py) + Crop.mask agree
    exactly: the same float32 millimetres, the same ray slopes, the same sums in the same order."""
    from clearance.server.scan.pointcloud2 import transform_columns

    depth = scene_depth(np.random.default_rng(8))
    img = image(depth, "16UC1")
    cols, _ = depth_points(img, CAM)
    p = transform_columns(T_WORLD_CAM, cols)
    crop = CROPS[1]
    got = depth_points_world(img, CAM, T_WORLD_CAM, crop.region()).points_world
    assert np.array_equal(got, p[crop.mask(p)])


def test_bad_images_are_refused_with_their_cause():
    depth = scene_depth(np.random.default_rng(1))
    good = image(depth, "16UC1")
    region = NO_CROP.region()
    cases = [
        ("encoding", {"encoding": "rgb8"}, "encoding 'rgb8'"),
        ("step", {"step": 10}, "step 10 is too small"),
        ("size", {"data": good.data[:-2]}, "expected step x height"),
        ("size", {"width": 32, "step": 64, "data": good.data[: 64 * 48]}, "but its CameraInfo says 64 x 48"),
        ("empty", {"data": bytes(len(good.data))}, "none of its 3072 pixels has a depth"),
    ]
    for cause, change, text in cases:
        bad = SimpleNamespace(**{**good.__dict__, **change})
        for fn, args in ((depth_points, (bad, CAM)), (depth_points_world, (bad, CAM, T_WORLD_CAM, region))):
            with pytest.raises(DepthImageError, match=text) as e:
                fn(*args)
            assert e.value.cause == cause
