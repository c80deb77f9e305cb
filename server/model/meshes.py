"""Meshes for robot parts (simple crane links, a grabber), mesh files, and even surface sampling.

Every mesh is built in its link frame (see clearance.server.model.kinematics for
the DH frame of each link); units are metres.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
from typing import Sequence

import numpy as np
import trimesh

from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import PRISMATIC, CraneModel
from clearance.server.model.ply import read_ply_mesh

#: Mesh file types load_mesh accepts (by suffix).
MESH_SUFFIXES = (".stl", ".obj", ".ply")

#: Default cross sections (metres) of the crane links, outer to inner.
COLUMN_RADIUS_M = 0.12
BOOM_WIDTH_M = 0.22
JIB_WIDTH_M = 0.20
TELESCOPE_WIDTH_M = 0.15
#: Length added beyond a joint axis at each end of a beam (the joint housing), metres.
JOINT_OVERHANG_M = 0.10
#: Pedestal of the base: half width and height, metres.
BASE_HALF_WIDTH_M = 0.30
BASE_HEIGHT_M = 0.15


# ------------------------------------------------------------------ primitives
def box_mesh(extents_m: Sequence[float], centre_m: Sequence[float] = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """An axis-aligned box with ``extents_m`` (3,) centred at ``centre_m`` (3,)."""
    T = np.eye(4)
    T[:3, 3] = centre_m
    return trimesh.creation.box(extents=np.asarray(extents_m, dtype=float), transform=T)


def beam_mesh(p0_m: Sequence[float], p1_m: Sequence[float], width_m: float, *, overhang_m: float = 0.0) -> trimesh.Trimesh:
    """A square beam of side ``width_m`` from p0 to p1 (each (3,)), lengthened by ``overhang_m`` at both ends.

    The beam's faces are aligned with the frame axes when p1 - p0 is (an axis
    direction is the usual case for DH links).
    """
    p0, p1 = np.asarray(p0_m, dtype=float), np.asarray(p1_m, dtype=float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    if length == 0.0:
        raise InvalidInput("beam_mesh: p0 and p1 coincide")
    u = axis / length
    T = np.eye(4)
    T[:3, :3] = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], u)[:3, :3]
    T[:3, 3] = (p0 + p1) / 2.0
    return trimesh.creation.box(extents=(width_m, width_m, length + 2.0 * overhang_m), transform=T)


def grabber_mesh(
    *,
    body_extents_m: Sequence[float] = (0.40, 0.30, 0.25),
    jaw_extents_m: Sequence[float] = (0.36, 0.04, 0.25),
    top_z_m: float = -0.10,
) -> trimesh.Trimesh:
    """A grabber in its frame (origin at the TCP, z up): a body box with two jaw plates below.

    Defaults: 0.40 (x) × 0.30 (y) × 0.50 (z) overall, from z = -0.10 to -0.60,
    body centre (bounding box centre) at z = -0.35 (control.md). The 0.10 m gap
    under the TCP is the rotator / Cardan joint, kept free so the grabber does
    not touch the telescope tip.
    """
    bx, by, bz = body_extents_m
    jx, jy, jz = jaw_extents_m
    body = box_mesh(body_extents_m, (0.0, 0.0, top_z_m - bz / 2.0))
    z_jaw = top_z_m - bz - jz / 2.0
    y_jaw = by / 2.0 - jy / 2.0 - 0.005
    jaws = [box_mesh(jaw_extents_m, (0.0, s * y_jaw, z_jaw)) for s in (-1.0, 1.0)]
    return trimesh.util.concatenate([body, *jaws])


# ------------------------------------------------------------------ crane links
def _origin_of_previous_frame(joint) -> np.ndarray:
    """o_{k-1} in DH frame k for a revolute joint k: A_k^-1 applied to the origin."""
    ca, sa = math.cos(joint.alpha_rad), math.sin(joint.alpha_rad)
    return np.array([-joint.a_m, -joint.d_m * sa, -joint.d_m * ca])


def link_mesh(model: CraneModel, link: str, *, width_m: float | None = None) -> trimesh.Trimesh:
    """A simple mesh of ``link`` in its DH frame, sized from the model's DH table.

    Rules (k = the link's DH frame, joint k the one that moves it):
    - k = 0 (base): a pedestal box on the floor under the slew axis.
    - joint k revolute: a beam from o_{k-1} to o_k (a cylinder for the first link,
      the column), with JOINT_OVERHANG_M at the ends; if joint k + 1 is prismatic,
      also the outer sleeve along z_k up to that joint's d offset (the jib).
    - joint k prismatic: the extending section, along -z_k from the TCP back by
      the joint's d offset minus the overhang (inside the sleeve at q = 0).
    width_m overrides the default cross section.
    """
    k = model.link_frame(link)
    if model.grabber is not None and link == model.grabber.name:
        return grabber_mesh()
    if k == 0:
        h = BASE_HALF_WIDTH_M * 2.0 if width_m is None else width_m
        return box_mesh((h, h, BASE_HEIGHT_M), (0.0, 0.0, BASE_HEIGHT_M / 2.0))
    joint = model.joints[k - 1]
    if joint.kind == PRISMATIC:
        w = TELESCOPE_WIDTH_M if width_m is None else width_m
        length = max(joint.d_m - JOINT_OVERHANG_M, w)
        return beam_mesh((0.0, 0.0, -length), (0.0, 0.0, 0.0), w, overhang_m=0.0).apply_translation((0.0, 0.0, 0.05))
    parts = []
    p0 = _origin_of_previous_frame(joint)
    if k == 1:
        r = COLUMN_RADIUS_M if width_m is None else width_m / 2.0
        if np.linalg.norm(p0) > 0.0:
            u = -p0 / np.linalg.norm(p0)
            parts.append(trimesh.creation.cylinder(radius=r, segment=np.stack([p0, u * JOINT_OVERHANG_M]), sections=24))
    elif np.linalg.norm(p0) > 1e-9:
        w = BOOM_WIDTH_M if width_m is None else width_m
        parts.append(beam_mesh(p0, (0.0, 0.0, 0.0), w, overhang_m=JOINT_OVERHANG_M))
    nxt = model.joints[k] if k < model.dof else None
    if nxt is not None and nxt.kind == PRISMATIC and nxt.d_m > 0.0:
        w = JIB_WIDTH_M if width_m is None else width_m
        parts.append(beam_mesh((0.0, 0.0, 0.0), (0.0, 0.0, nxt.d_m), w, overhang_m=JOINT_OVERHANG_M).apply_translation((0.0, 0.0, -0.05)))
    if not parts:
        raise InvalidInput(f"link {link!r}: no geometry can be derived from the DH table (zero-length link)")
    return trimesh.util.concatenate(parts)


# ------------------------------------------------------------------ sampling
@contextlib.contextmanager
def _quiet_trimesh():
    """sample_surface_even logs a warning when it falls short; we top up instead."""
    logger = logging.getLogger("trimesh")
    old = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


def sample_surface_points(mesh: trimesh.Trimesh, n_points: int, seed: int) -> np.ndarray:
    """Exactly ``n_points`` points, about evenly spaced, on the surface of ``mesh``.

    Returns (n_points, 3) float64 in the mesh's frame. Even sampling (trimesh's
    rejection sampling) may return fewer than asked; the rest is topped up by
    area-weighted random samples from the same seeded generator, so the result
    is reproducible for a given (mesh, n_points, seed).
    """
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 1:
        raise InvalidInput(f"n_points: expected an integer >= 1, got {n_points!r}")
    if len(mesh.faces) == 0 or not mesh.area > 0.0:
        raise InvalidInput("sample_surface_points: the mesh has no surface (no faces or zero area)")
    rng = np.random.default_rng(seed)
    with _quiet_trimesh():
        pts, _ = trimesh.sample.sample_surface_even(mesh, int(n_points), seed=rng)
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) < n_points:
        extra, _ = trimesh.sample.sample_surface(mesh, int(n_points) - len(pts), seed=rng)
        pts = np.concatenate([pts, np.asarray(extra, dtype=np.float64)])
    return np.ascontiguousarray(pts[:n_points])


# ------------------------------------------------------------------ files
def _load_ply(path: str) -> trimesh.Trimesh | trimesh.PointCloud:
    """A PLY mesh (faces fanned into triangles) or, for vertices only, a point cloud."""
    vertices, faces = read_ply_mesh(path)
    if faces is None:
        return trimesh.PointCloud(vertices)
    with _quiet_trimesh():
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=True)


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh | trimesh.PointCloud:
    """Load an STL / OBJ / PLY file as one mesh (or a point cloud for a PLY of vertices only).

    Raises InvalidInput naming the file when it is missing, of an unknown type,
    unreadable, or empty.
    """
    p = os.fspath(path)
    suffix = os.path.splitext(p)[1].lower()
    if suffix not in MESH_SUFFIXES:
        raise InvalidInput(f"{p}: expected a mesh file ending in one of {MESH_SUFFIXES}, got {suffix or 'no suffix'!r}")
    if not os.path.isfile(p):
        raise InvalidInput(f"{p}: no such mesh file")
    try:
        if suffix == ".ply":  # the project's one PLY reader (model/ply.py, plyfile), the point files' too
            geom = _load_ply(p)
        else:
            with _quiet_trimesh():
                geom = trimesh.load(p, force="mesh", process=True)
    except InvalidInput:
        raise
    except ModuleNotFoundError:
        # trimesh falls back to guessing a text encoding (with an optional
        # module) only for a file that is neither valid binary nor ASCII
        raise InvalidInput(f"{p}: cannot read the mesh: not a valid binary or ASCII {suffix[1:].upper()} file") from None
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise InvalidInput(f"{p}: cannot read the mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(geom, trimesh.Trimesh):
        if len(geom.faces) == 0 and len(geom.vertices) > 0:
            geom = trimesh.PointCloud(geom.vertices)
        elif len(geom.faces) == 0 or not geom.area > 0.0:
            raise InvalidInput(f"{p}: the mesh is empty (no faces with area)")
    if isinstance(geom, trimesh.PointCloud):
        if len(geom.vertices) == 0:
            raise InvalidInput(f"{p}: the file holds no points")
        return geom
    if not isinstance(geom, trimesh.Trimesh):
        raise InvalidInput(f"{p}: expected a mesh, got {type(geom).__name__}")
    if not np.isfinite(geom.vertices).all():
        raise InvalidInput(f"{p}: the mesh has non-finite vertices")
    return geom


def load_mesh_cloud(path: str | os.PathLike, n_points: int, seed: int) -> np.ndarray:
    """Points sampled from a mesh file: (n_points, 3) float64, in the file's frame and units.

    A mesh is sampled evenly (``sample_surface_points``, exactly n_points). A PLY
    holding only vertices is a point cloud: n_points of its points are drawn
    without replacement (all of them if it has fewer). Errors name the file.
    """
    geom = load_mesh(path)
    if isinstance(geom, trimesh.PointCloud):
        pts = np.asarray(geom.vertices, dtype=np.float64)
        if not np.isfinite(pts).all():
            raise InvalidInput(f"{os.fspath(path)}: the point cloud has non-finite points")
        if len(pts) > n_points:
            idx = np.sort(np.random.default_rng(seed).choice(len(pts), size=int(n_points), replace=False))
            pts = pts[idx]
        return np.ascontiguousarray(pts)
    return sample_surface_points(geom, n_points, seed)

