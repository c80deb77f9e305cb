"""The arm's drives in the simulator (controller.sim.arm_joints): lag, limits, watchdog, path-maintaining stop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.sim.arm_joints import ArmJointParams, KinematicArm

V_MAX = np.array([1.0, 1.0, 2.0])
A_MAX = np.array([5.0, 5.0, 10.0])
LO, HI = np.array([-2.0, -2.0, -2.0]), np.array([2.0, 2.0, 0.5])


def arm(q0=(0.0, 0.0, 0.0), **kw):
    return KinematicArm(V_MAX, A_MAX, LO, HI, q0, ArmJointParams(**kw))


def test_a_velocity_step_follows_the_first_order_lag():
    a = arm(tau_s=0.015)
    a.command([0.05, 0.0, 0.0], 0.0)  # small: the lag, not the acceleration limit, shapes it
    a.advance(0.015)
    assert a.v[0] == pytest.approx(0.05 * (1 - math.exp(-1.0)), rel=1e-6)  # one time constant: 63 %
    a.command([0.05, 0.0, 0.0], 0.05)
    a.advance(0.09)
    assert a.v[0] == pytest.approx(0.05, rel=1e-2)
    assert not a.watchdog


def test_speed_acceleration_and_position_limits():
    a = arm(tau_s=0.001)
    a.command([5.0, -5.0, 0.0], 0.0)  # beyond v_max
    a.advance(0.01)
    np.testing.assert_allclose(a.v[:2], [A_MAX[0] * 0.01, -A_MAX[1] * 0.01])  # the ramp at a_max
    for k in range(1, 100):
        a.command([5.0, -5.0, 0.0], k * 0.01)
        a.advance((k + 1) * 0.01)
    np.testing.assert_allclose(a.v[:2], [1.0, -1.0])  # clipped to v_max
    a = arm(q0=(0.0, 0.0, 0.45), tau_s=0.005)
    for k in range(100):  # keep commanding into the upper limit of joint 3
        a.command([0.0, 0.0, 1.0], k * 0.01)
        a.advance((k + 1) * 0.01)
    assert a.q[2] == pytest.approx(0.5) and a.v[2] == 0.0


def test_the_watchdog_stops_the_arm_100_ms_after_the_last_command_and_keeps_its_direction():
    a = arm(q0=(0.0, 0.0, -1.5), tau_s=0.005)
    for k in range(50):
        a.command([0.6, -0.3, 1.2], k * 0.01)
        a.advance((k + 1) * 0.01)
    v0 = a.v.copy()
    assert not a.watchdog and np.linalg.norm(v0) > 1.0
    last = 0.49
    a.advance(last + 0.0995)
    assert not a.watchdog and np.linalg.norm(a.v) == pytest.approx(np.linalg.norm(v0))
    vs = []
    t = last + 0.1005
    a.advance(t)
    while np.any(a.v != 0.0):
        t += 0.001
        a.advance(t)
        assert a.watchdog
        vs.append(a.v.copy())
    # path-maintaining: the velocity vector shrinks without turning, at the slowest joint's a_max
    for v in vs[:-1]:
        np.testing.assert_allclose(v / np.linalg.norm(v), v0 / np.linalg.norm(v0), atol=1e-9)
    t_stop = t - (last + 0.1)
    assert t_stop == pytest.approx(float(np.max(np.abs(v0) / A_MAX)), abs=0.003)
    q_rest = a.q.copy()
    a.advance(t + 1.0)
    np.testing.assert_array_equal(a.q, q_rest)
    assert a.rest_since_s is not None


def test_the_stop_flag_stops_at_once_and_a_new_command_resumes():
    a = arm(tau_s=0.005)
    a.command([0.5, 0.5, 0.5], 0.0)
    a.advance(0.2)
    a.command([0.5, 0.5, 0.5], 0.2, stop=True)
    a.advance(0.21)
    assert np.all(a.v < 0.5)
    a.advance(0.4)
    assert not np.any(a.v) and a.rest_since_s is not None
    a.command([0.2, 0.0, 0.0], 0.4)
    a.advance(0.5)
    assert a.v[0] > 0.15 and a.rest_since_s is None


def test_commands_act_from_their_arrival_time_and_sensors_quantise():
    a = arm(tau_s=0.001, quant_rad=1e-3)
    a.command([1.0, 0.0, 0.0], 0.05)
    a.advance(0.049)  # a command acts from the sub-step in which it arrived
    assert a.q[0] == 0.0
    a.advance(0.1)
    assert a.q[0] > 0.005
    assert np.allclose(a.measured_q() / 1e-3, np.round(a.measured_q() / 1e-3))
