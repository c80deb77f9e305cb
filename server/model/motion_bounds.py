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
from typing import Any, Mapping

import numpy as np

from clearance.server.model.kinematics import PRISMATIC, CraneModel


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


class CraneMotion:
    """A scene robot as engine.motion.MotionModel: its clouds' poses and sweep radii.

    scene : a loaded Scene; robot : the name of one of its robots.
    """

    def __init__(self, scene: Any, robot: str) -> None:
        self.scene = scene
        self.robot = robot
        self.model: CraneModel = scene.robots[robot]
        self.dof = self.model.dof
        radii = {}
        for cloud, link in scene._by_robot[robot]:
            pts = scene.clouds[cloud].points_local
            reach = float(np.linalg.norm(pts, axis=1).max()) if len(pts) else 0.0
            radii[cloud] = dh_sweep_radii(self.model, self.model.link_frame(link), reach)
        self._radii = radii

    def poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        return self.scene.poses_from_joints(self.robot, q)

    @property
    def sweep_radii(self) -> Mapping[str, np.ndarray]:
        return self._radii
