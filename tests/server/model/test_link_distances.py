"""URDF link clouds posed by our FK, queried through the distance engine, against brute force (scipy cdist).

The engine is used here, in the test only (the model layer knows no engine): the
robot's link clouds against an environment and against each other, over random
configurations, every answer within the range equal to the brute-force
distance of the same posed points.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation
from urdf_helpers import IIWA, PANDA, random_configurations

from clearance.server.engine import DistanceEngine, PairSpec
from clearance.server.model.link_clouds import link_clouds
from clearance.server.model.self_collision import compute_self_collision_pairs
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

RANGE_M = 1.0


def _environment(rng):
    """A floor patch and a box's faces near the arm: (n, 3) world points on a 2 cm grid, jittered."""
    g = np.arange(-0.8, 0.8, 0.02)
    X, Y = np.meshgrid(g, g)
    floor = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, -0.01)])
    s = np.arange(0.0, 0.3, 0.02)
    A, B = np.meshgrid(s, s)
    box = np.concatenate([np.column_stack([np.full(A.size, 0.45), A.ravel() - 0.15, B.ravel() + 0.2]),
                          np.column_stack([A.ravel() + 0.45, np.full(A.size, -0.15), B.ravel() + 0.2])])
    pts = np.concatenate([floor, box])
    return pts + rng.normal(scale=0.002, size=pts.shape)


@pytest.mark.parametrize("path", [IIWA, PANDA], ids=["iiwa", "panda"])
def test_link_cloud_distances_equal_brute_force(path):
    rng = np.random.default_rng(21)
    robot = load_urdf(path)
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = Rotation.from_euler("z", 0.4).as_matrix()
    T_world_base[:3, 3] = [0.05, -0.02, 0.0]
    tree = KinematicTree.from_robot(robot, T_world_base=T_world_base, name="arm")
    clouds = link_clouds(robot, robot_name="arm", spacing_m=0.02)
    env = _environment(rng)
    scp = compute_self_collision_pairs(robot, margin_m=0.05, samples=300, seed=0)
    engine = DistanceEngine(range_m=RANGE_M)
    for c in clouds.values():
        engine.put_cloud(c.name, c.points_link, frame=c.frame)
    engine.put_cloud("environment", env)
    env_pairs = [PairSpec(n, "environment", 0.1) for n in clouds]
    self_pairs = [PairSpec(a, b, 0.05) for a, b in scp.checked]
    # the disabled non-adjacent pairs too: the engine must be exact for any two links
    self_pairs += [PairSpec(a, b, 0.05) for (a, b), why in scp.disabled.items() if why != "adjacent"]
    engine.set_pairs(env_pairs + self_pairs)
    checked = 0
    for q in random_configurations(tree, 15, seed=22):
        T = tree.link_poses(q)
        poses = {n: T[c.link] for n, c in clouds.items()}
        world = {n: c.points_link @ poses[n][:3, :3].T + poses[n][:3, 3] for n, c in clouds.items()}
        world["environment"] = env
        result = engine.query(poses)
        for spec in env_pairs + self_pairs:
            brute = cdist(world[spec.a], world[spec.b]).min()
            got = result.pair(spec.a, spec.b)
            if brute <= RANGE_M:
                assert abs(got.distance_m - brute) <= 1e-9, (spec.a, spec.b, got.distance_m, brute)
                checked += 1
            else:
                assert got.distance_m == np.inf and got.lower_bound_m <= brute
    assert checked > 15 * len(clouds)  # most pairs were within the range: the comparison had numbers to compare
