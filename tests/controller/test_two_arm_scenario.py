"""Two arms swap sides above the table in lockstep (controller/experiment/two_arms.py): both laws, both arms' drives,
the project's DistanceEngine of server/scenes/two_iiwa.toml in process (the other arm posed at its joints of the
step), python-fcl on the URDF's collision shapes as the truth of every cross pair.

The TCPs' straight paths cross in the top view, the left one 0.15 m above the right one: conventional (no
avoidance) drives the arms through each other; with avoidance on both arms they keep clear of each other. The
cross pairs' speed bound matters: with the other arm's link speed bound as the server reports it (the URDF's
joint limits: up to 4.7 m/s at the tool) each law's budget keeps a band of v_obs (tau + T), about 0.25 m, and
the two arms hold each other off short of their goals (clear of each other, no stop); told no speed (each law
sees the other arm where it is every 10 ms, lockstep) both reach their goals.
"""
from __future__ import annotations

import numpy as np
import pytest

from clearance.controller.cell import cell_arm
from clearance.controller.experiment.two_arms import run_two_arms, summary
from clearance.controller.law import ControlLaw, arm_gains, solve_tcp_ik
from clearance.controller.sim.arm_joints import KinematicArm
from clearance.server.engine import DistanceEngine
from clearance.server.model.cross_pairs import link_spheres
from clearance.server.model.motion_bounds import link_speed_bounds
from clearance.server.scene import load_scene, resolve_scene_path, scene_table

pytestmark = pytest.mark.slow  # 17-33 s on the shared 2-core machine (three lockstep runs, 14 s simulated)

Y = 0.25
START = {"left": (-0.25, Y, 0.45), "right": (0.25, -Y, 0.30)}
GOAL = {"left": (0.25, -Y, 0.45), "right": (-0.25, Y, 0.30)}


@pytest.fixture(scope="module")
def cell():
    path = resolve_scene_path("two_iiwa")
    scene = load_scene(path)
    table = scene_table(path)
    arms = {r: cell_arm(table, r, path, scene.pairs) for r in ("left", "right")}
    eng = DistanceEngine.of_scene(scene)
    spheres = {r: link_spheres(scene.robots[r]) for r in arms}
    return scene, arms, eng, spheres


def run(cell, mode, speed_scale, duration_s):
    scene, arms, eng, spheres = cell

    def speeds(r, q):
        return {arms[r].cloud_name(k): speed_scale * v
                for k, v in link_speed_bounds(scene.robots[r].tree, q, spheres[r]).items()}

    laws, plants = {}, {}
    for r, a in arms.items():
        kin = a.setup.kin
        plants[r] = KinematicArm.for_model(kin, solve_tcp_ik(kin, START[r], kin.q_centre))
        laws[r] = ControlLaw(kin, arm_gains(a.setup))
    rec = run_two_arms(arms, laws, plants, GOAL, mode, lambda P, pairs: eng.query(P, pairs=list(pairs)).pairs,
                       scene.poses_from_joints, speeds, duration_s=duration_s)
    margins = {f"{a}:{b}": m for (a, b), m in arms["left"].expected.items()}
    s = summary(rec, GOAL, margins)
    print(f"two arms {mode}, speed bound x {speed_scale}, {duration_s} s: {s}")  # the docs' figures (pytest -s)
    return rec, s


def test_the_start_is_where_it_says_and_the_straight_paths_cross(cell):
    _, arms, _, _ = cell
    for r, a in arms.items():
        kin = a.setup.kin
        q = solve_tcp_ik(kin, START[r], kin.q_centre)
        assert np.allclose(kin.frames(q).p_tcp, START[r], atol=1e-3)
    # the two TCP segments meet in the top view (at the table's centre line), 0.15 m apart in height
    mid = {r: (np.asarray(START[r]) + GOAL[r]) / 2 for r in START}
    assert np.allclose(mid["left"][:2], mid["right"][:2]) and mid["left"][2] - mid["right"][2] == pytest.approx(0.15)


def test_conventional_collides(cell):
    _, s = run(cell, "conventional", 1.0, 3.0)
    assert s["min_cross_clearance_m"] < 0.0, s  # the true shapes interpenetrate


def test_avoid_on_both_arms_reaches_both_goals_clear_of_each_other_when_told_no_speed(cell):
    _, s = run(cell, "avoid", 0.0, 7.0)
    assert s["worst_over_margin"] >= 0.9, s
    assert s["left_goal_error_m"] < 0.02 and s["right_goal_error_m"] < 0.02, s
    assert s["stops"] == 0, s


def test_avoid_with_the_reported_speed_bound_holds_the_arms_apart_short_of_their_goals(cell):
    _, s = run(cell, "avoid", 1.0, 4.0)
    assert s["worst_over_margin"] >= 0.9 and s["stops"] == 0, s
    assert s["min_cross_clearance_m"] > 0.15, s  # the budget's band about the other arm (module docstring)
    assert s["left_goal_error_m"] > 0.1 and s["right_goal_error_m"] > 0.1, s  # stalled: what a priority rule is for
