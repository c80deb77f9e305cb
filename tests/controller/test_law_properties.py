"""Properties of the laws over random configurations: the body term, the null space,
repulsion monotonicity, the limit guard, the scaling order, receding pairs, stall detection."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.fields import khatib_magnitude
from clearance.controller.law import ControlLaw, Features, Gains
from clearance.controller.linalg import damped_pinv, null_projector
from clearance.controller.robot import CraneKinematics, Frames, distance_gradient
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses, tcp_position

M = DEFAULT_CRANE
KIN = CraneKinematics(M)
BODY_LINKS = ("boom", "jib", "telescope")
Q_MID = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])


def pair(a, b, d, point_a, n, margin=0.1, point_b=None):
    pa, n = np.asarray(point_a, float), np.asarray(n, float)
    pb = pa - d * n if point_b is None else np.asarray(point_b, float)
    return SimpleNamespace(a=a, b=b, distance_m=d, lower_bound_m=d, point_a_world=pa, point_b_world=pb,
                           direction_world=n, margin_m=margin)


def random_q(rng):
    return M.lower + rng.random(M.dof) * (M.upper - M.lower)


def unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def link_point(q, link, rng, scale=0.3):
    T = link_poses(M, q)[link]
    return T[:3, :3] @ rng.normal(scale=scale, size=3) + T[:3, 3]


def one_step(features, q, pairs, goal=None, **gains):
    law = ControlLaw(M, Gains(filter_tau_s=1e-9, **gains), features=features)
    law.set_goal(tcp_position(M, q) if goal is None else goal)
    return law.step(q, pairs, 0.01)


# ------------------------------------------------------------------ the distance gradient
def test_distance_gradient_matches_finite_differences_of_the_true_distance():
    """g . qdot is the first-order rate of |c_a(q) - c_b(q)| for body-fixed points: obstacle
    in the world (b fixed), and self-collision (b a crane link too)."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = random_q(rng)
        a = rng.choice(["grabber", *BODY_LINKS])
        b = rng.choice(["environment", "column", "boom"])
        Ta, Tb = link_poses(M, q)[a], (link_poses(M, q)[b] if b != "environment" else np.eye(4))
        la, lb = rng.normal(scale=0.3, size=3), rng.normal(scale=0.5, size=3) + [0, 0, 1.0]

        def dist(qq):
            P = link_poses(M, qq)
            ca = P[a][:3, :3] @ la + P[a][:3, 3]
            cb = (P[b][:3, :3] @ lb + P[b][:3, 3]) if b != "environment" else lb
            return float(np.linalg.norm(ca - cb))

        ca, cb = Ta[:3, :3] @ la + Ta[:3, 3], Tb[:3, :3] @ lb + Tb[:3, 3]
        n = (ca - cb) / np.linalg.norm(ca - cb)
        g = distance_gradient(Frames(M, q), KIN.links, a, b, ca, cb, n)
        h = 1e-6
        fd = np.array([(dist(q + h * e) - dist(q - h * e)) / (2 * h) for e in np.eye(M.dof)])
        np.testing.assert_allclose(g, fd, atol=1e-6)


# ------------------------------------------------------------------ the body term
def test_the_paper_body_term_can_move_the_point_towards_the_obstacle():
    """Why the old term failed: N J~+_O is not positive semi-definite through J_O, so the
    projected least-squares motion may shorten the distance it was meant to grow. The
    Jacobian, the point and the frame were right (finite differences above)."""
    rng = np.random.default_rng(0)
    bad = 0
    for _ in range(1000):
        q = random_q(rng)
        link = rng.choice(BODY_LINKS)
        c, n = link_point(q, link, rng), unit(rng)
        fr = Frames(M, q)
        N = null_projector(fr.tcp_jacobian())
        J_O = fr.point_jacobian(link, c)
        if n @ J_O @ (N @ damped_pinv(J_O, 0.05, 0.08) @ n) < -1e-9:
            bad += 1
    assert bad > 50  # about 15 % of random cases: a real defect, not noise


def test_body_term_never_decreases_the_pairs_distance_and_never_moves_the_tcp():
    """Over random configurations, links, points, obstacle directions and distances (and a
    random goal, so the task is active): the body term's first-order rate of its pair's
    distance is >= 0, and J_G (z_body + z_post) = 0 (the TCP does not move: < 1e-9 m per step)."""
    rng = np.random.default_rng(1)
    moved = 0
    for _ in range(3000):
        q = random_q(rng)
        link = rng.choice(BODY_LINKS)
        c, n = link_point(q, link, rng), unit(rng)
        d = rng.uniform(0.01, 0.59)
        goal = tcp_position(M, q) + rng.normal(scale=0.3, size=3)
        out = one_step(Features(), q, [pair(link, "environment", d, c, n)], goal=goal)
        z = out.terms["z_body"]
        g = out.terms["pairs"][0].grad
        assert g @ z >= -1e-12
        J = out.terms["J_G"]
        assert np.linalg.norm(J @ (z + out.terms["z_post"])) * 0.01 < 1e-9
        moved += g @ z > 1e-6
    assert moved > 1000  # the term really acts (not a vacuous property)


def test_body_term_over_several_pairs_never_works_against_them_as_a_whole():
    """Several body pairs at once: sum_i r_i (g_i . z) >= 0 (the damped least squares never
    opposes its right-hand side), and the TCP stays put."""
    rng = np.random.default_rng(2)
    for _ in range(500):
        q = random_q(rng)
        ps = [pair(link, "environment", rng.uniform(0.05, 0.5), link_point(q, link, rng), unit(rng))
              for link in rng.choice(BODY_LINKS, size=3)]
        out = one_step(Features(), q, ps)
        z = out.terms["z_body"]
        r = np.array([khatib_magnitude(p.distance_m, Gains().eta_at(0.1, body=True), 0.6, 0.01) for p in ps])
        rates = np.array([c.grad @ z for c in out.terms["pairs"]])
        assert r @ rates >= -1e-12
        assert np.linalg.norm(out.terms["J_G"] @ z) < 1e-9


def test_closed_loop_tcp_held_the_jib_moves_away_from_a_point_below_it():
    """The issue's closed loop: TCP held, an obstacle point 0.25 m below a jib point. With
    the paper's body term the jib first dives towards it; with the full law the distance
    never shrinks, and the TCP does not move."""
    pl = np.array([0.0, 0.0, 0.3])

    def run(features):
        law = ControlLaw(M, Gains(), features=features)
        q = Q_MID.copy()
        p0 = tcp_position(M, q)
        law.set_goal(p0)
        T = link_poses(M, q)["jib"]
        o = T[:3, :3] @ pl + T[:3, 3] - [0.0, 0.0, 0.25]
        ds = []
        for _ in range(700):
            T = link_poses(M, q)["jib"]
            c = T[:3, :3] @ pl + T[:3, 3]
            d = float(np.linalg.norm(c - o))
            ds.append(d)
            q = q + law.step(q, [pair("jib", "environment", d, c, (c - o) / d)], 0.01).qdot * 0.01
        return np.array(ds), float(np.linalg.norm(tcp_position(M, q) - p0))

    ds, drift = run(Features())
    assert ds.min() >= ds[0] - 1e-9 and ds[-1] > ds[0] + 0.01
    assert drift < 1e-6
    ds_paper, _ = run(Features.paper())
    assert ds_paper.min() < ds[0] - 0.05  # the defect the fix removes


# ------------------------------------------------------------------ repulsion monotonicity
def test_khatib_magnitude_is_monotone_continuous_and_finite():
    rng = np.random.default_rng(3)
    eta = Gains().eta
    for _ in range(2000):
        d1, d2 = np.sort(rng.uniform(0.0, 0.8, size=2))
        assert khatib_magnitude(d1, eta, 0.6, 0.01) >= khatib_magnitude(d2, eta, 0.6, 0.01)
    assert khatib_magnitude(0.6 - 1e-9, eta, 0.6) < 1e-6  # continuous at rho_0
    assert math.isfinite(khatib_magnitude(0.0, eta, 0.6, 0.01))
    with pytest.raises(ValueError):
        khatib_magnitude(math.nan, eta, 0.6)  # NaN is never "clear"


@pytest.mark.parametrize("link", ["grabber", "jib"])
def test_a_closer_obstacle_never_pushes_less(link):
    """The law's push away from an obstacle (the pair's first-order separation rate from
    the repulsion terms) does not decrease as the obstacle comes closer."""
    rng = np.random.default_rng(4)
    for _ in range(300):
        q = random_q(rng)
        c, n = link_point(q, link, rng), unit(rng)
        d1, d2 = np.sort(rng.uniform(0.02, 0.58, size=2))
        rates = []
        for d in (d1, d2):
            out = one_step(Features().with_(limits=False, budget=False, sliding=False, centring=False), q,
                           [pair(link, "environment", d, c, n)])
            rates.append(out.terms["pairs"][0].grad @ out.qdot)
        assert rates[0] >= rates[1] - 1e-9


# ------------------------------------------------------------------ limits: what is really commanded
def _random_episode(rng, law, steps=60):
    q = random_q(rng)
    law.set_goal(tcp_position(M, q) + rng.normal(scale=1.0, size=3))
    outs = []
    for k in range(steps):
        if k % 20 == 10:
            law.set_goal(tcp_position(M, q) + rng.normal(scale=1.0, size=3))  # goal steps
        link = rng.choice(["grabber", *BODY_LINKS])
        ps = [pair(link, "environment", rng.uniform(0.12, 0.9), link_point(q, link, rng), unit(rng))] if k % 3 else []
        outs.append((q.copy(), law.step(q, ps, 0.01)))
        q = np.clip(q + outs[-1][1].qdot * 0.01, M.lower, M.upper)
    return outs


def test_limit_guard_speed_acceleration_and_position_over_random_episodes():
    """The final command: |qdot_j| <= v_max_j; its change per period <= a_max_j dt and its TCP
    acceleration <= tcp_acc_max (unless the safety budget brakes harder); never into a
    position limit faster than the guard allows."""
    rng = np.random.default_rng(5)
    g = Gains()
    for _ in range(40):
        law = ControlLaw(M, g)
        prev = np.zeros(M.dof)
        for q, out in _random_episode(rng, law):
            qdot = out.qdot
            assert np.all(np.abs(qdot) <= M.v_max * (1 + 1e-12))
            if out.terms.get("budget_scale", 1.0) == 1.0:
                dq = qdot - prev
                assert np.all(np.abs(dq) <= M.a_max * 0.01 + 1e-12)
                assert np.linalg.norm(Frames(M, q).tcp_jacobian() @ dq) <= g.tcp_acc_max_m_s2 * 0.01 + 1e-12
            room_up = np.clip((M.upper - q) / (g.limit_margin * (M.upper - M.lower)), 0, 1)
            room_lo = np.clip((q - M.lower) / (g.limit_margin * (M.upper - M.lower)), 0, 1)
            # within the margin, a joint never speeds up towards its limit
            assert np.all(qdot <= np.maximum(M.v_max * room_up, prev) + 1e-12)
            assert np.all(qdot >= np.minimum(-M.v_max * room_lo, prev) - 1e-12)
            prev = qdot


def test_tcp_acceleration_is_bounded_after_the_joint_scale():
    """The issue's step test: a goal step that saturates the joint speeds. The old order
    (rate limit, then the common joint scale) let the TCP jump; now the commanded change
    J_G (qdot_k - qdot_k-1) is at most tcp_acc_max dt per period, and the TCP's whole
    acceleration (with the curvature of joint motion) stays near it."""
    law = ControlLaw(M, Gains(pdot_max_m_s=2.0))
    q = Q_MID.copy()
    law.set_goal(tcp_position(M, q) + [0.0, -3.0, 0.0])
    prev_q, prev_p, worst = np.zeros(M.dof), np.zeros(3), 0.0
    scales = []
    for k in range(300):
        if k == 150:
            law.set_goal(tcp_position(M, q) + [0.0, 3.0, 1.0])
        out = law.step(q, [], 0.01)
        assert np.linalg.norm(out.terms["J_G"] @ (out.qdot - prev_q)) / 0.01 <= 0.4 + 1e-9
        worst = max(worst, float(np.linalg.norm(out.pdot - prev_p)) / 0.01)
        prev_q, prev_p = out.qdot, out.pdot
        scales.append(out.scale)
        q = q + out.qdot * 0.01
    assert worst < 0.6
    assert min(scales) < 1.0  # the joint limits really bit


def test_stall_detection_reads_the_commanded_speed():
    """A command slowed to a crawl (here by the safety budget: the grabber 2 mm outside its
    safety distance, the goal straight through the obstacle, no sliding) is a stall, even
    though the attraction asks for 0.3 m/s."""
    law = ControlLaw(M, Gains(stall_time_s=0.2), features=Features().with_(sliding=False))
    q = Q_MID.copy()
    p = tcp_position(M, q)
    law.set_goal(p + [0.0, -2.0, 0.0])
    wall = [pair("grabber", "environment", 0.102, p, [0.0, 1.0, 0.0])]
    states = [law.step(q, wall, 0.01) for _ in range(60)]
    assert np.linalg.norm(states[-1].terms["pdot_G"]) > 0.29
    assert np.linalg.norm(states[-1].pdot) < 0.02
    assert states[-1].state == "stalled"


def test_a_receding_body_pair_does_not_slow_the_tcp():
    """A body pair the task motion already moves away from its obstacle: no body term, no
    slow-down (MoveIt Servo's complaint). Compared with the same pair approaching. (Where the
    centring term would close the pair it is held back: test_no_null_space_term_closes_a_near_pair.)"""
    rng = np.random.default_rng(6)
    found = 0
    for _ in range(400):
        q = random_q(rng)
        goal = tcp_position(M, q) + rng.normal(scale=1.0, size=3)
        c = link_point(q, "jib", rng)
        free = one_step(Features(), q, [], goal=goal)
        t = free.terms["qdot_task"]
        g0 = distance_gradient(Frames(M, q), KIN.links, "jib", "environment", c, c - [0, 0, 0.1], np.array([0, 0, 1.0]))
        if g0 @ t < 0.05 or g0 @ free.terms["z_post"] < 0.0:  # the task lifts the jib point fast, no centring closes
            continue
        found += 1
        out = one_step(Features(), q, [pair("jib", "environment", 0.3, c, [0.0, 0.0, 1.0])], goal=goal)
        np.testing.assert_allclose(out.terms["z_body"], 0.0, atol=1e-15)
        np.testing.assert_allclose(out.qdot, free.qdot, atol=1e-12)
    assert found > 10


def test_a_receding_grabber_gets_no_extra_push():
    law = ControlLaw(M, Gains(filter_tau_s=1e-9))
    q = Q_MID.copy()
    p = tcp_position(M, q)
    law.set_goal(p + [0.0, 2.0, 0.0])  # straight away from the obstacle at -y
    out = law.step(q, [pair("grabber", "environment", 0.3, p, [0.0, 1.0, 0.0])], 0.01)
    np.testing.assert_allclose(out.terms["ee_sum"], 0.0, atol=1e-15)  # the attraction already recedes faster


# ------------------------------------------------------------------ the paper mode
def test_paper_mode_is_the_equations_as_written():
    """(3) uncapped, (5) + (6) + (7), (11) with the damped projector; no limits, no filter (the one mode
    without the limits on what goes out: the baseline, as written)."""
    g = Gains()
    law = ControlLaw(M, g)
    q = Q_MID.copy()
    p = tcp_position(M, q)
    law.set_goal(p + [0.0, -2.0, 0.0], "paper")
    c = link_point(q, "jib", np.random.default_rng(8))
    ps = [pair("grabber", "environment", 0.3, p, [1.0, 0.0, 0.0]), pair("jib", "environment", 0.2, c, [0.0, 0.0, 1.0])]
    out = law.step(q, ps, 0.01)
    fr = Frames(M, q)
    J = fr.tcp_jacobian()
    pdot = np.array([0.0, -1.6, 0.0]) + khatib_magnitude(0.3, g.eta, g.rho_0_m, g.rho_min_m) * np.array([1.0, 0, 0])
    pdot *= g.pdot_max_m_s / np.linalg.norm(pdot)  # (7)
    Jd = damped_pinv(J, g.lambda_max_m, g.eps_m)
    N = np.eye(4) - Jd @ J
    J_O = fr.point_jacobian("jib", c)
    v_O = khatib_magnitude(0.2, g.eta_body, g.rho_0_m, g.rho_min_m) * np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(out.qdot, Jd @ pdot + N @ damped_pinv(J_O, g.lambda_max_m, g.eps_m) @ v_O, atol=1e-12)
