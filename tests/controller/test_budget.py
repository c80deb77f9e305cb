"""The safety budget: the speed allowed at distance d is one the crane can stop from
before the safety distance, given its deceleration and the latency; held in closed loop with the
hydraulic joint model."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.budget import budget_scale, required_rate_m_s
from clearance.controller.stopping import brake_time_s, closing_while_stopping_m
from clearance.controller.law import ControlLaw, Features, Gains, solve_tcp_ik
from clearance.controller.sim.hydraulics import HydraulicCrane
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position

M = DEFAULT_CRANE


def test_the_stop_closes_what_the_budget_says_and_its_row_keeps_it():
    # static: closing at u, braking along the path at the pair's own deceleration a = u / T, is the classic
    # u tau + u^2 / (2 a): the figure, 0.3 m/s at 0.4 m/s^2 over 0.1125 m (+ 0.3 tau)
    assert closing_while_stopping_m(-0.3, 0.0, 0.0, 0.3 / 0.4) == pytest.approx(0.1125)
    assert closing_while_stopping_m(-0.3, 0.0, 0.04, 0.3 / 0.4) == pytest.approx(0.1245)
    # an obstacle at 0.15 m/s closes through the latency and the stop, whatever the robot does
    assert closing_while_stopping_m(0.0, 0.15, 0.05, 0.0) == pytest.approx(0.0075)
    assert closing_while_stopping_m(0.15, 0.15, 0.05, 0.2) == pytest.approx(0.15 * 0.2 / 2)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        tau, ds, v_obs = rng.uniform(0.005, 0.1), rng.uniform(0.0, 0.3), rng.choice([0.0, rng.uniform(0.0, 1.0)])
        d = ds + rng.uniform(-0.05, 0.5)
        T_lo = rng.uniform(0.0, 0.8)
        T_hi = T_lo + rng.uniform(0.0, 0.2)
        r = required_rate_m_s(d, ds, v_obs, tau, T_lo, T_hi)
        H = max(d - ds, 0.0)
        worst = max(closing_while_stopping_m(r, v_obs, tau, T) for T in np.linspace(T_lo, T_hi, 7))
        assert worst <= H + 1e-12  # the row keeps every stop time of the range
        assert max(closing_while_stopping_m(r - 1e-6, v_obs, tau, T) for T in (T_lo, T_hi)) > H  # and no more
        if v_obs == 0.0:
            assert r <= 0.0  # static: never a reason to recede
        if v_obs * tau > H:
            assert r > 0.0  # the obstacle would reach the safety distance even at rest: recede


def test_budget_scale_slows_only_for_closing_pairs_and_cannot_make_a_pair_recede():
    qdot = np.array([1.0, 0.0, 0.0, 0.0])
    receding = np.array([1.0, 0.0, 0.0, 0.0])
    closing = -receding
    assert budget_scale(qdot, [receding], [-0.2]) == (1.0, -1)
    s, i = budget_scale(qdot, [receding, closing], [-0.5, -0.25])
    assert i == 1 and s == pytest.approx(0.25)
    s, i = budget_scale(qdot, [closing], [0.1])  # must recede at 0.1 m/s: no scale of a closing command does
    assert math.isnan(s) and i == 0
    s, i = budget_scale(qdot, [receding], [0.4])  # receding at 1 m/s, 0.4 needed: s = 1
    assert s == 1.0


def _pair(a, d, pa, n, margin=0.1, v_obs=0.0):
    return SimpleNamespace(a=a, b="environment", distance_m=d, lower_bound_m=d, point_a_world=pa,
                           point_b_world=pa - d * n, direction_world=n, margin_m=margin, obstacle_speed_m_s=v_obs)


def test_the_final_command_keeps_the_budget_within_the_acceleration_limits():
    """Over random states, moving already, one pair at random: the command a stop can follow from to rest
    beyond the safety distance (the budget itself, its exact stop time), every change within the joint and
    TCP acceleration limits; where none does (an obstacle that comes on faster than braking allows), the
    law says evading."""
    rng = np.random.default_rng(1)
    g = Gains()
    a_tcp = min(g.brake_m_s2, 0.886 * g.tcp_acc_max_m_s2)
    evading = kept = 0
    for k in range(2000):
        q = M.lower + rng.random(4) * (M.upper - M.lower)
        link = rng.choice(["grabber", "jib", "telescope", "boom"])
        T = link_poses(M, q)[link]
        c = T[:3, :3] @ rng.normal(scale=0.3, size=3) + T[:3, 3]
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        d = rng.uniform(0.05, 0.6)
        v_obs = 0.0 if k % 2 else rng.uniform(0.0, 0.5)
        law = ControlLaw(M, g)
        law.set_goal(tcp_position(M, q) + rng.normal(scale=1.0, size=3))
        prev = rng.uniform(-1, 1, size=4) * M.v_max  # moving already
        law._qdot_prev = prev.copy()
        out = law.step(q, [_pair(link, d, c, n, v_obs=v_obs)], 0.01)
        J = out.terms["J_G"]
        assert np.all(np.abs(out.qdot - prev) <= M.a_max * 0.01 + 1e-12)
        assert np.linalg.norm(J @ (out.qdot - prev)) <= g.tcp_acc_max_m_s2 * 0.01 + 1e-9
        assert np.all(np.abs(out.qdot) <= M.v_max + 1e-12)
        if out.state == "evading":
            evading += 1
            continue
        rate = float(out.terms["pairs"][0].grad @ out.qdot)
        stop = closing_while_stopping_m(rate, v_obs, g.latency_s, brake_time_s(out.qdot, M.a_max, J, a_tcp))
        assert stop <= max(d - 0.1, 0.0) + 1e-9, (k, stop, d)
        kept += stop > 0.0  # a stop would close the pair: the budget is what bounds it
    assert kept > 500 and 0 < evading < 1000, (kept, evading)


def headon(features, mode="avoid", start=(1.6, 0.3, 1.0), wall_x=2.3, seconds=8.0):
    """The grabber (its point at the TCP) driven straight at a wall x = wall_x, the goal 1 m behind
    it, no sliding: the hydraulic joint model (valve lag, deadband, acceleration limits), the
    command acting 2 ms after the state it was computed from. Returns the smallest distance."""
    q0 = solve_tcp_ik(M, start, (M.lower + M.upper) / 2)
    crane = HydraulicCrane.for_model(M, q0)
    law = ControlLaw(M, Gains(), features=features)
    law.set_goal([wall_x + 1.0, start[1], start[2]], mode)
    n = np.array([-1.0, 0.0, 0.0])
    clear = SimpleNamespace(a="grabber", b="environment", distance_m=math.inf, lower_bound_m=1.0,
                            point_a_world=np.full(3, math.nan), point_b_world=np.full(3, math.nan),
                            direction_world=np.zeros(3), margin_m=0.1)
    d_min, t = math.inf, 0.0
    for _ in range(int(seconds / 0.01)):
        crane.advance(t)
        q = crane.measured_q()
        p = tcp_position(M, q)
        d = wall_x - p[0]
        d_min = min(d_min, d)
        out = law.step(q, [_pair("grabber", d, p, n)] if d < 1.0 else [clear], 0.01)
        crane.command(out.qdot, t + 0.002)
        t += 0.01
    return d_min


@pytest.mark.parametrize("start", [(1.6, 0.3, 1.0), (1.2, -0.5, 1.4), (1.9, 0.0, 0.8)])
def test_head_on_without_sliding_stops_before_the_safety_distance(start):
    d_budget = headon(Features().with_(sliding=False), start=start)
    d_none = headon(Features().with_(sliding=False, budget=False), start=start)
    d_cbf = headon(None, "cbf", start=start)
    # sensor quantisation (0.01 deg on a 2.5 m lever: 0.4 mm) is the tolerance
    assert d_budget >= 0.1 - 1e-3, d_budget
    assert d_cbf >= 0.1 - 1e-3, d_cbf
    assert d_none < 0.1 - 5e-3, d_none  # the budget is what keeps it (the issue saw 0.080-0.088 m)
