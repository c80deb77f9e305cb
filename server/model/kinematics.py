"""Crane kinematics: a serial chain from standard DH parameters, link poses and Jacobians.

Conventions (control.md): standard DH, ``A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``;
DH frame 0 is the crane base (z0 up, slew axis through its origin), placed in the
world by ``T_world_base`` (a translation and a yaw only, so z0 stays vertical);
frame i (i = 1..n) is attached after joint i, frame n is the TCP. A revolute joint
has ``theta = q + theta_rad`` (``d_m`` fixed), a prismatic one ``d = q + d_m``
(``theta_rad`` fixed). Joint values are SI: rad for revolute, m for prismatic.

Link geometry is expressed in the DH frame named by ``CraneModel.links``; for
the default Hiab XS 033-type model (``DEFAULT_CRANE``):

=========  ==========  ========================================================
link       DH frame    frame origin / axes (q = 0)
=========  ==========  ========================================================
base       0           base origin on the floor, z0 up (static pedestal)
column     1           top of the column (lift axis), x1 radial, y1 up, z1 = lift axis
boom       2           boom tip (tilt axis), x2 along the boom, origin at its outer end
jib        3           tilt axis, z3 along the jib (outer telescope section)
telescope  4           the TCP, z4 along the jib; the extending section lies at z4 <= 0
=========  ==========  ========================================================

The grabber hangs from the TCP on two free (Cardan) joints and is assumed
vertical: ``T_world_grabber`` has its origin at the TCP and the rotation
``Rz(q_slew)`` of the base (its yaw follows the slew), so its body points are
``p_TCP + Rz(q1) r_g``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model import tables
from clearance.server.model.robots import finite_or_none, q_from_map, robot_joint_values
from clearance.server.native import _native

REVOLUTE = "revolute"
PRISMATIC = "prismatic"
_KINDS = (REVOLUTE, PRISMATIC)


@dataclass(frozen=True)
class Joint:
    """One DH joint with its limits.

    kind : "revolute" (q in rad) or "prismatic" (q in m).
    theta_rad : theta offset added to q (revolute) or the constant theta (prismatic).
    d_m : constant d (revolute) or the offset added to q (prismatic), metres.
    a_m, alpha_rad : the constant DH link length and twist.
    lower, upper : position limits, rad or m.
    v_max, a_max : velocity and acceleration limits, rad/s and rad/s² (or m/s, m/s²).
    """

    name: str
    kind: str
    theta_rad: float = 0.0
    d_m: float = 0.0
    a_m: float = 0.0
    alpha_rad: float = 0.0
    lower: float = -math.pi
    upper: float = math.pi
    v_max: float = 1.0
    a_max: float = 1.0


@dataclass(frozen=True)
class Grabber:
    """A grabber hanging vertically from the last DH frame (the TCP).

    name : the link name of the grabber's frame (origin at the TCP, rotation
        Rz(q[yaw_joint]) in the base frame).
    yaw_joint : index of the joint whose angle the grabber's yaw follows (the slew).
    centre_local_m : (3,) body centre in the grabber frame (informative; the
        geometry comes with the cloud).
    """

    name: str = "grabber"
    yaw_joint: int = 0
    centre_local_m: tuple[float, float, float] = (0.0, 0.0, -0.35)


@dataclass(frozen=True)
class CraneModel:
    """A serial crane: DH joints, link frames that carry geometry, an optional grabber.

    links : (link name, DH frame index 0..n) pairs; frame 0 is the base.
    base_xyz_m, base_yaw_rad : T_world_base (translation and yaw about z).
    """

    name: str
    joints: tuple[Joint, ...]
    links: tuple[tuple[str, int], ...]
    grabber: Grabber | None = Grabber()
    base_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_yaw_rad: float = 0.0
    # Derived constants for the hot path (not part of equality).
    _c: Any = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [n for n, _ in self.links] + ([self.grabber.name] if self.grabber else [])
        if len(set(names)) != len(names):
            raise InvalidInput(f"robot {self.name!r}: link names must be unique, got {names}")
        n = len(self.joints)
        if n == 0:
            raise InvalidInput(f"robot {self.name!r}: expected at least one joint")
        for j in self.joints:
            if j.kind not in _KINDS:
                raise InvalidInput(f"robot {self.name!r}: joint {j.name!r}: kind expected one of {_KINDS}, got {j.kind!r}")
            if not j.lower <= j.upper:
                raise InvalidInput(f"robot {self.name!r}: joint {j.name!r}: expected lower <= upper, got {j.lower} > {j.upper}")
        for lname, k in self.links:
            if not (isinstance(k, int) and 0 <= k <= n):
                raise InvalidInput(f"robot {self.name!r}: link {lname!r}: DH frame expected an integer in 0..{n}, got {k!r}")
        if self.grabber is not None and not 0 <= self.grabber.yaw_joint < n:
            raise InvalidInput(f"robot {self.name!r}: grabber yaw_joint expected 0..{n - 1}, got {self.grabber.yaw_joint}")
        cy, sy = math.cos(self.base_yaw_rad), math.sin(self.base_yaw_rad)
        T_world_base = np.array(
            [[cy, -sy, 0.0, self.base_xyz_m[0]], [sy, cy, 0.0, self.base_xyz_m[1]], [0.0, 0.0, 1.0, self.base_xyz_m[2]], [0.0, 0.0, 0.0, 1.0]]
        )
        T_world_base.flags.writeable = False
        consts = tuple(
            (j.kind == REVOLUTE, j.theta_rad, j.d_m, j.a_m, math.cos(j.alpha_rad), math.sin(j.alpha_rad)) for j in self.joints
        )
        # The one forward kinematics of every path (controller, simulator, the server's
        # Python path and its compiled hot path): bit-identical poses everywhere.
        chain = _native.DHChain(T_world_base.reshape(-1).tolist(), [[1.0 if c[0] else 0.0, *c[1:]] for c in consts])
        object.__setattr__(
            self,
            "_c",
            _Derived(
                T_world_base=T_world_base,
                joint_consts=consts,
                chain=chain,
                revolute=np.array([j.kind == REVOLUTE for j in self.joints]),
                link_frame=dict(self.links),
                lower=np.array([j.lower for j in self.joints]),
                upper=np.array([j.upper for j in self.joints]),
            ),
        )

    # ------------------------------------------------------------ properties
    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def T_world_base(self) -> np.ndarray:
        """(4, 4) read-only pose of DH frame 0 in the world."""
        return self._c.T_world_base

    @property
    def link_names(self) -> tuple[str, ...]:
        """Every link that carries geometry, the grabber last."""
        return tuple(n for n, _ in self.links) + ((self.grabber.name,) if self.grabber else ())

    @property
    def lower(self) -> np.ndarray:
        return self._c.lower.copy()

    @property
    def upper(self) -> np.ndarray:
        return self._c.upper.copy()

    @property
    def v_max(self) -> np.ndarray:
        return np.array([j.v_max for j in self.joints])

    @property
    def a_max(self) -> np.ndarray:
        return np.array([j.a_max for j in self.joints])

    # ------------------------------------------------- the scene's robot interface (model/robots.py)
    kind = "dh"

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def q_vector(self, q: Any) -> np.ndarray:
        """(dof,) float64 from dof numbers or a map joint name -> value; finite, not limit-checked (as before:
        the controller's sensed joints may sit on an end stop)."""
        if isinstance(q, Mapping):
            q = q_from_map(self.name, self.joint_names, q)
        return check_joints(self, q)

    def link_poses(self, q: Any) -> dict[str, np.ndarray]:
        """T_world_<link> for every link that carries geometry and the grabber (``link_poses(self, q)``)."""
        return link_poses(self, self.q_vector(q) if isinstance(q, Mapping) else q)

    def joint_table(self) -> list[dict]:
        """The joints for the objects reply: name, type, limits, velocity and acceleration limits."""
        return [{"name": j.name, "type": j.kind, "lower": finite_or_none(j.lower), "upper": finite_or_none(j.upper),
                 "velocity_max": finite_or_none(j.v_max), "acceleration_max": finite_or_none(j.a_max), "effort_max": None}
                for j in self.joints]

    def link_frame(self, link: str) -> int:
        """DH frame index of ``link`` (the grabber: n, the TCP it hangs from)."""
        k = self._c.link_frame.get(link)
        if k is not None:
            return k
        if self.grabber is not None and link == self.grabber.name:
            return self.dof
        raise UnknownObject(f"robot {self.name!r}: no link named {link!r}; known: {list(self.link_names)}")

    # ------------------------------------------------------------ building
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, name: str = "crane", where: str | None = None) -> "CraneModel":
        """Build a model from a mapping (a scene file's ``[robots.<name>]`` table).

        Keys: ``joints`` (list of tables: name, type "revolute" | "prismatic",
        theta_deg | theta_rad, d_m, a_m, alpha_deg | alpha_rad,
        limits_deg | limits_rad | limits_m = [lower, upper], v_max, a_max in SI),
        ``links`` (table link name -> DH frame index), optional ``grabber``
        (table: name, yaw_joint, centre_m) or ``grabber = false``,
        ``base_xyz_m``, ``base_yaw_deg`` | ``base_yaw_rad``.
        Raises InvalidInput naming the field (prefixed by ``where``).
        """
        return _model_from_dict(data, name, where or f"robots.{name}")


@dataclass(frozen=True)
class _Derived:
    T_world_base: np.ndarray
    joint_consts: tuple
    chain: Any  # _native.DHChain
    revolute: np.ndarray
    link_frame: dict
    lower: np.ndarray
    upper: np.ndarray


# ------------------------------------------------------------------ parsing
def _model_from_dict(data: Mapping[str, Any], name: str, where: str) -> CraneModel:
    if not isinstance(data, Mapping):
        raise InvalidInput(f"{where}: expected a table, got {type(data).__name__}")
    tables.check_keys(data, {"joints", "links", "grabber", "base_xyz_m", "base_yaw_deg", "base_yaw_rad"}, where)
    raw_joints = data.get("joints")
    if not isinstance(raw_joints, list) or not raw_joints:
        raise InvalidInput(f"{tables.path(where, 'joints')}: missing or empty (expected a list of joint tables)")
    joints = []
    for i, jt in enumerate(raw_joints):
        w = f"{where}.joints[{i}]"
        if not isinstance(jt, Mapping):
            raise InvalidInput(f"{w}: expected a table, got {jt!r}")
        tables.check_keys(
            jt,
            {"name", "type", "theta_deg", "theta_rad", "d_m", "a_m", "alpha_deg", "alpha_rad",
             "limits_deg", "limits_rad", "limits_m", "v_max", "a_max"},
            w,
        )
        jname = jt.get("name", f"q{i + 1}")
        if not isinstance(jname, str):
            raise InvalidInput(f"{w}.name: expected a string, got {jname!r}")
        kind = jt.get("type")
        if kind not in _KINDS:
            raise InvalidInput(f"{w}.type: expected one of {_KINDS}, got {kind!r}")
        lim_keys = [k for k in ("limits_deg", "limits_rad", "limits_m") if k in jt]
        if len(lim_keys) != 1:
            raise InvalidInput(f"{w}.limits_deg: expected exactly one of limits_deg / limits_rad / limits_m, got {lim_keys or 'none'}")
        lo, hi = tables.interval(jt, lim_keys[0], w)
        if lim_keys[0] == "limits_deg":
            if kind != REVOLUTE:
                raise InvalidInput(f"{w}.limits_deg: degrees only for a revolute joint; use limits_m")
            lo, hi = math.radians(lo), math.radians(hi)
        elif (lim_keys[0] == "limits_m") != (kind == PRISMATIC):
            raise InvalidInput(f"{w}.{lim_keys[0]}: wrong unit for a {kind} joint")
        joints.append(
            Joint(
                name=jname,
                kind=kind,
                theta_rad=tables.angle(jt, "theta", w, 0.0),
                d_m=tables.number(jt, "d_m", w, 0.0),
                a_m=tables.number(jt, "a_m", w, 0.0),
                alpha_rad=tables.angle(jt, "alpha", w, 0.0),
                lower=lo,
                upper=hi,
                v_max=tables.number(jt, "v_max", w, sign="> 0"),
                a_max=tables.number(jt, "a_max", w, sign="> 0"),
            )
        )
    raw_links = data.get("links")
    if not isinstance(raw_links, Mapping) or not raw_links:
        raise InvalidInput(f"{tables.path(where, 'links')}: missing or empty (expected a table link name -> DH frame index)")
    links = []
    for lname, k in raw_links.items():
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= len(joints):
            raise InvalidInput(f"{where}.links.{lname}: expected a DH frame index 0..{len(joints)}, got {k!r}")
        links.append((lname, k))
    grabber: Grabber | None = Grabber()
    g = data.get("grabber", {})
    if g is False:
        grabber = None
    elif isinstance(g, Mapping):
        wg = f"{where}.grabber"
        tables.check_keys(g, {"name", "yaw_joint", "centre_m"}, wg)
        gname = g.get("name", "grabber")
        yaw = g.get("yaw_joint", 0)
        if isinstance(yaw, bool) or not isinstance(yaw, int) or not 0 <= yaw < len(joints):
            raise InvalidInput(f"{wg}.yaw_joint: expected a joint index 0..{len(joints) - 1}, got {yaw!r}")
        if not isinstance(gname, str):
            raise InvalidInput(f"{wg}.name: expected a string, got {gname!r}")
        grabber = Grabber(gname, yaw, tables.vector(g, "centre_m", wg, 3, (0.0, 0.0, -0.35), what="[x, y, z] in metres"))
    else:
        raise InvalidInput(f"{where}.grabber: expected a table or false, got {g!r}")
    return CraneModel(
        name=name,
        joints=tuple(joints),
        links=tuple(links),
        grabber=grabber,
        base_xyz_m=tables.vector(data, "base_xyz_m", where, 3, (0.0, 0.0, 0.0), what="[x, y, z] in metres"),
        base_yaw_rad=tables.angle(data, "base_yaw", where, 0.0),
    )


#: The DH table of control.md (Hiab XS 033 type, [proposal] numbers), as scene-file data.
DEFAULT_CRANE_TABLE: dict[str, Any] = {
    "joints": [
        {"name": "slew", "type": "revolute", "theta_deg": 0.0, "d_m": 0.90, "a_m": 0.0, "alpha_deg": 90.0,
         "limits_deg": [-170.0, 170.0], "v_max": 0.30, "a_max": 0.6},
        {"name": "lift", "type": "revolute", "theta_deg": 0.0, "d_m": 0.0, "a_m": 1.50, "alpha_deg": 0.0,
         "limits_deg": [-20.0, 80.0], "v_max": 0.20, "a_max": 0.5},
        {"name": "tilt", "type": "revolute", "theta_deg": 90.0, "d_m": 0.0, "a_m": 0.0, "alpha_deg": 90.0,
         "limits_deg": [-150.0, 30.0], "v_max": 0.25, "a_max": 0.6},
        {"name": "telescope", "type": "prismatic", "theta_deg": 0.0, "d_m": 1.00, "a_m": 0.0, "alpha_deg": 0.0,
         "limits_m": [0.0, 0.80], "v_max": 0.20, "a_max": 0.5},
    ],
    "links": {"base": 0, "column": 1, "boom": 2, "jib": 3, "telescope": 4},
    "grabber": {"name": "grabber", "yaw_joint": 0, "centre_m": [0.0, 0.0, -0.35]},
}

DEFAULT_CRANE = CraneModel.from_dict(DEFAULT_CRANE_TABLE, name="crane")


# ------------------------------------------------------------------ checks
def check_joints(model: CraneModel, q: Any, *, within_limits: bool = False, tol: float = 1e-9) -> np.ndarray:
    """Return ``q`` as a (dof,) float64 array; InvalidInput for a wrong length, NaN or inf.

    within_limits : also refuse values outside [lower - tol, upper + tol].
    """
    if not isinstance(q, (list, tuple, np.ndarray)) or (isinstance(q, np.ndarray) and q.ndim != 1):
        shape = np.shape(q) if isinstance(q, np.ndarray) else type(q).__name__
        raise InvalidInput(f"q of robot {model.name!r}: expected shape ({model.dof},), got {shape}")
    arr = robot_joint_values(model.name, q)
    if arr.shape != (model.dof,):
        raise InvalidInput(f"q of robot {model.name!r}: expected shape ({model.dof},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InvalidInput(f"q of robot {model.name!r}: expected finite values, got {arr.tolist()}")
    if within_limits:
        bad = limit_violations(model, arr, tol=tol)
        if bad:
            raise InvalidInput(f"q of robot {model.name!r}: outside the joint limits: {'; '.join(bad)}")
    return arr


def limit_violations(model: CraneModel, q: np.ndarray, *, tol: float = 1e-9) -> list[str]:
    """One message per joint of ``q`` (dof,) outside its limits (empty: all within)."""
    out = []
    for j, v in zip(model.joints, q):
        if not j.lower - tol <= v <= j.upper + tol:
            unit = "rad" if j.kind == REVOLUTE else "m"
            out.append(f"{j.name} = {v:.6g} {unit} not in [{j.lower:.6g}, {j.upper:.6g}]")
    return out


def is_within_limits(model: CraneModel, q: np.ndarray, *, tol: float = 1e-9) -> bool:
    """True when every joint of ``q`` (dof,) is within its position limits (± tol)."""
    q = np.asarray(q, dtype=np.float64)
    return bool(np.all(q >= model._c.lower - tol) and np.all(q <= model._c.upper + tol))


def clip_to_limits(model: CraneModel, q: np.ndarray) -> np.ndarray:
    """``q`` (dof,) clipped into the position limits (a new array)."""
    return np.clip(np.asarray(q, dtype=np.float64), model._c.lower, model._c.upper)


def _q_list(model: CraneModel, q: Any) -> list[float]:
    """Cheap boundary check for the hot path: a list of dof finite floats."""
    try:
        vals = q.tolist() if isinstance(q, np.ndarray) else [float(v) for v in q]
    except (TypeError, ValueError):
        raise InvalidInput(f"q of robot {model.name!r}: expected {model.dof} numbers, got {q!r}") from None
    if len(vals) != model.dof or (isinstance(q, np.ndarray) and q.ndim != 1):
        raise InvalidInput(f"q of robot {model.name!r}: expected shape ({model.dof},), got {np.shape(q)}")
    for v in vals:
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise InvalidInput(f"q of robot {model.name!r}: expected finite numbers, got {vals}")
    return vals


# ------------------------------------------------------------------ forward kinematics
def frame_poses(model: CraneModel, q: Any) -> list[np.ndarray]:
    """T_world_<DH frame i> for i = 0..n: a list of n + 1 (4, 4) float64 arrays.

    q : (dof,) joint values, rad / m.
    """
    vals = _q_list(model, q)
    # T_i = T_{i-1} A_i, A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i), in C (server/native/kinematics.c)
    F = np.frombuffer(model._c.chain.frames(vals), dtype=np.float64).reshape(-1, 4, 4)  # writable: a bytearray
    return list(F)


def _grabber_pose(model: CraneModel, vals: Sequence[float], T_world_tcp: np.ndarray) -> np.ndarray:
    g = model.grabber
    yaw = model.base_yaw_rad + vals[g.yaw_joint]
    c, s = math.cos(yaw), math.sin(yaw)
    p = T_world_tcp[:3, 3]
    return np.array(((c, -s, 0.0, p[0]), (s, c, 0.0, p[1]), (0.0, 0.0, 1.0, p[2]), (0.0, 0.0, 0.0, 1.0)))


def link_poses(model: CraneModel, q: Any) -> dict[str, np.ndarray]:
    """T_world_<link> for every link that carries geometry (and the grabber).

    q : (dof,) joint values, rad / m. Returns link name -> (4, 4) float64 (fresh
    arrays). The DH frame
    of each link is in ``model.links`` (see the module docstring).
    """
    vals = _q_list(model, q)
    frames = frame_poses(model, vals)
    out = {name: frames[k] for name, k in model.links}
    if model.grabber is not None:
        out[model.grabber.name] = _grabber_pose(model, vals, frames[-1])
    return out


def tcp_position(model: CraneModel, q: Any) -> np.ndarray:
    """p_TCP : (3,) float64, metres, world frame (origin of the last DH frame)."""
    return frame_poses(model, q)[-1][:3, 3].copy()


def _columns(model: CraneModel, frames: list[np.ndarray], point_world: np.ndarray, k: int) -> np.ndarray:
    """Position Jacobian (3, dof) of a point fixed to DH frame k; columns j >= k are zero."""
    J = np.zeros((3, model.dof))
    cx, cy, cz = point_world.tolist()
    rev = model._c.revolute
    for j in range(k):
        F = frames[j]
        zx, zy, zz = F[0, 2], F[1, 2], F[2, 2]
        if rev[j]:
            rx, ry, rz = cx - F[0, 3], cy - F[1, 3], cz - F[2, 3]
            # z_{j} x (c - o_{j}), written out: np.cross costs ~10 us per call
            J[0, j] = zy * rz - zz * ry
            J[1, j] = zz * rx - zx * rz
            J[2, j] = zx * ry - zy * rx
        else:
            J[0, j], J[1, j], J[2, j] = zx, zy, zz
    return J


def tcp_jacobian(model: CraneModel, q: Any) -> np.ndarray:
    """J_TCP : (3, dof) position Jacobian of the TCP, world frame: dp_TCP = J dq.

    Column j: z_{j-1} × (p_TCP − o_{j-1}) for a revolute joint, z_{j-1} for a
    prismatic one. Singular when the TCP lies on the slew axis (column 0 vanishes).
    """
    frames = frame_poses(model, q)
    return _columns(model, frames, frames[-1][:3, 3], model.dof)


def point_jacobian(model: CraneModel, q: Any, link: str, point_world: Any) -> np.ndarray:
    """J : (3, dof) position Jacobian of a point c fixed to ``link``, world frame.

    point_world : (3,) float, metres, world frame (e.g. the closest point of a
        collision pair; treated as body-fixed to the link at this q).
    Columns of joints that do not move the link are zero (the telescope column is
    non-zero only for the "telescope" link, the extending section). For the
    grabber (hanging vertically, yaw following the slew, control.md) it is
    J_TCP plus z0 × (c − p_TCP) = z0 × Rz(q1) r_g in the yaw joint's column.
    """
    c = np.asarray(point_world, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise InvalidInput(f"point_world: expected a finite (3,) point, got {c!r}")
    vals = _q_list(model, q)
    frames = frame_poses(model, vals)
    k = model.link_frame(link)
    if model.grabber is not None and link == model.grabber.name:
        p_tcp = frames[-1][:3, 3]
        J = _columns(model, frames, p_tcp, model.dof)
        # z0 is world z (T_world_base is a yaw only): z0 x r = (-r_y, r_x, 0)
        r = c - p_tcp
        J[0, model.grabber.yaw_joint] -= r[1]
        J[1, model.grabber.yaw_joint] += r[0]
        return J
    return _columns(model, frames, c, k)


def grabber_point_jacobian(model: CraneModel, q: Any, point_world: Any) -> np.ndarray:
    """Position Jacobian (3, dof) of a grabber point, world frame (see point_jacobian)."""
    if model.grabber is None:
        raise UnknownObject(f"robot {model.name!r} has no grabber")
    return point_jacobian(model, q, model.grabber.name, point_world)
