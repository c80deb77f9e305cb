"""Hydraulic joint dynamics: valve lag, deadband (and its compensation), limits, watchdog stop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.sim.hydraulics import (
    HydraulicCrane,
    HydraulicParams,
    deadband,
    driver_command,
    valve_lag_step,
)
from clearance.server.model.kinematics import DEFAULT_CRANE

M = DEFAULT_CRANE
Q0 = np.array([0.0, math.radians(30), math.radians(-60), 0.4])


def crane(**kw) -> HydraulicCrane:
    return HydraulicCrane.for_model(M, Q0, HydraulicParams(**kw))


def run(c: HydraulicCrane, qdot, t_end: float, dt_cmd: float = 0.01, stop: bool = False) -> list:
    """Command qdot every dt_cmd until t_end; returns [(t, q, v)] per command period."""
    out = []
    while c.t < t_end - 1e-9:
        c.command(qdot, c.t, stop=stop)
        c.advance(c.t + dt_cmd)
        out.append((c.t, c.q.copy(), c.v.copy()))
    return out


def test_valve_lag_is_first_order():
    u_s = np.zeros(1)
    tau, dt = 0.015, 0.001
    for _ in range(15):
        u_s = valve_lag_step(u_s, np.ones(1), dt, tau)
    assert u_s[0] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)  # 63 % after one time constant


def test_deadband_function():
    np.testing.assert_allclose(deadband(np.array([0.1, -0.14, 0.15, 0.575, -1.0]), 0.15), [0, 0, 0, 0.5, -1.0])


def test_driver_inverts_the_nominal_valve():
    v_max = np.array([0.3])
    for v in (0.01, 0.1, -0.2, 0.3):
        u = driver_command(np.array([v]), v_max, 0.15)
        assert deadband(u, 0.15)[0] * 0.3 == pytest.approx(v)
    assert driver_command(np.zeros(1), v_max, 0.15)[0] == 0.0


def test_uncompensated_deadband_swallows_small_commands():
    small = np.array([0.1 * 0.3, 0.0, 0.0, 0.0])  # 10 % of the slew's v_max, below u0 = 0.15
    c = crane(deadband=0.15, deadband_comp=0.0)
    run(c, small, 1.0)
    assert c.q[0] == pytest.approx(Q0[0], abs=1e-12)
    c = crane(deadband=0.15, deadband_comp=0.15)
    run(c, small, 1.0)
    assert c.q[0] > Q0[0] + 0.02  # compensated: it moves (about 0.03 rad minus the lag)


def test_velocity_follows_command_with_lag():
    c = crane(tau_valve_s=0.05)
    cmd = np.array([0.02, 0.0, 0.0, 0.0])  # small: the a_max ramp takes 33 ms
    rows = run(c, cmd, 0.6, dt_cmd=0.001)
    v = np.array([r[2][0] for r in rows])
    t = np.array([r[0] for r in rows])
    assert v[np.searchsorted(t, 0.03)] < 0.5 * 0.02  # lagging behind
    assert v[-1] == pytest.approx(0.02, rel=0.01)  # and settling on the command


def test_velocity_and_acceleration_limits():
    c = crane()
    rows = run(c, np.array([10.0, 10.0, -10.0, 10.0]), 2.0, dt_cmd=0.001)
    V = np.array([r[2] for r in rows])
    assert np.all(np.abs(V) <= M.v_max * 1.0 + 1e-12)
    assert np.all(np.abs(c.v_ref) <= M.v_max + 1e-12)
    # The driver ramps at a_max; the compensated deadband makes the valve open with a
    # short jerk at the start, so the acceleration is bounded on average over 50 ms.
    acc50 = np.abs(V[50:] - V[:-50]) / 0.05
    assert np.all(acc50 <= M.a_max * 1.3)
    t_full = np.argmax(np.abs(V[:, 0]) >= 0.99 * M.v_max[0]) * 0.001
    assert t_full == pytest.approx(M.v_max[0] / M.a_max[0], abs=0.05)


def test_joint_limits_are_end_stops():
    c = crane()
    run(c, np.array([0.0, 0.0, 0.0, 0.2]), 6.0)  # telescope out for longer than its 0.4 m of travel
    assert c.q[3] == pytest.approx(M.upper[3])
    assert c.v[3] == 0.0
    run(c, np.array([0.0, 0.0, 0.0, -0.2]), 12.0)
    assert c.q[3] == pytest.approx(M.lower[3])


def test_retracting_runs_slower_than_extending_slightly():
    c = crane()
    up = run(c, np.array([0.0, 0.0, 0.0, 0.1]), 1.5)[-1][2][3]
    down = run(c, np.array([0.0, 0.0, 0.0, -0.1]), 3.5)[-1][2][3]
    assert up == pytest.approx(0.1, rel=1e-3)
    assert -down == pytest.approx(0.1 * 0.96 / 0.98, rel=1e-3)  # the driver's imperfect area-ratio estimate


def test_watchdog_stops_the_joints_when_commands_stop():
    c = crane()
    run(c, np.array([0.2, 0.0, 0.0, 0.0]), 1.5)
    assert c.v[0] > 0.19 and not c.watchdog
    t_last = c.t - 0.01  # the last command arrived here
    c.advance(t_last + 0.099)
    assert not c.watchdog and c.v[0] > 0.19  # still moving on the last command
    c.advance(t_last + 0.101)
    assert c.watchdog
    # a category 2 stop: the driver ramps to rest at the joint's a_max (0.2 / 0.6 = 0.33 s), then blocks
    c.advance(t_last + 0.101 + 0.2)
    assert 0.0 < c.v[0] < 0.2 - 0.6 * 0.18
    c.advance(t_last + 0.101 + 0.2 / 0.6 + 0.03)
    assert c.v[0] == 0.0
    q = c.q.copy()
    c.advance(c.t + 1.0)
    np.testing.assert_array_equal(c.q, q)


def _direction_kept(c, until_s):
    """Steps c to until_s; returns the smallest cosine between the joint velocity (scaled per joint by v_max)
    and the one at the start, while moving."""
    v0 = c.v / c.v_max
    worst = 1.0
    while c.t < until_s - 1e-9:
        c.advance(c.t + 0.001)
        v = c.v / c.v_max
        if np.linalg.norm(v) > 0.05 * np.linalg.norm(v0):
            worst = min(worst, float(v @ v0 / (np.linalg.norm(v) * np.linalg.norm(v0))))
    return worst


def test_protective_stop_brakes_along_the_path_at_the_slowest_joints_rate_then_blocks():
    c = crane()
    v = np.array([0.25, -0.1, 0.1, 0.15])
    run(c, v, 1.5)
    t_stop = c.t
    c.command(np.zeros(4), t_stop, stop=True)
    T = float(np.max(np.abs(v) / c.a_max))  # the slew: 0.25 / 0.6 = 0.42 s
    assert _direction_kept(c, t_stop + T - 0.05) > 0.999  # path-preserving (the deadband compensated)
    c.advance(t_stop + T + 0.03)
    np.testing.assert_array_equal(c.v, np.zeros(4))
    assert t_stop + T - 0.02 < c.rest_since_s <= t_stop + T + 0.03
    q = c.q.copy()
    c.advance(c.t + 0.5)
    np.testing.assert_array_equal(c.q, q)  # blocked


def test_the_driver_ramps_every_change_along_its_direction():
    """Any change of speed is scaled by one factor (the joint with least room sets it): an ordinary zero
    command brakes along the path too, and the stop command of the controller (its ramp) is followed."""
    c = crane()
    v = np.array([0.3, 0.0, 0.2, 0.1])
    run(c, v, 1.5)
    c.command(np.zeros(4), c.t)
    assert _direction_kept(c, c.t + 0.4) > 0.999
    from clearance.controller.stopping import StopRamp

    c2 = crane()
    run(c2, v, 1.5)
    ramp = StopRamp(c2.a_max)
    ramp.sent(v)
    T = float(np.max(np.abs(v) / c2.a_max))
    t0 = c2.t
    for _ in range(int(T / 0.01) + 5):
        c2.command(ramp.next(0.01), c2.t, stop=True)
        c2.advance(c2.t + 0.01)
        expect = v * max(0.0, 1.0 - (c2.t - t0) / T)
        assert np.all(np.abs(c2.v - expect) <= 0.02 * c2.v_max + 1e-9)  # within the valve lag
    assert not np.any(c2.v)


def test_commands_act_from_their_arrival_time():
    c = crane(tau_valve_s=0.001, deadband=0.0, deadband_comp=0.0)
    run(c, np.array([0.3, 0, 0, 0]), 1.0)  # up to speed
    c.command(np.zeros(4), 1.005, stop=True)  # arrives half way through the next 10 ms
    c.advance(1.004)
    assert c.v[0] == pytest.approx(0.3, abs=1e-9)
    c.advance(1.010)
    assert 0.3 - 0.6 * 0.006 < c.v[0] < 0.3 - 0.6 * 0.003  # braking at a_max from 1.005 on


def test_sensor_quantisation():
    c = crane()
    q = c.measured_q()
    assert np.all(np.abs(q - c.q) <= np.array([math.radians(0.01)] * 3 + [1e-4]) / 2 + 1e-15)


def test_cut_off_valve_blocks_the_cylinders_even_with_a_slow_spool():
    for stop_valve, stopped in ((None, False), (0.008, True)):
        c = crane(tau_valve_s=0.1, stop_valve_s=stop_valve)  # a mobile sectional valve: slow spool
        run(c, np.array([0.3, 0.0, 0.0, 0.0]), 2.0)
        t_stop = c.t
        c.command(np.zeros(4), t_stop, stop=True)
        T = 0.3 / 0.6  # the driver's ramp to rest
        c.advance(t_stop + T + 0.02)
        assert bool(c.v[0] == 0.0) is stopped  # without the cut-off valve the slow spool lags the ramp
        if stopped:
            assert c.rest_since_s == pytest.approx(t_stop + T + 0.008, abs=0.0021)
