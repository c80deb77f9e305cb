"""A scene robot as a planner needs it: joint limits, velocity and acceleration limits, the TCP, the checker."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model.motion_bounds import RobotMotion
from clearance.server.model.robots import attached_clouds

#: A continuous joint (no limits) is planned over [-pi, pi] (no wrap-around).
CONTINUOUS_BOUND_RAD = math.pi
#: A joint without a velocity limit (a URDF's may have none) moves at most this, rad/s or m/s.
DEFAULT_VELOCITY = 1.0
#: A joint without an acceleration limit (URDF has none) accelerates at most this many times its velocity
#: limit per second (full speed in 0.5 s).
DEFAULT_ACCELERATION_PER_VELOCITY = 2.0
#: The jerk limit of the trajectory: this many times the acceleration limit per second.
JERK_PER_ACCELERATION = 10.0


@dataclass(frozen=True, eq=False)
class PlanningRobot:
    """One robot of a scene over the engine's current clouds.

    lower, upper : (dof,) the planning bounds, rad / m (the joint limits; continuous joints +-pi).
    v_max, a_max, j_max : (dof,) velocity, acceleration and jerk limits of the trajectory.
    motion : the clouds its joints pose with their sweep radii (model.motion_bounds.RobotMotion).
    """

    name: str
    model: Any
    motion: RobotMotion
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray
    tcp_link: str

    @classmethod
    def of(cls, robots: Mapping[str, Any], robot: str, clouds: Mapping[str, Any],
           tcp_link: str | None = None) -> "PlanningRobot":
        """robots : name -> scene robot model; clouds : the engine snapshot's clouds (name -> Cloud), whose
        ones in frame "<robot>.<link>" the joints pose (run-time clouds too)."""
        model = robots.get(robot)
        if model is None:
            raise UnknownObject(f"robot: no robot model named {robot!r}; known: {sorted(robots)}")
        links = attached_clouds(model, {n: c.frame for n, c in clouds.items() if not c.is_static})
        if not links:
            raise InvalidInput(f"robot {robot!r}: no cloud of the server is attached to its links")
        motion = RobotMotion(model, {c: (link, clouds[c].points_local) for c, link in links.items()})
        table = model.joint_table()
        lo = np.array([j["lower"] if j.get("lower") is not None else -CONTINUOUS_BOUND_RAD for j in table])
        hi = np.array([j["upper"] if j.get("upper") is not None else CONTINUOUS_BOUND_RAD for j in table])
        v = np.array([j.get("velocity_max") or DEFAULT_VELOCITY for j in table], dtype=np.float64)
        a = np.array([j.get("acceleration_max") or DEFAULT_ACCELERATION_PER_VELOCITY * vj
                      for j, vj in zip(table, v)], dtype=np.float64)
        if tcp_link is None:
            tcp_link = _default_tcp(model)
        elif tcp_link not in model.link_names:
            raise InvalidInput(f"tcp_link: robot {robot!r} has no link {tcp_link!r}; its links: "
                               f"{', '.join(model.link_names)}")
        return cls(robot, model, motion, tuple(model.joint_names), lo, hi, v, a, JERK_PER_ACCELERATION * a, tcp_link)

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def q_vector(self, q: Any, what: str) -> np.ndarray:
        """(dof,) float64 of a list or a joint map, within the planning bounds; InvalidInput naming the joint."""
        try:
            v = self.model.q_vector(q)
        except InvalidInput as exc:
            raise InvalidInput(f"{what}: {exc}") from None
        for name, x, lo, hi in zip(self.joint_names, v.tolist(), self.lower, self.upper):
            if not lo - 1e-9 <= x <= hi + 1e-9:
                raise InvalidInput(f"{what}: joint {name!r} = {x} is outside its limits [{lo}, {hi}]")
        return np.clip(v, self.lower, self.upper)

    def tcp_world(self, Q: np.ndarray) -> np.ndarray:
        """(k, 3) the TCP link's origin, world frame, metres, for Q (k, dof)."""
        return np.array([self.model.link_poses(q)[self.tcp_link][:3, 3] for q in np.atleast_2d(Q)])

    def checker(self, engine: Any, *, pairs: Sequence[tuple[str, str]] | None = None, margin_m: float | None = None):
        """The engine's RobotChecker over this robot's pairs (default: every monitored pair of its clouds
        whose other side is the world or the robot itself)."""
        if pairs is None:
            pairs = self.default_pairs(engine.state)
        return engine.checker(self.motion, pairs=pairs, margin_m=margin_m)

    def default_pairs(self, st: Any) -> tuple[tuple[str, str], ...]:
        links = self.motion.sweep_radii.keys()
        others = {n for n, c in st.clouds.items() if not c.is_static} - set(links)
        pairs = tuple(p.key for p in st.pairs if (p.a in links or p.b in links) and p.a not in others
                      and p.b not in others)
        if not pairs:
            raise InvalidInput(f"robot {self.name!r}: its clouds are in no monitored pair")
        return pairs


def _default_tcp(model: Any) -> str:
    """The crane's TCP frame link (its last DH link), a URDF robot's last link (its tool flange in a chain)."""
    if model.kind == "dh":
        grabber = model.grabber.name if model.grabber is not None else None
        chain = [link for link, _ in model.links if link != grabber]
        return chain[-1] if chain else model.link_names[-1]
    return model.link_names[-1]
