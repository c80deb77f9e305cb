"""A simulated depth camera: pinhole rays cast against convex solids (boxes, cylinders, spheres), vectorised.

The depth camera of the sense benchmark and the arm's person demo: the true
scene (world solids, the robot's link pieces from selffilter.robot_pieces, a
person) rendered as a depth image in the camera's optical frame (x right, y
down, z forward; depth = z, metres), each pixel the nearest surface along its
ray. A solid is tested only on the pixels of its bounding sphere's projection,
so a frame costs the solids' image area, not their count times the image.
Static solids can be rendered once (``static``) and the moving ones over them.
Noise: Gaussian along z with ``noise_m`` standard deviation, drawn per frame;
``max_range_m``: farther surfaces give no return (NaN).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from clearance.server.scan.depth_image import Camera
from clearance.server.scan.selffilter import BOX, CYLINDER, SPHERE


@dataclass(frozen=True, eq=False)
class Solid:
    """A convex solid in the world: kind SPHERE (dims[0] radius), CYLINDER (along its z: radius, half length) or
    BOX (half extents); T_world_solid (4, 4)."""

    kind: int
    dims: tuple[float, float, float]
    T_world_solid: np.ndarray


def solids_of_pieces(pieces: Sequence, link_frames: np.ndarray, links: Sequence[str]) -> list[Solid]:
    """The robot's pieces (selffilter.Piece, primitives only) posed by link_frames (L, 4, 4) in ``links`` order."""
    out = []
    for p in pieces:
        if p.kind not in (SPHERE, CYLINDER, BOX):
            raise ValueError(f"depth render: piece {p.source} is a hull; only boxes, cylinders and spheres are cast")
        out.append(Solid(p.kind, p.dims, link_frames[links.index(p.link)] @ p.T_link_piece))
    return out


def _entry(kind: int, dims: tuple[float, float, float], o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(m,) the ray parameter where o + t d (o (3,), d (m, 3), solid frame) enters the solid; inf for a miss."""
    a, b, c = dims
    if kind == SPHERE:
        A = np.einsum("ij,ij->i", d, d)
        B = d @ o
        C = float(o @ o) - a * a
        disc = B * B - A * C
        t = (-B - np.sqrt(np.maximum(disc, 0.0))) / A
        return np.where((disc >= 0) & (t > 0), t, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == BOX:
            e = np.array([a, b, c])
            t1 = (-e - o) / d
            t2 = (e - o) / d
            t_in = np.minimum(t1, t2).max(axis=1)
            t_out = np.maximum(t1, t2).min(axis=1)
        else:
            z1, z2 = (-b - o[2]) / d[:, 2], (b - o[2]) / d[:, 2]
            A = d[:, 0] ** 2 + d[:, 1] ** 2
            B = d[:, 0] * o[0] + d[:, 1] * o[1]
            C = o[0] ** 2 + o[1] ** 2 - a * a
            disc = B * B - A * C
            s = np.sqrt(np.maximum(disc, 0.0))
            r1, r2 = (-B - s) / A, (-B + s) / A
            r1 = np.where(disc >= 0, r1, np.inf)
            r2 = np.where(disc >= 0, r2, -np.inf)
            t_in = np.maximum(np.minimum(z1, z2), r1)
            t_out = np.minimum(np.maximum(z1, z2), r2)
    return np.where((t_in <= t_out) & (t_in > 0) & np.isfinite(t_in), t_in, np.inf)


class DepthCamera:
    """A pinhole depth camera at T_world_camera (its optical frame) seeing Solids; see the module docstring."""

    def __init__(self, camera: Camera, T_world_camera: np.ndarray, *, noise_m: float = 0.01,
                 max_range_m: float = 8.0) -> None:
        self.camera = camera
        self.T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
        self.T_camera_world = np.linalg.inv(self.T_world_camera)
        self.noise_m = float(noise_m)
        self.max_range_m = float(max_range_m)
        w, h = camera.width, camera.height
        self._rays = np.c_[camera.rays, np.ones(w * h)]  # (h w, 3): direction with z = 1, so t is the depth
        self._base = np.full(w * h, np.inf)

    def _rect(self, centre_cam: np.ndarray, radius: float) -> np.ndarray | None:
        """Row-major pixel indices whose rays may meet a sphere (camera frame); None: none, all: it holds the camera."""
        cam = self.camera
        x, y, z = centre_cam
        if z + radius <= 0:
            return None
        if z - radius <= 1e-3:
            return np.arange(cam.width * cam.height)
        # the sphere's projection lies within the corners of its box's front face seen from the camera
        zs = z - radius
        us = [cam.fx * (x + sx * radius) / zz + cam.cx for sx in (-1, 1) for zz in (zs, z + radius)]
        vs = [cam.fy * (y + sy * radius) / zz + cam.cy for sy in (-1, 1) for zz in (zs, z + radius)]
        u0, u1 = max(int(math.floor(min(us))), 0), min(int(math.ceil(max(us))), cam.width - 1)
        v0, v1 = max(int(math.floor(min(vs))), 0), min(int(math.ceil(max(vs))), cam.height - 1)
        if u0 > u1 or v0 > v1:
            return None
        return (np.arange(v0, v1 + 1)[:, None] * cam.width + np.arange(u0, u1 + 1)[None, :]).reshape(-1)

    def _cast(self, solids: Iterable[Solid], depth: np.ndarray) -> np.ndarray:
        """depth (h w,) with each solid's nearer surfaces written in (in place); returns it."""
        for s in solids:
            T = self.T_camera_world @ s.T_world_solid  # solid -> camera
            radius = float(np.linalg.norm(s.dims)) if s.kind != SPHERE else s.dims[0]
            if s.kind == CYLINDER:
                radius = math.hypot(s.dims[0], s.dims[1])
            idx = self._rect(T[:3, 3], radius)
            if idx is None or not len(idx):
                continue
            R = T[:3, :3]
            o = -R.T @ T[:3, 3]  # the camera's origin in the solid frame
            t = _entry(s.kind, s.dims, o, self._rays[idx] @ R)
            cur = depth[idx]
            depth[idx] = np.minimum(cur, t)
        return depth

    def static(self, solids: Iterable[Solid]) -> None:
        """Render these solids once: every later frame sees them (a table, a wall)."""
        self._base = self._cast(solids, np.full(self.camera.width * self.camera.height, np.inf))

    def cast(self, solids: Iterable[Solid]) -> np.ndarray:
        """(height, width) float64 noise-free depth of these solids alone (inf: none of them on the pixel's ray):
        which pixels see which part of a scene (a person's share of an image, the robot's)."""
        return self._cast(solids, np.full(self.camera.width * self.camera.height, np.inf)).reshape(
            self.camera.height, self.camera.width)

    @property
    def static_depth(self) -> np.ndarray:
        """(height, width) float64 noise-free depth of the static solids (inf: none)."""
        return self._base.reshape(self.camera.height, self.camera.width)

    def render(self, solids: Iterable[Solid], rng: np.random.Generator | None = None) -> np.ndarray:
        """(height, width) float32 depth in metres of the static solids and these, noise added; NaN: no return."""
        depth = self._cast(solids, self._base.copy())
        depth[depth > self.max_range_m] = np.inf
        hit = np.isfinite(depth)
        if rng is not None and self.noise_m > 0:
            depth[hit] += rng.normal(0.0, self.noise_m, int(hit.sum()))
        out = depth.astype(np.float32)
        out[~hit] = np.nan
        return out.reshape(self.camera.height, self.camera.width)


def look_at(eye_m: Sequence[float], target_m: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera (4, 4) of an optical frame (z forward, x right, y down) at eye looking at target (world)."""
    eye, target = np.asarray(eye_m, float), np.asarray(target_m, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def depth_u16(depth_m: np.ndarray) -> np.ndarray:
    """(h, w) uint16 millimetres of a float depth image (16UC1), 0 where there is no return or beyond 65.535 m."""
    mm = np.round(np.nan_to_num(depth_m, nan=0.0) * 1000.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)
