"""The law's model of a URDF arm (controller.arm): Jacobians against finite differences and pinocchio, limits, bad input.

Oracles: central finite differences of our own forward kinematics, and
pinocchio's frame Jacobians (code we did not write) for the iiwa 14 URDF the
project ships and for pybullet_data's panda (fixed joints, a prismatic finger
and a mimic joint off the chain).
"""
from __future__ import annotations

import math
import os

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation
from urdf_helpers import PANDA, joint, link, robot, write

from clearance.controller.arm import TASK_POSE, ArmKinematics, GoalOutOfReach
from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

HERE = os.path.dirname(__file__)
IIWA14 = os.path.normpath(os.path.join(HERE, "..", "..", "server", "scenes", "iiwa14", "iiwa14.urdf"))
TOOL_OFFSET = (0.0, 0.0, 0.10)


def _arm(path=IIWA14, tcp="iiwa_tool", offset=TOOL_OFFSET, **kw):
    return ArmKinematics(KinematicTree.from_robot(load_urdf(path), name="r"), tcp, offset, **kw)


def _random_q(arm, n, seed):
    return np.random.default_rng(seed).uniform(arm.lower, arm.upper, size=(n, arm.dof))


def _fd_point(arm, q, link_name, p_link, h=1e-6):
    """Central differences of a point fixed to a link (p_link in the link's frame)."""
    J = np.zeros((3, arm.dof))
    for k in range(arm.dof):
        dq = np.zeros(arm.dof)
        dq[k] = h
        Tp, Tm = arm.link_poses(q + dq)[link_name], arm.link_poses(q - dq)[link_name]
        J[:, k] = (Tp[:3, :3] @ p_link + Tp[:3, 3] - Tm[:3, :3] @ p_link - Tm[:3, 3]) / (2 * h)
    return J


@pytest.mark.parametrize("path,tcp", [(IIWA14, "iiwa_tool"), (PANDA, "panda_hand")])
def test_point_jacobians_of_every_link_equal_finite_differences(path, tcp):
    arm = _arm(path, tcp)
    rng = np.random.default_rng(1)
    worst = 0.0
    for q in _random_q(arm, 20, 2):
        fr = arm.frames(q)
        for name in arm.tree.link_names:
            p_link = rng.uniform(-0.2, 0.2, 3)
            T = fr.link_pose(name)
            J = fr.point_jacobian(name, T[:3, :3] @ p_link + T[:3, 3])
            worst = max(worst, float(np.abs(J - _fd_point(arm, q, name, p_link)).max()))
    assert worst < 1e-8


def test_tcp_and_pose_task_jacobians_equal_finite_differences():
    arm = _arm(task=TASK_POSE)
    h = 1e-6
    for q in _random_q(arm, 30, 3):
        fr = arm.frames(q)
        J = fr.task_jacobian()
        assert J.shape == (6, 7)
        for k in range(arm.dof):
            dq = np.zeros(arm.dof)
            dq[k] = h
            fp, fm = arm.frames(q + dq), arm.frames(q - dq)
            np.testing.assert_allclose(J[:3, k], (fp.p_tcp - fm.p_tcp) / (2 * h), atol=1e-8)
            w = Rotation.from_matrix(fp.R_tcp @ fm.R_tcp.T).as_rotvec() / (2 * h)
            np.testing.assert_allclose(J[3:, k], w, atol=1e-8)


def _pin_point_jacobian(model, data, frame, q_pin, p_world):
    """pinocchio: the frame's 6-D Jacobian (world-aligned), moved to a point fixed to the frame."""
    pin.computeJointJacobians(model, data, q_pin)
    pin.updateFramePlacements(model, data)
    fid = model.getFrameId(frame, pin.FrameType.BODY)
    J6 = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    r = p_world - data.oMf[fid].translation
    skew = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    return J6[:3] - skew @ J6[3:], J6[3:]


def test_jacobians_equal_pinocchio_on_the_shipped_arm():
    arm = _arm(task=TASK_POSE)
    model = pin.buildModelFromUrdf(IIWA14)
    data = model.createData()
    idx = [model.joints[model.getJointId(n)].idx_v for n in arm.joint_names]
    rng = np.random.default_rng(4)
    for q in _random_q(arm, 50, 5):
        q_pin = pin.neutral(model)
        for k, n in enumerate(arm.joint_names):
            q_pin[model.joints[model.getJointId(n)].idx_q] = q[k]
        fr = arm.frames(q)
        Jv, Jw = _pin_point_jacobian(model, data, arm.tcp_link, q_pin, fr.p_tcp)
        np.testing.assert_allclose(fr.tcp_jacobian(), Jv[:, idx], atol=1e-12)
        np.testing.assert_allclose(fr.angular_jacobian(), Jw[:, idx], atol=1e-12)
        name = rng.choice(arm.tree.link_names[1:])
        p = rng.uniform(-0.5, 0.5, 3) + np.array([0, 0, 0.6])
        Jv, _ = _pin_point_jacobian(model, data, name, q_pin, p)
        np.testing.assert_allclose(fr.point_jacobian(name, p), Jv[:, idx], atol=1e-12)


def test_the_chain_is_the_joints_moving_the_tcp_and_the_rest_are_held():
    arm = _arm(PANDA, "panda_hand", (0, 0, 0.1), q_hold=[0.0] * 7 + [0.03])
    assert arm.dof == 7 and arm.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    q = _random_q(arm, 1, 6)[0]
    full = arm.full_q(q)
    assert full.shape == (8,) and full[-1] == pytest.approx(0.03)
    P = arm.link_poses(q)
    F = arm.tree.link_poses(full)
    for n in arm.tree.link_names:
        np.testing.assert_allclose(P[n], F[n], atol=1e-15)
    # a finger (moved by the held prismatic joint) has no controlled column but the arm's
    fr = arm.frames(q)
    J = fr.point_jacobian("panda_leftfinger", F["panda_leftfinger"][:3, 3])
    np.testing.assert_allclose(J, fr.point_jacobian("panda_hand", F["panda_leftfinger"][:3, 3]), atol=1e-15)
    assert {"panda_hand", "panda_link8"} <= arm.ee_links and "panda_link6" not in arm.ee_links


def test_limits_from_the_urdf_and_overrides():
    arm = _arm()
    np.testing.assert_allclose(np.degrees(arm.upper), [170, 120, 170, 120, 170, 120, 175], atol=1e-9)
    np.testing.assert_allclose(np.degrees(arm.v_max), [85, 85, 100, 75, 130, 135, 135], atol=1e-9)
    np.testing.assert_allclose(arm.a_max, arm.v_max / 0.25)
    arm2 = _arm(a_max=[2.0] * 7, v_max=[1.0] * 7, lower=[-1.0] * 7, upper=[1.0] * 7)
    assert arm2.a_max.tolist() == [2.0] * 7 and arm2.v_max.tolist() == [1.0] * 7 and arm2.upper.tolist() == [1.0] * 7


def test_reach_bounds_every_tcp_and_goals_beyond_it_are_refused():
    arm = _arm()
    Q = _random_q(arm, 3000, 7)
    d = np.array([np.linalg.norm(arm.tcp_position(q) - arm.reach_anchor_world) for q in Q])
    assert d.max() <= arm.reach_m + 1e-12
    np.testing.assert_allclose(arm.reach_anchor_world, [0.0, 0.0, 0.36])  # the shoulder
    assert arm.reach_m == pytest.approx(0.42 + 0.40 + 0.126 + 0.10)  # straight: upper arm, forearm, wrist, tool
    arm.check_goal([0.5, 0.0, 0.5])
    with pytest.raises(GoalOutOfReach, match=r"outside the workspace of robot 'r': 1\.6\d\d m from \[0\.0, 0\.0, 0\.36\], "
                                              r"its reach is 1\.046 m"):
        arm.check_goal([1.6, 0.0, 0.5])


# ------------------------------------------------------------------ bad input, one line each
def test_a_tcp_link_that_does_not_exist_is_named_with_the_links():
    with pytest.raises(UnknownObject, match=r"robot 'r' has no TCP link 'flange'; links: iiwa_link_0, iiwa_link_1"):
        _arm(tcp="flange")


def test_a_chain_with_fewer_joints_than_the_task_is_refused(tmp_path):
    two = write(tmp_path, robot(link("base"), link("a"), link("b"), joint("j1", "base", "a"), joint("j2", "a", "b",
                                                                                                    axis="0 1 0")))
    tree = KinematicTree.from_robot(load_urdf(two), name="two")
    with pytest.raises(InvalidInput) as e:
        ArmKinematics(tree, "b")
    assert str(e.value) == "robot 'two': the chain to 'b' has 2 joints (j1, j2), the position task needs at least 3"
    assert "\n" not in str(e.value)
    with pytest.raises(InvalidInput, match=r"the chain to 'iiwa_link_4' has 4 joints .* the pose task needs at least 6"):
        _arm(tcp="iiwa_link_4", task=TASK_POSE)


def test_a_joint_without_a_velocity_limit_needs_one_from_the_scene(tmp_path):
    urdf = write(tmp_path, robot(link("base"), link("a"), link("b"), link("c"), joint("j1", "base", "a"),
                                 joint("j2", "a", "b", axis="0 1 0"), joint("j3", "b", "c", kind="continuous")))
    tree = KinematicTree.from_robot(load_urdf(urdf), name="c")
    with pytest.raises(InvalidInput, match=r"joint\(s\) j3 without a velocity limit .* give v_max in the scene"):
        ArmKinematics(tree, "c")
    arm = ArmKinematics(tree, "c", v_max=[2.0, 2.0, 2.0])
    assert arm.upper[2] == pytest.approx(math.pi) and arm.lower[2] == pytest.approx(-math.pi)  # continuous: +-pi


@pytest.mark.parametrize("kw,msg", [({"a_max": [1.0] * 6}, r"a_max of robot 'r': expected 7 finite positive numbers"),
                                    ({"a_max": [1.0] * 6 + [-1.0]}, r"a_max .* positive"),
                                    ({"tcp_offset_m": [0.0, 0.1]}, r"tcp_offset_m of robot 'r': expected 3"),
                                    ({"task": "orientation"}, r"task of robot 'r': expected one of \('position', 'pose'\)")])
def test_bad_settings_name_the_field(kw, msg):
    offset = kw.pop("tcp_offset_m", TOOL_OFFSET)
    with pytest.raises(InvalidInput, match=msg):
        _arm(offset=offset, **kw)
