"""The fallback when the law stalls (controller.fallback): a plan from the engine's own planner (in process, as
the server's plan worker runs it), followed as TCP via points by the reactive law, in lockstep with the crane's
hydraulics and fcl's true solids. The trap: a wall 1.3 m tall across the crane's way from +30 to -30 deg of
slew, from 0.8 m to 3.6 m out (the TCP's 0.6 m rise does not clear it); `avoid` alone stalls in front of it.
The ground is a cloud too (the paper scene's scanned floor covers only the box's surroundings; a plan around
the back would otherwise run the grabber through the true floor)."""
from __future__ import annotations

import math
import time

import fcl
import numpy as np
import pytest

from clearance.controller.experiment.motion_scenarios import Mover, run_motion, summary
from clearance.controller.fallback import (
    BACKING,
    FAILED,
    FOLLOWING,
    OFF,
    PLANNING,
    Fallback,
    InlinePlanner,
    PlanResult,
    ThreadPlanner,
    plan_function,
    via_points,
)
from clearance.controller.law import ControlLaw, Gains, solve_tcp_ik
from clearance.controller.robot import as_kinematics
from clearance.controller.sim.groundtruth import GroundTruth, Solid, box_and_floor
from clearance.controller.sim.hydraulics import HydraulicCrane
from clearance.proto.control import PLANNING as S_PLANNING
from clearance.proto.control import STALLED, Goal
from clearance.proto.messages import PlanRequest
from clearance.server.engine import DistanceEngine
from clearance.server.model.scenario import BoxObstacle
from clearance.server.scene import load_scene

SCENE = load_scene(None)
MODEL = SCENE.robot("crane")
LINKS = ("grabber", "boom", "jib", "telescope")
WALL = Mover("wall", (2.8, 0.1, 1.3), (2.2, 0.0, 0.65))
GROUND = Mover("ground", (8.0, 8.0, 0.1), (0.0, 0.0, -0.05))
A = math.radians(30.0)
START, GOAL = (2.5 * math.cos(A), 2.5 * math.sin(A), 1.0), (2.5 * math.cos(A), -2.5 * math.sin(A), 1.0)


def trap():
    """(engine with the wall and the ground paired with the crane's links at 0.10 m, truth with the box, floor,
    wall and ground as solids)."""
    eng = DistanceEngine.of_scene(SCENE)
    for m, spacing in ((WALL, 0.03), (GROUND, 0.1)):
        eng.put_cloud(m.name, m.points_local(spacing), pairs=[(link, m.name, 0.10) for link in LINKS])
    env = box_and_floor(BoxObstacle()) + [Solid(m.name, fcl.Box(*m.size_m), m.T_world(0.0)) for m in (WALL, GROUND)]
    pairs = [(link, "environment") for link in LINKS] + [("grabber", "column"), ("grabber", "boom")]
    return eng, GroundTruth(MODEL, pairs, environment=env)


def in_process_planner(eng, time_limit_s=2.0):
    from clearance.server.plan.solve import solve

    return plan_function(MODEL, lambda qs, qg, scale: solve(eng, SCENE.robots, PlanRequest(
        "crane", qs, qg, time_limit_s=time_limit_s * scale)))


def run(fallback, duration_s):
    eng, truth = trap()
    q0 = solve_tcp_ik(MODEL, START, (MODEL.lower + MODEL.upper) / 2)
    fb = None if fallback is None else fallback(eng)
    rec = run_motion(HydraulicCrane.for_model(MODEL, q0), as_kinematics(MODEL), ControlLaw(MODEL, Gains()), GOAL,
                     "avoid", lambda P: eng.query(P).pairs, lambda q: SCENE.poses_from_joints("crane", q),
                     [WALL, GROUND], truth, truth.move_environment, duration_s=duration_s, fallback=fb)
    margins = {p: (0.10 if p.endswith(":environment") else 0.05) for p in truth.pair_names}
    return rec, summary(rec, truth.pair_names, margins), fb


def test_via_points_follow_the_path_at_their_spacing_and_end_at_the_goal():
    path = np.c_[np.linspace(0.0, 1.0, 101), np.zeros(101), np.zeros(101)]
    v = via_points(path, (1.0, 0.0, 0.0), 0.25)
    assert np.allclose([p[0] for p in v], [0.25, 0.5, 0.75, 1.0], atol=0.011)
    assert np.allclose(v[-1], (1.0, 0.0, 0.0))
    assert len(via_points(path[:5], (1.0, 0.0, 0.0), 0.25)) == 1  # a short path: the goal alone


@pytest.mark.slow
def test_avoid_alone_stalls_at_the_wall():
    """The trap is one: the law alone ends stalled, the goal not reached (~8 s)."""
    rec, _, _ = run(None, 15.0)
    assert rec.state[-1] == STALLED
    assert float(np.linalg.norm(rec.tcp[-1] - np.asarray(GOAL))) > 1.0


def test_a_plan_that_fails_is_reported_and_the_robot_holds():
    """A goal inside the wall: on the stall the TCP is first backed off 0.25 m away from the goal, then the
    planner says invalid_goal (or no joints); the fallback reports it, holds (the law's goal cancelled) and
    says stalled."""
    eng, _ = trap()
    fb = Fallback(InlinePlanner(in_process_planner(eng)))
    q0 = solve_tcp_ik(MODEL, START, (MODEL.lower + MODEL.upper) / 2)
    target = (2.1, 0.0, 0.9)
    fb.new_goal(Goal(target, "avoid", "trap"))
    fb.observe(STALLED, q0, START)
    assert fb.phase == BACKING and fb.status_state(STALLED) == S_PLANNING
    back = np.asarray(fb.goal_for_cycle().p_world)
    assert np.isclose(np.linalg.norm(back - START), 0.25)
    assert np.linalg.norm(back - target) > np.linalg.norm(np.asarray(START) - target)
    fb.observe("moving", q0, back)  # there: now the plan
    assert fb.phase == PLANNING and fb.status_state(STALLED) == S_PLANNING
    hold = fb.goal_for_cycle()
    assert hold is not None and hold.p_world == ()
    fb.observe("idle", q0, START)
    assert fb.phase == FAILED, fb.reason
    assert "plan failed" in fb.reason and fb.status_state("idle") == STALLED
    assert fb.goal_for_cycle().p_world == ()
    assert any(level == 30 for level, _ in fb.logs())


def test_a_search_out_of_time_is_asked_for_again_with_twice_the_time():
    """A loaded machine: the first search (the engine's planner, given a budget too short to find the way past
    the wall) ends "failed"; the fallback asks again at once with twice the budget (here: enough), and follows."""
    from clearance.server.plan.solve import solve

    eng, _ = trap()
    scales: list[float] = []

    def plan_q(qs, qg, scale):
        scales.append(scale)
        return solve(eng, SCENE.robots, PlanRequest("crane", qs, qg, time_limit_s=1e-4 if scale == 1.0 else 2.0))

    fb = Fallback(InlinePlanner(plan_function(MODEL, plan_q)), plan_first=True)
    q0 = solve_tcp_ik(MODEL, START, (MODEL.lower + MODEL.upper) / 2)
    fb.new_goal(Goal(GOAL, "avoid", "trap"))
    fb.observe("moving", q0, START)  # plan 1 asked for
    fb.observe("idle", q0, START)  # its answer: out of time -> plan 2
    assert fb.phase == PLANNING and fb.plans == 2 and scales == [1.0, 2.0], (fb.phase, fb.reason, scales)
    said = [m for _, m in fb.logs()]
    assert any("plan 1 failed" in m and "twice the time" in m for m in said), said
    fb.observe("idle", q0, START)
    assert fb.phase == FOLLOWING and fb.last.reply.status == "solved", fb.reason


def test_a_plan_not_back_within_its_timeout_is_given_up():
    planner = ThreadPlanner(lambda q, p, scale: time.sleep(1.0), timeout_s=0.2, clock=time.monotonic)
    planner.start(np.zeros(4), np.zeros(3))
    assert planner.poll() is None
    time.sleep(0.3)
    res = planner.poll()
    assert isinstance(res, PlanResult) and "no plan within" in res.error
    # asked for with twice the time (a budget of 0.5 s at scale 1): waited for 0.5 s longer
    planner = ThreadPlanner(lambda q, p, scale: time.sleep(1.0), timeout_s=0.2, clock=time.monotonic, budget_s=0.5)
    planner.start(np.zeros(4), np.zeros(3), time_scale=2.0)
    time.sleep(0.3)
    assert planner.poll() is None
    time.sleep(0.5)
    assert "no plan within 0.7 s" in planner.poll().error


def test_a_new_goal_ends_the_fallback():
    eng, _ = trap()
    fb = Fallback(InlinePlanner(in_process_planner(eng)), plan_first=True)
    q0 = solve_tcp_ik(MODEL, START, (MODEL.lower + MODEL.upper) / 2)
    fb.new_goal(Goal(GOAL, "avoid", "trap"))
    fb.observe("moving", q0, START)
    fb.observe("idle", q0, START)
    assert fb.phase == FOLLOWING and fb.status_state("moving") == "following"
    assert fb.goal_for_cycle().p_world != ()
    fb.new_goal(Goal(START, "avoid", "back"))
    assert fb.phase == OFF and fb.goal_for_cycle() is None


@pytest.mark.slow
def test_the_fallback_plans_past_the_wall_and_the_law_reaches_the_goal():
    """Stall -> plan (RRT-Connect in process, OMPL seeded) -> the law on the plan's via points -> reached; no
    protective stop. The smallest true clearance is the law's own, at the stall in front of the wall (0.88x of
    the boom's 0.10 m in this run: what `avoid` keeps, >= 0.85x); following the plan keeps at least that
    (~25 s on this machine)."""
    from ompl import util as ou

    ou.RNG.setSeed(1)
    rec, s, fb = run(lambda eng: Fallback(InlinePlanner(in_process_planner(eng))), 40.0)
    err = np.linalg.norm(np.asarray(rec.tcp) - np.asarray(GOAL), axis=1)
    assert fb.plans >= 1 and fb.last is not None and fb.last.reply.status == "solved", fb.reason
    assert "planning" in rec.state and "following" in rec.state
    assert err[-1] < 0.02 and rec.state[-1] == "reached", (err[-1], rec.state[-1], fb.reason)
    assert fb.phase == OFF
    assert s["stops"] == 0, s
    assert s["worst_over_margin"] >= 0.85, s
    i0 = rec.state.index("planning")
    stall_min = float(np.min(np.asarray(rec.truth)[:i0]))
    assert float(np.min(np.asarray(rec.truth)[i0:])) >= stall_min - 1e-3  # the plan goes no nearer than the stall


def test_a_goal_s_own_fallback_overrides_the_controller_s():
    """Goal.fallback: "first" plans at once on a controller whose fallback waits for a stall, "off" leaves a stall
    the law's, "" keeps the controller's; a plan's log says its time, its via points in full (the demo's report
    reads them back: base.trap.plans_of_log); an unknown fallback is refused at the boundary."""
    from clearance.controller.experiment.base.trap import plans_of_log
    from clearance.proto.errors import InvalidInput

    eng, _ = trap()
    q0 = solve_tcp_ik(MODEL, START, (MODEL.lower + MODEL.upper) / 2)
    fb = Fallback(InlinePlanner(in_process_planner(eng)))  # the controller's default: a plan on a stall
    fb.new_goal(Goal(GOAL, "cbf", "trap-forward", "first"))
    fb.observe("moving", q0, START)
    assert fb.phase == PLANNING
    fb.observe("moving", q0, START)
    assert fb.phase == FOLLOWING and fb.goal_for_cycle().mode == "cbf", fb.reason
    said = "\n".join(m for _, m in fb.logs())
    (plan,) = plans_of_log(said, "trap-forward")
    assert plan["via_points_count"] == len(fb.vias) == len(plan["via_points"]) and plan["time_to_plan_s"] >= 0.0
    assert np.allclose(plan["via_points"], np.round(fb.vias, 4)) and plans_of_log(said, "other") == []
    fb.new_goal(Goal(GOAL, "avoid", "x", "off"))
    fb.observe(STALLED, q0, START)
    assert fb.phase == OFF and fb.status_state(STALLED) == STALLED
    fb.new_goal(Goal(GOAL, "avoid", "x"))
    fb.observe(STALLED, q0, START)
    assert fb.phase == BACKING
    assert Goal.decode(Goal(GOAL, "cbf", "t", "first").encode()).fallback == "first"
    with pytest.raises(InvalidInput, match="fallback"):
        Goal(GOAL, "avoid", "t", "sometimes")
