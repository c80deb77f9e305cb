"""The safety budget (issue 13, point 4): the speed allowed at distance d is one the crane can stop from
before the safety distance, given its deceleration and the latency; held in closed loop with the
hydraulic joint model."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.budget import allowed_closing_speed, budget_scale, stopping_distance_m
from clearance.controller.law import ControlLaw, Features, Gains, solve_tcp_ik
from clearance.controller.sim.hydraulics import HydraulicCrane
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position

M = DEFAULT_CRANE


def test_stopping_distance_and_its_inverse():
    # the figure: 0.3 m/s at 0.4 m/s^2 brakes over 0.1125 m, more than the 0.10 m safety distance
    assert stopping_distance_m(0.3, 0.0, 0.4) == pytest.approx(0.1125)
    assert stopping_distance_m(0.3, 0.04, 0.4) == pytest.approx(0.1245)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        tau, a, ds = rng.uniform(0, 0.1), rng.uniform(0.1, 2.0), rng.uniform(0.0, 0.3)
        d = ds + rng.uniform(0.0, 1.0)
        u = allowed_closing_speed(d, ds, tau, a)
        assert stopping_distance_m(u, tau, a) == pytest.approx(d - ds, abs=1e-12)
        assert allowed_closing_speed(d + 0.01, ds, tau, a) > u  # farther: faster allowed
    assert allowed_closing_speed(0.1, 0.1, 0.04, 0.4) == 0.0
    assert allowed_closing_speed(0.05, 0.1, 0.04, 0.4) == 0.0


def test_budget_scale_slows_only_for_closing_pairs():
    qdot = np.array([1.0, 0.0, 0.0, 0.0])
    receding = np.array([1.0, 0.0, 0.0, 0.0])
    closing = -receding
    assert budget_scale(qdot, [receding], [0.101], [0.1], 0.04, 0.4) == (1.0, -1)
    s, i = budget_scale(qdot, [receding, closing], [0.101, 0.2], [0.1, 0.1], 0.04, 0.4)
    assert i == 1 and s == pytest.approx(allowed_closing_speed(0.2, 0.1, 0.04, 0.4))


def _pair(a, d, pa, n, margin=0.1):
    return SimpleNamespace(a=a, b="environment", distance_m=d, lower_bound_m=d, point_a_world=pa,
                           point_b_world=pa - d * n, direction_world=n, margin_m=margin)


def test_the_final_command_closes_no_pair_faster_than_its_budget():
    rng = np.random.default_rng(1)
    g = Gains()
    for _ in range(2000):
        q = M.lower + rng.random(4) * (M.upper - M.lower)
        link = rng.choice(["grabber", "jib", "telescope", "boom"])
        T = link_poses(M, q)[link]
        c = T[:3, :3] @ rng.normal(scale=0.3, size=3) + T[:3, 3]
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        d = rng.uniform(0.05, 0.6)
        law = ControlLaw(M, g)
        law.set_goal(tcp_position(M, q) + rng.normal(scale=1.0, size=3))
        law._qdot_prev = rng.uniform(-1, 1, size=4) * M.v_max  # moving already
        out = law.step(q, [_pair(link, d, c, n)], 0.01)
        closing = -float(out.terms["pairs"][0].grad @ out.qdot)
        assert closing <= allowed_closing_speed(d, 0.1, g.latency_s, g.brake_m_s2) + 1e-12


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
