"""Fail-open cases at the law's boundary: every untrusted answer is a protective stop."""
from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.fields import khatib_magnitude
from clearance.controller.law import ControlLaw, Gains
from clearance.controller.trust import UntrustedDistance, check_pair, check_pairs
from clearance.server.model.kinematics import DEFAULT_CRANE, tcp_position

M = DEFAULT_CRANE
Q = np.array([math.radians(20), math.radians(30), math.radians(-60), 0.4])
P = tcp_position(M, Q)


def pair(d=0.3, n=(1.0, 0.0, 0.0), a="grabber", b="environment", margin=0.1, lower=None, pa=None, pb=None):
    pa = np.asarray(P if pa is None else pa, float)
    n = np.asarray(n, float)
    pb = (pa - (d if math.isfinite(d) else 0.0) * n) if pb is None else np.asarray(pb, float)
    if not math.isfinite(d) and not math.isnan(d):
        pa = pb = np.full(3, math.nan)
        n = np.zeros(3)
    return SimpleNamespace(a=a, b=b, distance_m=d, lower_bound_m=d if lower is None else lower, point_a_world=pa,
                           point_b_world=pb, direction_world=n, margin_m=margin)


def stepping_law():
    law = ControlLaw(M, Gains())
    law.set_goal(P + [0.0, -1.0, 0.0])
    return law


@pytest.mark.parametrize("bad, what", [
    (pair(d=math.nan), "distance nan"),
    (pair(d=-math.inf), "distance -inf"),
    (pair(d=-0.01, n=(0.0, 0.0, 0.0)), "direction of length 0 at distance -0.01"),  # a penetration needs a way out
    (pair(d=-0.01, pb=P + [0.0, 0.0, 0.01]), "disagree"),
    (SimpleNamespace(**{**vars(pair()), "distance_m": "0.3"}), "distance '0.3'"),  # a string is not a number
    (pair(d=math.inf, lower=0.3), "only proven beyond 0.3"),
    (pair(d=math.inf, lower=math.nan), "only proven beyond nan"),
    (pair(n=(0.0, 0.0, 0.0)), "direction of length 0"),
    (pair(n=(2.0, 0.0, 0.0)), "direction of length 2"),
    (pair(n=(math.nan, 0.0, 0.0)), "non-finite"),
    (pair(pb=P + [0.0, 0.0, 1.0]), "disagree"),
    (pair(margin=math.nan), "margin nan"),
    (pair(margin=-0.1), "margin -0.1"),
    (pair(margin=math.inf), "margin inf"),
])
def test_untrusted_pairs_are_refused_and_the_law_does_not_step(bad, what):
    with pytest.raises(UntrustedDistance, match=re.escape(what)):
        check_pair(bad, seen_range_m=0.6)
    law = stepping_law()
    with pytest.raises(UntrustedDistance):
        law.step(Q, [pair(), bad], 0.01)


def test_nan_never_counts_as_clear():
    """The issue: `not rho <= rho_0` made NaN "clear". Now a NaN anywhere stops."""
    with pytest.raises(ValueError):
        khatib_magnitude(math.nan, 1e-3, 0.6)
    law = stepping_law()
    with pytest.raises(UntrustedDistance, match="nan"):
        law.step(Q, [pair(d=math.nan, n=(math.nan,) * 3, pa=[math.nan] * 3, pb=[math.nan] * 3)], 0.01)


def test_good_answers_pass_clear_and_touching_included():
    views = check_pairs([pair(), pair(d=math.inf, lower=1.0), pair(d=0.0, n=(0.0, 0.0, 0.0))], seen_range_m=0.6)
    assert views[0].n is not None and views[1].clear and views[2].n is None


def test_a_penetrating_pair_is_trusted_as_contact_and_the_law_never_closes_it():
    """A negative distance is the server's signed distance (-depth, the direction out of the contact): trusted when
    consistent, and the law treats it as contact: no mode's command closes it (avoid's budget allows no closing
    below the safety distance; cbf makes it recede)."""
    rng = np.random.default_rng(7)
    for mode in ("avoid", "cbf"):
        for _ in range(20):
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            law = ControlLaw(M, Gains())
            law.set_goal(P - 0.5 * n, mode)  # the goal lies deeper in the obstacle
            bad = pair(d=-float(rng.uniform(0.001, 0.05)), n=n)
            assert check_pair(bad, seen_range_m=0.6).distance_m < 0.0
            try:
                out = law.step(Q, [bad], 0.01)
            except UntrustedDistance:
                raise
            except Exception as exc:  # cbf: a penetration it cannot leave is no safe command, a stop
                assert mode == "cbf" and "infeasible" in str(exc)
                continue
            g = n @ law.kin.frames(Q).point_jacobian("grabber", P)
            assert float(g @ out.qdot) >= -1e-9, (mode, float(g @ out.qdot))


def test_a_missing_monitored_pair_is_untrusted():
    with pytest.raises(UntrustedDistance, match=r"missing.*\(jib, environment\)"):
        check_pairs([pair()], seen_range_m=0.6, expected=[("grabber", "environment"), ("jib", "environment")])


def test_a_pair_at_another_margin_than_the_controllers_is_untrusted_and_its_order_is_held():
    m = pair().margin_m
    assert check_pairs([pair()], seen_range_m=0.6, expected={("grabber", "environment"): m})
    # answered the other way round: the server answers in the scene's order, so the names were swapped
    with pytest.raises(UntrustedDistance, match=r"pair \(environment, grabber\) answered as \(grabber, environment\)"):
        check_pairs([pair()], seen_range_m=0.6, expected={("environment", "grabber"): m})
    with pytest.raises(UntrustedDistance, match=r"pair \(grabber, environment\): the server's margin 0.0 m is not"):
        check_pairs([pair(margin=0.0)], seen_range_m=0.6, expected={("grabber", "environment"): m})
    # a list of names: the margins are not compared
    assert check_pairs([pair(margin=0.0)], seen_range_m=0.6, expected=[("grabber", "environment")])


def test_a_contact_first_seen_without_a_direction_is_a_stop_and_later_uses_the_last_one():
    law = stepping_law()
    with pytest.raises(UntrustedDistance, match="no direction"):
        law.step(Q, [pair(d=0.0, n=(0.0, 0.0, 0.0))], 0.01)
    # the same contact after the pair was seen approaching along +x: pushed out along +x
    law = ControlLaw(M, Gains(filter_tau_s=1e-9))
    law.set_goal(P)
    law.step(Q, [pair(d=0.05, n=(1.0, 0.0, 0.0))], 0.01)
    out = law.step(Q, [pair(d=0.0, n=(0.0, 0.0, 0.0))], 0.01)
    assert out.terms["pairs"][0].n.tolist() == [1.0, 0.0, 0.0]
    assert out.pdot[0] > 0.0 and out.terms["pairs"][0].grad @ out.qdot > 0.0
    # conventional mode ignores obstacles: a contact does not stop it
    law = ControlLaw(M, Gains())
    law.set_goal(P + [0.0, -1.0, 0.0], "conventional")
    assert np.any(law.step(Q, [pair(d=0.0, n=(0.0, 0.0, 0.0))], 0.01).qdot != 0.0)


def test_per_pair_margins_are_read_eta_and_budget_use_them():
    """A pair with a 0.3 m margin: its repulsion is pdot_max at 0.3 m (not at the common
    0.10 m), and the budget lets nothing close it below 0.3 m."""
    g = Gains(filter_tau_s=1e-9)
    law = ControlLaw(M, g)
    law.set_goal(P)
    for _ in range(300):
        out = law.step(Q, [pair(d=0.3, margin=0.3)], 0.01)
    assert float(np.linalg.norm(out.terms["pdot_task"])) == pytest.approx(g.pdot_max_m_s, rel=1e-6)
    # the goal straight through it, sliding off: the budget holds the grabber at 0.3 m
    from clearance.controller.law import Features

    law = ControlLaw(M, g, features=Features().with_(sliding=False))
    law.set_goal(P + [-2.0, 0.0, 0.0])
    for _ in range(50):
        out = law.step(Q, [pair(d=0.3, margin=0.3)], 0.01)
        assert out.terms["pairs"][0].grad @ out.qdot >= -1e-12


@pytest.mark.parametrize("value", [math.nan, -0.1, math.inf, "fast", True])
def test_an_obstacle_speed_that_is_not_a_finite_number_at_least_zero_is_untrusted(value):
    bad = pair()
    bad.obstacle_speed_m_s = value
    with pytest.raises(UntrustedDistance, match=r"pair \(grabber, environment\): obstacle_speed_m_s"):
        check_pair(bad, seen_range_m=0.6)
    with pytest.raises(UntrustedDistance):
        stepping_law().step(Q, [bad], 0.01)


def test_an_obstacle_speed_absent_or_null_is_a_static_cloud_and_a_given_one_is_carried():
    assert check_pair(pair(), seen_range_m=0.6).obstacle_speed_m_s == 0.0  # an older server: no field
    p = pair()
    p.obstacle_speed_m_s = None
    assert check_pair(p, seen_range_m=0.6).obstacle_speed_m_s == 0.0
    p.obstacle_speed_m_s = 1.6
    assert check_pair(p, seen_range_m=0.6).obstacle_speed_m_s == 1.6
    clear = pair(d=math.inf, lower=0.6)
    clear.obstacle_speed_m_s = 0.5
    assert check_pair(clear, seen_range_m=0.6).obstacle_speed_m_s == 0.5
    # the law reads a pair in its canonical order with its bound, either order named
    for given in (p, pair(a="environment", b="grabber", n=(-1.0, 0.0, 0.0), pa=P - 0.3 * np.array([1.0, 0, 0]),
                          pb=P)):
        given.obstacle_speed_m_s = 1.6
        out = stepping_law().step(Q, [given], 0.01)
        assert out.terms["pairs"][0].view.key == ("grabber", "environment")
        assert out.terms["pairs"][0].view.obstacle_speed_m_s == 1.6
