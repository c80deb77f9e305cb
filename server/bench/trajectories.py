"""The benchmarks' poses: seeded crane configurations near and far from the environment, and paths through them;
for a URDF robot, paths through random configurations that keep it above the floor and out of contact."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import DEFAULT_CRANE, CraneModel, frame_poses
from clearance.server.model.scenario import (
    GRID_SPACING_M,
    WorkingArea,
    environment_grid_cloud,
    grabber_cloud,
)


def scaled_environment(n_points: int, **kwargs) -> np.ndarray:
    """The same floor-and-box geometry on a finer grid with about ``n_points`` points.

    For scaling benchmarks (e.g. 55_000, 550_000, 1_000_000). The count scales as
    1 / spacing², so one correction step lands within a few percent.
    Returns (m, 3) float64, world frame; kwargs go to environment_grid_cloud.
    """
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 100:
        raise InvalidInput(f"n_points: expected an integer >= 100, got {n_points!r}")
    kwargs.pop("spacing_m", None)
    spacing = GRID_SPACING_M
    base = len(environment_grid_cloud(spacing_m=spacing, **kwargs))
    for _ in range(2):
        spacing *= math.sqrt(base / n_points)
        pts = environment_grid_cloud(spacing_m=spacing, **kwargs)
        base = len(pts)
    return pts


def _grabber_clearance(
    model: CraneModel, Q: np.ndarray, points_grabber: np.ndarray, tree: cKDTree, upper_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per configuration (m,): smallest grabber-environment point distance (inf beyond upper_m), grabber bottom z."""
    yaw_joint = model.grabber.yaw_joint
    p_tcp = np.array([frame_poses(model, q)[-1][:3, 3] for q in Q]).reshape(-1, 3)
    yaw = model.base_yaw_rad + Q[:, yaw_joint]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, y, z = points_grabber[:, 0], points_grabber[:, 1], points_grabber[:, 2]
    # (m, k, 3): Rz(yaw) r_g + p_TCP for every configuration, queried in one call
    pts = np.stack([c * x - s * y, s * x + c * y, np.broadcast_to(z, (len(Q), len(z)))], axis=-1) + p_tcp[:, None, :]
    dist = tree.query(pts.reshape(-1, 3), k=1, distance_upper_bound=upper_m)[0].reshape(len(Q), -1)
    d, z_bottom = dist.min(axis=1), pts[:, :, 2].min(axis=1)
    return d, z_bottom


def random_configurations(
    model: CraneModel = DEFAULT_CRANE,
    n: int = 1000,
    seed: int = 0,
    *,
    points_environment_world: np.ndarray | None = None,
    points_grabber: np.ndarray | None = None,
    touching_fraction: float = 0.1,
    near_fraction: float = 0.4,
    touching_m: float = 0.03,
    near_m: float = 0.5,
    floor_tolerance_m: float = 0.02,
) -> np.ndarray:
    """Q : (n, dof) float64 joint vectors within the limits, for distance benchmarks.

    A seeded mix, shuffled: ``touching_fraction`` with the grabber cloud within
    ``touching_m`` of the environment cloud (3 cm: the grid spacing, i.e. in
    contact), ``near_fraction`` within (touching_m, near_m], the rest uniform
    over the joint limits (mostly far, and so exercising the cheap path). Near
    and touching ones are found by rejection (slew restricted to the working
    sector ± 15°, KD-tree distance of the grabber's cloud); configurations with
    the grabber more than ``floor_tolerance_m`` under the floor are refused.
    Environment and grabber clouds default to the paper's.
    """
    if model.grabber is None:
        raise InvalidInput(f"random_configurations: robot {model.name!r} has no grabber")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InvalidInput(f"n: expected an integer >= 0, got {n!r}")
    rng = np.random.default_rng(seed)
    env = environment_grid_cloud() if points_environment_world is None else np.asarray(points_environment_world, dtype=np.float64)
    grab = grabber_cloud() if points_grabber is None else np.asarray(points_grabber, dtype=np.float64)
    grab_coarse = grab[:: max(1, len(grab) // 200)]  # the screening subset
    tree = cKDTree(env)
    lo, hi = model.lower, model.upper
    n_touch = int(round(touching_fraction * n))
    n_near = int(round(near_fraction * n))
    n_far = n - n_touch - n_near
    if n_far < 0:
        raise InvalidInput("touching_fraction + near_fraction: expected <= 1")

    far = lo + rng.random((n_far, model.dof)) * (hi - lo)
    # Screening bounds: the grabber lies within radius_m of its box centre, and
    # every grabber point within gap_m of the coarse subset.
    centre = (grab.min(axis=0) + grab.max(axis=0)) / 2.0
    radius_m = float(np.linalg.norm(grab - centre, axis=1).max())
    gap_m = float(cKDTree(grab_coarse).query(grab)[0].max())
    # Biased candidates: slew within the working sector (about +x) ± 15°.
    yaw_joint = model.grabber.yaw_joint
    half = WorkingArea().half_angle_rad + math.radians(15.0)
    slo, shi = max(lo[yaw_joint], -half - model.base_yaw_rad), min(hi[yaw_joint], half - model.base_yaw_rad)
    touch: list[np.ndarray] = []
    near: list[np.ndarray] = []
    for _ in range(400):  # batches; bounded so a scene without a near region ends
        if len(touch) >= n_touch and len(near) >= n_near:
            break
        band = near_m if len(near) < n_near else touching_m
        C = lo + rng.random((512, model.dof)) * (hi - lo)
        C[:, yaw_joint] = slo + rng.random(512) * (shi - slo)
        d_c, zb = _grabber_clearance(model, C, centre[None, :], tree, band + radius_m)
        zb -= radius_m
        C = C[(d_c - radius_m <= band) & (zb >= -floor_tolerance_m - 2 * radius_m)]
        if not len(C):
            continue
        d_coarse, zb = _grabber_clearance(model, C, grab_coarse, tree, band + gap_m)
        ok = (d_coarse - gap_m <= band) & (zb >= -floor_tolerance_m - gap_m)
        C, d_coarse, zb = C[ok], d_coarse[ok], zb[ok]
        # The true distance d is in [d_coarse - gap_m, d_coarse]: only the
        # ambiguous ones need the full cloud.
        sure = (d_coarse - gap_m > touching_m) & (d_coarse <= near_m) & (zb - gap_m >= -floor_tolerance_m)
        d_all, zb_all = d_coarse.copy(), zb.copy()
        if (~sure).any():
            d_all[~sure], zb_all[~sure] = _grabber_clearance(model, C[~sure], grab, tree, band)
        for q, d, z in zip(C, d_all, zb_all):
            if z < -floor_tolerance_m:
                continue
            if d <= touching_m and len(touch) < n_touch:
                touch.append(q)
            elif touching_m < d <= near_m and len(near) < n_near:
                near.append(q)
    if len(touch) < n_touch or len(near) < n_near:
        raise InvalidInput(
            f"random_configurations: found only {len(touch)}/{n_touch} touching and {len(near)}/{n_near} near configurations"
        )
    Q = np.concatenate([far, np.array(touch).reshape(-1, model.dof), np.array(near).reshape(-1, model.dof)])
    return Q[rng.permutation(len(Q))]


def trajectory(model, n: int, seed: int, steps_per_leg: int = 40) -> np.ndarray:
    """(n, dof) joint vectors: straight legs between random waypoints, as a controller moves."""
    legs = max(2, math.ceil(n / steps_per_leg) + 1)
    way = np.asarray(random_configurations(model, legs, seed))
    s = np.linspace(0.0, 1.0, steps_per_leg, endpoint=False)[:, None]
    path = np.concatenate([way[i] + s * (way[i + 1] - way[i]) for i in range(legs - 1)])
    return path[:n]


def scene_trajectory(scene: Any, robot: str, n: int, seed: int, steps_per_leg: int = 40) -> np.ndarray:
    """(n, dof) joint vectors of ``robot`` along straight legs between random waypoints: the crane's
    ``trajectory``, or ``urdf_trajectory`` for a URDF robot."""
    model = scene.robots[robot]
    if model.kind == "urdf":
        return urdf_trajectory(scene, robot, n, seed, steps_per_leg)
    return trajectory(model, n, seed, steps_per_leg)


def urdf_trajectory(scene: Any, robot: str, n: int, seed: int, steps_per_leg: int = 40, *,
                    contact_m: float | None = None, max_tries: int = 2000) -> np.ndarray:
    """(n, dof) joint vectors of a URDF robot: straight legs in joint space between uniform random waypoints
    within the limits, every step of every leg acceptable: no point of a moving link cloud below the lowest
    world point (the floor) and no monitored pair of the robot closer than ``contact_m`` (default: the link
    clouds' spacing; closer is contact). A controller's path: near the environment and far, never through it.
    """
    from clearance.server.engine import DistanceEngine

    model = scene.robots[robot]
    tree = model.tree
    lo, hi = tree.sampling_bounds()
    rng = np.random.default_rng(seed)
    world = [c.points_local for c in scene.clouds.values() if c.robot is None and c.frame == "world"]
    floor_z = min(float(p[:, 2].min()) for p in world) if world else -math.inf
    mine = {n_ for n_, c in scene.clouds.items() if c.robot == robot}
    moving = [n_ for n_ in mine if not tree.is_fixed_to_base(scene.clouds[n_].link)]
    if contact_m is None:
        contact_m = min((c.spacing_m for c in model.clouds.values()), default=0.0)
    engine = DistanceEngine.of_scene(scene)
    pairs = [(p.a, p.b) for p in scene.pairs if p.a in mine or p.b in mine]

    def ok(q: np.ndarray) -> bool:
        poses = scene.poses_from_joints(robot, q)
        for name in moving:
            T = poses[name]
            if (scene.clouds[name].points_local @ T[2, :3] + T[2, 3]).min() < floor_z:
                return False
        return not pairs or engine.query(poses, pairs=pairs).min_distance_m >= contact_m

    def waypoint() -> np.ndarray:
        for _ in range(max_tries):
            q = rng.uniform(lo, hi)
            if ok(q):
                return q
        raise InvalidInput(f"urdf_trajectory: no acceptable configuration of {robot!r} in {max_tries} tries")

    s = np.linspace(0.0, 1.0, steps_per_leg, endpoint=False)[:, None]
    path, a = [], waypoint()
    tries = 0
    while sum(len(leg) for leg in path) < n:
        b = waypoint()
        leg = a + s * (b - a)
        if all(ok(q) for q in leg[1:]):
            path.append(leg)
            a = b
        elif (tries := tries + 1) > max_tries:
            raise InvalidInput(f"urdf_trajectory: no acceptable leg of {robot!r} in {max_tries} tries")
    return np.concatenate(path)[:n]


def scene_path_joints(scene: Any, n: int, seed: int) -> tuple[str, np.ndarray]:
    """(the scene's first robot, (n, dof) joint vectors): a path through seeded random configurations."""
    robot = next(iter(scene.robots))
    model = scene.robots[robot]
    if model.kind == "urdf":
        return robot, urdf_trajectory(scene, robot, n, seed)
    env = next((c.points_local for c in scene.clouds.values() if c.robot is None), None)
    waypoints = random_configurations(model, max(2, n // 100 + 2), seed, points_environment_world=env)
    s = np.linspace(0, len(waypoints) - 1, n)
    i = np.minimum(s.astype(int), len(waypoints) - 2)
    f = (s - i)[:, None]
    return robot, waypoints[i] * (1 - f) + waypoints[i + 1] * f
