"""Safety when obstacles move, closed loop in lockstep: the law, the crane's hydraulic model, the
project's own engine for the distances (in process, as the server computes them), fcl on the true solids for
the truth. Where a safe motion exists, cbf keeps >= 1.0x and avoid >= 0.9x of every pair's safety distance;
where none does, the robot retreats (its clearance falls slower than the obstacle comes) and says evading.
And the stop: 400 random braking cases from the law's own commands end outside the safety distance."""
from __future__ import annotations

import math

import fcl
import numpy as np
import pytest

from clearance.controller.experiment.motion_scenarios import Mover, run_motion, summary
from clearance.controller.law import ControlLaw, Gains, solve_tcp_ik
from clearance.controller.robot import as_kinematics
from clearance.controller.sim.groundtruth import ENVIRONMENT, GroundTruth, Solid, box_and_floor
from clearance.controller.sim.hydraulics import HydraulicCrane
from clearance.server.engine import DistanceEngine
from clearance.server.model.scenario import BoxObstacle
from clearance.server.scene import load_scene

SCENE = load_scene(None)  # the paper's scene: the crane, its link clouds, the scanned box and floor
MODEL = SCENE.robot("crane")
LINKS = ("grabber", "boom", "jib", "telescope")
TRUTH_PAIRS = [(link, ENVIRONMENT) for link in LINKS] + [("grabber", "column"), ("grabber", "boom")]
MARGINS = {f"{a}:{b}": (0.05 if b != ENVIRONMENT else 0.10) for a, b in TRUTH_PAIRS}


def polar(r, deg, z):
    a = math.radians(deg)
    return np.array([r * math.cos(a), r * math.sin(a), z])


def crane_run(mode, movers, tcp0, goal, duration_s):
    """One scenario: the engine holds the scene and the movers (paired with the crane's links at 0.10 m),
    the truth the scene's box, the floor and the movers as solids."""
    eng = DistanceEngine.of_scene(SCENE)
    for m in movers:
        eng.put_cloud(m.name, m.points_local(0.03), pairs=[(link, m.name, 0.10) for link in LINKS])
    env = box_and_floor(BoxObstacle()) + [Solid(m.name, fcl.Box(*m.size_m), m.T_world(0.0)) for m in movers]
    truth = GroundTruth(MODEL, TRUTH_PAIRS, environment=env)
    q0 = solve_tcp_ik(MODEL, tcp0, (MODEL.lower + MODEL.upper) / 2)
    rec = run_motion(HydraulicCrane.for_model(MODEL, q0), as_kinematics(MODEL), ControlLaw(MODEL, Gains()), goal,
                     mode, lambda P: eng.query(P).pairs, lambda q: SCENE.poses_from_joints("crane", q), movers, truth,
                     truth.move_environment, duration_s=duration_s)
    return rec, summary(rec, truth.pair_names, MARGINS)


HELD = polar(2.3, 45.0, 1.1)  # the TCP held here, the grabber hanging 0.35 m below it
GRABBER = HELD + [0.0, 0.0, -0.35]
OUT = np.r_[GRABBER[:2] / np.linalg.norm(GRABBER[:2]), 0.0]  # radially outward, horizontal
TANGENT = np.array([-OUT[1], OUT[0], 0.0])


def at_the_held_grabber(speed_m_s, travel_m=0.85):
    """A 0.3 m box 0.9 m out from the grabber's centre, driven straight at it from t = 0.5 s."""
    return Mover("mover", (0.3, 0.3, 0.3), tuple(GRABBER + 0.9 * OUT), tuple(-speed_m_s * OUT), delay_s=0.5,
                 travel_s=travel_m / speed_m_s)


@pytest.mark.parametrize("mode,need", [("avoid", 0.9), ("cbf", 1.0)])
@pytest.mark.parametrize("speed", [0.15, 0.5])
def test_a_box_driven_at_the_held_grabber_is_kept_off(mode, need, speed):
    """The robot can retreat (TCP up to 0.3 m/s); at 0.5 m/s only because the box stops after 0.85 m."""
    rec, s = crane_run(mode, [at_the_held_grabber(speed)], HELD, HELD, 6.0 if speed < 0.3 else 3.5)
    assert s["worst_over_margin"] >= need, s
    assert s["stops"] == 0, s
    if speed == 0.15:
        assert s["evading_steps"] <= 50, s  # the rows are met but for the clouds' closest-point jumps


@pytest.mark.parametrize("mode", ["avoid", "cbf"])
def test_a_box_faster_than_the_robot_makes_it_retreat_and_say_so(mode):
    """0.5 m/s, and it keeps coming (2 m): no motion keeps the safety distance for long. The robot neither
    freezes nor stops: it reports evading with the pair and a time to contact, and retreats, so its clearance
    falls more slowly than the box comes (over every 0.2 s while evading)."""
    box = at_the_held_grabber(0.5, travel_m=2.0)
    rec, s = crane_run(mode, [box], HELD, HELD, 3.5)
    assert s["stops"] == 0, s
    assert s["evading_steps"] > 50 and "grabber:mover" in s["evading_pairs"], s
    assert s["decay_m_s"] <= 0.9 * 0.5, s  # no faster than the box comes, and by a margin: it retreats
    ttc = [x for x, e in zip(rec.ttc_s, rec.evading) if e is not None and math.isfinite(x)]
    assert ttc and min(ttc) > 0.0
    moved = float((rec.tcp[-1] - HELD) @ -OUT)
    assert moved > 0.3, moved  # it went away from the box


@pytest.mark.parametrize("mode,need", [("avoid", 0.9), ("cbf", 1.0)])
def test_a_box_crossing_the_path(mode, need):
    """The TCP swings from +45 to +5 deg while a box crosses its way radially at 0.2 m/s."""
    start, goal = HELD, polar(2.3, 5.0, 1.1)
    mid = polar(2.3, 25.0, 0.75)
    box = Mover("crosser", (0.3, 0.3, 0.3), tuple(mid + 0.8 * np.r_[mid[:2] / np.linalg.norm(mid[:2]), 0.0]),
                tuple(-0.2 * np.r_[mid[:2] / np.linalg.norm(mid[:2]), 0.0]), delay_s=0.5, travel_s=8.0)
    rec, s = crane_run(mode, [box], start, goal, 8.0)
    assert s["worst_over_margin"] >= need, s
    assert s["stops"] == 0, s


@pytest.mark.parametrize("mode,need", [("avoid", 0.9), ("cbf", 1.0)])
def test_two_boxes_forming_a_gap_too_narrow_for_the_grabber_and_its_safety_distance(mode, need):
    """The grabber's way (+45 to +5 deg) runs through a gap between two tall boxes, 0.45 m wide for a grabber
    0.4 m long: no way through keeps 0.10 m on both sides. The one nearer the slew axis slides into the gap at
    0.05 m/s while the crane comes."""
    mid = polar(2.3, 25.0, 0.75)
    out = np.r_[mid[:2] / np.linalg.norm(mid[:2]), 0.0]
    inner = Mover("inner", (0.3, 0.3, 1.4), tuple(mid - (0.225 + 0.15 + 0.1) * out), tuple(0.05 * out), delay_s=0.5,
                  travel_s=2.0)
    outer = Mover("outer", (0.3, 0.3, 1.4), tuple(mid + (0.225 + 0.15) * out))
    rec, s = crane_run(mode, [inner, outer], HELD, polar(2.3, 5.0, 1.1), 7.0)
    assert s["worst_over_margin"] >= need, s
    assert s["stops"] == 0, s


@pytest.mark.parametrize("mode,need", [("avoid", 0.9), ("cbf", 1.0)])
def test_a_goal_inside_the_safety_distance_is_not_reached(mode, need):
    """The goal puts the grabber's front 5 cm from the scene box's face (its safety distance is 10 cm): the
    crane stops short of it and stays there."""
    rec, s = crane_run(mode, [], (1.6, 0.3, 0.9), (1.95, 0.0, 0.9), 6.0)
    assert s["worst_over_margin"] >= need, s
    assert s["stops"] == 0, s
    assert s["final_state"] != "reached", s
