"""The self pairs' influence distance (Gains.rho_0_self_m), over random configurations and answers.

With rho_0_self_m set, a self pair (both sides links of the controlled robot) farther than it adds
nothing; a clear self pair needs to be proven beyond rho_0_self_m only, every other pair beyond
rho_0_m (controller.trust, controller.late_answer); unset, the law is the one before, bit for bit
(the law of the branch point, read from git, is the oracle).
"""
from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.arm import ArmKinematics
from clearance.controller.late_answer import late_views
from clearance.controller.law import ControlLaw, Features, Gains, UntrustedDistance, arm_gains, pair_influence_m
from clearance.controller.trust import check_pair, check_pairs
from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

HERE = os.path.dirname(__file__)
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
IIWA14 = os.path.join(ROOT, "server", "scenes", "iiwa14", "iiwa14.urdf")
ARM = ArmKinematics(KinematicTree.from_robot(load_urdf(IIWA14), name="iiwa"), "iiwa_tool", (0.0, 0.0, 0.10),
                    a_max=[3.0] * 7)
ARM_LINKS = ("iiwa_link_0", "iiwa_link_2", "iiwa_link_3", "iiwa_link_4", "iiwa_link_5", "iiwa_link_6",
             "iiwa_link_7", "iiwa_tool")
#: the shipped arm scene's law settings (server/scenes/iiwa_table.toml), without and with rho_0_self_m
ARM_GAINS = dict(rho_0_m=0.25, tcp_acc_max_m_s2=0.8, brake_m_s2=0.8, via_rise_m=0.25, lambda_max_m=0.02,
                 eps_m=0.04, slide_full_m=0.08, slide_start_m=0.25, actuator_lag_s=0.015)
RHO_SELF = 0.1
MODES = ("avoid", "paper", "cbf", "conventional")


def _pair(a, b, d, pa, n, margin, pb=None, lb=None):
    pa, n = np.asarray(pa, float), np.asarray(n, float)
    pb = pa - d * n if pb is None else np.asarray(pb, float)
    if math.isinf(d):
        pa = pb = n = np.full(3, math.nan)
    return SimpleNamespace(a=a, b=b, distance_m=d, lower_bound_m=d if lb is None else lb, point_a_world=pa,
                           point_b_world=pb, direction_world=n, margin_m=margin)


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _arm_q(rng):
    span = ARM.upper - ARM.lower
    return ARM.lower + 0.1 * span + rng.random(ARM.dof) * 0.8 * span


def _arm_goal(q, rng, scale):
    """A TCP goal near the TCP at q, within the arm's reach."""
    v = rng.normal(scale=scale, size=3)
    while True:
        try:
            ARM.check_goal(ARM.tcp_position(q) + v)
            return ARM.tcp_position(q) + v
        except ValueError:
            v = 0.5 * v


def _point(poses, link, rng, scale=0.06):
    T = poses[link]
    return T[:3, :3] @ (rng.normal(scale=scale, size=3) + [0, 0, 0.1]) + T[:3, 3]


def _self_pair(q, a, b, rng, d=None):
    """A self pair between a point of link a and one of link b; at distance d along a random direction
    from a's point when given, else the true distance of the two points."""
    P = ARM.link_poses(q)
    pa = _point(P, a, rng)
    if d is None:
        pb = _point(P, b, rng)
        d = float(np.linalg.norm(pa - pb))
        return _pair(a, b, d, pa, (pa - pb) / d, 0.03, pb)
    return _pair(a, b, d, pa, _unit(rng), 0.03)


def _arm_answer(q, rng, *, rho_0, clear_lb):
    """A random answer: env pairs (links against 'table') and self pairs, some clear (proven beyond clear_lb)."""
    P = ARM.link_poses(q)
    out = []
    for link in rng.choice(ARM_LINKS[1:], size=3, replace=False):
        d = math.inf if rng.random() < 0.3 else float(rng.uniform(0.0, 1.3 * rho_0))
        out.append(_pair(str(link), "table", d, _point(P, str(link), rng), _unit(rng), 0.05, lb=clear_lb))
    for _ in range(2):
        a, b = (str(x) for x in rng.choice(ARM_LINKS, size=2, replace=False))
        d = math.inf if rng.random() < 0.3 else float(rng.uniform(0.0, 1.3 * rho_0))
        out.append(_pair(a, b, d, _point(P, a, rng), _unit(rng), 0.03, lb=clear_lb))
    return out


def _crane_answer(q, rng, *, rho_0, clear_lb):
    P = link_poses(DEFAULT_CRANE, q)
    out = []
    for a, b, m in (("grabber", "environment", 0.1), ("boom", "environment", 0.1), ("jib", "environment", 0.1),
                    ("telescope", "environment", 0.1), ("grabber", "column", 0.05), ("grabber", "boom", 0.05)):
        d = math.inf if rng.random() < 0.3 else float(rng.uniform(0.0, 1.3 * rho_0))
        T = P[a]
        out.append(_pair(a, b, d, T[:3, :3] @ rng.normal(scale=0.3, size=3) + T[:3, 3], _unit(rng), m, lb=clear_lb))
    return out


# ------------------------------------------------------------------ None: rho_0_m for every pair, bit for bit
def _episode(make_law, model, q0, answers, goal, mode):
    """qdot of each step (or the exception's type) for one law over one sequence of answers."""
    law = make_law()
    law.set_goal(goal, mode)
    q, out = np.array(q0, float), []
    for pairs in answers:
        try:
            r = law.step(q, pairs, 0.01)
        except Exception as exc:  # an untrusted answer, no safe command: compared by type
            out.append(type(exc).__name__)
            law.reset()
            law.hold()
            continue
        out.append(r.qdot.copy())
        q = np.clip(q + 0.01 * r.qdot, law.lower, law.upper)
    return out


@pytest.mark.parametrize("robot", ["arm", "crane"])
def test_without_rho_0_self_every_pair_has_rho_0_bit_for_bit(robot):
    """Unset, rho_0_self_m is rho_0_m for every pair: the law with rho_0_self_m = rho_0_m gives the very same
    commands and stops, every mode, over random answers."""
    rng = np.random.default_rng(120 if robot == "arm" else 121)
    compared = {"commands": 0, "stops": 0}
    for k in range(24 if robot == "arm" else 30):
        mode = MODES[k % len(MODES)]
        if robot == "arm":
            model, gains, q0 = ARM, dict(ARM_GAINS), _arm_q(rng)
            goal = _arm_goal(q0, rng, 0.15)
            answer = _arm_answer
        else:
            model, gains = DEFAULT_CRANE, {}
            q0 = DEFAULT_CRANE.lower + rng.random(4) * (DEFAULT_CRANE.upper - DEFAULT_CRANE.lower)
            from clearance.server.model.kinematics import tcp_position

            goal = tcp_position(DEFAULT_CRANE, q0) + rng.normal(scale=0.5, size=3)
            answer = _crane_answer
        rho_0 = gains.get("rho_0_m", Gains().rho_0_m)
        # mostly answers the law trusts; now and then a clear pair proven short of rho_0 (a stop in both)
        answers = [answer(q0, rng, rho_0=rho_0, clear_lb=rho_0 if rng.random() < 0.9 else 0.8 * rho_0)
                   for _ in range(12)]
        new = _episode(lambda: ControlLaw(model, Gains(**gains)), model, q0, answers, goal, mode)
        old = _episode(lambda: ControlLaw(model, Gains(**gains, rho_0_self_m=rho_0)), model, q0, answers, goal, mode)
        assert len(new) == len(old)
        for a, b in zip(new, old):
            if isinstance(b, str):
                assert a == b
                compared["stops"] += 1
            else:
                assert not isinstance(a, str) and np.array_equal(a, b), (mode, a, b)  # the very same floats
                compared["commands"] += 1
    assert compared["commands"] > 150 and compared["stops"] > 0, compared


# ------------------------------------------------------------------ a self pair beyond rho_0_self adds nothing
def test_a_self_pair_beyond_rho_0_self_adds_nothing_and_within_it_repels():
    """Over random configurations: a self pair at rho_0_self < d <= rho_0 gives the very command the law gives
    when that pair is clear (budget off: it only ever slows, and sees every distance the server reports);
    with rho_0_self_m unset the same pair does push (the property is not vacuous); within rho_0_self it pushes."""
    rng = np.random.default_rng(122)
    gains_self = Gains(**ARM_GAINS, rho_0_self_m=RHO_SELF, filter_tau_s=1e-9)
    gains_none = Gains(**ARM_GAINS, filter_tau_s=1e-9)
    features = Features().with_(budget=False)
    counts = {"beyond": 0, "differs_without": 0, "within_pushes": 0}
    for _ in range(300):
        q = _arm_q(rng)
        a, b = (str(x) for x in rng.choice(ARM_LINKS, size=2, replace=False))
        goal = _arm_goal(q, rng, 0.1)
        env = [_pair("iiwa_link_4", "table", float(rng.uniform(0.06, 0.3)), _point(ARM.link_poses(q), "iiwa_link_4",
                                                                                    rng), _unit(rng), 0.05)]
        d = float(rng.uniform(RHO_SELF * 1.0001, ARM_GAINS["rho_0_m"]))
        far = _self_pair(q, a, b, rng, d)
        clear = _pair(a, b, math.inf, far.point_a_world, far.direction_world, 0.03, lb=RHO_SELF)

        def step(gains, pairs):
            law = ControlLaw(ARM, gains, features=features)
            law.set_goal(goal)
            return law.step(q, pairs, 0.01)

        with_far, with_clear = step(gains_self, env + [far]), step(gains_self, env + [clear])
        assert np.array_equal(with_far.qdot, with_clear.qdot)
        assert np.array_equal(with_far.terms["ee_sum"], with_clear.terms["ee_sum"])
        assert np.array_equal(with_far.terms["z_body"], with_clear.terms["z_body"])
        counts["beyond"] += 1
        old = step(gains_none, env + [far]).qdot
        counts["differs_without"] += not np.allclose(old, with_clear.qdot, atol=1e-12)
        near = _self_pair(q, a, b, rng, float(rng.uniform(0.035, 0.9 * RHO_SELF)))
        pushed = step(gains_self, env + [near])
        counts["within_pushes"] += not np.allclose(pushed.qdot, with_clear.qdot, atol=1e-12)
    assert counts["differs_without"] > 200 and counts["within_pushes"] > 200, counts


def test_a_self_pair_s_eta_is_sized_at_its_safety_distance_below_its_own_influence():
    """eta_at with a pair's influence distance: |pdot_O| at the safety distance is gain * pdot_max, as for any pair."""
    from clearance.controller.fields import khatib_magnitude

    g = Gains(**ARM_GAINS, rho_0_self_m=RHO_SELF)
    for safe in (0.01, 0.03, 0.05, 0.08):
        eta = g.eta_at(safe, True, RHO_SELF)
        assert khatib_magnitude(safe, eta, RHO_SELF) == pytest.approx(g.eta_body_gain * g.pdot_max_m_s, rel=1e-12)
    assert g.eta_at(0.03) == Gains(**ARM_GAINS).eta_at(0.03)  # the common one: unchanged


# ------------------------------------------------------------------ trust: proven beyond each pair's influence
def test_a_clear_self_pair_needs_rho_0_self_a_clear_world_pair_rho_0():
    rng = np.random.default_rng(123)
    law = ControlLaw(ARM, Gains(**ARM_GAINS, rho_0_self_m=RHO_SELF))
    influence = law.influence_m
    n = 0
    for _ in range(200):
        q = _arm_q(rng)
        law.set_goal(ARM.tcp_position(q))
        lb = float(rng.uniform(RHO_SELF, ARM_GAINS["rho_0_m"] * 0.999))
        a, b = (str(x) for x in rng.choice(ARM_LINKS, size=2, replace=False))
        self_clear = _pair(a, b, math.inf, None, None, 0.03, pb=np.zeros(3), lb=lb)
        world_clear = _pair(a, "table", math.inf, None, None, 0.05, pb=np.zeros(3), lb=lb)
        assert influence(a, b) == RHO_SELF and influence(a, "table") == ARM_GAINS["rho_0_m"]
        check_pair(self_clear, seen_range_m=influence)  # trusted
        out = law.step(q, [self_clear], 0.01)
        assert np.all(np.isfinite(out.qdot))
        with pytest.raises(UntrustedDistance, match=r"influence distance 0.25 m for this pair"):
            check_pairs([self_clear, world_clear], seen_range_m=influence)
        with pytest.raises(UntrustedDistance):
            law.step(q, [self_clear, world_clear], 0.01)  # the loop's protective stop
        short = _pair(a, b, math.inf, None, None, 0.03, pb=np.zeros(3), lb=float(rng.uniform(0.0, RHO_SELF * 0.999)))
        with pytest.raises(UntrustedDistance, match=r"influence distance 0.1 m"):
            law.step(q, [short], 0.01)
        # the one-number form, as before: every pair against it
        with pytest.raises(UntrustedDistance):
            check_pair(self_clear, seen_range_m=ARM_GAINS["rho_0_m"])
        n += 1
    assert n == 200


def test_late_answers_reduce_a_clear_self_pair_from_rho_0_self():
    """late_views: a clear pair counts as at its influence distance less the motion; a self pair's is
    rho_0_self, so a reserve that a world pair survives can stop on a clear self pair."""
    law = ControlLaw(ARM, Gains(**ARM_GAINS, rho_0_self_m=RHO_SELF))
    views = check_pairs([_pair("iiwa_link_2", "iiwa_link_6", math.inf, None, None, 0.03, pb=np.zeros(3), lb=0.1),
                         _pair("iiwa_link_4", "table", math.inf, None, None, 0.05, pb=np.zeros(3), lb=0.25)],
                        seen_range_m=law.influence_m)
    links = law.kin.links
    ok, worst = late_views(views, {"iiwa_link_2": 0.02, "iiwa_link_6": 0.02, "iiwa_link_4": 0.1}, links=links,
                           seen_range_m=law.influence_m, what="late")
    assert worst == pytest.approx(0.1) and [math.isinf(v.distance_m) for v in ok] == [True, True]
    with pytest.raises(UntrustedDistance, match=r"pair \(iiwa_link_2, iiwa_link_6\) clear, less 0.080 m"):
        late_views(views, {"iiwa_link_2": 0.04, "iiwa_link_6": 0.04, "iiwa_link_4": 0.0}, links=links,
                   seen_range_m=law.influence_m, what="late")
    # the one-number form (rho_0 for all) is as before
    late_views(views, {"iiwa_link_2": 0.04, "iiwa_link_6": 0.04, "iiwa_link_4": 0.0}, links=links,
               seen_range_m=0.25, what="late")


# ------------------------------------------------------------------ the gain's checks
def test_rho_0_self_must_be_within_0_and_rho_0():
    for bad in (0.0, -0.1, 0.3, math.nan, "0.1", True):
        with pytest.raises(ValueError, match=r"rho_0_self_m: expected 0 < rho_0_self_m <= rho_0_m = 0.25 m"):
            Gains(rho_0_m=0.25, rho_0_self_m=bad)
    assert Gains(rho_0_m=0.25, rho_0_self_m=0.25).rho_0_self_m == 0.25
    g = Gains(rho_0_m=0.25)
    assert pair_influence_m(g, ARM.links, "iiwa_link_2", "iiwa_link_6") == 0.25  # None: rho_0 for every pair


def _scene_with(tmp_path, old, new):
    from clearance.server.scene import scene_table

    src = os.path.join(ROOT, "server", "scenes", "iiwa_table.toml")
    text = open(src).read()
    assert old in text, old
    p = tmp_path / "iiwa_table.toml"
    p.write_text(text.replace(old, new, 1).replace('urdf = "iiwa14/iiwa14.urdf"',
                                                    f'urdf = "{os.path.dirname(src)}/iiwa14/iiwa14.urdf"'))
    return scene_table(str(p)), str(p)


@pytest.mark.parametrize("old, new, match", [
    ("rho_0_self_m = 0.1,", "rho_0_self_m = 0.3,",
     r"control.iiwa.gains.rho_0_self_m: expected 0 < rho_0_self_m <= rho_0_m = 0.25 m .*got 0.3"),
    ("rho_0_self_m = 0.1,", "rho_0_self_m = 0.1, rho_zero = 1,", r"control.iiwa.gains: .*rho_zero"),
    ("self_range_m = 0.1 ", "self_range_m = 0.08 ",
     r"robots.iiwa.self_range_m: expected >= the law's influence distance 0.1 m \(control.iiwa.gains.rho_0_self_m\)"),
    ("rho_0_self_m = 0.1,", "",
     r"robots.iiwa.self_range_m: expected >= the law's influence distance 0.25 m \(control.iiwa.gains.rho_0_m\)"),
    ("range_m = 0.3 ", "range_m = 0.2 ", r"range_m: expected >= the law's influence distance 0.25 m"),
])
def test_the_arm_scene_refuses_gains_and_ranges_that_do_not_fit(tmp_path, old, new, match):
    """arm_gains (what `clearance control` and the demo build the law's Gains with) refuses them, naming the field."""
    from clearance.controller.arm_scene import load_arm

    table, path = _scene_with(tmp_path, old, new)
    setup = load_arm(table, "iiwa", path)
    with pytest.raises(InvalidInput, match=match):
        arm_gains(setup)


def test_the_shipped_arm_scene_s_ranges_cover_the_law():
    from clearance.controller.arm_scene import load_arm, resolve_scene
    from clearance.server.scene import scene_table

    path = resolve_scene("iiwa_table")
    setup = load_arm(scene_table(path), "iiwa", path)
    g = arm_gains(setup)
    assert g.rho_0_self_m == 0.1 and g.rho_0_m == 0.25
    with pytest.raises(InvalidInput, match=r"robots.iiwa.self_range_m: expected >= the law's influence distance 0.12"):
        arm_gains(setup, {"rho_0_self_m": 0.12})  # `clearance control --gain rho_0_self_m=0.12`: checked too
    kinds = {(a, b): (a in setup.kin.links and b in setup.kin.links) for a, b, _ in setup.pairs}
    assert any(kinds.values()) and not all(kinds.values())
    for (a, b), is_self in kinds.items():
        assert setup.pair_ranges[(a, b)] == ((0.1, "robots.iiwa.self_range_m") if is_self else (0.3, "range_m"))
