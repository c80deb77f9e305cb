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

    def _world(self, name: str, poses) -> tuple[np.ndarray, np.ndarray]:
        T = poses.get(name, np.eye(4))
        return self.scene.clouds[name].points_local @ T[:3, :3].T + T[:3, 3], T

    def distance(self, poses, a: str, b: str, upper_m: float = np.inf) -> float:
        """The signed distance of (a, b): the closest point pair's (inf beyond ``upper_m``), or -1 when a point
        of one lies inside the other's solid (the server's "penetrating": within any margin)."""
        pa, Ta = self._world(a, poses)
        pb, Tb = self._world(b, poses)
        for pts, other, T in ((pa, b, Tb), (pb, a, Ta)):
            solid = self.scene.clouds[other].solid
            if solid is not None:
                local = (pts - T[:3, 3]) @ T[:3, :3]
                # only points within a part's enclosing sphere can be inside it (solid.h: centre, radius)
                near = (np.linalg.norm(local[:, None, :] - solid.parts[None, :, 16:19], axis=2)
                        <= solid.parts[None, :, 19]).any(axis=1)
                if near.any() and (solid.depth(local[near])[0] > 0.0).any():
                    return -1.0
        in_b = (pa - Tb[:3, 3]) @ Tb[:3, :3]  # a's points in b's frame: distances are kept
        return float(self.trees[b].query(in_b, distance_upper_bound=upper_m)[0].min())

    def clearances(self, q, upper_m: float = 0.1) -> np.ndarray:
        """(m,) distance - margin of every pair at q (inf where more than ``upper_m`` above the margin)."""
        poses = self.scene.poses_from_joints(self.robot, q)
        return np.array([self.distance(poses, a, b, m + upper_m) - m for a, b, m in self.pairs])

    def within(self, q) -> bool:
        return bool((self.clearances(q) <= 0.0).any())
