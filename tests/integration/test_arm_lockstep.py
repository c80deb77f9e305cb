"""The one law on the 7-DOF arm in lockstep against a real server over Zenoh: every mode, the elbow, a moving obstacle.

A `clearance serve` process holds the scene's world clouds and the arm's link
clouds (put as the demo puts them); the test process steps the arm's drives
(controller.sim.arm_joints) 10 ms at a time, asks the server for the
distances at the sensed joints, runs the law and applies its command; ground
truth is the true geometry (controller.sim.arm_truth). The moving obstacle's
cloud is put to the server every 10th step (10 Hz of simulated time) while it
slides into the arm's way, stays, and leaves.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from clearance.client.client import Client
from clearance.controller.arm_scene import cloud_poses, link_clouds, load_arm, resolve_scene
from clearance.controller.experiment import arm_lockstep
from clearance.controller.experiment.arm_demo import INTRUDER, POLE, _put_extra, check_server_model, plan_of
from clearance.controller.experiment.arm_report import path_deviation_m
from clearance.controller.experiment.demo import Proc, free_port
from clearance.controller.law import ControlLaw, Gains
from clearance.controller.sim.arm_truth import arm_truth, solid_shape
from clearance.proto.config import TransportConfig
from clearance.server.model.solids import solids_cloud
from clearance.server.scene import scene_table


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm_lockstep")
    path = resolve_scene("iiwa_table")
    table = scene_table(path)
    setup = load_arm(table, "iiwa", path)
    plan = plan_of(setup, table)
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = Proc("server", [sys.executable, "-m", "clearance.server.service.daemon", "--listen", ep, "--scene",
                             setup.scene_path, "--scene-name", setup.scene_name], out / "server.log")
    server.start().wait_for_log("listening on", 60.0)
    try:
        check_server_model(setup, ep, link_clouds(setup))
        with Client.open(TransportConfig.client(ep), scene=setup.scene_name, timeout_s=2.0) as c:
            yield setup, plan, c, ep
    finally:
        server.stop()


def _run(world, mode, q0, goal, truth, **kw):
    setup, plan, c, _ = world
    law = ControlLaw(setup.kin, Gains(**setup.gains))
    names = setup.link_clouds_names
    return arm_lockstep.run_leg(setup.kin, law, q0, goal, mode, lambda P: c.distance(poses=P),
                                lambda q: cloud_poses(setup, q, names), truth=truth, **kw)


def _worst_over_margin(rec, truth, margins):
    T = np.asarray(rec.truth)
    return min(float(T[:, i].min()) / margins[p] for i, p in enumerate(truth.pair_names))


@pytest.mark.timeout(300)
def test_every_mode_on_the_forward_leg(world):
    setup, plan, _, _ = world
    truth = arm_truth(setup)
    for mode in ("avoid", "cbf"):
        rec = _run(world, mode, plan.q_start, plan.goal, truth)
        assert rec.outcome == "reached" and rec.stops == 0, (mode, rec.outcome)
        assert np.linalg.norm(rec.tcp[-1] - np.asarray(plan.goal)) < 0.01
        assert _worst_over_margin(rec, truth, plan.margins) >= 0.9, mode  # every pair, env and self, true geometry
    conv = _run(world, "conventional", plan.q_start, plan.goal, truth)
    T = np.asarray(conv.truth)
    box = [i for i, p in enumerate(truth.pair_names) if p.endswith(":obstacles")]
    assert T[:, box].min() < -0.02  # the straight line runs through the box
    paper = _run(world, "paper", plan.q_start, plan.goal, truth, timeout_s=8.0)  # the paper's law as written: it runs
    assert paper.stops == 0 and np.all(np.isfinite(np.asarray(paper.q)))


@pytest.mark.timeout(300)
def test_the_elbow_moves_away_while_the_tcp_keeps_its_path(world):
    setup, plan, c, ep = world
    links = list(setup.moving_links)
    _put_extra(setup, ep, POLE, plan.pole, links, plan.margin_m)
    try:
        pairs = [(l, POLE) for l in links]
        truth = arm_truth(setup, extra_world={POLE: [plan.pole]}, pairs=pairs)
        conv = _run(world, "conventional", plan.q_elbow, plan.elbow_goal, truth)
        avoid = _run(world, "avoid", plan.q_elbow, plan.elbow_goal, truth)
    finally:
        c.delete_cloud(POLE)
    assert conv.outcome == avoid.outcome == "reached"
    assert np.asarray(conv.truth).min() < 0.0  # conventionally the arm's body hits the pole
    Ta = np.asarray(avoid.truth)
    assert Ta.min() >= 0.9 * plan.margin_m
    # the body, not the TCP: the TCP was never near the pole
    assert Ta[:, truth.pair_names.index(f"iiwa_tool:{POLE}")].min() > 0.25
    assert path_deviation_m(np.asarray(avoid.tcp), np.asarray(conv.tcp)) < 0.005
    e_conv = np.array([setup.kin.link_poses(q)["iiwa_link_4"][:3, 3] for q in conv.q])
    e_avoid = np.array([setup.kin.link_poses(q)["iiwa_link_4"][:3, 3] for q in avoid.q])
    assert path_deviation_m(e_avoid, e_conv) > 0.05  # the elbow took another way


@pytest.mark.timeout(300)
def test_a_moving_obstacle_is_waited_for_and_never_touched(world):
    setup, plan, c, ep = world
    links = list(setup.moving_links)
    spec = plan.moving
    truth = arm_truth(setup, extra_world={INTRUDER: [spec.solid(0.0)]}, pairs=[(l, INTRUDER) for l in links])
    puts = []

    def move(t):
        truth.move_world(INTRUDER, [solid_shape(spec.solid(t))[1]])
        if round(t / arm_lockstep.PERIOD_S) % 10 == 0:  # 10 Hz: a new scan of the obstacle
            pairs = [(l, INTRUDER, plan.margin_m) for l in links] if not puts else ()
            c.put_cloud(INTRUDER, solids_cloud([spec.solid(t)], spec.spacing_m), pairs=pairs,
                        speed_bound_m_s=spec.speed_m_s)  # its true bound: undeclared, a re-put is 1.6 m/s
            puts.append(t)

    try:
        rec = _run(world, "avoid", plan.q_start, plan.goal, truth, before_step=move, stall_ends=False,
                   timeout_s=spec.duration_s + 20.0)
    finally:
        c.delete_cloud(INTRUDER)
    T = np.asarray(rec.truth)
    t = np.asarray(rec.t)
    in_way = (t > spec.delay_s + spec.travel_s) & (t < spec.delay_s + spec.travel_s + spec.dwell_s)
    assert rec.outcome == "reached" and rec.stops == 0
    assert T.min() >= 0.9 * plan.margin_m  # clearance kept to the moving box at every step
    assert T[in_way].min() < 0.15  # it was really in the way (the arm had to wait next to it)
    reached_at = t[[i for i, s in enumerate(rec.state) if s == "reached"][0]]
    assert reached_at > spec.delay_s + spec.travel_s + spec.dwell_s  # only once the way was clear
    assert len(puts) > 50


@pytest.mark.timeout(300)
def test_the_pose_task_goes_round_the_box_holding_the_tool_orientation(world):
    """task = "pose": 6 rows, 1 redundant joint; the TCP goes round the box and the tool keeps its orientation."""
    from scipy.spatial.transform import Rotation

    setup0, plan, c, _ = world
    table = scene_table(setup0.scene_path)
    table["control"]["iiwa"]["task"] = "pose"
    setup = load_arm(table, "iiwa", setup0.scene_path)
    assert setup.kin.task == "pose" and setup.pairs == setup0.pairs
    truth = arm_truth(setup)
    law = ControlLaw(setup.kin, Gains(**setup.gains))
    names = setup.link_clouds_names
    rec = arm_lockstep.run_leg(setup.kin, law, plan.q_start, plan.goal, "avoid", lambda P: c.distance(poses=P),
                               lambda q: cloud_poses(setup, q, names), truth=truth)
    assert rec.outcome == "reached" and rec.stops == 0
    assert _worst_over_margin(rec, truth, plan.margins) >= 0.9
    R0 = setup.kin.frames(plan.q_start).R_tcp
    turned = max(Rotation.from_matrix(setup.kin.frames(q).R_tcp @ R0.T).magnitude() for q in rec.q)
    assert np.degrees(turned) < 5.0
    path = float(np.sum(np.linalg.norm(np.diff(np.asarray(rec.tcp), axis=0), axis=1)))
    assert path > 1.2 * np.linalg.norm(np.subtract(plan.goal, plan.start))  # it went round
