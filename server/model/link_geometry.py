"""Each URDF link's shape as one triangle mesh in the link's frame (the input of link clouds and self-collision).

A link's shape is its ``<collision>`` geometry, or its ``<visual>`` geometry when it
has no collision element (said in the log); every element's ``<origin>`` and mesh
``scale`` applied. Meshes load through trimesh (STL, OBJ, DAE, ...; PLY through model/ply.py; a file of
several objects becomes one mesh); boxes, cylinders (along z) and spheres are
tessellated finely enough that the chord error is at most PRIMITIVE_CHORD_M
(spheres up to 1.4 m radius; a larger one gets the finest icosphere, 327,680 faces). A
link with no geometry has no mesh. A mesh file that loads as nothing (no
triangle with an area) is an EmptyMesh error naming the file and the element.

Mesh files are read in metres, as the URDF specification says; a COLLADA
file's ``<unit>`` is not applied (trimesh ignores it).

Each link also gets its **solid** (``LinkMesh.solid``, native.solids): the closed shapes among its
elements -- every sphere, box and cylinder (exact, not the tessellation), and every mesh that is closed
(watertight) and convex (its convex hull adds less than CONVEX_GAP_M of thickness on average: the hull's
face planes stand for it). An open mesh, or a closed one that is not convex, is a surface only (no solid
part): points inside it are not seen. A link none of whose elements is closed has no solid.
"""
from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from clearance.server.model.ply import read_ply_mesh
from clearance.server.model.urdf import EmptyMesh, Geometry, Robot, URDFMeshError
from clearance.server.native.solids import Solid

log = logging.getLogger(__name__)

#: Largest distance between a tessellated cylinder or sphere and the true surface, metres.
PRIMITIVE_CHORD_M = 1e-4
COLLISION, VISUAL = "collision", "visual"
#: A closed mesh is taken as convex (its hull's planes its solid) when hull volume - volume <= this x hull area, metres.
CONVEX_GAP_M = 1e-4


@dataclass(frozen=True, eq=False)
class LinkMesh:
    """One link's shape: ``mesh`` in the link frame (metres; treat as read-only), and where it came from.

    source : "collision" or "visual" (a link without collision elements).
    solid : the closed convex parts of its elements (module docstring), link frame; None when none is closed.
    """

    link: str
    mesh: trimesh.Trimesh
    source: str
    solid: Solid | None = None


def _cylinder_sections(radius_m: float) -> int:
    # chord error of an N-gon: r (1 - cos(pi / N))
    return max(16, math.ceil(math.pi / math.acos(max(1.0 - PRIMITIVE_CHORD_M / radius_m, -1.0))))


@functools.lru_cache(maxsize=None)
def _icosphere_depth(subdivisions: int) -> float:
    """1 - the smallest distance from the centre to a face plane of a unit icosphere (its chord error)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return float(1.0 - np.abs(np.einsum("ij,ij->i", m.face_normals, m.triangles[:, 0])).min())


def _icosphere_subdivisions(radius_m: float) -> int:
    for s in range(1, 7):
        if radius_m * _icosphere_depth(s) <= PRIMITIVE_CHORD_M:
            return s
    return 7


def _load_mesh_file(g: Geometry, file: str) -> trimesh.Trimesh:
    where = f"{g.element} <mesh filename={g.mesh_uri!r}>"
    try:
        if g.mesh_path.lower().endswith(".ply"):  # the project's one PLY reader (model/ply.py)
            vertices, faces = read_ply_mesh(g.mesh_path)
            loaded = trimesh.Trimesh(vertices=vertices, faces=np.empty((0, 3), dtype=np.int64) if faces is None else faces, process=True)
        else:
            loaded = trimesh.load(g.mesh_path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for a corrupt or unreadable file
        raise URDFMeshError(file, where, f"cannot read {g.mesh_path} ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or not loaded.area > 0.0:
        raise EmptyMesh(file, where, f"{g.mesh_path} loads as nothing: no triangles with an area")
    if not np.isfinite(loaded.vertices).all():
        raise URDFMeshError(file, where, f"{g.mesh_path} has non-finite vertices")
    loaded.vertices = loaded.vertices * g.scale
    if np.prod(np.sign(g.scale)) < 0:  # a mirroring scale turns the triangles inside out
        loaded.invert()
    return loaded


def geometry_mesh(g: Geometry, file: str) -> trimesh.Trimesh:
    """The mesh of one geometry element in its link's frame (origin and scale applied)."""
    if g.kind == "mesh":
        m = _load_mesh_file(g, file)
    elif g.kind == "box":
        m = trimesh.creation.box(extents=np.asarray(g.size_m))
    elif g.kind == "cylinder":
        m = trimesh.creation.cylinder(radius=g.radius_m, height=g.length_m, sections=_cylinder_sections(g.radius_m))
    else:
        m = trimesh.creation.icosphere(subdivisions=_icosphere_subdivisions(g.radius_m), radius=g.radius_m)
    m.apply_transform(np.asarray(g.T_link_geometry))
    return m


def geometry_solid(g: Geometry, mesh: trimesh.Trimesh) -> Solid | None:
    """The solid of one element (link frame): exact for primitives; a closed convex mesh's hull planes; else None."""
    T = np.asarray(g.T_link_geometry)
    if g.kind == "sphere":
        return Solid.sphere(T, g.radius_m)
    if g.kind == "box":
        return Solid.box(T, g.size_m)
    if g.kind == "cylinder":
        return Solid.cylinder(T, g.radius_m, g.length_m)
    if not mesh.is_watertight:
        return None
    hull = mesh.convex_hull
    if not (abs(mesh.volume) > 0.0 and hull.volume - abs(mesh.volume) <= CONVEX_GAP_M * hull.area):
        return None
    n = np.asarray(hull.face_normals)
    planes = np.column_stack([n, np.einsum("ij,ij->i", n, hull.triangles[:, 0])])
    planes = np.unique(np.round(planes, 12), axis=0)  # coplanar triangles: one plane
    planes[:, :3] /= np.linalg.norm(planes[:, :3], axis=1)[:, None]
    return Solid.convex(planes, hull.vertices)


def link_meshes(robot: Robot) -> dict[str, LinkMesh]:
    """link name -> LinkMesh for every link with geometry, in the robot's link order."""
    out: dict[str, LinkMesh] = {}
    for link in robot.links:
        geoms, source = link.collisions, COLLISION
        if not geoms and link.visuals:
            geoms, source = link.visuals, VISUAL
            log.info("%s: link %r has no <collision>: its <visual> geometry stands in", robot.path, link.name)
        if not geoms:
            continue
        parts = [geometry_mesh(g, robot.path) for g in geoms]
        mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
        solid = Solid.union(geometry_solid(g, m) for g, m in zip(geoms, parts))
        out[link.name] = LinkMesh(link.name, mesh, source, solid)
    return out
