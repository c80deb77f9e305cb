"""Shared test helpers for URDF robots: pybullet_data paths, small URDFs written to files, random configurations."""
from __future__ import annotations

import os

import numpy as np
import pybullet_data

DATA = pybullet_data.getDataPath()
IIWA = os.path.join(DATA, "kuka_iiwa", "model.urdf")
PANDA = os.path.join(DATA, "franka_panda", "panda.urdf")
XARM6 = os.path.join(DATA, "xarm", "xarm6_robot.urdf")
XARM6_GRIPPER = os.path.join(DATA, "xarm", "xarm6_with_gripper.urdf")
R2D2 = os.path.join(DATA, "r2d2.urdf")  # continuous, prismatic and fixed joints; boxes and cylinders
#: URDFs from pybullet_data the FK is verified on (iiwa: the tuned one; panda and xarm6 were not tuned on).
FK_ROBOTS = (IIWA, PANDA, XARM6, XARM6_GRIPPER, R2D2)

LIMIT = '<limit lower="{lo}" upper="{hi}" effort="10" velocity="2"/>'


def link(name: str, body: str = "") -> str:
    return f'<link name="{name}">{body}</link>'


def joint(name: str, parent: str, child: str, kind: str = "revolute", *, xyz: str = "0 0 0.1", rpy: str = "0 0 0",
          axis: str = "0 0 1", lo: float = -2.0, hi: float = 2.0, extra: str = "") -> str:
    limit = LIMIT.format(lo=lo, hi=hi) if kind in ("revolute", "prismatic") else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{limit}{extra}</joint>')


def robot(*elements: str, name: str = "r") -> str:
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n' + "\n".join(elements) + "\n</robot>\n"


def box_collision(size: str, xyz: str = "0 0 0", rpy: str = "0 0 0") -> str:
    return f'<collision><origin xyz="{xyz}" rpy="{rpy}"/><geometry><box size="{size}"/></geometry></collision>'


def write(tmp_path, text: str, name: str = "robot.urdf") -> str:
    path = os.path.join(os.fspath(tmp_path), name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def random_configurations(tree, n: int, seed: int) -> np.ndarray:
    """(n, dof) uniform within the limits (continuous joints over [-pi, pi])."""
    lo, hi = tree.sampling_bounds()
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, tree.dof))
