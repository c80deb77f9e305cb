"""The world state of a scene with several robots: each robot's latest joint state, for the other robots' cross pairs.

A robot's state comes from its own distance requests (``robot`` and ``q``, with the request's state_stamp_s) and
from JointState puts on ``.../joint_state/<robot>``; the latest to arrive wins. Each state keeps T_world of the
robot's link clouds (posed once, on arrival), each link cloud's speed bound at that state
(model.motion_bounds.link_speed_bounds: the URDF's velocity limits and the lever arms), the sender's stamp, and
the server's monotonic time of arrival: a state's age is measured on the server's clock from that arrival.

``cross_pairs(robot)`` are the monitored pairs of ``robot``'s clouds with another robot's; a distance request for
``robot`` answers them with the other robot's clouds at its latest state (handlers.Service).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from clearance.proto.errors import UnknownObject
from clearance.server.model.cross_pairs import link_spheres
from clearance.server.model.motion_bounds import link_speed_bounds


@dataclass(frozen=True)
class RobotState:
    """One robot's latest state: q (dof,), poses cloud -> T_world_cloud (4, 4), speeds cloud -> m/s,
    stamp_s (the sender's, or None), received_s (time.monotonic() at arrival)."""

    q: np.ndarray
    poses: Mapping[str, np.ndarray]
    speeds: Mapping[str, float]
    stamp_s: float | None
    received_s: float

    def age_s(self, now_s: float | None = None) -> float:
        return (time.monotonic() if now_s is None else now_s) - self.received_s


class WorldState:
    """The latest RobotState of each URDF robot of ``scene`` (thread-safe; a state is replaced whole)."""

    def __init__(self, scene: Any) -> None:
        self.scene = scene
        self._robots = {n: m for n, m in scene.robots.items() if getattr(m, "kind", "") == "urdf"}
        self._spheres = {n: link_spheres(m) for n, m in self._robots.items()}
        self._cloud_link = {c.name: (c.robot, c.link) for c in scene.clouds.values() if c.robot in self._robots}
        self._lock = threading.Lock()
        self._states: dict[str, RobotState] = {}

    def robot_of(self, cloud: str) -> str | None:
        """The robot whose link ``cloud`` is (None: a world cloud, or not a URDF robot's)."""
        got = self._cloud_link.get(cloud)
        return None if got is None else got[0]

    def record(self, robot: str, q: Any, stamp_s: float | None, poses: Mapping[str, np.ndarray] | None = None
               ) -> RobotState:
        """``robot``'s new latest state at joints ``q`` (checked by the model: joint count, limits, finiteness;
        InvalidInput / UnknownObject naming what came). poses : its clouds' T_world when the caller has them."""
        model = self._robots.get(robot)
        if model is None:
            raise UnknownObject(f"robot: no URDF robot named {robot!r} in the world state; known: {sorted(self._robots)}")
        qv = model.q_vector(q)
        if poses is None:
            poses = self.scene.poses_from_joints(robot, qv)
        by_link = link_speed_bounds(model.tree, qv, self._spheres[robot])
        speeds = {c: by_link.get(link, 0.0) for c, (r, link) in self._cloud_link.items() if r == robot}
        st = RobotState(qv, {c: T for c, T in poses.items() if c in speeds}, speeds, stamp_s, time.monotonic())
        with self._lock:
            self._states[robot] = st
        return st

    def latest(self, robot: str) -> RobotState | None:
        with self._lock:
            return self._states.get(robot)
