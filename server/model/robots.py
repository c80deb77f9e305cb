"""The robots a scene holds, behind one interface: the crane's DH chain and URDF robots.

A scene's ``robots`` maps a name to a ``SceneRobot``: ``kinematics.CraneModel``
(the paper's crane, a standard-DH chain with a hanging grabber) or
``urdf_robot.UrdfRobot`` (any robot from its URDF). The server needs only this
of either: the joint order, the links clouds may be attached to (a cloud in
frame ``<robot>.<link>`` is posed by the robot's forward kinematics), the
joint vector checked at the boundary (a list in the joint order, or a map
joint name -> value), the link poses, and the joint table of the objects reply.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from clearance.proto.checks import check_joint_values
from clearance.proto.errors import InvalidInput

#: Tolerance on the position limits of a joint request, rad or m (the URDF model's check).
LIMIT_TOL = 1e-9


@runtime_checkable
class SceneRobot(Protocol):
    """What a scene, the service and the benchmarks use of a robot model.

    name : the robot's name in the scene; kind : "dh" (CraneModel) or "urdf" (UrdfRobot).
    joint_names : (dof,) the order of q. link_names : the links a cloud may be attached to.
    """

    name: str

    @property
    def kind(self) -> str: ...

    @property
    def dof(self) -> int: ...

    @property
    def joint_names(self) -> tuple[str, ...]: ...

    @property
    def link_names(self) -> tuple[str, ...]: ...

    def q_vector(self, q: Any) -> np.ndarray:
        """(dof,) float64 from dof numbers in joint_names order or a map naming every joint; InvalidInput naming
        the joint (a URDF robot also refuses values outside the limits)."""

    def link_poses(self, q: Any) -> dict[str, np.ndarray]:
        """link name -> T_world_<link> (4, 4) for every link of link_names (q as q_vector takes it)."""

    def joint_table(self) -> list[dict]:
        """One map per joint: name, type, lower, upper, velocity_max, acceleration_max, effort_max (None: none)."""


def q_from_map(robot_name: str, joint_names: Sequence[str], q: Mapping, *, also: Mapping[str, str] | None = None) -> np.ndarray:
    """(dof,) float64 of a map joint name -> value naming every joint of ``joint_names`` once.

    also : names that are joints but take no value (a URDF's mimic joints -> the joint they follow),
        for a message that says so. InvalidInput names an unknown joint and lists the known ones.
    """
    index = {n: k for k, n in enumerate(joint_names)}
    arr = np.zeros(len(joint_names))
    given = set()
    for key, value in q.items():
        k = index.get(key) if isinstance(key, str) else None
        if k is None:
            why = (f"it is a mimic joint (it follows {also[key]!r})" if also and key in also else "no such joint")
            raise InvalidInput(f"q of robot {robot_name!r}: joint {key!r}: {why}; the joints are {', '.join(joint_names)}")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise InvalidInput(f"q of robot {robot_name!r}: joint {key!r}: expected a number, got {value!r}")
        arr[k] = float(value)
        given.add(k)
    missing = [n for k, n in enumerate(joint_names) if k not in given]
    if missing:
        raise InvalidInput(f"q of robot {robot_name!r}: missing joints {', '.join(missing)} "
                           "(a map must name every joint)")
    return arr


def robot_joint_values(robot_name: str, q: Any) -> np.ndarray:
    """q (a list, tuple or 1-D array) as float64 numbers, NaN and inf left to the caller; InvalidInput
    ``q of robot 'r': q[1]: expected a number (int or float), got str '0.1'`` for anything but numbers."""
    try:
        return check_joint_values(q, "q", finite=False)
    except InvalidInput as exc:
        raise InvalidInput(f"q of robot {robot_name!r}: {exc}") from None


def finite_or_none(v: float) -> float | None:
    """A limit for the wire: None (JSON null) where there is none (inf)."""
    return float(v) if math.isfinite(v) else None


def link_of_frame(robot: SceneRobot, frame: str) -> str | None:
    """The link of ``robot`` that ``frame`` ("<robot>.<link>") names, or None when it names none of its links."""
    prefix = robot.name + "."
    if not frame.startswith(prefix):
        return None
    link = frame[len(prefix):]
    return link if link in robot.link_names else None


def attached_clouds(robot: SceneRobot, frames: Mapping[str, str]) -> dict[str, str]:
    """cloud name -> link for the clouds of ``frames`` (cloud name -> frame) attached to ``robot``'s links."""
    out = {}
    for cloud, frame in frames.items():
        link = link_of_frame(robot, frame)
        if link is not None:
            out[cloud] = link
    return out
