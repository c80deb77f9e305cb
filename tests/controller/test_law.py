"""The control law's pieces against hand-computed cases, and the projector really projecting."""
from __future__ import annotations

import math
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.fields import (
    activation,
    attraction,
    bound_velocity,
    eta_for,
    khatib_magnitude,
    potential,
    repulsion,
)
from clearance.controller.law import ControlLaw, Gains, solve_tcp_ik
from clearance.controller.linalg import damped_pinv, null_projector, saturate_priority, scale_to_limits, truncated_pinv
from clearance.controller.robot import Frames
from clearance.server.model.kinematics import DEFAULT_CRANE, point_jacobian, tcp_jacobian, tcp_position

M = DEFAULT_CRANE
Q_MID = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])


def pair(a, b, d, point_a, n, margin=0.1):
    """A pair result as the server gives it (point_b = point_a - d n)."""
    pa, n = np.asarray(point_a, float), np.asarray(n, float)
    return SimpleNamespace(a=a, b=b, distance_m=d, lower_bound_m=d, point_a_world=pa, point_b_world=pa - d * n,
                           direction_world=n, margin_m=margin)


# ------------------------------------------------------------------ (3), (4), (5), (7)
def test_attraction_is_proportional_and_capped():
    np.testing.assert_allclose(attraction([0, 0, 0], [0.1, 0, 0], 0.8), [0.08, 0, 0])
    v = attraction([0, 0, 0], [3.0, 4.0, 0], 0.8, cap_m_s=0.3)
    np.testing.assert_allclose(v, [0.18, 0.24, 0])  # direction kept, |v| = 0.3


def test_repulsion_is_zero_beyond_rho_0_and_at_it():
    n = np.array([0.0, 1.0, 0.0])
    assert khatib_magnitude(0.61, 1e-3, 0.6) == 0.0
    assert khatib_magnitude(0.6, 1e-3, 0.6) == 0.0
    assert khatib_magnitude(math.inf, 1e-3, 0.6) == 0.0
    np.testing.assert_array_equal(repulsion(0.7, n, 1e-3, 0.6), np.zeros(3))


def test_repulsion_value_of_eq_5_at_a_chosen_rho():
    # eta (1/rho - 1/rho_0) / rho^2 at rho = 0.2, rho_0 = 0.5, eta = 0.01:
    # 0.01 * (5 - 2) / 0.04 = 0.75 m/s, along n
    n = np.array([0.6, 0.0, 0.8])
    np.testing.assert_allclose(repulsion(0.2, n, 0.01, 0.5), 0.75 * n)
    # the potential (4) at the same point: 0.5 * 0.01 * 3^2 = 0.045
    assert potential(0.2, 0.01, 0.5) == pytest.approx(0.045)
    # and (5) is minus the derivative of (4)
    h = 1e-6
    dU = (potential(0.2 + h, 0.01, 0.5) - potential(0.2 - h, 0.01, 0.5)) / (2 * h)
    assert khatib_magnitude(0.2, 0.01, 0.5) == pytest.approx(-dU, rel=1e-6)


def test_eta_sized_for_pdot_max_at_the_safety_distance():
    eta = eta_for(0.3, 0.1, 0.6)
    assert khatib_magnitude(0.1, eta, 0.6) == pytest.approx(0.3)
    assert Gains().eta == pytest.approx(eta)


def test_rho_min_keeps_contact_finite():
    assert math.isfinite(khatib_magnitude(0.0, 1e-3, 0.6, rho_min_m=0.01))


def test_bound_7_scales_uniformly():
    v = np.array([0.3, 0.4, 0.0])  # |v| = 0.5
    np.testing.assert_allclose(bound_velocity(v, 0.3), [0.18, 0.24, 0.0])
    np.testing.assert_array_equal(bound_velocity(np.array([0.1, 0, 0]), 0.3), [0.1, 0, 0])


def test_activation_is_smooth_and_bounded():
    assert activation(0.05, 0.1, 0.4) == 1.0
    assert activation(0.4, 0.1, 0.4) == 0.0
    assert activation(0.25, 0.1, 0.4) == pytest.approx(0.5)
    xs = np.linspace(0.0, 0.5, 501)
    hs = np.array([activation(x, 0.1, 0.4) for x in xs])
    assert np.all(np.diff(hs) <= 1e-12) and np.max(np.abs(np.diff(hs))) < 0.01


def test_saturate_priority_gives_way_on_the_extra_first():
    v = np.array([0.3, 0.2, 0.25, 0.2])
    qdot, beta, s = saturate_priority(np.array([0.1, 0.0, 0.0, 0.0]), np.array([0.4, 0.1, 0.0, 0.0]), v)
    assert s == 1.0 and beta == pytest.approx(0.5)
    np.testing.assert_allclose(qdot, [0.3, 0.05, 0.0, 0.0])
    qdot, beta, s = saturate_priority(np.array([0.6, 0.0, 0.0, 0.0]), np.array([0.0, 0.1, 0.0, 0.0]), v)
    assert beta == 0.0 and s == pytest.approx(0.5)
    np.testing.assert_allclose(qdot, [0.3, 0.0, 0.0, 0.0])


def test_scale_to_limits_keeps_direction():
    qdot, s = scale_to_limits(np.array([0.6, -0.1, 0.0, 0.05]), np.array([0.3, 0.2, 0.25, 0.2]))
    assert s == pytest.approx(0.5)
    np.testing.assert_allclose(qdot, [0.3, -0.05, 0.0, 0.025])


# ------------------------------------------------------------------ pseudo-inverses, projector
def test_damped_pinv_equals_pinv_when_well_conditioned():
    J = tcp_jacobian(M, Q_MID)
    np.testing.assert_allclose(damped_pinv(J, 0.05, 0.08), np.linalg.pinv(J), atol=1e-12)
    np.testing.assert_allclose(truncated_pinv(J), np.linalg.pinv(J), atol=1e-12)


def test_damped_pinv_is_bounded_near_a_singularity():
    J = np.array([[1.0, 0.0], [0.0, 1e-6]])
    Jd = damped_pinv(J, 0.05, 0.08)
    assert np.abs(Jd).max() < 1.0 / 0.05  # undamped would be 1e6


def test_null_projector_is_a_projector_and_J_N_is_zero():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = M.lower + rng.random(4) * (M.upper - M.lower)
        J = tcp_jacobian(M, q)
        N = null_projector(J)
        np.testing.assert_allclose(J @ N, np.zeros((3, 4)), atol=1e-10)
        np.testing.assert_allclose(N @ N, N, atol=1e-10)
        np.testing.assert_allclose(N, N.T, atol=1e-12)


def test_a_damped_projector_would_leak():
    """The pitfall: I - J~+ J with a damped J~+ moves the TCP; the truncated one does not."""
    q = np.array([0.3, math.radians(75), math.radians(-10), 0.0])  # arm near stretched: small s_min
    J = tcp_jacobian(M, q)
    s = np.linalg.svd(J, compute_uv=False)
    lam = 0.5 * s[-1] + 0.05
    Jd = damped_pinv(J, lam, 10.0)  # heavy damping
    leaky = np.eye(4) - Jd @ J
    z = np.array([0.0, 0.1, -0.1, 0.05])
    assert np.linalg.norm(J @ leaky @ z) > 1e-3
    assert np.linalg.norm(J @ null_projector(J) @ z) < 1e-12


# ------------------------------------------------------------------ Jacobians from one FK pass
@pytest.mark.parametrize("link", ["boom", "jib", "telescope", "grabber"])
def test_frames_jacobians_match_kinematics(link):
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = M.lower + rng.random(4) * (M.upper - M.lower)
        c = tcp_position(M, q) + rng.normal(scale=0.3, size=3)
        fr = Frames(M, q)
        np.testing.assert_allclose(fr.point_jacobian(link, c), point_jacobian(M, q, link, c), atol=1e-12)
        np.testing.assert_allclose(fr.tcp_jacobian(), tcp_jacobian(M, q), atol=1e-12)


# ------------------------------------------------------------------ the law
def _law(**kw) -> ControlLaw:
    g = Gains(filter_tau_s=1e-9, **kw)  # no filter: the repulsion's own value
    law = ControlLaw(M, g)
    return law


def steady(law: ControlLaw, q, pairs, steps: int = 400):
    """The command once the acceleration limits have ramped it up (q held: the law's fixed point)."""
    for _ in range(steps):
        out = law.step(q, pairs, 0.01)
    return out


def test_body_avoidance_does_not_move_the_tcp():
    """(11): a body point's repulsion acts only in the null space: J_G qdot = pdot."""
    law = _law()
    p = tcp_position(M, Q_MID)
    law.set_goal(p + np.array([0.0, -0.2, 0.0]))
    free = steady(law, Q_MID, [])
    # a jib point 0.15 m above an obstacle: strong repulsion upward
    c = Frames(M, Q_MID).T[3][:3, 3] + 0.3 * Frames(M, Q_MID).T[3][:3, 2]
    law2 = _law()
    law2.set_goal(p + np.array([0.0, -0.2, 0.0]))
    out = steady(law2, Q_MID, [pair("jib", "environment", 0.15, c, [0.0, 0.0, 1.0])])
    assert np.linalg.norm(out.terms["z_body"]) > 0.05  # the body term is really there
    J = tcp_jacobian(M, Q_MID)
    # The TCP velocity is that of the free case (both scaled alike if limits bite).
    np.testing.assert_allclose(J @ out.qdot / out.scale, J @ free.qdot / free.scale, atol=1e-9)
    assert not np.allclose(out.qdot / out.scale, free.qdot / free.scale)
    np.testing.assert_allclose(J @ out.terms["N"], 0.0, atol=1e-10)


def test_end_effector_repulsion_adds_to_the_tcp_velocity():
    """(6): a grabber pair's repulsion adds to pdot; far beyond rho_0 it does nothing."""
    law = _law(vortex=False, slide_start_m=0.0 + 1e-9, slide_full_m=0.0)
    p = tcp_position(M, Q_MID)
    law.set_goal(p)  # no attraction
    g = law.g
    out = steady(law, Q_MID, [pair("grabber", "environment", 0.2, p, [1.0, 0.0, 0.0])])
    expect = khatib_magnitude(0.2, g.eta, g.rho_0_m)
    np.testing.assert_allclose(out.pdot, [expect, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tcp_jacobian(M, Q_MID) @ out.qdot / out.scale, out.pdot, atol=1e-9)
    law.reset()
    out = steady(law, Q_MID, [pair("grabber", "environment", 0.7, p, [1.0, 0.0, 0.0])])
    np.testing.assert_allclose(out.pdot, 0.0, atol=1e-12)


def test_vortex_turns_a_head_on_approach_sideways():
    """A wall across the line to the goal: the into-obstacle attraction becomes tangential."""
    law = _law()
    p = tcp_position(M, Q_MID)
    law.set_goal(p + np.array([0.0, -2.0, 0.0]))  # goal straight through the obstacle at -y
    out = law.step(Q_MID, [pair("grabber", "environment", 0.1, p, [0.0, 1.0, 0.0])], 0.01)
    pG = out.terms["pdot_G"]
    assert pG[1] == pytest.approx(0.0, abs=1e-9)  # nothing left into the obstacle
    assert abs(pG[0]) == pytest.approx(0.3, rel=1e-6)  # all of it sideways
    assert pG[0] * p[0] + pG[1] * p[1] < 0.0  # toward the slew axis: the free side for a crane


def test_conventional_mode_ignores_obstacles():
    law = _law()
    p = tcp_position(M, Q_MID)
    law.set_goal(p + np.array([0.0, -0.1, 0.0]), "conventional")
    out = steady(law, Q_MID, [pair("grabber", "environment", 0.05, p, [0.0, 1.0, 0.0])])
    np.testing.assert_allclose(out.pdot, [0.0, -0.08, 0.0], atol=1e-12)


def test_tcp_rate_limit_bounds_acceleration():
    law = ControlLaw(M, Gains(tcp_acc_max_m_s2=0.4))
    p = tcp_position(M, Q_MID)
    law.set_goal(p + np.array([0.0, -2.0, 0.0]))
    speeds = [np.linalg.norm(law.step(Q_MID, [], 0.01).pdot) for _ in range(5)]
    np.testing.assert_allclose(speeds, [0.004, 0.008, 0.012, 0.016, 0.02], atol=1e-9)


def test_joint_velocity_respects_limits():
    law = ControlLaw(M, Gains(tcp_acc_max_m_s2=1e9, pdot_max_m_s=5.0))
    law.set_goal(tcp_position(M, Q_MID) + np.array([0.0, -3.0, 0.0]))
    out = law.step(Q_MID, [], 0.01)
    assert np.all(np.abs(out.qdot) <= M.v_max + 1e-12)
    assert out.scale < 1.0


def test_reached_and_stall_states():
    law = ControlLaw(M, Gains(stall_time_s=0.05))
    law.set_goal(tcp_position(M, Q_MID))
    assert law.step(Q_MID, [], 0.01).state == "reached"
    # A goal behind a wall that cancels the attraction exactly (no vortex): a stall,
    # then the via-point above, then (stalling again) a clear STALLED status.
    law = ControlLaw(M, Gains(stall_time_s=0.05, vortex=False, slide_full_m=0.5, slide_start_m=0.6))
    p = tcp_position(M, Q_MID)
    law.set_goal(p + np.array([0.0, -1.0, 0.0]))
    wall = [pair("grabber", "environment", 0.3, p, [0.0, 1.0, 0.0])]
    states = [law.step(Q_MID, wall, 0.01).state for _ in range(20)]
    assert states[-1] == "escaping"  # the via-point above: the attraction now points up
    np.testing.assert_allclose(law._via, p + [0.0, 0.0, law.g.via_rise_m])
    # ... and a ceiling as well (a second pair pushing down): stalled again, now reported
    cage = wall + [pair("grabber", "column", 0.3, p, [0.0, 0.0, -1.0])]
    states = [law.step(Q_MID, cage, 0.01).state for _ in range(20)]
    assert states[-1] == "stalled"
    assert law.step(Q_MID, cage, 0.01).state == "stalled"  # it stays reported, no oscillation"


def test_ik_reaches_the_paper_start():
    p = np.array([2.5 * math.cos(math.radians(30)), 2.5 * math.sin(math.radians(30)), 1.0])
    q = solve_tcp_ik(M, p, (M.lower + M.upper) / 2)
    np.testing.assert_allclose(tcp_position(M, q), p, atol=1e-5)
    assert np.all(q >= M.lower) and np.all(q <= M.upper)
    with pytest.raises(ValueError):
        solve_tcp_ik(M, [9.0, 0.0, 1.0], (M.lower + M.upper) / 2, max_iter=300)


def test_a_new_goal_picks_the_vortex_sense_again():
    """A pair still within its activation range when a leg ends keeps no sense into the next leg: going back, the
    vortex turns towards the new goal's side, not the old one's (a kept sense took the crane's return leg round
    the wrong side of the box into a trap). The obstacle's face across x, the goals either side along y."""
    p = tcp_position(M, Q_MID)
    wall = [pair("grabber", "environment", 0.3, p, [1.0, 0.0, 0.0])]  # the TCP 0.3 m off a face whose normal is +x
    law = _law()
    law.set_goal(p + np.array([-2.0, -0.6, 0.0]))  # into the face, a little to -y: turns to -y
    first = law.step(Q_MID, wall, 0.01).terms["pdot_G"]
    law.set_goal(p + np.array([-2.0, 0.6, 0.0]))  # the same face, the goal now to +y: must turn to +y
    again = law.step(Q_MID, wall, 0.01).terms["pdot_G"]
    fresh = _law()
    fresh.set_goal(p + np.array([-2.0, 0.6, 0.0]))
    alone = fresh.step(Q_MID, wall, 0.01).terms["pdot_G"]
    assert first[1] < 0.0 < again[1]
    np.testing.assert_allclose(again, alone, atol=1e-12)  # as a law that never saw the first goal


def test_warming_the_solvers_imports_everything_the_loop_would_import_in_its_first_near_cycle():
    """In a fresh interpreter: after warm_solvers, the first body-term cone, NNLS projection, retreat and safety
    filter of a cycle import nothing more (a first import inside the 10 ms loop took 240 ms: a protective stop)."""
    import subprocess
    import sys

    code = textwrap.dedent("""
        import sys, numpy as np
        from clearance.controller.law import warm_solvers
        warm_solvers(4)
        before = set(sys.modules)
        from clearance.controller import evade, nullspace, safety_filter
        eye = np.eye(4); g = eye[:1] + 0.1
        nullspace.keep_pairs_open(-np.ones(4), eye, g)
        nullspace.rates_within_cone(eye[:1], np.array([0.1]), eye[:, :3], g, 1e-3)
        evade.retreat(g, np.array([0.1]), -np.ones(4), np.ones(4), np.zeros(4))
        safety_filter.SafetyFilter().solve(eye[:1], np.array([0.1]), np.zeros(4), g, np.array([0.0]), -np.ones(4),
                                           np.ones(4))
        print(sorted(m for m in set(sys.modules) - before if not m.startswith("clearance")))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
