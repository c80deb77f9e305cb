"""What the control law needs from a robot: limits, and per cycle the TCP and point Jacobians.

The law (controller.law) is written against this small interface, not against the
crane: any serial robot whose model gives, for a joint vector q,

- ``p_tcp`` (3,) world, ``tcp_jacobian()`` (3, dof), and
- ``point_jacobian(link, point_world)`` (3, dof) of a point fixed to a link
  (world frame, the closest point of a collision pair),

plus ``dof``, ``lower`` / ``upper`` / ``v_max`` / ``a_max`` (dof,) and the names
of its links (``links``; the end-effector link ``ee_link``) can be steered by
the same three laws. Optional: ``ee_links`` (every link rigidly attached to the
TCP), ``posture_weights`` and ``q_centre`` (the law's joint-centring defaults),
``base_world`` (3,), ``task`` ("position" or "pose": then the frames give
``angular_jacobian()`` and ``R_tcp`` too) and ``check_goal(p)`` (raises a
ValueError for a goal out of reach). ``CraneKinematics`` is that interface for
the crane model (clearance.server.model.kinematics.CraneModel): one
forward-kinematics pass per cycle, Jacobians from it; controller.arm's
``ArmKinematics`` for any URDF robot's chain.
"""
from __future__ import annotations

from typing import Any, Protocol, Sequence

import numpy as np

from clearance.server.model.kinematics import CraneModel, frame_poses, link_poses


class RobotFrames(Protocol):
    """One cycle's kinematics of a robot at joints q."""

    p_tcp: np.ndarray

    def tcp_jacobian(self) -> np.ndarray: ...

    def point_jacobian(self, link: str, point_world: np.ndarray) -> np.ndarray: ...


class RobotKinematics(Protocol):
    """A robot model as the law sees it (see the module docstring)."""

    dof: int
    lower: np.ndarray
    upper: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    links: frozenset
    ee_link: str

    def frames(self, q: Sequence[float]) -> RobotFrames: ...

    def link_poses(self, q: Sequence[float]) -> dict[str, np.ndarray]:
        """T_world_<link> (4, 4) of every link at q (the late-answer check places each link's cloud with it)."""
        ...


class Frames:
    """One crane forward-kinematics pass and the Jacobians it gives (computed once per cycle).

    T : list of n + 1 (4, 4) T_world_<DH frame i>. Z, O : (3, n) joint axes
    z_{j} and origins o_{j} of frames 0..n-1, world frame.
    """

    __slots__ = ("model", "T", "Z", "O", "p_tcp", "_rev", "_pris")

    def __init__(self, model: CraneModel, q: Sequence[float]) -> None:
        self.model = model
        self.T = frame_poses(model, q)
        n = model.dof
        F = np.array(self.T[:n])  # (n, 4, 4)
        self.Z = F[:, :3, 2].T.copy()
        self.O = F[:, :3, 3].T.copy()
        self.p_tcp = self.T[-1][:3, 3].copy()
        rev = model._c.revolute
        self._rev = rev
        self._pris = ~rev

    def jacobian(self, point_world: np.ndarray, k: int) -> np.ndarray:
        """(3, dof) position Jacobian of a point fixed to DH frame k (columns j >= k zero)."""
        J = np.zeros((3, self.model.dof))
        Z, O = self.Z[:, :k], self.O[:, :k]
        r = np.asarray(point_world, dtype=float)[:, None] - O
        cross = np.empty_like(r)
        cross[0] = Z[1] * r[2] - Z[2] * r[1]
        cross[1] = Z[2] * r[0] - Z[0] * r[2]
        cross[2] = Z[0] * r[1] - Z[1] * r[0]
        J[:, :k] = np.where(self._rev[:k], cross, Z)
        return J

    def tcp_jacobian(self) -> np.ndarray:
        return self.jacobian(self.p_tcp, self.model.dof)

    def point_jacobian(self, link: str, point_world: np.ndarray) -> np.ndarray:
        """As kinematics.point_jacobian (the grabber: J_TCP plus z0 x (c - p_TCP) in the yaw column)."""
        m = self.model
        if m.grabber is not None and link == m.grabber.name:
            J = self.jacobian(self.p_tcp, m.dof)
            r = np.asarray(point_world, dtype=float) - self.p_tcp
            J[0, m.grabber.yaw_joint] -= r[1]
            J[1, m.grabber.yaw_joint] += r[0]
            return J
        return self.jacobian(point_world, m.link_frame(link))

    link_point_jacobian = point_jacobian


class CraneKinematics:
    """The crane model (server.model.kinematics.CraneModel) behind the RobotKinematics interface."""

    def __init__(self, model: CraneModel) -> None:
        self.model = model
        self.dof = model.dof
        self.lower, self.upper = model.lower, model.upper
        self.v_max, self.a_max = model.v_max, model.a_max
        self.links = frozenset(model.link_names)
        self.joint_names = tuple(model.joint_names)
        self.ee_link = model.grabber.name if model.grabber is not None else model.links[-1][0]
        self.ee_links = frozenset((self.ee_link,))
        #: the law's joint-centring weights: the slew has none (the TCP task fixes it)
        self.posture_weights = np.r_[0.0, np.ones(model.dof - 1)]
        self.base_world = np.asarray(model.base_xyz_m, dtype=float)

    def frames(self, q: Sequence[float]) -> Frames:
        return Frames(self.model, q)

    def link_poses(self, q: Sequence[float]) -> dict[str, np.ndarray]:
        return link_poses(self.model, q)


def as_kinematics(model: Any) -> RobotKinematics:
    """A CraneModel wrapped in CraneKinematics; anything with ``frames`` is taken as it is."""
    if isinstance(model, CraneModel):
        return CraneKinematics(model)
    if not callable(getattr(model, "frames", None)):
        raise TypeError(f"expected a CraneModel or a RobotKinematics (with frames(q)), got {type(model).__name__}")
    return model


def relative_jacobian(fr: RobotFrames, robot_links: frozenset, a: str, b: str, point_a: np.ndarray,
                      point_b: np.ndarray) -> np.ndarray:
    """J_a(point_a) - J_b(point_b) (3, dof): the velocity of point_a relative to point_b (a world
    point when b is not a robot link)."""
    J = fr.point_jacobian(a, point_a) if a in robot_links else None
    if b in robot_links:
        Jb = fr.point_jacobian(b, point_b)
        J = -Jb if J is None else J - Jb
    if J is None:
        raise ValueError(f"pair ({a!r}, {b!r}) names no link of the robot")
    return J


def relative_jacobians(fr: RobotFrames, robot_links: frozenset, pairs: Sequence[tuple[str, str, np.ndarray,
                                                                                   np.ndarray]]) -> np.ndarray:
    """(K, 3, dof): ``relative_jacobian`` of K pairs (a, b, point_a, point_b) at once. Frames with
    ``point_jacobians`` (controller.arm) give every robot side's Jacobian in one call; others pair by pair."""
    batch = getattr(fr, "point_jacobians", None)
    if batch is None:
        return np.array([relative_jacobian(fr, robot_links, a, b, pa, pb) for a, b, pa, pb in pairs]).reshape(
            len(pairs), 3, -1)
    index = fr.arm.tree.link_index
    sides, points, sign, owner = [], [], [], []
    for i, (a, b, pa, pb) in enumerate(pairs):
        a_in, b_in = a in robot_links, b in robot_links
        if not (a_in or b_in):
            raise ValueError(f"pair ({a!r}, {b!r}) names no link of the robot")
        for name, point, s, inside in ((a, pa, 1.0, a_in), (b, pb, -1.0, b_in)):
            if inside:
                sides.append(index(name))
                points.append(point)
                sign.append(s)
                owner.append(i)
    J = batch(np.array(sides, dtype=np.int64), np.array(points, dtype=float).reshape(-1, 3))
    J *= np.array(sign)[:, None, None]
    out = np.zeros((len(pairs),) + J.shape[1:])
    np.add.at(out, np.array(owner, dtype=np.int64), J)
    return out


def distance_gradient(fr: RobotFrames, robot_links: frozenset, a: str, b: str, point_a: np.ndarray,
                      point_b: np.ndarray, n: np.ndarray) -> np.ndarray:
    """g (dof,): the first-order rate of a pair's distance, d' = g . qdot.

    n : the pair's unit direction from point_b to point_a. point_a moves with
    link a; point_b with link b when b is a robot link (self-collision pairs),
    else it is fixed in the world: d' = n^T (J_a(point_a) - J_b(point_b)) qdot.
    """
    g = n @ fr.point_jacobian(a, point_a) if a in robot_links else None
    if b in robot_links:
        gb = n @ fr.point_jacobian(b, point_b)
        g = -gb if g is None else g - gb
    if g is None:
        raise ValueError(f"pair ({a!r}, {b!r}) names no link of the robot")
    return g
