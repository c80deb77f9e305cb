"""Exact pair clearances of a scene at a robot configuration, from the scene itself and code we did not write:
scipy's exact nearest-neighbour search for the point distances, and each solid's depth test in numpy
(native/solids.py's numpy path: every point against every part) for penetration."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


class SceneOracle:
    """within(q) / clearances(q): the scene's monitored pairs (or ``pairs``: (a, b, margin_m)) at joint vector q."""

    def __init__(self, scene, robot: str, pairs=None) -> None:
        self.scene, self.robot = scene, robot
        self.pairs = [(p.a, p.b, p.margin_m) for p in scene.pairs] if pairs is None else list(pairs)
        self.trees = {n: cKDTree(c.points_local) for n, c in scene.clouds.items()}
        self.spheres = {}  # each cloud's enclosing sphere in its own frame (centre (3,), radius)
        for n, c in scene.clouds.items():
            centre = (c.points_local.min(axis=0) + c.points_local.max(axis=0)) / 2.0
            self.spheres[n] = centre, float(np.linalg.norm(c.points_local - centre, axis=1).max())

    def _world(self, name: str, poses) -> tuple[np.ndarray, np.ndarray]:
        T = poses.get(name, np.eye(4))
        return self.scene.clouds[name].points_local @ T[:3, :3].T + T[:3, 3], T

    def distance(self, poses, a: str, b: str, upper_m: float = np.inf) -> float:
        """The signed distance of (a, b): the closest point pair's (inf beyond ``upper_m``), or -1 when a point
        of one lies inside the other's solid (the server's "penetrating": within any margin)."""
        pa, _ = self._world(a, poses)
        pb, Tb = self._world(b, poses)
        for cloud, pts, other in ((a, pa, b), (b, pb, a)):
            if self._inside(cloud, pts, other, poses):
                return -1.0
        in_b = (pa - Tb[:3, 3]) @ Tb[:3, :3]  # a's points in b's frame: distances are kept
        return float(self.trees[b].query(in_b, distance_upper_bound=upper_m)[0].min())

    def _inside(self, cloud: str, pts_world: np.ndarray, other: str, poses) -> bool:
        """Whether a point of ``cloud`` (its world points (n, 3)) lies inside ``other``'s solid."""
        solid = self.scene.clouds[other].solid
        if solid is None:
            return False
        T_world_other, T_world_cloud = poses.get(other, np.eye(4)), poses.get(cloud, np.eye(4))
        # only points within a part's enclosing sphere (solid.h: centre, radius) can be inside it: none when the
        # cloud's own enclosing sphere meets none of them, else those the cloud's tree finds in one
        T_cloud_other = np.linalg.inv(T_world_cloud) @ T_world_other
        centres = solid.parts[:, 16:19] @ T_cloud_other[:3, :3].T + T_cloud_other[:3, 3]
        radii = solid.parts[:, 19]
        c, r = self.spheres[cloud]
        if (np.linalg.norm(centres - c, axis=1) > radii + r).all():
            return False
        near = np.unique(np.concatenate([self.trees[cloud].query_ball_point(ck, rk * (1.0 + 1e-12), return_sorted=False)
                                         for ck, rk in zip(centres, radii)]).astype(np.intp))
        if len(near) == 0:
            return False
        local = (pts_world[near] - T_world_other[:3, 3]) @ T_world_other[:3, :3]
        return bool((solid.depth(local)[0] > 0.0).any())

    def clearances(self, q, upper_m: float = 0.1) -> np.ndarray:
        """(m,) distance - margin of every pair at q (inf where more than ``upper_m`` above the margin)."""
        poses = self.scene.poses_from_joints(self.robot, q)
        return np.array([self.distance(poses, a, b, m + upper_m) - m for a, b, m in self.pairs])

    def within(self, q) -> bool:
        return bool((self.clearances(q) <= 0.0).any())
