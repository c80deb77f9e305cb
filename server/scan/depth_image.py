"""Depth images to points: sensor_msgs/msg/Image (16UC1 mm, 32FC1 m) through its CameraInfo's pinhole model.

The messages are any objects with the ROS fields (rosbags dataclasses, as
deserialised from CDR). ``Camera.from_info(info)`` checks a CameraInfo once:
``width``, ``height`` > 0, ``k`` the row-major 3 x 3 intrinsic matrix
``[fx 0 cx; 0 fy cy; 0 0 1]`` finite with fx, fy > 0, and the distortion ``d``
all zero (or empty): a distorted image is refused with a message, since its
pixels are not on the pinhole rays (rectify it first: image_proc's
``rectify`` node, or a driver's ``image_rect_raw``). ``depth_points(img, cam)``
then gives, vectorised, the points of the valid pixels in the image's (optical)
frame: x right, y down, z forward, metres, ``(u - cx) z / fx``, ``(v - cy) z / fy``,
``z``; zero, NaN and infinite depths (no return) dropped. ``depth_points_world(img, cam,
T_world_camera, crop)`` does the same and places the points in the world and crops them in one pass in C
(server/native/framecrop.c; the same points bit for bit): the bridge's path.

Every refusal is a ``DepthImageError`` with a ``cause`` (one of CAUSES), so a
stream of bad images can be logged once per cause.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clearance.proto.errors import InvalidInput

#: encoding -> (numpy kind, metres per unit). mono16 is how some drivers name 16UC1 depth.
ENCODINGS = {"16UC1": ("u2", 0.001), "mono16": ("u2", 0.001), "32FC1": ("f4", 1.0)}
CAUSES = ("encoding", "step", "size", "no_camera_info", "camera_info", "empty")


class DepthImageError(InvalidInput):
    """An Image or CameraInfo that cannot be used; ``cause`` is one of CAUSES."""

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: image size (pixels), intrinsics (pixels), the frame of its images.

    rays : (height * width, 2) float64, (u - cx) / fx and (v - cy) / fy of every pixel in row-major order
    (a point at depth z is ``(rx z, ry z, z)``); ray_u (width,), ray_v (height,) the same per column and row.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    frame_id: str = ""
    rays: np.ndarray = field(init=False, repr=False)
    ray_u: np.ndarray = field(init=False, repr=False)
    ray_v: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        u = (np.arange(self.width) - self.cx) / self.fx
        v = (np.arange(self.height) - self.cy) / self.fy
        rays = np.empty((self.height * self.width, 2))
        rays[:, 0] = np.tile(u, self.height)
        rays[:, 1] = np.repeat(v, self.width)
        for a in (rays, u, v):
            a.setflags(write=False)
        object.__setattr__(self, "rays", rays)
        object.__setattr__(self, "ray_u", u)
        object.__setattr__(self, "ray_v", v)

    @classmethod
    def from_info(cls, info: Any) -> "Camera":
        """A Camera of a sensor_msgs/msg/CameraInfo; DepthImageError('camera_info') when it has no pinhole model."""
        w, h = int(info.width), int(info.height)
        k = np.asarray(info.k, dtype=np.float64).reshape(-1)
        d = np.asarray(info.d, dtype=np.float64).reshape(-1)
        where = f"CameraInfo ({info.header.frame_id!r})"
        if w <= 0 or h <= 0:
            raise DepthImageError("camera_info", f"{where}: expected width and height > 0, got {w} x {h}")
        if k.shape != (9,) or not np.isfinite(k).all():
            raise DepthImageError("camera_info", f"{where}: expected a finite 3 x 3 K, got {k.tolist()}")
        fx, fy, cx, cy = k[0], k[4], k[2], k[5]
        if not (fx > 0 and fy > 0) or k[1] != 0 or k[3] != 0 or k[6:].tolist() != [0.0, 0.0, 1.0]:
            raise DepthImageError("camera_info", f"{where}: expected K = [fx 0 cx; 0 fy cy; 0 0 1] with fx, fy > 0, "
                                                 f"got {k.tolist()}")
        if d.size and (not np.isfinite(d).all() or np.any(d != 0)):
            raise DepthImageError("camera_info", f"{where}: distortion {info.distortion_model!r} {d.tolist()} is not "
                                                 "supported: expected a rectified image (all-zero D); rectify it first "
                                                 "(image_proc), or use the driver's rectified depth")
        return cls(w, h, float(fx), float(fy), float(cx), float(cy), str(info.header.frame_id))

    def same_as(self, other: "Camera") -> bool:
        return (self.width, self.height, self.fx, self.fy, self.cx, self.cy) == (
            other.width, other.height, other.fx, other.fy, other.cx, other.cy)


def _pixels(img: Any) -> tuple[str, float, int, int, int, Any]:
    """(numpy kind, metres per unit, width, height, step, data) of a depth Image, checked; DepthImageError otherwise."""
    enc = str(img.encoding)
    if enc not in ENCODINGS:
        raise DepthImageError("encoding", f"Image: encoding {enc!r}: expected a depth image, one of "
                                          f"{', '.join(ENCODINGS)}")
    kind, scale = ENCODINGS[enc]
    w, h, step = int(img.width), int(img.height), int(img.step)
    size = int(kind[1])
    if w <= 0 or h <= 0:
        raise DepthImageError("empty", f"Image: no pixels ({w} x {h})")
    if step < w * size:
        raise DepthImageError("step", f"Image: step {step} is too small: expected at least width x {size} bytes = "
                                      f"{w} x {size} = {w * size} for {enc}")
    data = img.data if isinstance(img.data, (bytes, bytearray, memoryview)) else np.asarray(img.data, dtype=np.uint8)
    n = len(data)
    if n != step * h:
        raise DepthImageError("size", f"Image: data: expected step x height = {step} x {h} = {step * h} bytes, got {n}")
    return kind, scale, w, h, step, data


def depth_metres(img: Any) -> np.ndarray:
    """(height * width,) float32 depth in metres of a depth Image, row-major; DepthImageError otherwise."""
    kind, scale, w, h, step, data = _pixels(img)
    dt = np.dtype(kind).newbyteorder(">" if img.is_bigendian else "<")
    px = np.ndarray((h, w), dtype=dt, buffer=data, strides=(step, int(kind[1])))
    if kind == "u2":
        return px.astype(np.float32).reshape(-1) * np.float32(scale)
    return px.astype(np.float32).reshape(-1)


def _check_fits(img: Any, cam: Camera) -> None:
    if (int(img.width), int(img.height)) != (cam.width, cam.height):
        raise DepthImageError("size", f"Image: {int(img.width)} x {int(img.height)} pixels, but its CameraInfo says "
                                      f"{cam.width} x {cam.height}")


def depth_points(img: Any, cam: Camera) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], int]:
    """((x, y, z) (n,) float64 each, in the image's optical frame, metres; the pixels dropped as no return).

    DepthImageError when the image does not fit the camera (size) or cannot be read.
    """
    _check_fits(img, cam)
    z = depth_metres(img)
    valid = np.flatnonzero((z > 0) & np.isfinite(z))  # 0: no return (16UC1); NaN / inf: no return (32FC1)
    if not len(valid):
        raise DepthImageError("empty", f"Image: none of its {len(z)} pixels has a depth (all zero or NaN)")
    zv = z[valid].astype(np.float64)
    r = cam.rays[valid]
    return (r[:, 0] * zv, r[:, 1] * zv, zv), int(len(z) - len(valid))


@dataclass(frozen=True, eq=False)
class WorldPoints:
    """A depth image's points in the world: points_world (n, 3) float64, metres, row-major pixel order; pixels without
    a return; points outside the crop; extent_m, the largest |coordinate| of the points."""

    points_world: np.ndarray
    no_return: int
    outside: int
    extent_m: float


def depth_points_world(img: Any, cam: Camera, T_world_camera: np.ndarray, region: np.ndarray) -> WorldPoints:
    """The points of a depth Image's pixels with a return, placed in the world and cropped in one pass (C).

    T_world_camera : (4, 4) float64, the image's optical frame in the world. region : (11,) float64, a crop's table
    (scan/cloudproc.py Crop.region). The points are depth_points' placed by T_world_camera (the same arithmetic,
    bit for bit) and kept where Crop.mask is True. DepthImageError as depth_points, and "empty" when no pixel has a
    depth.
    """
    from clearance.server.native import _native

    _check_fits(img, cam)
    kind, _, w, h, step, data = _pixels(img)
    out = np.empty((w * h, 3), dtype=np.float64)
    T = np.ascontiguousarray(T_world_camera, dtype=np.float64)
    n, no_return, outside, extent = _native.depth_world(data, w, h, step, 0 if kind == "u2" else 1,
                                                        bool(img.is_bigendian), cam.ray_u, cam.ray_v, T,
                                                        np.ascontiguousarray(region, dtype=np.float64), out)
    if no_return == w * h:
        raise DepthImageError("empty", f"Image: none of its {w * h} pixels has a depth (all zero or NaN)")
    return WorldPoints(out[:n], int(no_return), int(outside), float(extent))
