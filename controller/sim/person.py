"""A person who walks into a robot's workspace and out again: a cylinder body with a sphere head on a seeded path.

The person stands on the floor (``floor_z_m``, world frame): the body an upright
cylinder of ``body_radius_m`` from the floor to ``shoulder_m`` above it, the head a
sphere of ``head_radius_m`` on top. They walk a polyline of waypoints (xy, world
frame) at a constant ``speed_m_s`` from ``start_s`` on, standing at the first
waypoint before and at the last one after. ``walk_in_and_out(rng, ...)`` draws a
path seeded by the caller's generator: from ``far_m`` away in to an approach point
``approach_m`` from the robot's base axis (beside or behind a table, never
through it), then out another way, at 1.0-1.6 m/s.

Ground truth (``PersonTruth``): the signed distance between the person and each
of the arm's links, python-fcl on the exact shapes (the links' URDF collision
primitives and the convex parts of their meshes, controller/sim/arm_truth.py's
shapes; the person's cylinder and sphere), for a report's panel of the true
clearance over time. The server never sees these shapes: only a depth camera's
frames of them (controller/sim/camera.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

#: The floor below the table top of the iiwa_table scene (z = 0 there): a 0.76 m table.
FLOOR_Z_M = -0.76
SPEED_RANGE_M_S = (1.0, 1.6)


@dataclass(frozen=True)
class Person:
    """A walking person (see the module docstring). waypoints_xy_m : (k, 2) world frame, k >= 1."""

    waypoints_xy_m: np.ndarray
    speed_m_s: float = 1.3
    start_s: float = 0.0
    floor_z_m: float = FLOOR_Z_M
    body_radius_m: float = 0.18
    shoulder_m: float = 1.45
    head_radius_m: float = 0.11
    _cum: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints_xy_m, dtype=np.float64).reshape(-1, 2)
        if not len(w) or not np.isfinite(w).all():
            raise ValueError(f"person waypoints: expected (k >= 1, 2) finite metres, got "
                             f"{np.shape(self.waypoints_xy_m)}")
        if not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0):
            raise ValueError(f"person speed: expected m/s > 0, got {self.speed_m_s}")
        object.__setattr__(self, "waypoints_xy_m", w)
        seg = np.linalg.norm(np.diff(w, axis=0), axis=1)
        object.__setattr__(self, "_cum", np.r_[0.0, np.cumsum(seg)])

    @property
    def path_length_m(self) -> float:
        return float(self._cum[-1])

    @property
    def end_s(self) -> float:
        """When the person reaches the last waypoint."""
        return self.start_s + self.path_length_m / self.speed_m_s

    def xy(self, t_s: float | np.ndarray) -> np.ndarray:
        """(2,) or (n, 2): where the person stands at time(s) t_s (world xy, metres)."""
        s = np.clip((np.asarray(t_s, dtype=np.float64) - self.start_s) * self.speed_m_s, 0.0, self.path_length_m)
        w, c = self.waypoints_xy_m, self._cum
        if len(w) == 1:
            return np.broadcast_to(w[0], (*np.shape(s), 2)).copy()
        i = np.clip(np.searchsorted(c, s, side="right") - 1, 0, len(w) - 2)
        f = (s - c[i]) / np.maximum(c[i + 1] - c[i], 1e-12)
        return w[i] + f[..., None] * (w[i + 1] - w[i])

    def velocity_xy(self, t_s: float) -> np.ndarray:
        """(2,) m/s: the walking velocity at t_s (zero standing before the start and after the end)."""
        if not (self.start_s <= t_s < self.end_s) or len(self.waypoints_xy_m) < 2:
            return np.zeros(2)
        dt = 1e-3
        return (self.xy(t_s + dt) - self.xy(t_s)) / dt

    def poses(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_body, T_world_head), (4, 4) each: the cylinder's centre (its axis along z) and the sphere's."""
        x, y = self.xy(t_s)
        body, head = np.eye(4), np.eye(4)
        body[:3, 3] = (x, y, self.floor_z_m + 0.5 * self.shoulder_m)
        head[:3, 3] = (x, y, self.floor_z_m + self.shoulder_m + self.head_radius_m)
        return body, head

    def solids(self, t_s: float) -> list[Any]:
        """The person at t_s as server/scan/depth_render.py Solids (what a depth camera sees)."""
        from clearance.server.scan.depth_render import Solid
        from clearance.server.scan.selffilter import CYLINDER, SPHERE

        body, head = self.poses(t_s)
        return [Solid(CYLINDER, (self.body_radius_m, 0.5 * self.shoulder_m, 0.0), body),
                Solid(SPHERE, (self.head_radius_m, 0.0, 0.0), head)]


def _outside_boxes(p_xy: np.ndarray, boxes_xy: Sequence[tuple[float, float, float, float]], clear_m: float) -> bool:
    """Every point (n, 2) farther than clear_m (in x or y) from every box (x0, y0, x1, y1)."""
    for x0, y0, x1, y1 in boxes_xy:
        inside = ((p_xy[:, 0] > x0 - clear_m) & (p_xy[:, 0] < x1 + clear_m) &
                  (p_xy[:, 1] > y0 - clear_m) & (p_xy[:, 1] < y1 + clear_m))
        if inside.any():
            return False
    return True


def walk_in_and_out(rng: np.random.Generator, *, base_xy_m: Sequence[float] = (0.0, 0.0),
                    keep_out_xy_m: Sequence[tuple[float, float, float, float]] = ((-0.30, -0.80, 1.00, 0.80),),
                    approach_m: tuple[float, float] = (1.05, 1.30), far_m: float = 4.0,
                    speed_m_s: tuple[float, float] = SPEED_RANGE_M_S, start_s: float = 0.0,
                    clear_m: float = 0.23, tries: int = 1000) -> Person:
    """A seeded Person: from far_m away in to a point approach_m from the base axis (xy), then out another way.

    keep_out_xy_m : (x0, y0, x1, y1) boxes the path keeps clear_m from (default: the iiwa_table scene's table top,
    the body radius and 5 cm). Raises ValueError when no path fits in ``tries`` draws.
    """
    base = np.asarray(base_xy_m, dtype=np.float64)
    for _ in range(tries):
        phi = rng.uniform(-math.pi, math.pi)
        radial = np.array([math.cos(phi), math.sin(phi)])
        p = base + rng.uniform(*approach_m) * radial
        turn_in, turn_out = rng.uniform(math.radians(35), math.radians(80), 2)
        side = rng.choice([-1.0, 1.0])
        d_in = _rotate(radial, side * turn_in)
        d_out = _rotate(radial, -side * turn_out)
        way = np.array([p + far_m * d_in, p, p + far_m * d_out])
        s = np.linspace(0.0, 1.0, 200)[:, None]
        samples = np.vstack([way[0] + s * (way[1] - way[0]), way[1] + s * (way[2] - way[1])])
        if _outside_boxes(samples, keep_out_xy_m, clear_m):
            return Person(way, float(rng.uniform(*speed_m_s)), start_s)
    raise ValueError(f"walk_in_and_out: no path {approach_m} m from the base clear of {list(keep_out_xy_m)} in "
                     f"{tries} draws")


def _rotate(v: np.ndarray, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class PersonTruth:
    """The true signed distance between a Person and each link of an arm (python-fcl; see the module docstring).

    setup : controller.arm_scene.ArmSetup (its URDF's collision shapes, its kinematics ``kin.link_poses``).
    """

    def __init__(self, setup: Any, person: Person) -> None:
        import fcl

        from clearance.controller.sim.arm_truth import ArmTruth, geometry_shapes
        from clearance.server.model.urdf import load_urdf

        model = load_urdf(setup.urdf_path, package_paths=setup.package_paths)
        links = {}
        for link in model.links:
            geoms = link.collisions or link.visuals
            if geoms:
                links[link.name] = [s for g in geoms for s in geometry_shapes(g, model.path)]
        body, head = person.poses(0.0)
        world = {"person": [(fcl.Cylinder(person.body_radius_m, person.shoulder_m), body),
                            (fcl.Sphere(person.head_radius_m), head)]}
        self.person = person
        self.links = tuple(links)
        tree = setup.kin.tree
        #: the links a joint moves (the base's clearance to a passer-by is the table's business, not the law's)
        self.moving = np.array([not tree.is_fixed_to_base(n) for n in self.links])
        self._truth = ArmTruth(setup.kin.link_poses, links, world, [(n, "person") for n in self.links])

    def distances(self, t_s: float, q: Sequence[float]) -> np.ndarray:
        """(L,) signed distance, metres, of each link (``links`` order) to the person at time t_s, joints q."""
        self._truth.move_world("person", list(self.person.poses(t_s)))
        return self._truth.clearances(q)

    def distance(self, t_s: float, q: Sequence[float], *, moving_only: bool = False) -> tuple[float, str]:
        """(the smallest signed distance person-to-arm, metres; the link it is to), over every link with geometry
        or (moving_only) over the links a joint moves."""
        d = self.distances(t_s, q)
        if moving_only:
            d = np.where(self.moving, d, np.inf)
        k = int(np.argmin(d))
        return float(d[k]), self.links[k]
