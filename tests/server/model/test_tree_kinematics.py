"""Forward kinematics of URDF trees against code we did not write: pinocchio and yourdfpy (float64), pybullet (float32).

Tolerances: pinocchio and yourdfpy compute in float64 like us, so every link
frame must agree to 1e-9 m / 1e-9 rad (we see ~1e-15). pybullet's wheel
computes in single precision (iiwa's 0.1575 m comes back as 0.1574999988), so
against it 1e-6 m / 2e-6 rad is what any float64 implementation can meet
(we see ~1e-7).
"""
from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from urdf_helpers import (
    FK_ROBOTS,
    IIWA,
    PANDA,
    R2D2,
    XARM6,
    XARM6_GRIPPER,
    joint,
    link,
    random_configurations,
    robot,
    write,
)
from urdf_oracles import pinocchio_frames, pybullet_frames, yourdfpy_frames

from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model.tree_kinematics import JOINT_FIXED, JOINT_PRISMATIC, JOINT_REVOLUTE, KinematicTree
from clearance.server.model.urdf import load_urdf

N_CONFIGS = 100


def _tree(path, **kw):
    return KinematicTree.from_robot(load_urdf(path), **kw)


def _rot_err(Ra, Rb):
    return Rotation.from_matrix(Ra.T @ Rb).magnitude()


def _worst(F_ours, F_ref):
    """(max position error m, max rotation error rad) over paired (…, 4, 4) frames."""
    pos = np.linalg.norm(F_ours[..., :3, 3] - F_ref[..., :3, 3], axis=-1).max()
    rot = max(_rot_err(a[:3, :3], b[:3, :3]) for a, b in zip(F_ours.reshape(-1, 4, 4), F_ref.reshape(-1, 4, 4)))
    return float(pos), float(rot)


@pytest.mark.parametrize("path", FK_ROBOTS, ids=os.path.basename)
def test_every_link_frame_equals_pinocchio_and_yourdfpy_in_float64(path):
    tree = _tree(path)
    Q = random_configurations(tree, N_CONFIGS, seed=1)
    F = tree.frames_batch(Q)
    for name, ref in (("pinocchio", pinocchio_frames(path, tree, Q)), ("yourdfpy", yourdfpy_frames(path, tree, Q))):
        pos, rot = _worst(F, ref)
        assert pos <= 1e-9 and rot <= 1e-9, (name, pos, rot)


@pytest.mark.parametrize("path", [IIWA, PANDA, XARM6], ids=os.path.basename)
def test_every_link_frame_equals_pybullet_within_its_float32(path):
    rng = np.random.default_rng(7)
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    T_world_base[:3, 3] = rng.uniform(-1, 1, 3)
    tree = _tree(path, T_world_base=T_world_base)
    Q = random_configurations(tree, N_CONFIGS, seed=2)
    pos, rot = _worst(tree.frames_batch(Q), pybullet_frames(path, tree, Q, T_world_base))
    assert pos <= 1e-6 and rot <= 2e-6, (pos, rot)


def test_single_and_batched_and_map_forms_agree():
    tree = _tree(PANDA)
    Q = random_configurations(tree, 5, seed=3)
    F = tree.frames_batch(Q)
    for b in range(len(Q)):
        np.testing.assert_array_equal(tree.link_frames(Q[b]), F[b])
        by_name = dict(zip(tree.joint_names, Q[b].tolist()))
        np.testing.assert_array_equal(tree.link_frames(by_name), F[b])
        poses = tree.link_poses(list(Q[b]))
        assert list(poses) == list(tree.link_names)
        np.testing.assert_array_equal(poses["panda_hand"], F[b, tree.link_index("panda_hand")])


# ------------------------------------------------------------------ the flat arrays
def test_flat_arrays_are_topological_and_read_only():
    tree = _tree(PANDA)
    n = len(tree.link_names)
    assert tree.parent[0] == -1 and all(0 <= tree.parent[i] < i for i in range(1, n))
    assert tree.T_parent_origin.shape == (n, 4, 4) and tree.axis.shape == (n, 3)
    for a in (tree.parent, tree.T_parent_origin, tree.joint_type, tree.axis, tree.q_index, tree.multiplier, tree.offset):
        assert not a.flags.writeable and len(a) == n
    f2 = tree.link_index("panda_rightfinger")  # moved by panda_finger_joint2, mimic of finger_joint1
    assert tree.joint_type[f2] == JOINT_PRISMATIC and tree.joint_names[tree.q_index[f2]] == "panda_finger_joint1"
    assert (tree.multiplier[f2], tree.offset[f2]) == (1.0, 0.0)
    assert tree.joint_type[tree.link_index("panda_link8")] == JOINT_FIXED and tree.q_index[tree.link_index("panda_link8")] == -1
    assert tree.joint_type[tree.link_index("panda_link3")] == JOINT_REVOLUTE
    assert tree.mimic_joints == {"panda_finger_joint2": "panda_finger_joint1"}


def _T(t, R=None):
    T = np.eye(4)
    T[:3, 3] = t
    if R is not None:
        T[:3, :3] = R.as_matrix()
    return T


def test_mimic_chain_multiplier_and_offset_compose(tmp_path):
    # m2 follows m1 follows j: v_m1 = -0.5 q + 0.03, v_m2 = 2 v_m1 + 0.1
    text = robot(link("a"), link("b"), link("c"), link("d"),
                 joint("j", "a", "b"),
                 joint("m1", "b", "c", "prismatic", axis="1 0 0", extra='<mimic joint="j" multiplier="-0.5" offset="0.03"/>'),
                 joint("m2", "c", "d", axis="0 1 0", extra='<mimic joint="m1" multiplier="2" offset="0.1"/>'))
    tree = _tree(write(tmp_path, text))
    assert tree.joint_names == ("j",)
    for q in (-1.3, 0.0, 0.4, 2.0):
        V = tree.joint_values(np.array([[q]]))[0]
        np.testing.assert_allclose(V, [0.0, q, -0.5 * q + 0.03, 2 * (-0.5 * q + 0.03) + 0.1], atol=1e-15)
        F = tree.link_frames([q])
        # d's frame by hand: a -> b: Tz(0.1) Rz(q); b -> c: Tz(0.1) Tx(v_m1); c -> d: Tz(0.1) Ry(v_m2)
        T = _T([0, 0, 0.1], Rotation.from_euler("z", q)) @ _T([V[2], 0, 0.1]) @ _T([0, 0, 0.1], Rotation.from_euler("y", V[3]))
        np.testing.assert_allclose(F[3], T, atol=1e-12)


# ------------------------------------------------------------------ q at the boundary
def test_values_outside_the_limits_name_the_joint():
    tree = _tree(IIWA)
    q = np.zeros(7)
    q[3] = 2.5  # joint 4: +-2.094
    with pytest.raises(InvalidInput, match=r"lbr_iiwa_joint_4 = 2\.5 rad not in \[-2\.09439510239, 2\.09439510239\]"):
        tree.link_frames(q)
    with pytest.raises(InvalidInput, match="lbr_iiwa_joint_4"):
        tree.frames_batch(np.vstack([np.zeros(7), q]))
    q[3] = 2.09439510239 + 1e-10  # within the 1e-9 tolerance
    tree.link_frames(q)
    tree.link_frames(np.full(7, 10.0).clip(tree.lower, tree.upper))


def test_prismatic_limits_in_metres_and_continuous_joints_unlimited():
    tree = _tree(R2D2)
    q = dict.fromkeys(tree.joint_names, 0.0)
    q["right_front_wheel_joint"] = 1e3  # continuous: any angle
    tree.link_frames(q)
    q["gripper_extension"] = 0.5  # prismatic [-0.38, 0]
    with pytest.raises(InvalidInput, match=r"gripper_extension = 0\.5 m not in"):
        tree.link_frames(q)


def test_unknown_joint_name_is_named_with_the_known_ones():
    tree = _tree(PANDA)
    q = dict.fromkeys(tree.joint_names, 0.0)
    q["panda_joint4"] = -1.0
    q["elbow"] = 0.3
    with pytest.raises(InvalidInput) as info:
        tree.link_frames(q)
    msg = str(info.value)
    assert "'elbow'" in msg and all(n in msg for n in tree.joint_names), msg
    del q["elbow"]
    q["panda_finger_joint2"] = 0.01
    with pytest.raises(InvalidInput, match="mimic joint .*follows 'panda_finger_joint1'"):
        tree.link_frames(q)
    del q["panda_finger_joint2"], q["panda_joint7"]
    with pytest.raises(InvalidInput, match="missing joints panda_joint7"):
        tree.link_frames(q)


@pytest.mark.parametrize("bad", [[0.0] * 6, [[0.0] * 7], "abc", [0, 0, 0, float("nan"), 0, 0, 0], [0, 0, 0, float("inf"), 0, 0, 0]])
def test_malformed_q(bad):
    with pytest.raises(InvalidInput):
        _tree(IIWA).link_frames(bad)


def test_map_values_must_be_numbers():
    tree = _tree(IIWA)
    q = dict.fromkeys(tree.joint_names, 0.0)
    q["lbr_iiwa_joint_1"] = "0.1"
    with pytest.raises(InvalidInput, match="lbr_iiwa_joint_1.*expected a number"):
        tree.link_frames(q)


def test_unknown_link():
    with pytest.raises(UnknownObject, match="no link 'flange'.*lbr_iiwa_link_7"):
        _tree(IIWA).point_jacobian(np.zeros(7), "flange", [0, 0, 0])


def test_base_pose_moves_every_frame():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    a, b = _tree(XARM6), _tree(XARM6, T_world_base=T)
    q = random_configurations(a, 1, seed=5)[0]
    np.testing.assert_allclose(b.link_frames(q), T @ a.link_frames(q), atol=1e-14)
    with pytest.raises(InvalidInput, match="T_world_base"):
        _tree(XARM6, T_world_base=np.diag([1.0, 1.0, -1.0, 1.0]))


# ------------------------------------------------------------------ point Jacobians
def _fd_jacobian(tree, q, link_name, p_link, h=1e-6):
    i = tree.link_index(link_name)
    J = np.zeros((3, tree.dof))
    for k in range(tree.dof):
        dq = np.zeros(tree.dof)
        dq[k] = h
        Fp, Fm = tree._frames((q + dq)[None])[0, i], tree._frames((q - dq)[None])[0, i]
        J[:, k] = (Fp[:3, :3] @ p_link + Fp[:3, 3] - Fm[:3, :3] @ p_link - Fm[:3, 3]) / (2 * h)
    return J


@pytest.mark.parametrize("path", [IIWA, PANDA, XARM6_GRIPPER, R2D2], ids=os.path.basename)
def test_point_jacobian_equals_finite_differences(path):
    tree = _tree(path)
    rng = np.random.default_rng(11)
    lo, hi = tree.sampling_bounds()
    margin = 1e-4 * (hi - lo)  # keep q +- h inside the limits
    for q in rng.uniform(lo + margin, hi - margin, size=(20, tree.dof)):
        name = tree.link_names[rng.integers(len(tree.link_names))]
        p_link = rng.normal(scale=0.1, size=3)
        T = tree.link_frames(q)[tree.link_index(name)]
        J = tree.point_jacobian(q, name, T[:3, :3] @ p_link + T[:3, 3])
        np.testing.assert_allclose(J, _fd_jacobian(tree, q, name, p_link), atol=1e-7)


def test_point_jacobian_columns_of_joints_off_the_path_are_zero():
    tree = _tree(PANDA)
    q = random_configurations(tree, 1, seed=4)[0]
    J = tree.point_jacobian(q, "panda_link3", [0.3, 0.1, 0.5])
    assert np.all(J[:, 3:] == 0.0) and np.all(np.abs(J[:, :2]).sum(axis=0) > 0)
    # both fingers move with panda_finger_joint1 (the mimic one with its multiplier and axis 0 -1 0)
    Jl = tree.point_jacobian(q, "panda_leftfinger", [0.3, 0.1, 0.5])
    Jr = tree.point_jacobian(q, "panda_rightfinger", [0.3, 0.1, 0.5])
    np.testing.assert_allclose(Jl[:, 7], -Jr[:, 7], atol=1e-12)
    assert np.linalg.norm(Jl[:, 7]) == pytest.approx(1.0)
