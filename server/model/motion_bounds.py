"""How far a robot's link clouds can sweep per joint motion: the bounds a certified motion check needs.

For a straight joint-space move dq, no point of a link moves farther than
``sum_j r_j |dq_j|``. Revolute joint j turns the link about its axis (z_{j-1}
through o_{j-1} in standard DH), so r_j is a bound on the distance of the
link's points from o_{j-1} in every configuration: the lengths of the DH
translations between frame j-1 and the link's frame (sqrt(a^2 + d^2), with a
prismatic joint's largest stroke), plus the cloud's radius about its own
frame. A prismatic joint translates the link rigidly: r_j = 1. The grabber
hangs from the TCP with its yaw following the slew: a slew move turns it
rigidly about z0, any other joint only moves the TCP, so the TCP's bound plus
the grabber cloud's radius covers it. Joints after the link's frame do not move it.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.server.model.kinematics import PRISMATIC, CraneModel
from clearance.server.model.tree_kinematics import JOINT_PRISMATIC


def dh_sweep_radii(model: CraneModel, frame: int, reach_local_m: float) -> np.ndarray:
    """(dof,) r_j for points fixed to DH frame ``frame`` (0..n) within reach_local_m of its origin."""
    r = np.zeros(model.dof)
    reach = reach_local_m
    for j in range(frame - 1, -1, -1):  # joint j + 1 (0-based j) moves frames j + 1 .. n
        jt = model.joints[j]
        d = max(abs(jt.d_m + jt.lower), abs(jt.d_m + jt.upper)) if jt.kind == PRISMATIC else abs(jt.d_m)
        reach += math.hypot(jt.a_m, d)  # |translation of A_{j+1}| (o_j to o_{j+1}): the points' reach from o_j
        r[j] = 1.0 if jt.kind == PRISMATIC else reach
    return r


def tree_sweep_radii(tree: Any, link: str, reach_local_m: float) -> np.ndarray:
    """(dof,) r_j for points fixed to ``link`` of a KinematicTree within reach_local_m of its frame's origin.

    Revolute joint j: the distance of the points from j's axis in every
    configuration is at most the reach plus the joint-origin offsets between j
    and the link (rotations keep lengths; a prismatic joint in between adds its
    largest stroke: inf if unlimited). Prismatic joint j: r_j = 1. A mimic
    joint adds |multiplier| times its own bound to its source's.
    """
    r = np.zeros(tree.dof)
    reach = float(reach_local_m)
    i = tree.link_index(link)
    while i > 0:  # up to the base: link i's joint turns about an axis through link i's frame origin
        k = int(tree.q_index[i])
        prismatic = tree.joint_type[i] == JOINT_PRISMATIC
        if k >= 0:
            r[k] += abs(tree.multiplier[i]) * (1.0 if prismatic else reach)
        # from the parent's frame origin: this joint's origin offset, and its stroke
        reach += float(np.linalg.norm(tree.T_parent_origin[i, :3, 3]))
        if k >= 0 and prismatic:
            reach += abs(tree.multiplier[i]) * max(abs(tree.lower[k]), abs(tree.upper[k])) + abs(tree.offset[i])
        i = int(tree.parent[i])
    return r


class RobotMotion:
    """Any scene robot (a DH crane or a URDF robot) as engine.motion.MotionModel.

    model : the robot (server.model.robots.SceneRobot: ``kind`` "dh" or "urdf").
    attached : cloud name -> (link, (n, 3) points in the link frame) of every cloud the
        joints pose (the server passes its current clouds: run-time ones in frame
        "<robot>.<link>" too).
    """

    def __init__(self, model: Any, attached: Mapping[str, tuple[str, np.ndarray]]) -> None:
        self.model = model
        self.dof = int(model.dof)
        self._links = {cloud: link for cloud, (link, _) in attached.items()}
        radii = {}
        for cloud, (link, pts) in attached.items():
            reach = float(np.linalg.norm(pts, axis=1).max()) if len(pts) else 0.0
            if model.kind == "dh":
                radii[cloud] = dh_sweep_radii(model, model.link_frame(link), reach)
            else:
                radii[cloud] = tree_sweep_radii(model.tree, link, reach)
        self._radii = radii

    @classmethod
    def of_scene(cls, scene: Any, robot: str) -> "RobotMotion":
        """The scene's robot with the scene's clouds attached to its links."""
        return cls(scene.robots[robot], {cloud: (link, scene.clouds[cloud].points_local)
                                         for cloud, link in scene._by_robot[robot]})

    def native_robot(self, clouds: Sequence[str]) -> tuple[str, tuple] | None:
        """How the joints pose ``clouds`` in C (engine.validity.NativeJoints, _native.Checker's setters): a URDF
        tree's links, or the crane's DH frames (-1: the grabber, at the TCP with the slew's yaw); None when a
        cloud is not attached to the robot."""
        if not set(clouds) <= self._links.keys():
            return None
        links = [self._links[c] for c in clouds]
        model = self.model
        if model.kind == "urdf":
            return "set_tree", (model.tree.native, [model.tree.link_index(link) for link in links])
        grabber = model.grabber.name if model.grabber is not None else None
        frame_of = dict(model.links)  # link -> DH frame
        sources = [-1 if link == grabber else int(frame_of[link]) for link in links]
        consts = np.array([[1.0 if rev else 0.0, th, d, a, ca, sa] for rev, th, d, a, ca, sa in model._c.joint_consts])
        yaw_joint = model.grabber.yaw_joint if model.grabber is not None else 0
        return "set_dh", (np.ascontiguousarray(model._c.T_world_base.reshape(-1)), np.ascontiguousarray(consts),
                          sources, int(yaw_joint), float(model.base_yaw_rad))

    def poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        T = self.model.link_poses(q)
        return {cloud: T[link] for cloud, link in self._links.items()}

    @property
    def sweep_radii(self) -> Mapping[str, np.ndarray]:
        return self._radii


def link_speed_bounds(tree: Any, q: Any, spheres: Mapping[str, tuple[np.ndarray, float]]) -> dict[str, float]:
    """link -> a bound (m/s) on how fast any point of the link can move at joints ``q`` (a KinematicTree's).

    spheres : link -> (centre (3,) in the link's frame, radius m) enclosing the link's points (cross_pairs'
    link_spheres). The lever arms of the controller's late-answer rule (controller/late_answer.MotionBound.levers):
    a point c + u of the rigid link moves at J(c) dq + omega(dq) x u, so per joint j its speed is at most
    |J_c[:, j]| + |omega_j| r, and the link's at most sum_j |qdot_max_j| (|J_c[:, j]| + |omega_j| r), with the
    URDF's velocity limits (inf where a joint has none: the bound is inf). Exact at ``q``; the controller
    adds how much the levers can grow while the state ages.
    """
    names = list(spheres)
    if not names:
        return {}
    F = tree.link_frames(q)
    v_max = np.abs(np.asarray(tree.velocity_max, dtype=np.float64))
    n, idx = len(F), [tree.link_index(link) for link in names]
    M = np.zeros((len(names), n))  # M[l, k] = 1: the joint of tree link k moves link l (its ancestors)
    for row, i in enumerate(idx):
        M[row, tree._ancestors[i]] = 1.0
    act = np.flatnonzero(tree.q_index >= 0)
    S = np.zeros((n, tree.dof))  # S[k, j] = 1: tree link k's joint is (or mimics) actuated joint j
    S[act, tree.q_index[act]] = 1.0
    a = np.einsum("kij,kj->ki", F[:, :3, :3], tree.axis) * tree.multiplier[:, None]  # every joint axis, world
    c = np.einsum("lij,lj->li", F[idx, :3, :3], np.array([spheres[m][0] for m in names], dtype=np.float64)) \
        + F[idx, :3, 3]  # the spheres' centres, world (L, 3)
    rev = tree._revolute[None, :, None]
    lin = np.where(rev, np.cross(a[None, :, :], c[:, None, :] - F[None, :, :3, 3]), a[None, :, :])  # (L, n, 3)
    ang = np.where(rev, a[None, :, :], 0.0)
    Jc = np.einsum("lk,lkx,kj->lxj", M, lin, S)  # summed per actuated joint (a mimic and its source)
    om = np.einsum("lk,lkx,kj->lxj", M, ang, S)
    r = np.array([spheres[m][1] for m in names], dtype=np.float64)
    lever = np.linalg.norm(Jc, axis=1) + np.linalg.norm(om, axis=1) * r[:, None]  # (L, dof)
    speed = np.where(lever > 0.0, v_max[None, :] * np.where(lever > 0.0, lever, 1.0), 0.0).sum(axis=1)
    return dict(zip(names, speed.tolist()))
