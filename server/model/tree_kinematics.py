"""Forward kinematics and point Jacobians of a kinematic tree (a URDF robot), in numpy.

The tree is flat arrays in topological order (a parent before its children), one
entry per link, so that it compiles as it stands to a C loop of fixed transforms
and joint axes::

    T_world_link[0] = T_parent_origin[0]                                   (the base pose)
    T_world_link[i] = T_world_link[parent[i]] @ T_parent_origin[i] @ M_i(v_i),   i >= 1
    v_i = multiplier[i] * q[q_index[i]] + offset[i]                        (q_index -1: v_i = 0)
    M_i = Rot(axis[i], v_i) (REVOLUTE), Trans(axis[i] * v_i) (PRISMATIC), I (FIXED)

An actuated joint has multiplier 1 and offset 0; a mimic joint points at the
actuated joint it follows (chains of mimics composed at build time). Continuous
joints are REVOLUTE without limits. ``T_parent_origin[0]`` is the robot's base
pose in the world (identity unless given), so every result is ``T_world_<link>``.

The recursion runs in C (``_native.KinTree``, server/native/kinematics.c): the
one forward kinematics of URDF robots on every path -- this model (scene poses,
point Jacobians, self-collision sampling), the server's Python path and its
compiled hot path (server/native/wire.c), so a joint request gets bit-identical
poses on each.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from clearance.proto.checks import check_pose
from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model.robots import LIMIT_TOL, q_from_map, robot_joint_values
from clearance.server.model.urdf import FIXED, PRISMATIC, Robot
from clearance.server.native import _native

#: Joint type codes of the flat arrays.
JOINT_FIXED, JOINT_REVOLUTE, JOINT_PRISMATIC = 0, 1, 2


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class KinematicTree:
    """A robot's kinematic tree as flat arrays (see the module docstring); n links, dof actuated joints.

    link_names : (n,) names, topological order; link_joints : (n,) the joint moving each link ("" for the base).
    parent : (n,) int64, -1 for the base. T_parent_origin : (n, 4, 4). joint_type : (n,) int8 codes.
    axis : (n, 3) unit vectors in the link's frame. q_index : (n,) int64. multiplier, offset : (n,).
    joint_names : (dof,) the actuated joints, the order of q. joint_types : (dof,) their URDF types.
    lower, upper : (dof,) position limits (rad or m; -inf / inf for continuous joints).
    velocity_max, effort_max : (dof,) from the URDF (inf where it gives none).
    mimic_joints : mimic joint name -> the actuated joint it follows (through any chain of mimics).
    """

    name: str
    link_names: tuple[str, ...]
    link_joints: tuple[str, ...]
    parent: np.ndarray
    T_parent_origin: np.ndarray
    joint_type: np.ndarray
    axis: np.ndarray
    q_index: np.ndarray
    multiplier: np.ndarray
    offset: np.ndarray
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity_max: np.ndarray
    effort_max: np.ndarray
    mimic_joints: Mapping[str, str] = field(default_factory=dict)
    _link_index: Mapping[str, int] = field(init=False, repr=False)
    _joint_index: Mapping[str, int] = field(init=False, repr=False)
    _ancestors: tuple[np.ndarray, ...] = field(init=False, repr=False)
    _revolute: np.ndarray = field(init=False, repr=False)
    _c: Any = field(init=False, repr=False)  # _native.KinTree: the forward kinematics (C)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_link_index", {n: i for i, n in enumerate(self.link_names)})
        object.__setattr__(self, "_joint_index", {n: i for i, n in enumerate(self.joint_names)})
        chains = []
        for i in range(len(self.link_names)):
            chain, k = [], i
            while k > 0:
                if self.q_index[k] >= 0:
                    chain.append(k)
                k = int(self.parent[k])
            chains.append(_ro(np.array(chain[::-1], dtype=np.int64)))
        object.__setattr__(self, "_ancestors", tuple(chains))
        object.__setattr__(self, "_revolute", _ro(self.joint_type == JOINT_REVOLUTE))
        object.__setattr__(self, "_c", _native.KinTree(*self.native_args()))

    def native_args(self) -> tuple[list, ...]:
        """The arguments of ``_native.KinTree`` (flat lists): the tree as the C code reads it."""
        return (self.parent.tolist(), self.T_parent_origin.reshape(-1).tolist(), self.joint_type.tolist(),
                self.axis.reshape(-1).tolist(), self.q_index.tolist(), self.multiplier.tolist(), self.offset.tolist(),
                self.lower.tolist(), self.upper.tolist())

    @property
    def native(self) -> Any:
        """The compiled tree (``_native.KinTree``) every path computes the link frames with."""
        return self._c

    # -------------------------------------------------------------- building
    @classmethod
    def from_robot(cls, robot: Robot, *, T_world_base: Any = None, name: str | None = None) -> "KinematicTree":
        """The tree of a URDF Robot; T_world_base (4, 4) places its base link in the world."""
        n = len(robot.links)
        actuated = {jn: k for k, jn in enumerate(robot.actuated_joints)}
        parent = np.full(n, -1, dtype=np.int64)
        origin = np.tile(np.eye(4), (n, 1, 1))
        jtype = np.zeros(n, dtype=np.int8)
        axis = np.tile([1.0, 0.0, 0.0], (n, 1))
        q_index = np.full(n, -1, dtype=np.int64)
        mult, off = np.ones(n), np.zeros(n)
        index = {l.name: i for i, l in enumerate(robot.links)}
        link_joints = [""] * n
        mimics = {}
        for j in robot.joints:
            i = index[j.child]
            link_joints[i] = j.name
            parent[i] = index[j.parent]
            origin[i] = j.T_parent_origin
            axis[i] = j.axis
            if j.type == FIXED:
                continue
            jtype[i] = JOINT_PRISMATIC if j.type == PRISMATIC else JOINT_REVOLUTE
            src, m, o = j, 1.0, 0.0
            while src.mimic is not None:  # v = m * v_src + o, composed down the chain
                mimics[j.name] = src.mimic.joint
                m, o = m * src.mimic.multiplier, m * src.mimic.offset + o
                src = robot.joint(src.mimic.joint)
            q_index[i], mult[i], off[i] = actuated[src.name], m, o
        if T_world_base is not None:
            origin[0] = check_pose(T_world_base, "T_world_base")
        joints = [robot.joint(jn) for jn in robot.actuated_joints]
        return cls(
            name=name or robot.name,
            link_names=robot.link_names,
            link_joints=tuple(link_joints),
            parent=_ro(parent), T_parent_origin=_ro(origin), joint_type=_ro(jtype), axis=_ro(axis),
            q_index=_ro(q_index), multiplier=_ro(mult), offset=_ro(off),
            joint_names=robot.actuated_joints,
            joint_types=tuple(j.type for j in joints),
            lower=_ro(np.array([j.lower for j in joints], dtype=np.float64)),
            upper=_ro(np.array([j.upper for j in joints], dtype=np.float64)),
            velocity_max=_ro(np.array([j.velocity_max for j in joints], dtype=np.float64)),
            effort_max=_ro(np.array([j.effort_max for j in joints], dtype=np.float64)),
            mimic_joints=MappingProxyType(mimics),
        )

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def T_world_base(self) -> np.ndarray:
        return self.T_parent_origin[0].copy()

    def link_index(self, link: str) -> int:
        """The position of ``link`` in link_names; UnknownObject listing the links."""
        try:
            return self._link_index[link]
        except (KeyError, TypeError):
            raise UnknownObject(f"robot {self.name!r} has no link {link!r}; links: {', '.join(self.link_names)}") from None

    def is_fixed_to_base(self, link: str) -> bool:
        """True when no moving joint lies between the base and ``link``: its world pose never changes."""
        return not len(self._ancestors[self.link_index(link)])

    # -------------------------------------------------------------- q at the boundary
    def q_vector(self, q: Any, *, check_limits: bool = True, tol: float = LIMIT_TOL) -> np.ndarray:
        """``q`` as a (dof,) float64 array in joint_names order.

        q : dof numbers in the URDF's actuated-joint order, or a map joint name -> value
            naming every actuated joint (mimic joints follow their source and take no value).
        check_limits : refuse values outside [lower - tol, upper + tol] (InvalidInput naming the joint).
        """
        if isinstance(q, Mapping):
            arr = self._q_from_map(q)
        else:
            if not isinstance(q, (list, tuple, np.ndarray)):
                raise InvalidInput(f"q of robot {self.name!r}: expected {self.dof} numbers ({', '.join(self.joint_names)}) "
                                   f"or a map joint name -> value, got {type(q).__name__} {q!r}")
            arr = robot_joint_values(self.name, q) if not isinstance(q, np.ndarray) or q.ndim == 1 \
                else np.asarray(q, dtype=np.float64)
            if arr.shape != (self.dof,):
                raise InvalidInput(f"q of robot {self.name!r}: expected {self.dof} values in the order "
                                   f"{', '.join(self.joint_names)}, got shape {arr.shape}")
        bad = [f"{n} = {v!r}" for n, v in zip(self.joint_names, arr.tolist()) if not math.isfinite(v)]
        if bad:
            raise InvalidInput(f"q of robot {self.name!r}: expected finite values, got {', '.join(bad)}")
        if check_limits:
            self._check_limits(arr, tol)
        return arr

    def _q_from_map(self, q: Mapping) -> np.ndarray:
        return q_from_map(self.name, self.joint_names, q, also=self.mimic_joints)

    def limit_violations(self, q: np.ndarray, tol: float = LIMIT_TOL) -> list[str]:
        """One message per joint of ``q`` (dof,) outside its limits (empty: all within)."""
        out = []
        for n, t, v, lo, hi in zip(self.joint_names, self.joint_types, q.tolist(), self.lower.tolist(), self.upper.tolist()):
            if not lo - tol <= v <= hi + tol:
                unit = "m" if t == PRISMATIC else "rad"
                out.append(f"joint {n} = {v} {unit} not in [{lo}, {hi}]")
        return out

    def _check_limits(self, q: np.ndarray, tol: float) -> None:
        bad = self.limit_violations(q, tol)
        if bad:
            raise InvalidInput(f"q of robot {self.name!r}: outside the joint limits: {'; '.join(bad)}")

    def sampling_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) for uniform random configurations: continuous joints over [-pi, pi]."""
        lo = np.where(np.isfinite(self.lower), self.lower, -math.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, math.pi)
        return lo, hi

    # -------------------------------------------------------------- forward kinematics
    def joint_values(self, Q: np.ndarray) -> np.ndarray:
        """(B, n) the value of each link's joint (0 for fixed joints and the base) from Q (B, dof)."""
        safe = np.where(self.q_index >= 0, self.q_index, 0)
        return np.where(self.q_index >= 0, Q[:, safe] * self.multiplier + self.offset, 0.0)

    def frames_batch(self, Q: Any, *, check_limits: bool = True) -> np.ndarray:
        """T_world_link for B configurations: (B, n, 4, 4) from Q (B, dof), links in link_names order."""
        Q = np.asarray(Q, dtype=np.float64)
        if Q.ndim != 2 or Q.shape[1] != self.dof:
            raise InvalidInput(f"Q of robot {self.name!r}: expected shape (B, {self.dof}), got {Q.shape}")
        if not np.isfinite(Q).all():
            raise InvalidInput(f"Q of robot {self.name!r}: expected finite values")
        if check_limits:
            inside = (Q >= self.lower - LIMIT_TOL) & (Q <= self.upper + LIMIT_TOL)
            if not inside.all():
                self._check_limits(Q[np.argmin(inside.all(axis=1))], LIMIT_TOL)
        return self._frames(Q)

    def _frames(self, Q: np.ndarray) -> np.ndarray:
        # F[i] = F[parent[i]] @ T_parent_origin[i] @ M_i(v_i), in C (server/native/kinematics.c)
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        return np.frombuffer(self._c.frames_batch(Q), dtype=np.float64).reshape(len(Q), len(self.link_names), 4, 4)

    def link_frames(self, q: Any) -> np.ndarray:
        """T_world_link (n, 4, 4) for one configuration (a vector or a name map; limits checked)."""
        return self._frames(self.q_vector(q)[None, :])[0]

    def link_poses(self, q: Any) -> dict[str, np.ndarray]:
        """link name -> T_world_link (4, 4) for one configuration (limits checked)."""
        F = self.link_frames(q)
        return {n: F[i] for i, n in enumerate(self.link_names)}

    # -------------------------------------------------------------- Jacobians
    def point_jacobian(self, q: Any, link: str, point_world: Any) -> np.ndarray:
        """J : (3, dof) position Jacobian of a point fixed to ``link``, world frame: dp = J dq.

        point_world : (3,) metres, world frame (e.g. a collision pair's closest point,
        body-fixed to the link at this q). Column k sums, over the joints between the
        base and the link driven by q_k (a mimic joint counts with its multiplier),
        ``a × (p − o)`` for a revolute joint (a its world axis, o its origin) and ``a``
        for a prismatic one. Columns of joints that do not move the link are zero.
        """
        p = np.asarray(point_world, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InvalidInput(f"point_world: expected a finite (3,) point, got {point_world!r}")
        i = self.link_index(link)
        F = self.link_frames(q)
        k = self._ancestors[i]
        J = np.zeros((3, self.dof))
        if not len(k):
            return J
        a = np.einsum("kij,kj->ki", F[k, :3, :3], self.axis[k])  # the joint axes in the world
        cols = np.where(self._revolute[k, None], np.cross(a, p - F[k, :3, 3]), a) * self.multiplier[k, None]
        np.add.at(J.T, self.q_index[k], cols)  # add: a mimic joint and its source may both move the link
        return J



