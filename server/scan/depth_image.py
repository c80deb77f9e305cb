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
``z``; zero, NaN and infinite depths (no return) dropped.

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
    (a point at depth z is ``(rx z, ry z, z)``).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    frame_id: str = ""
    rays: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        u = (np.arange(self.width) - self.cx) / self.fx
        v = (np.arange(self.height) - self.cy) / self.fy
        rays = np.empty((self.height * self.width, 2))
        rays[:, 0] = np.tile(u, self.height)
        rays[:, 1] = np.repeat(v, self.width)
        rays.setflags(write=False)
        object.__setattr__(self, "rays", rays)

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


def depth_metres(img: Any) -> np.ndarray:
    """(height * width,) float32 or float64 depth in metres of a depth Image, row-major; DepthImageError otherwise."""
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
    dt = np.dtype(kind).newbyteorder(">" if img.is_bigendian else "<")
    px = np.ndarray((h, w), dtype=dt, buffer=data, strides=(step, size))
    if kind == "u2":
        return px.astype(np.float32).reshape(-1) * np.float32(scale)
    return px.astype(np.float32).reshape(-1)


def depth_points(img: Any, cam: Camera) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], int]:
    """((x, y, z) (n,) float64 each, in the image's optical frame, metres; the pixels dropped as no return).

    DepthImageError when the image does not fit the camera (size) or cannot be read.
    """
    if (int(img.width), int(img.height)) != (cam.width, cam.height):
        raise DepthImageError("size", f"Image: {int(img.width)} x {int(img.height)} pixels, but its CameraInfo says "
                                      f"{cam.width} x {cam.height}")
    z = depth_metres(img)
    valid = np.flatnonzero((z > 0) & np.isfinite(z))  # 0: no return (16UC1); NaN / inf: no return (32FC1)
    if not len(valid):
        raise DepthImageError("empty", f"Image: none of its {len(z)} pixels has a depth (all zero or NaN)")
    zv = z[valid].astype(np.float64)
    r = cam.rays[valid]
    return (r[:, 0] * zv, r[:, 1] * zv, zv), int(len(z) - len(valid))
