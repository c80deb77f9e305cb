"""Safety when obstacles move, on the 7-DOF arm at the table (iiwa_table), lockstep: the law, the arm's joint
model (controller.sim.arm_joints), the project's engine in process for the distances, fcl on the URDF's
collision shapes and the scene's solids for the truth. A box driven at the held tool: at 0.15 m/s and at
0.5 m/s (it stops after 0.3 m) cbf keeps >= 1.0x and avoid >= 0.9x of every pair's safety distance (the
arm's own pairs too); one that keeps coming faster than the tool may move (0.3 m/s) makes the arm retreat
and say evading."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.arm_scene import cloud_poses, load_arm, resolve_scene
from clearance.controller.experiment.motion_scenarios import Mover, run_motion, summary
from clearance.controller.law import ControlLaw, arm_gains, solve_tcp_ik
from clearance.controller.sim.arm_joints import KinematicArm
from clearance.controller.sim.arm_truth import arm_truth
from clearance.server.engine import DistanceEngine
from clearance.server.model.solids import BOX, Solid
from clearance.server.scene import load_scene, scene_table

PATH = resolve_scene("iiwa_table")
SETUP = load_arm(scene_table(PATH), "iiwa", PATH)
SCENE = load_scene(PATH)
KIN = SETUP.kin
TOOL = np.array([0.58, 0.36, 0.25])  # the demo's start: the tool held here, left of the scene's box
MARGIN_M = 0.05  # the movers' pairs, as the scene's world pairs


def arm_run(mode, movers, duration_s):
    eng = DistanceEngine.of_scene(SCENE)
    links = list(SETUP.moving_links)
    for m in movers:
        eng.put_cloud(m.name, m.points_local(0.015), pairs=[(link, m.name, MARGIN_M) for link in links])
    extra = {m.name: [Solid(BOX, tuple(m.centre_at(0.0)), size_m=m.size_m, name=m.name)] for m in movers}
    pairs = [(a, b) for a, b, _ in SETUP.pairs] + [(link, m.name) for m in movers for link in links]
    truth = arm_truth(SETUP, extra_world=extra, pairs=pairs)
    margins = {f"{a}:{b}": mm for a, b, mm in SETUP.pairs} | {f"{k}:{m.name}": MARGIN_M for m in movers for k in links}
    q0 = solve_tcp_ik(KIN, TOOL, KIN.q_centre if KIN.q_centre is not None else (KIN.lower + KIN.upper) / 2)
    rec = run_motion(KinematicArm.for_model(KIN, q0), KIN, ControlLaw(KIN, arm_gains(SETUP)), TOOL, mode,
                     lambda P: eng.query(P).pairs, lambda q: cloud_poses(SETUP, q, SETUP.link_clouds_names), movers,
                     truth, lambda name, T: truth.move_world(name, [T]), duration_s=duration_s, act_delay_s=0.003)
    return rec, summary(rec, truth.pair_names, margins)


def at_the_tool(speed_m_s, travel_m):
    """A 0.12 x 0.12 x 0.30 box on the table 0.42 m out along +x from the tool, driven at it from 0.5 s."""
    return Mover("mover", (0.12, 0.12, 0.30), (1.0, 0.36, 0.15), (-speed_m_s, 0.0, 0.0), delay_s=0.5,
                 travel_s=travel_m / speed_m_s)


@pytest.mark.parametrize("mode,need", [("avoid", 0.9), ("cbf", 1.0)])
@pytest.mark.parametrize("speed", [0.15, 0.5])
def test_a_box_driven_at_the_held_tool_is_kept_off(mode, need, speed):
    rec, s = arm_run(mode, [at_the_tool(speed, 0.3)], 4.0)
    assert s["worst_over_margin"] >= need, s
    assert s["stops"] == 0, s


@pytest.mark.parametrize("mode", ["avoid", "cbf"])
def test_a_box_faster_than_the_tool_makes_the_arm_retreat_and_say_so(mode):
    rec, s = arm_run(mode, [at_the_tool(0.5, 0.7)], 2.5)
    assert s["stops"] == 0, s
    assert s["evading_steps"] > 20 and any(p.endswith(":mover") for p in s["evading_pairs"]), s
    assert s["decay_m_s"] <= 0.9 * 0.5, s  # no faster than the box comes, and by a margin: it retreats
    # The time to contact it reports is positive for as long as the arm is clear of the box (the box outruns
    # the arm here and may touch it; the engine then reads a penetration, distance and time negative).
    ttc = [(x, float(np.min(tr))) for x, e, tr in zip(rec.ttc_s, rec.evading, rec.truth)
           if e is not None and math.isfinite(x)]
    assert ttc and all(x > 0.0 for x, clear_m in ttc if clear_m > 0.005), [x for x, _ in ttc]
    assert np.linalg.norm(rec.tcp[-1] - TOOL) > 0.1  # the tool did not stay: it made way (sideways, up or back)
