"""One plan request end to end: the robot, its checker, the path, its timing, the reply (``.../plan``)."""
from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np

from clearance.proto.messages import PlanReply, PlanRequest
from clearance.server.plan.planner import plan_path
from clearance.server.plan.robot import PlanningRobot
from clearance.server.plan.timing import parameterize


def solve(engine: Any, robots: Mapping[str, Any], req: PlanRequest, t0: float | None = None) -> PlanReply:
    """The PlanReply of ``req`` on the engine's current snapshot (one snapshot for the whole plan).

    robots : name -> scene robot model (the scene's). Bad input raises InvalidInput / UnknownObject.
    """
    t0 = time.perf_counter() if t0 is None else t0
    st = engine.state
    robot = PlanningRobot.of(robots, req.robot, st.clouds, req.tcp_link)
    q_start = robot.q_vector(req.q_start, "q_start")
    q_goal = robot.q_vector(req.q_goal, "q_goal")
    checker = robot.checker(engine, pairs=req.pairs, margin_m=req.margin_m)
    geo = plan_path(checker, robot.lower, robot.upper, q_start, q_goal, planner=req.planner,
                    time_limit_s=req.time_limit_s, simplify=req.simplify)
    common = dict(scene_version=int(checker.scene_version), planner=req.planner, joint_names=robot.joint_names,
                  message=geo.message, pair=geo.pair, tcp_link=robot.tcp_link, planning_s=geo.planning_s,
                  simplify_s=geo.simplify_s, states_checked=geo.states_checked, motions_checked=geo.motions_checked)
    if geo.status != "solved":
        return PlanReply(geo.status, **common, server_s=time.perf_counter() - t0)
    t1 = time.perf_counter()
    traj = parameterize(geo.waypoints, robot.v_max, robot.a_max, robot.j_max, dt_s=req.sample_dt_s,
                        velocity_scale=req.velocity_scale, acceleration_scale=req.acceleration_scale)
    timing_s = time.perf_counter() - t1
    length = float(np.linalg.norm(np.diff(geo.waypoints, axis=0), axis=1).sum())
    return PlanReply("solved", **common, certified=geo.certified, waypoints_q=geo.waypoints,
                     waypoints_t_s=traj.waypoints_t_s, waypoints_tcp_world=robot.tcp_world(geo.waypoints),
                     t_s=traj.t_s, q=traj.q, qd=traj.qd, tcp_world=robot.tcp_world(traj.q),
                     duration_s=traj.duration_s, length_rad=length, timing_s=timing_s,
                     server_s=time.perf_counter() - t0)
