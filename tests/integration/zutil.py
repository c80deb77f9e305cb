"""Small seeded scenes uploaded to an --empty daemon (no dependence on the paper scene)."""
from __future__ import annotations

import numpy as np


def arm_points(n: int = 300, seed: int = 0) -> np.ndarray:
    """(n, 3) metres in the "arm" frame: a 0.1 m blob around its origin."""
    return np.random.default_rng(seed).normal(scale=0.05, size=(n, 3))


def env_points(n: int = 2000, seed: int = 1) -> np.ndarray:
    """(n, 3) metres, world frame: a 2 m x 2 m floor patch at z = 0."""
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]


def pose_z(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def upload_basic(client, margin_m: float = 0.2) -> None:
    client.put_cloud("env", env_points())
    client.put_cloud("arm", arm_points(), frame="arm", pairs=[("arm", "env", margin_m)])
