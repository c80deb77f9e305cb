"""Teleoperation (controller.teleop): a twist or a jog in place of the goal's attraction, the avoidance acting on it
as on the goal's; the stale command's ramp to rest; the jog that holds the TCP (pinocchio the oracle); bad input at
the cycle's boundary; the servo-halt baseline."""
from __future__ import annotations

import math
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest

from clearance.controller.arm import TASK_POSE, ArmKinematics
from clearance.controller.cycle import CycleConfig, Memory, take_teleop
from clearance.controller.law import IDLE, MOVING, ControlLaw, Gains, solve_tcp_ik
from clearance.controller.sim.hydraulics import HydraulicCrane
from clearance.controller.stopping import brake_time_s, closing_while_stopping_m
from clearance.controller.teleop import servo_halt_scale
from clearance.proto import control
from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf
from tests.controller.test_arm_law import IIWA14
from tests.urdf_oracles import pinocchio_frames

M = DEFAULT_CRANE
Q_MID = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])
TREE = KinematicTree.from_robot(load_urdf(IIWA14), name="iiwa")
TOOL = (0.0, 0.0, 0.10)


def _pair(a, d, point_a, n, margin=0.1, v_obs=0.0):
    pa, n = np.asarray(point_a, float), np.asarray(n, float)
    return SimpleNamespace(a=a, b="environment", distance_m=d, lower_bound_m=d, point_a_world=pa,
                           point_b_world=pa - d * n, direction_world=n, margin_m=margin, obstacle_speed_m_s=v_obs)


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("mode", ["avoid", "cbf"])
def test_a_twist_never_closes_a_near_pair_faster_than_the_budget_allows(mode):
    """Over random states, moving already, a random operator twist (up to 3 x pdot_max) and one near pair: the
    command a stop can follow from to rest beyond the safety distance (the budget, its exact stop time), within
    the joint and TCP acceleration limits and the TCP speed bound; else the law says evading."""
    rng = np.random.default_rng(27)
    g = Gains()
    a_tcp = min(g.brake_m_s2, 0.886 * g.tcp_acc_max_m_s2)
    kept = evading = 0
    for k in range(600 if mode == "avoid" else 300):
        q = M.lower + rng.random(4) * (M.upper - M.lower)
        link = rng.choice(["grabber", "jib", "telescope", "boom"])
        T = link_poses(M, q)[link]
        c = T[:3, :3] @ rng.normal(scale=0.3, size=3) + T[:3, 3]
        d = rng.uniform(0.05, 0.6)
        v_obs = 0.0 if k % 2 else rng.uniform(0.0, 0.5)
        law = ControlLaw(M, g)
        law.set_twist(_unit(rng) * rng.uniform(0.0, 3.0 * g.pdot_max_m_s), mode=mode)
        prev = rng.uniform(-1, 1, size=4) * M.v_max
        law._qdot_prev = prev.copy()
        out = law.step(q, [_pair(link, d, c, _unit(rng), v_obs=v_obs)], 0.01)
        J = out.terms["J_G"]
        assert np.all(np.abs(out.qdot - prev) <= M.a_max * 0.01 + 1e-9)
        assert np.linalg.norm(J @ (out.qdot - prev)) <= g.tcp_acc_max_m_s2 * 0.01 + 1e-9
        assert np.linalg.norm(out.terms["pdot_task"]) <= g.pdot_max_m_s + 1e-12
        if out.state == "evading":
            evading += 1
            continue
        assert out.state == MOVING and math.isnan(out.error_m)
        rate = float(out.terms["pairs"][0].grad @ out.qdot)
        stop = closing_while_stopping_m(rate, v_obs, g.latency_s, brake_time_s(out.qdot, M.a_max, J, a_tcp))
        assert stop <= max(d - 0.1, 0.0) + 1e-6, (k, stop, d)
        kept += stop > 0.0
    assert kept > 50, (kept, evading)


def _push(mode, twist, wall_x=2.3, start=(1.6, 0.3, 1.0), seconds=6.0):
    """The crane's grabber pushed by an operator's twist at a wall x = wall_x (the hydraulic joint model, the
    command 2 ms after its state); the twist re-sent every cycle. Returns (smallest distance, TCP end)."""
    q0 = solve_tcp_ik(M, start, (M.lower + M.upper) / 2)
    crane = HydraulicCrane.for_model(M, q0)
    law = ControlLaw(M, Gains())
    n = np.array([-1.0, 0.0, 0.0])
    d_min, t = math.inf, 0.0
    for _ in range(int(seconds / 0.01)):
        crane.advance(t)
        q = crane.measured_q()
        p = tcp_position(M, q)
        d = wall_x - p[0]
        d_min = min(d_min, d)
        law.set_twist(twist, mode=mode)
        out = law.step(q, [_pair("grabber", d, p, n)], 0.01)
        crane.command(out.qdot, t + 0.002)
        t += 0.01
    return d_min, p


@pytest.mark.parametrize("mode", ["avoid", "cbf", "servo-halt"])
def test_a_twist_into_a_wall_stops_beyond_the_safety_distance_in_closed_loop(mode):
    """Head on: every law holds the grabber beyond the 0.1 m safety distance. Pushed at the wall and along it:
    the steering laws achieve >= 80 % of the sideways motion commanded, servo-halt < 60 % (it slows it all)."""
    d_min, _ = _push(mode, [0.25, 0.0, 0.0])
    assert 0.1 - 1e-3 <= d_min < 0.3, d_min
    d_min, p = _push(mode, [0.2, 0.15, 0.0])
    assert d_min >= 0.1 - 1e-3, d_min
    sideways = (p[1] - 0.3) / (0.15 * 6.0)  # of the twist's sideways motion over the 6 s
    if mode != "servo-halt":
        assert sideways >= 0.8, p  # it went on sideways along the wall (the sliding turns the push sideways too)
    else:
        assert sideways < 0.6, p  # slowed to a crawl: the nearest distance scales the whole command


def test_a_stale_twist_decays_to_rest_within_its_ramp():
    """The operator lets go: the command lives command_timeout_s, then the stop ramp brings every joint to rest
    in the stop time the budget counts on (controller.stopping.brake_time_s), its TCP speed never rising, IDLE."""
    g = Gains(command_timeout_s=0.1)
    law = ControlLaw(M, g)
    q = Q_MID.copy()
    for _ in range(150):
        law.set_twist([0.0, 0.15, -0.05])
        out = law.step(q, [], 0.01)
        q = q + 0.01 * out.qdot
    assert np.linalg.norm(out.pdot) == pytest.approx(math.hypot(0.15, 0.05), rel=1e-3)
    for _ in range(9):  # the last command lives 0.1 s (it was 0.01 s old after its first step)
        out = law.step(q, [], 0.01)
        q = q + 0.01 * out.qdot
        assert out.state == MOVING
    if law.step(q, [], 0.01).state == MOVING:  # (at 0.1 s, to the rounding of the summed periods)
        out = law.step(q, [], 0.01)
        assert out.state == IDLE
    J_G = law.kin.frames(q).tcp_jacobian()
    t_stop = brake_time_s(out.qdot, M.a_max, J_G, min(g.brake_m_s2, 0.886 * g.tcp_acc_max_m_s2))
    speeds = []
    for k in range(int(math.ceil(t_stop / 0.01)) + 1):
        out = law.step(q, [], 0.01)
        q = q + 0.01 * out.qdot
        assert out.state == IDLE
        speeds.append(float(np.linalg.norm(out.pdot)))
    assert np.all(np.diff(speeds) <= 1e-12) and np.all(out.qdot == 0.0), speeds


def test_twist_speed_is_bounded_by_pdot_max_and_a_goal_ends_teleoperation():
    law = ControlLaw(M, Gains())
    q = Q_MID.copy()
    for _ in range(200):
        law.set_twist([3.0, 0.0, 0.0])
        out = law.step(q, [], 0.01)
        q = q + 0.01 * out.qdot
        assert np.linalg.norm(out.pdot) <= law.g.pdot_max_m_s + 1e-9
    assert np.linalg.norm(out.pdot) > 0.9 * law.g.pdot_max_m_s
    law.set_goal(tcp_position(M, q) + [0.0, 0.0, 0.3])
    assert law.teleop is None
    out = law.step(q, [], 0.01)
    assert out.state == MOVING and out.error_m == pytest.approx(0.3, abs=1e-9)


def _pin_tcp(q):
    T = pinocchio_frames(IIWA14, TREE, np.asarray(q)[None])[0][TREE.link_names.index("iiwa_tool")]
    return T[:3, :3] @ np.array(TOOL) + T[:3, 3], T[:3, :3]


@pytest.mark.parametrize("task", ["position", TASK_POSE])
def test_a_jog_holds_the_tcp_on_the_arm(task):
    """iiwa (7 joints): each joint jogged from random configurations, the rest hold the TCP (pinocchio's
    forward kinematics the oracle): where the null space moves the joint (N_jj >= jog_hold_min) it moves at
    most the jog's speed and the TCP stays within 2 mm (the pose task: its orientation within 0.01 rad) over
    0.5 s; where it cannot hold, the joint moves alone, at most at the jog's speed (the TCP goes with it)."""
    arm = ArmKinematics(TREE, "iiwa_tool", TOOL, task=task, a_max=[3.0] * 7)
    rng = np.random.default_rng(5)
    held = released = 0
    for _ in range(6):
        span = arm.upper - arm.lower
        q0 = arm.lower + 0.25 * span + rng.random(7) * 0.5 * span
        for j in range(7):
            law = ControlLaw(arm, Gains(k_posture=0.0))
            q = q0.copy()
            p0, R0 = _pin_tcp(q)
            kinds = set()
            for _ in range(50):
                law.set_jog(j, 0.2)
                out = law.step(q, [], 0.01)
                q = q + 0.01 * out.qdot
                kinds.add(law._hold_p is not None)
            p1, R1 = _pin_tcp(q)
            if len(kinds) > 1:  # N_jj fell below the hysteresis mid-jog: held, then let go (neither property)
                continue
            if law._hold_p is not None:
                held += 1
                assert np.linalg.norm(p1 - p0) < 2e-3, (j, p1 - p0)
                if task == TASK_POSE:
                    assert np.linalg.norm(R1 @ R0.T - np.eye(3)) < 1e-2
                assert 0.05 < (q - q0)[j] <= 0.2 * 0.5 + 1e-9
            else:
                released += 1
                others = np.delete(q - q0, j)
                # (the TCP's acceleration limit takes its time: the tool's tip swings with the joint)
                assert 0.03 < (q - q0)[j] <= 0.2 * 0.5 + 1e-9 and np.all(np.abs(others) < 0.05 * (q - q0)[j]), q - q0
    assert held > 10 and (task == "position" or released > 0), (held, released)


def test_the_crane_slew_cannot_be_jogged_with_the_tcp_held_and_moves_alone():
    """The crane's slew is the only joint that turns the TCP about the column: N_00 = 0, the jog releases the TCP
    (the slew moves, the others stay); its boom can be held (the telescope and jib compensate)."""
    law = ControlLaw(M, Gains())
    q = Q_MID.copy()
    for _ in range(100):
        law.set_jog(0, 0.1)
        out = law.step(q, [], 0.01)
        q = q + 0.01 * out.qdot
    assert law._hold_p is None and q[0] - Q_MID[0] > 0.03 and np.all(np.abs(q[1:] - Q_MID[1:]) < 1e-3), q - Q_MID


def test_servo_halt_scale_is_linear_from_the_threshold_to_the_safety_distance():
    assert servo_halt_scale([], [], 0.3) == 1.0
    assert servo_halt_scale([0.5], [0.1], 0.3) == 1.0
    assert servo_halt_scale([0.2], [0.1], 0.3) == pytest.approx(0.5)
    assert servo_halt_scale([0.2, 0.15], [0.1, 0.1], 0.3) == pytest.approx(0.25)
    assert servo_halt_scale([0.1], [0.1], 0.3) == 0.0


# ------------------------------------------------------------------ the boundary
def _core(law):
    return CycleConfig(law=law, dof=law.kin.dof, period_s=0.01, on_time_s=0.005, on_time_age_s=0.02,
                       late_answers=True, state_limit_s=0.03, max_answer_age_s=0.03, law_allowance_s=0.002,
                       resume_after=2, expected_pairs={}, motion_for=lambda v: None)


def _decoded(cls, **fields):
    try:
        return cls.decode(msgspec.msgpack.encode(fields))
    except InvalidInput as exc:
        return exc


@pytest.mark.parametrize("bad", [
    dict(kind="twist", stamp_s=10.0, linear_m_s=[math.nan, 0.0, 0.0]),
    dict(kind="twist", stamp_s=10.0, linear_m_s=[0.1, 0.0, 0.0], angular_rad_s=[0.0, math.inf, 0.0]),
    dict(kind="twist", stamp_s=10.0, linear_m_s=[0.1, 0.0]),
    dict(kind="twist", stamp_s=10.0, linear_m_s=[0.1, 0.0, 0.0], frame="tool0"),
    dict(kind="twist", stamp_s=10.0, linear_m_s=[0.1, 0.0, 0.0], version=2),
    dict(kind="twist", stamp_s=10.0, linear_m_s=[0.1, 0.0, 0.0], mode="warp"),
    dict(kind="twist", stamp_s=10.5, linear_m_s=[0.1, 0.0, 0.0]),  # ahead of the clock
    dict(kind="jog", stamp_s=10.0, joint="slew", velocity=math.nan),
    dict(kind="jog", stamp_s=10.0, joint="elbow", velocity=0.1),  # no such joint on the crane
])
def test_bad_teleoperation_input_is_dropped_logged_once_and_the_robot_held(bad):
    """A bad command (decoded at the boundary, or naming a joint the robot has not): the law holds still (the
    stop ramp, IDLE) from a twist it was following, the status says why, the log says it once over a stream."""
    bad = dict(bad)
    cls = control.Twist if bad.pop("kind") == "twist" else control.Jog
    law = ControlLaw(M, Gains())
    core = _core(law)
    memory, _ = take_teleop(control.Twist(10.0, (0.1, 0.0, 0.0)), 10.0, Memory(), core)
    assert law.teleop is not None
    logged = 0
    for _ in range(5):
        memory, logs = take_teleop(_decoded(cls, **bad), 10.0, memory, core)
        logged += len(logs)
        assert law.teleop is None and "dropped" in memory.refused
    assert logged == 1
    assert law.step(Q_MID, [], 0.01).state == IDLE


def test_a_good_jog_by_name_and_a_twist_go_to_the_law_aged_from_their_stamp():
    law = ControlLaw(M, Gains())
    core = _core(law)
    names = M.joint_names
    memory, logs = take_teleop(control.Jog(9.95, names[1], 0.05, leg="jog"), 10.0, Memory(), core)
    assert law.teleop.joint == 1 and law.teleop.age_s == pytest.approx(0.05) and memory.leg == "jog" and not logs
    memory, _ = take_teleop(control.Twist(10.0, (0.0, 0.1, 0.0), mode="servo-halt"), 10.0, memory, core)
    assert law.teleop.joint is None and law.mode == "servo-halt" and memory.mode == "servo-halt"
