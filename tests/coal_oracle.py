"""coal (hpp-fcl's successor) as the oracle of penetration: the signed distance of a URDF's own collision geometry.

Each link's collision elements become coal shapes -- Sphere, Box, Cylinder (along z, as URDF's), and a closed
mesh its convex hull (coal.Convex) -- posed by the link frame and the element's origin. A pair's signed
distance is the smallest over its element pairs: negative is penetration, its magnitude coal's depth (GJK/EPA).
"""
from __future__ import annotations

import coal
import numpy as np


def link_shapes(robot, link_meshes_by_name) -> dict[str, list]:
    """link name -> [(coal shape, T_link_element (4, 4))] of its closed collision elements (open meshes left out)."""
    from clearance.server.model.link_geometry import geometry_mesh

    out: dict[str, list] = {}
    for link in robot.links:
        geoms = link.collisions or link.visuals
        shapes = []
        for g in geoms:
            T = np.asarray(g.T_link_geometry)
            if g.kind == "sphere":
                shapes.append((coal.Sphere(g.radius_m), T))
            elif g.kind == "box":
                shapes.append((coal.Box(*np.asarray(g.size_m)), T))
            elif g.kind == "cylinder":
                shapes.append((coal.Cylinder(g.radius_m, g.length_m), T))
            else:
                m = geometry_mesh(g, robot.path)  # link frame already: the element's origin is applied
                if not m.is_watertight:
                    continue
                vertices = coal.StdVec_Vec3s()
                for v in np.asarray(m.convex_hull.vertices, dtype=np.float64):
                    vertices.append(v)
                hull = coal.Convex.convexHull(vertices, False, None)
                shapes.append((hull, np.eye(4)))
        if shapes and link.name in link_meshes_by_name:
            out[link.name] = shapes
    return out


def _tf(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def signed_distance(shapes_a: list, T_world_a: np.ndarray, shapes_b: list, T_world_b: np.ndarray) -> float:
    """The smallest signed distance between any element of a and any of b (negative: penetration depth)."""
    best = np.inf
    req = coal.DistanceRequest()
    for sa, Ta in shapes_a:
        for sb, Tb in shapes_b:
            res = coal.DistanceResult()
            best = min(best, coal.distance(sa, _tf(T_world_a @ Ta), sb, _tf(T_world_b @ Tb), req, res))
    return float(best)
