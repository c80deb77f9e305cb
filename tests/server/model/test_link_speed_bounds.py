"""model.motion_bounds.link_speed_bounds (the server's link speed bound of a robot state, a cross pair's
obstacle_speed_m_s) against an implementation it shares no code with: the controller's late-answer lever arms
(controller.late_answer.MotionBound.levers: point Jacobians of the sphere's centre and its rotation per joint),
times the URDF's velocity limits, over seeded random configurations of the iiwa; and against finite motion: a
short random joint step moves no point of a link's cloud faster than the bound."""
from __future__ import annotations

import numpy as np
import pytest

from clearance.controller.arm import ArmKinematics
from clearance.controller.late_answer import LinkSphere, MotionBound
from clearance.server.model.cross_pairs import link_spheres
from clearance.server.model.motion_bounds import link_speed_bounds
from clearance.server.scene import load_scene, resolve_scene_path


@pytest.fixture(scope="module")
def robot():
    s = load_scene(resolve_scene_path("iiwa_table"))
    return next(m for m in s.robots.values() if getattr(m, "kind", "") == "urdf")


def test_equal_to_the_controllers_lever_arms_times_the_velocity_limits(robot):
    tree, spheres = robot.tree, link_spheres(robot)
    kin = ArmKinematics(tree, "iiwa_tool")
    mb = MotionBound(kin, {k: LinkSphere(c, r) for k, (c, r) in spheres.items()}, revolute=[True] * tree.dof)
    v_max = np.abs(np.asarray(tree.velocity_max, dtype=float))
    rng = np.random.default_rng(28)
    lo, hi = tree.sampling_bounds()
    for _ in range(30):
        q = rng.uniform(lo, hi)
        got = link_speed_bounds(tree, q, spheres)
        levers, _ = mb.levers(q)
        assert set(levers) <= set(got)
        for link, L in levers.items():
            assert got[link] == pytest.approx(float(v_max @ L), rel=1e-9, abs=1e-12), link
        assert got["iiwa_link_0"] == 0.0  # fixed to the base


def test_no_point_of_a_link_moves_faster_than_its_bound(robot):
    tree, spheres = robot.tree, link_spheres(robot)
    v_max = np.abs(np.asarray(tree.velocity_max, dtype=float))
    rng = np.random.default_rng(7)
    lo, hi = tree.sampling_bounds()
    dt = 1e-4
    for _ in range(20):
        q = rng.uniform(lo, hi)
        qdot = v_max * rng.choice([-1.0, 1.0], tree.dof)  # every joint at its limit
        bound = link_speed_bounds(tree, q, spheres)
        F0, F1 = tree.link_frames(q), tree.link_frames(q + qdot * dt)
        for link, lc in robot.clouds.items():
            i = tree.link_index(link)
            p = np.asarray(lc.points_link, dtype=float)
            v = np.linalg.norm(p @ (F1[i, :3, :3] - F0[i, :3, :3]).T + (F1[i, :3, 3] - F0[i, :3, 3]), axis=1) / dt
            assert v.max() <= bound[link] * (1 + 1e-3) + 1e-9, link
