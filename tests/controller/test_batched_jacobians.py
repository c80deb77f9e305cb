"""The law's batched kinematics (controller.arm.ArmFrames.point_jacobians, controller.robot.relative_jacobians)
against finite differences of our forward kinematics, point by point, on the iiwa 14 and on pybullet_data's
panda (a prismatic finger and a mimic joint off the chain); the crane's frames pair by pair."""
from __future__ import annotations

import os

import numpy as np
import pytest
from urdf_helpers import PANDA

from clearance.controller.arm import ArmKinematics
from clearance.controller.robot import CraneKinematics, relative_jacobian, relative_jacobians
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf
from clearance.server.scene import robot_from_scene, scene_table

HERE = os.path.dirname(__file__)
IIWA14 = os.path.normpath(os.path.join(HERE, "..", "..", "server", "scenes", "iiwa14", "iiwa14.urdf"))


def _fd(link_poses, q, link, p_link, h=1e-6):
    J = np.zeros((3, len(q)))
    for k in range(len(q)):
        dq = np.zeros(len(q))
        dq[k] = h
        Tp, Tm = link_poses(q + dq)[link], link_poses(q - dq)[link]
        J[:, k] = (Tp[:3, :3] @ p_link + Tp[:3, 3] - Tm[:3, :3] @ p_link - Tm[:3, 3]) / (2 * h)
    return J


@pytest.mark.parametrize("path,tcp", [(IIWA14, "iiwa_tool"), (PANDA, "panda_hand")])
def test_every_links_jacobians_in_one_call_equal_finite_differences(path, tcp):
    arm = ArmKinematics(KinematicTree.from_robot(load_urdf(path), name="r"), tcp, (0.0, 0.0, 0.1))
    rng = np.random.default_rng(5)
    names = arm.tree.link_names
    worst = 0.0
    for q in rng.uniform(arm.lower, arm.upper, size=(10, arm.dof)):
        fr = arm.frames(q)
        idx = rng.integers(0, len(names), size=12)
        p_link = rng.uniform(-0.2, 0.2, size=(12, 3))
        pts = np.array([fr.F[i][:3, :3] @ p + fr.F[i][:3, 3] for i, p in zip(idx, p_link)])
        J = fr.point_jacobians(idx, pts)
        assert J.shape == (12, 3, arm.dof)
        for k, (i, p) in enumerate(zip(idx, p_link)):
            worst = max(worst, float(np.abs(J[k] - _fd(arm.link_poses, q, names[i], p)).max()))
            assert np.array_equal(fr.point_jacobian(names[i], pts[k]), J[k])
    assert worst < 1e-8


def test_relative_jacobians_equal_the_pair_by_pair_ones_arm_and_crane():
    """Self pairs (both sides links), world pairs in either order, on the arm (one call) and the crane (a loop)."""
    rng = np.random.default_rng(8)
    arm = ArmKinematics(KinematicTree.from_robot(load_urdf(IIWA14), name="iiwa"), "iiwa_tool", (0.0, 0.0, 0.1))
    crane = CraneKinematics(robot_from_scene(scene_table(None), "crane"))
    for kin in (arm, crane):
        links = sorted(kin.links)
        for _ in range(10):
            q = rng.uniform(kin.lower, kin.upper)
            fr = kin.frames(q)
            pairs = []
            for _ in range(6):
                a, b = rng.choice(links, size=2, replace=False)
                kind = rng.integers(3)
                a, b = (a, b) if kind == 0 else ((a, "environment") if kind == 1 else ("environment", b))
                pairs.append((str(a), str(b), rng.normal(size=3), rng.normal(size=3)))
            got = relative_jacobians(fr, kin.links, pairs)
            want = np.array([relative_jacobian(fr, kin.links, *p) for p in pairs])
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="names no link of the robot"):
        relative_jacobians(arm.frames(rng.uniform(arm.lower, arm.upper)), arm.links,
                           [("table", "environment", np.zeros(3), np.zeros(3))])
