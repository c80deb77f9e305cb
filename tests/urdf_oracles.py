"""Link frames of URDF robots from code we did not write: pinocchio and yourdfpy (float64), pybullet (float32, in a
child process: it segfaults on some bad URDFs). ``tree`` (our KinematicTree of the same URDF) only maps the joint
values onto each library's own joint order; the frames are theirs."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pinocchio as pin
import yourdfpy
from scipy.spatial.transform import Rotation

from clearance.server.model.tree_kinematics import JOINT_FIXED

ORACLE = os.path.join(os.path.dirname(__file__), "pybullet_oracle.py")


def pinocchio_frames(path, tree, Q):
    """Link frames from pinocchio (mimic joints given their values: pinocchio's default treats them as free)."""
    model = pin.buildModelFromUrdf(path)
    data = model.createData()
    V = tree.joint_values(Q)
    out = np.empty((len(Q), len(tree.link_names), 4, 4))
    for b in range(len(Q)):
        q = pin.neutral(model)
        for i, jn in enumerate(tree.link_joints):
            if jn and model.existJointName(jn):
                jm = model.joints[model.getJointId(jn)]
                if jm.nq == 2:  # continuous joints are (cos, sin)
                    q[jm.idx_q:jm.idx_q + 2] = [math.cos(V[b, i]), math.sin(V[b, i])]
                elif jm.nq == 1:
                    q[jm.idx_q] = V[b, i]
        pin.framesForwardKinematics(model, data, q)
        for i, ln in enumerate(tree.link_names):
            out[b, i] = data.oMf[model.getFrameId(ln, pin.FrameType.BODY)].homogeneous
    return out


def yourdfpy_frames(path, tree, Q):
    """Link frames from yourdfpy's own FK (it applies <mimic> itself: q of the actuated joints only)."""
    u = yourdfpy.URDF.load(path, load_meshes=False)
    assert tuple(u.actuated_joint_names) == tree.joint_names
    out = np.empty((len(Q), len(tree.link_names), 4, 4))
    for b in range(len(Q)):
        u.update_cfg(Q[b])
        for i, ln in enumerate(tree.link_names):
            out[b, i] = u.get_transform(ln)
    return out


def pybullet_frames(path, tree, Q, T_world_base):
    """Link frames from pybullet in a child process (getLinkState [4], [5]); the base link is T_world_base."""
    V = tree.joint_values(Q)
    moving = [i for i in range(1, len(tree.link_names)) if tree.joint_type[i] != JOINT_FIXED]
    configs = [{tree.link_joints[i]: float(V[b, i]) for i in moving} for b in range(len(Q))]
    req = {"urdf": path, "base_xyz": T_world_base[:3, 3].tolist(),
           "base_quat_xyzw": Rotation.from_matrix(T_world_base[:3, :3]).as_quat().tolist(), "configs": configs}
    proc = subprocess.run([sys.executable, ORACLE], input=json.dumps(req), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    reply = json.loads(proc.stdout)
    assert reply["base"] == tree.link_names[0]
    out = np.empty((len(Q), len(tree.link_names), 4, 4))
    out[:, 0] = T_world_base
    for i, ln in enumerate(tree.link_names[1:], start=1):
        s = np.array(reply["links"][ln])
        out[:, i] = np.eye(4)
        out[:, i, :3, 3] = s[:, :3]
        out[:, i, :3, :3] = Rotation.from_quat(s[:, 3:]).as_matrix()
    return out


