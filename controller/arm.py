"""A redundant arm from its URDF behind the law's robot interface: the chain to a TCP link, its Jacobians and limits.

``ArmKinematics`` is the ``RobotKinematics`` of controller.robot for any serial
chain of a URDF robot (server.model.tree_kinematics.KinematicTree): the task is
the position of a named TCP link plus an offset in that link's frame (3 rows; a
7-DOF arm keeps 4 redundant DOF), or optionally its full pose (6 rows: position
and orientation, ``task="pose"``).

The controlled joints are the actuated joints that move the TCP link (through
any mimic joint on the way); every other actuated joint of the tree (a gripper's
fingers, a second arm) is held at ``q_hold`` and its links are posed with it.
One forward-kinematics pass per cycle (``frames(q)``), then the point Jacobian
of any point of any link from it:

    column k of J(link, p) = sum over the link's ancestors driven by q_k of
        m_j a_j x (p - o_j)   (revolute; a_j the joint's world axis, o_j its origin,
                               m_j the mimic multiplier, 1 for an actuated joint)
        m_j a_j               (prismatic)

and the TCP's angular rows, sum of m_j a_j over revolute ancestors.

Limits: position and velocity from the URDF (a continuous joint gets
+-``CONTINUOUS_RANGE_RAD`` so that the law's limit terms stay finite), the
acceleration from the caller (the scene: a URDF has none); each may be
overridden (the scene's ``[control.<robot>]``). Bad input is refused when the
model is made, one line each: a TCP link the URDF does not have, a chain with
fewer joints than the task needs, a joint without a velocity limit.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model.tree_kinematics import JOINT_PRISMATIC, JOINT_REVOLUTE, KinematicTree

#: Task kinds: the TCP's position (3 rows) or its pose (6 rows: position, then orientation).
TASK_POSITION, TASK_POSE = "position", "pose"
TASK_ROWS = {TASK_POSITION: 3, TASK_POSE: 6}
#: The range the law gives a continuous joint (its limit terms need finite bounds), rad.
CONTINUOUS_RANGE_RAD = 2.0 * math.pi
#: Acceleration limit when the scene gives none: full speed in this many seconds.
DEFAULT_RAMP_S = 0.25


class GoalOutOfReach(ValueError):
    """A TCP goal no configuration of the arm can reach (beyond the chain's reach)."""


class ArmFrames:
    """One forward-kinematics pass of the arm at q and the Jacobians it gives.

    F : (n_links, 4, 4) T_world_link of every link of the tree. p_tcp : (3,) world.
    R_tcp : (3, 3) the TCP link's orientation in the world.
    """

    __slots__ = ("arm", "F", "p_tcp", "R_tcp", "_M")

    def __init__(self, arm: "ArmKinematics", q: Sequence[float]) -> None:
        self.arm = arm
        self.F = arm.tree.frames_batch(arm.full_q(q)[None, :], check_limits=False)[0]
        T = self.F[arm.tcp_index]
        self.R_tcp = T[:3, :3].copy()
        self.p_tcp = T[:3, 3] + self.R_tcp @ arm.tcp_offset_m
        # Every link's Jacobian is linear in its point: column j of J(link, p) = A_j x p + C_j, with A_j the sum of
        # m a over the link's revolute ancestors driven by q_j (a their world axes, m the mimic multipliers) and C_j
        # the sum of -m a x o (o their origins), plus m a of the prismatic ones. _M (6, n_links, dof): A (rows 0-2)
        # and C (rows 3-5) of every link at once, per cycle: one product with the chain's incidence.
        a = np.einsum("kij,kj->ik", self.F[:, :3, :3], arm.tree.axis) * arm.multiplier_links  # (3, n_links)
        o = self.F[:, :3, 3].T
        rev = arm.revolute_links
        ax_o = np.array([a[1] * o[2] - a[2] * o[1], a[2] * o[0] - a[0] * o[2], a[0] * o[1] - a[1] * o[0]])
        rows = np.concatenate([np.where(rev, a, 0.0), np.where(rev, -ax_o, a)])  # (6, n_links)
        n = len(rev)
        self._M = (rows @ arm.incidence_flat).reshape(6, n, arm.dof)

    def point_jacobian(self, link: str, point_world: np.ndarray) -> np.ndarray:
        """(3, dof) position Jacobian of a point fixed to ``link`` (world frame, metres): dp = J dq."""
        M = self._M[:, self.arm.tree.link_index(link)]
        p = np.asarray(point_world, dtype=float).reshape(3)
        return np.array([M[1] * p[2] - M[2] * p[1] + M[3], M[2] * p[0] - M[0] * p[2] + M[4],
                         M[0] * p[1] - M[1] * p[0] + M[5]])

    link_point_jacobian = point_jacobian

    def point_jacobians(self, link_indices: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """(K, 3, dof) the position Jacobians of K points (K, 3) world, each fixed to the tree's link of
        ``link_indices`` (K,) (``tree.link_index``), in one call."""
        M = self._M[:, link_indices]  # (6, K, dof)
        P = np.asarray(points_world, dtype=float).T[:, :, None]  # (3, K, 1)
        J = np.empty((len(link_indices), 3, self.arm.dof))
        J[:, 0] = M[1] * P[2] - M[2] * P[1] + M[3]
        J[:, 1] = M[2] * P[0] - M[0] * P[2] + M[4]
        J[:, 2] = M[0] * P[1] - M[1] * P[0] + M[5]
        return J

    def tcp_jacobian(self) -> np.ndarray:
        """(3, dof) the TCP point's position Jacobian."""
        return self.point_jacobian(self.arm.tcp_link, self.p_tcp)

    def angular_jacobian(self) -> np.ndarray:
        """(3, dof) the TCP link's angular velocity Jacobian: w = J_w dq (world frame)."""
        return self._M[:3, self.arm.tcp_index].copy()

    def task_jacobian(self) -> np.ndarray:
        """(m, dof): the TCP's position rows, and for the pose task its angular rows under them."""
        J = self.tcp_jacobian()
        return np.vstack([J, self.angular_jacobian()]) if self.arm.task == TASK_POSE else J

    def link_pose(self, link: str) -> np.ndarray:
        """T_world_link (4, 4)."""
        return self.F[self.arm.tree.link_index(link)]


class ArmKinematics:
    """A URDF robot's chain to its TCP as the law sees it (module docstring).

    tree : the robot's KinematicTree (its base pose included). tcp_link : the link
    the task point is fixed to; tcp_offset_m : (3,) the point in that link's frame.
    task : "position" or "pose". a_max : (dof,) acceleration limits (None: v_max /
    DEFAULT_RAMP_S). v_max, lower, upper : overrides of the URDF's (None: the URDF's).
    posture_weights, q_centre : the law's joint-centring defaults (ones; mid-range).
    q_hold : (tree.dof,) the values of the tree's joints that are not controlled.
    """

    def __init__(self, tree: KinematicTree, tcp_link: str, tcp_offset_m: Sequence[float] = (0.0, 0.0, 0.0), *,
                 task: str = TASK_POSITION, a_max: Sequence[float] | None = None,
                 v_max: Sequence[float] | None = None, lower: Sequence[float] | None = None,
                 upper: Sequence[float] | None = None, posture_weights: Sequence[float] | None = None,
                 q_centre: Sequence[float] | None = None, q_hold: Sequence[float] | None = None) -> None:
        self.tree = tree
        self.name = tree.name
        if task not in TASK_ROWS:
            raise InvalidInput(f"task of robot {tree.name!r}: expected one of {tuple(TASK_ROWS)}, got {task!r}")
        self.task = task
        if tcp_link not in tree.link_names:
            raise UnknownObject(f"robot {tree.name!r} has no TCP link {tcp_link!r}; links: {', '.join(tree.link_names)}")
        self.tcp_link = tcp_link
        self.tcp_index = tree.link_index(tcp_link)
        self.tcp_offset_m = _vector(tcp_offset_m, 3, "tcp_offset_m", tree.name)
        self._ancestors = _ancestors(tree)
        chain = sorted({int(tree.q_index[k]) for k in self._ancestors[self.tcp_index]})
        self.chain = tuple(chain)  # indices into the tree's q of the controlled joints, base to TCP
        rows = TASK_ROWS[task]
        if len(chain) < rows:
            raise InvalidInput(f"robot {tree.name!r}: the chain to {tcp_link!r} has {len(chain)} joint"
                               f"{'' if len(chain) == 1 else 's'} ({', '.join(tree.joint_names[k] for k in chain) or 'none'}), "
                               f"the {task} task needs at least {rows}")
        self.dof = len(chain)
        self.joint_names = tuple(tree.joint_names[k] for k in chain)
        #: (dof,) True for the revolute (and continuous) joints, False for the prismatic ones
        self.revolute = np.array([tree.joint_types[k] != "prismatic" for k in chain], dtype=bool)
        col = np.full(tree.dof, -1, dtype=np.int64)
        col[chain] = np.arange(self.dof)
        #: per link of the tree: the controlled column of its joint (-1: fixed or not controlled)
        self.column_of_link = np.where(tree.q_index >= 0, col[np.maximum(tree.q_index, 0)], -1)
        self.revolute_links = tree.joint_type == JOINT_REVOLUTE
        self._chain_anc = {}
        self.multiplier_links = np.asarray(tree.multiplier, dtype=float)
        #: (n_links, n_links, dof): 1 at [l, k, j] when link k is an ancestor of link l whose joint q_j drives
        #: (the controlled joints' incidence: ArmFrames sums the chain's axes with it)
        self.incidence = np.zeros((len(tree.link_names), len(tree.link_names), self.dof))
        for li in range(len(tree.link_names)):
            k = self._ancestors[li]
            k = k[self.column_of_link[k] >= 0]
            self.incidence[li, k, self.column_of_link[k]] = 1.0
        self.incidence_flat = np.ascontiguousarray(self.incidence.transpose(1, 0, 2).reshape(len(tree.link_names), -1))
        self._set_limits(lower, upper, v_max, a_max)
        self.posture_weights = np.ones(self.dof) if posture_weights is None else _vector(
            posture_weights, self.dof, "posture_weights", tree.name)
        self.q_centre = None if q_centre is None else _vector(q_centre, self.dof, "q_centre", tree.name)
        hold = np.zeros(tree.dof) if q_hold is None else _vector(q_hold, tree.dof, "q_hold", tree.name)
        lo_all, hi_all = tree.sampling_bounds()
        self.q_hold = np.clip(hold, lo_all, hi_all)
        self.links = frozenset(tree.link_names)
        #: links moved by exactly the TCP link's joints: rigidly attached to the TCP (the law's end-effector pairs)
        tcp_cols = set(self.column_of_link[self._ancestors[self.tcp_index]].tolist())
        self.ee_links = frozenset(n for i, n in enumerate(tree.link_names)
                                  if set(self.column_of_link[self._ancestors[i]].tolist()) == tcp_cols)
        self.ee_link = tcp_link
        self.base_world = np.asarray(tree.T_world_base[:3, 3], dtype=float)
        self._anchor, self._reach = _reach(self)

    def _set_limits(self, lower: Sequence[float] | None, upper: Sequence[float] | None,
                    v_max: Sequence[float] | None, a_max: Sequence[float] | None) -> None:
        """lower, upper, v_max, a_max (dof,) of the controlled joints: the URDF's unless given (a continuous
        joint's range: CONTINUOUS_RANGE_RAD about zero; a_max: v_max / DEFAULT_RAMP_S), checked."""
        tree, chain = self.tree, list(self.chain)
        lo_t, hi_t = np.asarray(tree.lower)[chain], np.asarray(tree.upper)[chain]
        lo_t = np.where(np.isfinite(lo_t), lo_t, -CONTINUOUS_RANGE_RAD / 2)
        hi_t = np.where(np.isfinite(hi_t), hi_t, CONTINUOUS_RANGE_RAD / 2)
        self.lower = lo_t if lower is None else _vector(lower, self.dof, "lower", tree.name)
        self.upper = hi_t if upper is None else _vector(upper, self.dof, "upper", tree.name)
        if not np.all(self.lower < self.upper):
            raise InvalidInput(f"robot {tree.name!r}: expected lower < upper for every joint, got "
                               f"{self.lower.tolist()} / {self.upper.tolist()}")
        vm = (np.asarray(tree.velocity_max, dtype=float)[chain] if v_max is None
              else _vector(v_max, self.dof, "v_max", tree.name))
        bad = [n for n, v in zip(self.joint_names, vm.tolist()) if not (math.isfinite(v) and v > 0.0)]
        if bad:
            raise InvalidInput(f"robot {tree.name!r}: joint(s) {', '.join(bad)} without a velocity limit (the URDF's "
                               "<limit velocity=...>): give v_max in the scene")
        self.v_max = vm
        self.a_max = (vm / DEFAULT_RAMP_S if a_max is None
                      else _vector(a_max, self.dof, "a_max", tree.name, positive=True))

    # -------------------------------------------------------------- the interface
    def frames(self, q: Sequence[float]) -> ArmFrames:
        return ArmFrames(self, q)

    def full_q(self, q: Sequence[float]) -> np.ndarray:
        """(tree.dof,) the tree's joint vector: the controlled joints from q (dof,), the others at q_hold."""
        out = self.q_hold.copy()
        out[list(self.chain)] = np.asarray(q, dtype=float)
        return out

    def chain_ancestors(self, link: str) -> np.ndarray:
        """Indices of the links whose joints move ``link`` and are controlled (base to link)."""
        return self.chain_of(link)[0]

    def chain_of(self, link: str) -> tuple:
        """(k, revolute (n,), multiplier (n,), columns (n,), unique): the controlled joints moving ``link``
        (link indices k, base to link) and what their Jacobian columns need; unique: no column twice."""
        c = self._chain_anc.get(link)
        if c is None:
            k = self._ancestors[self.tree.link_index(link)]
            k = k[self.column_of_link[k] >= 0]
            cols = self.column_of_link[k]
            c = self._chain_anc[link] = (k, self.revolute_links[k], np.asarray(self.tree.multiplier)[k], cols,
                                         len(set(cols.tolist())) == len(cols))
        return c

    def link_poses(self, q: Sequence[float]) -> dict[str, np.ndarray]:
        """link name -> T_world_link (4, 4) at the controlled joints q (dof,)."""
        F = self.tree.frames_batch(self.full_q(q)[None, :], check_limits=False)[0]
        return {n: F[i] for i, n in enumerate(self.tree.link_names)}

    def tcp_position(self, q: Sequence[float]) -> np.ndarray:
        return ArmFrames(self, q).p_tcp

    # -------------------------------------------------------------- goals
    @property
    def reach_m(self) -> float:
        """The largest distance of the TCP from ``reach_anchor_world`` over all joint values."""
        return self._reach

    @property
    def reach_anchor_world(self) -> np.ndarray:
        """(3,) a world point that no controlled joint moves (the shoulder of an arm)."""
        return self._anchor.copy()

    def check_goal(self, p_world: Sequence[float]) -> None:
        """GoalOutOfReach when no configuration puts the TCP at ``p_world`` (farther from the anchor than the reach)."""
        p = np.asarray(p_world, dtype=float)
        d = float(np.linalg.norm(p - self._anchor))
        if d > self._reach:
            raise GoalOutOfReach(f"goal {np.round(p, 4).tolist()} is outside the workspace of robot {self.name!r}: "
                                 f"{d:.3f} m from {np.round(self._anchor, 4).tolist()}, its reach is {self._reach:.3f} m")


def _vector(v: Any, n: int, what: str, robot: str, *, positive: bool = False) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInput(f"{what} of robot {robot!r}: expected {n} numbers, got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)) or (positive and not np.all(a > 0.0)):
        raise InvalidInput(f"{what} of robot {robot!r}: expected {n} finite{' positive' if positive else ''} numbers, "
                           f"got {v!r}")
    return a


def _ancestors(tree: KinematicTree) -> list[np.ndarray]:
    """Per link: the links (base to it, itself included) whose joints move it (q_index >= 0)."""
    out = []
    for i in range(len(tree.link_names)):
        chain, k = [], i
        while k > 0:
            if tree.q_index[k] >= 0:
                chain.append(k)
            k = int(tree.parent[k])
        out.append(np.array(chain[::-1], dtype=np.int64))
    return out


def _reach(arm: ArmKinematics) -> tuple[np.ndarray, float]:
    """(anchor, reach): the last joint origin on the chain that no earlier controlled joint moves, and the
    sum of the distances from it along the chain's joint origins to the TCP (an upper bound of |p_TCP - anchor|).

    Computed at the hold configuration: the distances between consecutive joint origins of one chain are
    fixed except along prismatic joints, which add their full stroke.
    """
    tree = arm.tree
    F = tree.frames_batch(arm.full_q(np.clip(np.zeros(arm.dof), arm.lower, arm.upper))[None, :], check_limits=False)[0]
    k = arm.chain_ancestors(arm.tcp_link)
    origins = F[k, :3, 3]
    axes = np.einsum("kij,kj->ki", F[k, :3, :3], tree.axis[k])
    tcp = F[arm.tcp_index, :3, 3] + F[arm.tcp_index, :3, :3] @ arm.tcp_offset_m
    start = 0
    for j in range(1, len(k)):  # joint j's origin stays put while every earlier joint turns about an axis through it
        on_axes = all(tree.joint_type[k[i]] == JOINT_REVOLUTE and
                      np.linalg.norm(np.cross(axes[i], origins[j] - origins[i])) < 1e-9 for i in range(j))
        if not on_axes:
            break
        start = j
    pts = np.vstack([origins[start:], tcp])
    reach = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    for i in range(start, len(k)):
        if tree.joint_type[k[i]] == JOINT_PRISMATIC:
            c = int(arm.column_of_link[k[i]])
            reach += float(max(abs(arm.lower[c]), abs(arm.upper[c])))
    return origins[start].copy(), reach
