"""Teleoperation scenarios (controller.experiment.teleop_scenarios) in lockstep: an operator pushes the TCP past
an obstacle, into a corner and alongside a wall, on the crane (its hydraulic joint model, the paper scene) and
on the iiwa arm at its table (its joint model, the iiwa_table scene); the law's distances from the project's
engine in process, the truth from fcl on the true solids (the crane's, the URDF's collision shapes). avoid and
cbf achieve >= 80 % of the commanded motion where servo-halt stalls, and every law keeps every pair beyond its
safety distance.

``python -m pytest -q -s tests/controller/test_teleop_scenarios.py -k table`` prints the docs' table."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import fcl
import numpy as np
import pytest

from clearance.controller.arm_scene import cloud_poses, load_arm, resolve_scene
from clearance.controller.experiment.motion_scenarios import Mover, run_motion
from clearance.controller.experiment.teleop_scenarios import straight_line_reach_m, teleop_figures
from clearance.controller.law import ControlLaw, Gains, arm_gains, solve_tcp_ik
from clearance.controller.robot import as_kinematics
from clearance.controller.sim.arm_joints import KinematicArm
from clearance.controller.sim.arm_truth import arm_truth
from clearance.controller.sim.groundtruth import ENVIRONMENT, GroundTruth, Solid, box_and_floor
from clearance.controller.sim.hydraulics import HydraulicCrane
from clearance.server.engine import DistanceEngine
from clearance.server.model.scenario import BoxObstacle
from clearance.server.model.solids import BOX
from clearance.server.model.solids import Solid as ArmSolid
from clearance.server.scene import load_scene, scene_table

LAWS = ("avoid", "cbf", "servo-halt")
CRANE_SCENE = load_scene(None)
CRANE = CRANE_SCENE.robot("crane")
LINKS = ("grabber", "boom", "jib", "telescope")
CRANE_TRUTH = [(link, ENVIRONMENT) for link in LINKS] + [("grabber", "column"), ("grabber", "boom")]
MARGIN_M = 0.10  # the obstacles' pairs (the crane's links), as the scene's environment pairs


@dataclass(frozen=True)
class Push:
    """start (3,): the TCP at t = 0; twist (3,) m/s; along: the direction achieved motion is measured along
    (None: the twist's); obstacles: static boxes (Movers at rest)."""

    name: str
    start: tuple
    twist: tuple
    duration_s: float
    obstacles: tuple
    along: tuple | None = None


def _box(name, size, centre):
    return Mover(name, tuple(size), tuple(centre))


SIDE = _box("wall", (2.4, 0.2, 1.0), (0.3, 2.0 + 0.40 + 0.1, 0.5))  # along y = 2.4 m, below the boom and jib
CRANE_PUSHES = {
    # along y = 2.0 m from x = 1.2 to -0.3 (1.5 m at 0.15 m/s), a post whose face is 5 cm from the grabber's side
    "past": Push("past", (1.2, 2.0, 1.1), (-0.15, 0.0, 0.0), 10.0,
                 (_box("post", (0.3, 0.3, 1.6), (0.45, 2.0 + 0.15 + 0.12, 0.8)),)),
    # the same line at a slant (1 in 3) towards a wall along it (the grabber 0.15 m off it at the start): the
    # motion along the wall counts
    "wall": Push("wall", (1.2, 2.0, 1.1), (-0.15, 0.05, 0.0), 10.0, (SIDE,), along=(-1.0, 0.0, 0.0)),
    # alongside that wall into the corner it makes with one across the line at x = 0.3: the motion the straight
    # line can make beyond the safety distances counts
    "corner": Push("corner", (1.2, 2.0, 1.1), (-0.15, 0.0, 0.0), 8.0,
                   (SIDE, _box("end", (0.2, 1.2, 1.0), (0.3 - 0.1, 2.0 + 0.4 - 0.6, 0.5)))),
}


def crane_run(push, mode):
    eng = DistanceEngine.of_scene(CRANE_SCENE)
    for m in push.obstacles:
        eng.put_cloud(m.name, m.points_local(0.03), pairs=[(link, m.name, MARGIN_M) for link in LINKS])
    env = box_and_floor(BoxObstacle()) + [Solid(m.name, fcl.Box(*m.size_m), m.T_world(0.0)) for m in push.obstacles]
    truth = GroundTruth(CRANE, CRANE_TRUTH, environment=env)  # the obstacles are of the environment's solids
    margins = {f"{a}:{b}": (0.05 if b != ENVIRONMENT else MARGIN_M) for a, b in CRANE_TRUTH}
    q0 = solve_tcp_ik(CRANE, push.start, (CRANE.lower + CRANE.upper) / 2)
    rec = run_motion(HydraulicCrane.for_model(CRANE, q0), as_kinematics(CRANE), ControlLaw(CRANE, Gains()),
                     push.start, mode, lambda P: eng.query(P).pairs,
                     lambda q: CRANE_SCENE.poses_from_joints("crane", q), push.obstacles, truth,
                     truth.move_environment, duration_s=push.duration_s, twist_m_s=push.twist)
    return rec, teleop_figures(rec, push.start, push.twist, push.along, truth.pair_names, margins, push.duration_s,
                               _reach(CRANE, push, q0, truth, margins))


def _reach(kin, push, q0, truth, margins):
    """Into a corner: how far the straight line keeps every safety distance (inf for the others)."""
    if push.name != "corner":
        return math.inf
    over = np.array([margins[p] for p in truth.pair_names])
    return straight_line_reach_m(kin, push.start, push.twist, np.linalg.norm(push.twist) * push.duration_s, q0,
                                 lambda q: float(np.min(truth.clearances(q) / over)))


# ------------------------------------------------------------------ the iiwa arm at its table
ARM_PATH = resolve_scene("iiwa_table")
ARM = load_arm(scene_table(ARM_PATH), "iiwa", ARM_PATH)
ARM_SCENE = load_scene(ARM_PATH)
ARM_MARGIN_M = 0.05  # the obstacles' pairs, as the scene's world pairs
ARM_SIDE = _box("wall", (0.04, 0.6, 0.3), (0.60, 0.5, 0.15))  # a wall along y at x = 0.58 m, beside the scene's box
ARM_PUSHES = {
    # along x = 0.42 m from y = 0.36 to -0.34 (0.7 m at 0.1 m/s): the scene's box 8 cm beyond the tool's tip
    "past": Push("past", (0.42, 0.36, 0.25), (0.0, -0.1, 0.0), 7.0, ()),
    # at a slant (1 in 3) towards the wall, from 0.13 m off it: the motion along the wall counts
    "wall": Push("wall", (0.45, 0.6, 0.25), (0.033, -0.1, 0.0), 3.5, (ARM_SIDE,), along=(0.0, -1.0, 0.0)),
    # alongside the wall into the corner it makes with one across the line at y = 0.25 m
    "corner": Push("corner", (0.45, 0.6, 0.25), (0.0, -0.1, 0.0), 5.0,
                   (ARM_SIDE, _box("end", (0.3, 0.04, 0.3), (0.45, 0.23, 0.15)))),
}


def arm_run(push, mode):
    kin = ARM.kin
    eng = DistanceEngine.of_scene(ARM_SCENE)
    links = list(ARM.moving_links)
    for m in push.obstacles:
        eng.put_cloud(m.name, m.points_local(0.015), pairs=[(link, m.name, ARM_MARGIN_M) for link in links])
    extra = {m.name: [ArmSolid(BOX, tuple(m.centre_at(0.0)), size_m=m.size_m, name=m.name)] for m in push.obstacles}
    pairs = [(a, b) for a, b, _ in ARM.pairs] + [(link, m.name) for m in push.obstacles for link in links]
    truth = arm_truth(ARM, extra_world=extra, pairs=pairs)
    margins = {f"{a}:{b}": mm for a, b, mm in ARM.pairs} | {f"{k}:{m.name}": ARM_MARGIN_M for m in push.obstacles
                                                            for k in links}
    q0 = solve_tcp_ik(kin, push.start, kin.q_centre if kin.q_centre is not None else (kin.lower + kin.upper) / 2)
    rec = run_motion(KinematicArm.for_model(kin, q0), kin, ControlLaw(kin, arm_gains(ARM)), push.start, mode,
                     lambda P: eng.query(P).pairs, lambda q: cloud_poses(ARM, q, ARM.link_clouds_names),
                     push.obstacles, truth, lambda name, T: truth.move_world(name, [T]),
                     duration_s=push.duration_s, act_delay_s=0.003, twist_m_s=push.twist)
    return rec, teleop_figures(rec, push.start, push.twist, push.along, truth.pair_names, margins, push.duration_s,
                               _reach(kin, push, q0, truth, margins))


@functools.cache
def run(robot, scenario, mode):
    """One run (record, figures), once per session (the table and the picture read the same runs as the tests)."""
    if robot == "crane":
        return crane_run(CRANE_PUSHES[scenario], mode)
    return arm_run(ARM_PUSHES[scenario], mode)


def figures(robot, scenario, mode):
    return run(robot, scenario, mode)[1]


def push_of(robot, scenario):
    return (CRANE_PUSHES if robot == "crane" else ARM_PUSHES)[scenario]


CASES = [(r, s) for r in ("crane", "iiwa") for s in ("past", "wall", "corner")]


@pytest.mark.parametrize("robot,scenario", CASES)
def test_every_law_keeps_every_pair_beyond_its_safety_distance(robot, scenario):
    for mode in LAWS:
        f = figures(robot, scenario, mode)
        assert f["worst_over_margin"] >= 1.0 and f["stops"] == 0, (mode, f)


@pytest.mark.parametrize("robot,scenario", [c for c in CASES if c[1] != "corner"])
def test_steering_achieves_80_percent_of_the_commanded_motion_where_servo_halt_stalls(robot, scenario):
    """Past an obstacle and along a wall: avoid and cbf achieve >= 80 % of the operator's motion, never stuck;
    servo-halt (the nearest distance scales the whole command, no steering) achieves <= 30 %."""
    halt = figures(robot, scenario, "servo-halt")
    assert halt["achieved"] <= 0.3, halt
    for mode in ("avoid", "cbf"):
        f = figures(robot, scenario, mode)
        assert f["achieved"] >= 0.8 and f["stuck_s"] == 0.0, (mode, f)


@pytest.mark.parametrize("robot", ["crane", "iiwa"])
def test_into_a_corner_steering_goes_further_than_servo_halt(robot):
    """Into a corner no law can do all the operator asks: the steering laws go further (towards the corner, as
    far as the straight line could keep the safety distances, or around the end wall) than servo-halt."""
    halt = figures(robot, "corner", "servo-halt")
    for mode in ("avoid", "cbf"):
        f = figures(robot, "corner", mode)
        assert f["achieved"] >= 0.75 and f["achieved"] > halt["achieved"] + 0.2, (mode, f, halt)


def test_table():
    """The docs' table (run with -s)."""
    print("\n| robot | push | law | commanded motion achieved | min clearance / safety distance | time stuck (s) |")
    print("|---|---|---|---|---|---|")
    for robot, scenario in CASES:
        for mode in LAWS:
            f = figures(robot, scenario, mode)
            print(f"| {robot} | {scenario} | `{mode}` | {100 * f['achieved']:.0f} % | {f['worst_over_margin']:.2f} "
                  f"| {f['stuck_s']:.1f} |")
            assert math.isfinite(f["achieved"])
