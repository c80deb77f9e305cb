"""The certified safety filter (``--law cbf``): constraints always hold, the task gives
way only as much as needed, the solver agrees with an independent one, no feasible command is a stop."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.law import ControlLaw, Features, Gains
from clearance.controller.safety_filter import SafetyFilter
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position

M = DEFAULT_CRANE
LINKS = ("grabber", "boom", "jib", "telescope")


def _pair(a, d, pa, n, margin=0.1, v_obs=0.0):
    return SimpleNamespace(a=a, b="environment", distance_m=d, lower_bound_m=d, point_a_world=pa,
                           point_b_world=pa - d * n, direction_world=n, margin_m=margin, obstacle_speed_m_s=v_obs)


def _random_pairs(rng, q, k, d_lo=0.1, v_obs=0.0):
    out = []
    for link in rng.choice(LINKS, size=k):
        T = link_poses(M, q)[link]
        c = T[:3, :3] @ rng.normal(scale=0.2, size=3) + T[:3, 3]
        n = rng.normal(size=3)
        out.append(_pair(link, rng.uniform(d_lo, 0.8), c, n / np.linalg.norm(n), v_obs=v_obs))
    return out


def test_the_qp_agrees_with_quadprog():
    """The same programs solved by quadprog's own interface (Goldfarb-Idnani), an independent solver."""
    quadprog = pytest.importorskip("quadprog")
    rng = np.random.default_rng(0)
    f = SafetyFilter("daqp")
    solved = 0
    for _ in range(300):
        J = rng.normal(size=(3, 4))
        pdot, qn = rng.normal(size=3) * 0.3, rng.normal(size=4) * 0.1
        G = rng.normal(size=(6, 4))
        alpha = rng.uniform(0.0, 0.2, size=6)
        lb, ub = -np.full(4, 0.3), np.full(4, 0.3)
        res = f.solve(J, pdot, qn, G, -alpha, lb, ub)  # the rows g . qdot >= -alpha
        P = 2.0 * (J.T @ J + 1e-3 * np.eye(4))
        c = -2.0 * (J.T @ pdot + 1e-3 * qn)
        C = np.vstack([G, np.eye(4), -np.eye(4)]).T  # quadprog: C^T x >= b
        b = np.r_[-alpha, lb, -ub]
        x = quadprog.solve_qp(P, -c, C, b, 0)[0]
        np.testing.assert_allclose(res.qdot, x, atol=1e-7)
        solved += 1
    assert solved == 300


def test_cbf_command_satisfies_every_constraint_over_random_states():
    """Every pair row (the robust barrier, the budget) holds, and the speed and acceleration limits hold
    always; when no command meets the rows the filter retreats within the same limits (evading) and never
    stops."""
    rng = np.random.default_rng(1)
    g = Gains()
    evading = 0
    for k in range(500):
        q = M.lower + (0.05 + 0.9 * rng.random(4)) * (M.upper - M.lower)
        law = ControlLaw(M, g)
        law.set_goal(tcp_position(M, q) + rng.normal(scale=1.0, size=3), "cbf")
        prev = rng.uniform(-0.5, 0.5, size=4) * M.v_max
        law._qdot_prev = prev.copy()
        pairs = _random_pairs(rng, q, rng.integers(1, 6), v_obs=0.0 if k % 2 else 0.3)
        out = law.step(q, pairs, 0.01)
        assert np.all(np.abs(out.qdot) <= M.v_max + 1e-9)
        assert np.all(np.abs(out.qdot - prev) <= M.a_max * 0.01 + 1e-9)  # never a reversal in one step
        assert np.linalg.norm(out.terms["J_G"] @ (out.qdot - prev)) <= g.tcp_acc_max_m_s2 * 0.01 + 1e-9
        rates = np.array([float(c.grad @ out.qdot) for c in out.terms["pairs"]])
        req = out.terms["filter_required_m_s"]
        if out.state == "evading":
            evading += 1
            assert out.evading_pair is not None and out.time_to_contact_s > 0.0
            continue
        assert np.all(rates >= req - 1e-7)
        for c, r in zip(out.terms["pairs"], req):  # the row is at least the robust barrier
            h = c.view.distance_m - c.safe_m
            assert r >= -g.cbf_gamma * h + c.view.obstacle_speed_m_s - 1e-12
    assert 0 < evading < 350, evading  # half the cases have a 0.3 m/s obstacle as near as 0.1 m, moving already


def test_cbf_follows_the_nominal_when_it_is_safe_and_gives_way_on_the_task_when_not():
    law = ControlLaw(M, Gains())
    q = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])
    p = tcp_position(M, q)
    law.set_goal(p + [0.0, -1.0, 0.0], "cbf")
    for _ in range(200):  # ramp up: a far pair constrains nothing
        out = law.step(q, [_pair("grabber", 0.9, p, np.array([1.0, 0.0, 0.0]))], 0.01)
    np.testing.assert_allclose(out.pdot, out.terms["pdot_task"], atol=1e-6)
    # an obstacle straight ahead (-y), 5 mm outside the safety distance, no sliding in the
    # nominal: the closing rate is held and the TCP task gives way
    law = ControlLaw(M, Gains(), features=Features().with_(sliding=False))
    law.set_goal(p + [0.0, -1.0, 0.0], "cbf")
    wall = [_pair("grabber", 0.105, p, np.array([0.0, 1.0, 0.0]))]
    for _ in range(200):
        out = law.step(q, wall, 0.01)
    closing = -float(out.terms["pairs"][0].grad @ out.qdot)
    assert closing <= 2.0 * 0.005 + 1e-7
    assert out.terms["filter_residual_m_s"] > 0.01  # the task gave way


def test_below_the_safety_distance_the_filter_makes_the_pair_recede():
    law = ControlLaw(M, Gains())
    q = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])
    p = tcp_position(M, q)
    law.set_goal(p + [0.0, -1.0, 0.0], "cbf")
    out = None
    for _ in range(100):
        out = law.step(q, [_pair("grabber", 0.07, p, np.array([0.0, 1.0, 0.0]))], 0.01)
    assert float(out.terms["pairs"][0].grad @ out.qdot) >= 2.0 * 0.03 - 1e-7


def test_no_feasible_command_is_a_retreat_not_a_stop():
    """A pair below its safety distance on a link no joint moves (the base): nothing can make it recede, so
    no command keeps its barrier. The law neither stops nor freezes: it says evading, names the pair, and
    the retreat closes no other pair (the second stage: the hopeless pair licenses nothing)."""
    law = ControlLaw(M, Gains())
    q = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])
    p = tcp_position(M, q)
    law.set_goal(p + [0.0, -1.0, 0.0], "cbf")
    base = _pair("base", 0.05, np.array([0.3, 0.0, 0.3]), np.array([1.0, 0.0, 0.0]))
    wall = _pair("grabber", 0.3, p, np.array([0.0, 1.0, 0.0]))
    for _ in range(50):
        out = law.step(q, [base, wall], 0.01)
        assert out.state == "evading" and out.evading_pair == ("base", "environment")
        assert out.time_to_contact_s == math.inf  # the base does not move, the obstacle is static
        g_wall = out.terms["pairs"][1].grad
        assert float(g_wall @ out.qdot) >= out.terms["filter_required_m_s"][1] - 1e-7