"""The one law on a 7-DOF URDF arm, over random configurations: the null space, self pairs, modes, the pose task.

The arm is the project's iiwa 14 (server/scenes/iiwa14), its TCP the tool's tip,
so the position task leaves 4 redundant joints. Pairs are made up per case:
body points on random links against world points, and self pairs between two
links, at distances inside the law's influence.
"""
from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.arm import TASK_POSE, ArmKinematics
from clearance.controller.law import ControlLaw, Features, Gains, NoSafeCommand, solve_tcp_ik
from clearance.controller.robot import distance_gradient
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

HERE = os.path.dirname(__file__)
IIWA14 = os.path.normpath(os.path.join(HERE, "..", "..", "server", "scenes", "iiwa14", "iiwa14.urdf"))
TREE = KinematicTree.from_robot(load_urdf(IIWA14), name="iiwa")
ARM = ArmKinematics(TREE, "iiwa_tool", (0.0, 0.0, 0.10), a_max=[3.0] * 7)
BODY = ("iiwa_link_2", "iiwa_link_3", "iiwa_link_4", "iiwa_link_5", "iiwa_link_6")
GAINS = Gains(rho_0_m=0.25, filter_tau_s=1e-9, lambda_max_m=0.02, eps_m=0.04)


def pair(a, b, d, point_a, n, margin=0.05, point_b=None):
    pa, n = np.asarray(point_a, float), np.asarray(n, float)
    pb = pa - d * n if point_b is None else np.asarray(point_b, float)
    return SimpleNamespace(a=a, b=b, distance_m=d, lower_bound_m=d, point_a_world=pa, point_b_world=pb,
                           direction_world=n, margin_m=margin)


def random_q(rng, arm=ARM):
    # away from the limits by 10 %: the limit push is not what these tests are about
    span = arm.upper - arm.lower
    return arm.lower + 0.1 * span + rng.random(arm.dof) * 0.8 * span


def unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def link_point(q, link, rng, scale=0.06):
    T = ARM.link_poses(q)[link]
    return T[:3, :3] @ (rng.normal(scale=scale, size=3) + [0, 0, 0.1]) + T[:3, 3]


def self_pair(q, a, b, rng):
    """A pair between body-fixed points of links a and b, its distance and direction from them."""
    pa, pb = link_point(q, a, rng), link_point(q, b, rng)
    d = float(np.linalg.norm(pa - pb))
    return pair(a, b, d, pa, (pa - pb) / d, margin=0.03, point_b=pb)


def one_step(q, pairs, *, features=None, mode="avoid", arm=ARM, gains=GAINS):
    law = ControlLaw(arm, gains, features=features)
    law.set_goal(arm.tcp_position(q), mode)
    return law, law.step(q, pairs, 0.01)


def test_body_avoidance_moves_the_tcp_by_less_than_1e9_m_per_step():
    """The null-space property in the linearisation: J_G z_body dt < 1e-9 m, every random case, body and
    self pairs alike; and the body term moves the joints (it is not zero)."""
    rng = np.random.default_rng(11)
    worst, moved = 0.0, 0
    for _ in range(1000):
        q = random_q(rng)
        pairs = []
        for _ in range(rng.integers(1, 4)):
            if rng.random() < 0.3:
                a, b = rng.choice(BODY, size=2, replace=False)
                pairs.append(self_pair(q, a, b, rng))
            else:
                a = str(rng.choice(BODY))
                pairs.append(pair(a, "environment", rng.uniform(0.04, 0.2), link_point(q, a, rng), unit(rng)))
        pairs = [p for p in pairs if p.distance_m < GAINS.rho_0_m]
        if not pairs:
            continue
        law, out = one_step(q, pairs)
        z = out.terms["z_body"]
        J = ARM.frames(q).tcp_jacobian()
        worst = max(worst, float(np.linalg.norm(J @ z)) * 0.01)
        moved += float(np.linalg.norm(z)) > 1e-6
    assert worst < 1e-9, worst
    assert moved > 500


def test_a_self_pair_is_pushed_apart_through_both_links_jacobians():
    """A lone self pair: the body term grows the distance between the two body-fixed points (finite
    differences of the true distance, both points moving with their links), and the gradient the law
    uses is the relative one: n^T (J_a - J_b)."""
    rng = np.random.default_rng(12)
    checked = 0
    for _ in range(800):
        q = random_q(rng)
        a, b = rng.choice(BODY, size=2, replace=False)
        Ta, Tb = ARM.link_poses(q)[a], ARM.link_poses(q)[b]
        la, lb = rng.normal(scale=0.05, size=3), rng.normal(scale=0.05, size=3)
        pa, pb = Ta[:3, :3] @ la + Ta[:3, 3], Tb[:3, :3] @ lb + Tb[:3, 3]
        d = float(np.linalg.norm(pa - pb))
        if not 0.02 < d < GAINS.rho_0_m:
            continue
        n = (pa - pb) / d
        _, out = one_step(q, [pair(a, b, d, pa, n, margin=0.03, point_b=pb)])
        z = out.terms["z_body"]
        g = distance_gradient(ARM.frames(q), ARM.links, a, b, pa, pb, n)
        np.testing.assert_allclose(out.terms["pairs"][0].grad, g, atol=1e-12)

        def dist(qq):
            P = ARM.link_poses(qq)
            return float(np.linalg.norm(P[a][:3, :3] @ la + P[a][:3, 3] - P[b][:3, :3] @ lb - P[b][:3, 3]))

        eps = 1e-6
        rate = (dist(q + eps * z) - dist(q - eps * z)) / (2 * eps)
        assert rate >= -1e-9, (a, b, rate)
        if float(np.linalg.norm(z)) > 1e-6:
            assert rate > 0.0
            checked += 1
    assert checked > 100


def test_every_mode_gives_a_finite_command_on_the_arm():
    rng = np.random.default_rng(13)
    counts = {m: 0 for m in ("avoid", "paper", "cbf", "conventional")}
    for _ in range(150):
        q = random_q(rng)
        p = ARM.tcp_position(q)
        goal = p + rng.uniform(-0.2, 0.2, 3)
        if np.linalg.norm(goal - ARM.reach_anchor_world) > 0.95 * ARM.reach_m:
            continue
        a = str(rng.choice(BODY))
        pairs = [pair(a, "environment", rng.uniform(0.06, 0.24), link_point(q, a, rng), unit(rng)),
                 pair("iiwa_tool", "environment", rng.uniform(0.06, 0.24), p, unit(rng)),
                 self_pair(q, "iiwa_link_2", "iiwa_link_6", rng)]
        pairs = [x for x in pairs if x.distance_m < GAINS.rho_0_m]
        for mode in counts:
            law = ControlLaw(ARM, GAINS)
            law.set_goal(goal, mode)
            try:
                out = law.step(q, pairs, 0.01)
            except NoSafeCommand:
                assert mode == "cbf"  # the filter may find no safe command: a protective stop, never a bad one
                continue
            assert out.qdot.shape == (7,) and np.all(np.isfinite(out.qdot))
            assert np.all(np.abs(out.qdot) <= ARM.v_max * (1 + 1e-9) + (mode == "paper") * 1e9)
            counts[mode] += 1
    assert min(counts.values()) > 80, counts


def test_the_arm_end_effector_pairs_are_the_links_rigid_with_the_tcp():
    law = ControlLaw(ARM, GAINS)
    assert law.ee_links == frozenset({"iiwa_link_7", "iiwa_link_ee", "iiwa_tool"})
    assert law.W.tolist() == [1.0] * 7 and law.q_centre.tolist() == pytest.approx([0.0] * 7)


def test_a_goal_out_of_reach_is_refused_and_the_law_holds_still():
    law = ControlLaw(ARM, GAINS)
    with pytest.raises(ValueError, match="outside the workspace"):
        law.set_goal([2.0, 0.0, 0.3])
    assert law.goal is None
    q = random_q(np.random.default_rng(14))
    out = law.step(q, [], 0.01)
    assert out.state == "idle" and not np.any(out.qdot)


def test_ik_and_the_position_task_on_the_arm():
    q0 = np.radians([0, 30, 0, -80, 0, 70, 0])
    target = np.array([0.55, 0.3, 0.25])
    q = solve_tcp_ik(ARM, target, q0, GAINS)
    np.testing.assert_allclose(ARM.tcp_position(q), target, atol=1e-6)
    law = ControlLaw(ARM, GAINS)
    law.set_goal(target + [0.0, -0.1, 0.0], "conventional")
    out = law.step(q, [], 0.01)
    v = ARM.frames(q).tcp_jacobian() @ out.qdot
    assert v[1] < 0 and abs(v[0]) < 1e-3 * abs(v[1]) and abs(v[2]) < 1e-3 * abs(v[1])


def test_the_pose_task_holds_the_orientation_while_the_position_moves():
    arm = ArmKinematics(TREE, "iiwa_tool", (0.0, 0.0, 0.10), task=TASK_POSE, a_max=[3.0] * 7)
    rng = np.random.default_rng(15)
    for _ in range(50):
        q = random_q(rng, arm)
        law = ControlLaw(arm, GAINS)
        p = arm.tcp_position(q)
        law.set_goal(p + [0.05, 0.0, 0.0], "avoid")
        out = law.step(q, [], 0.01)
        fr = arm.frames(q)
        assert out.terms["J_task"].shape == (6, 7) and out.terms["N"].shape == (7, 7)
        w = fr.angular_jacobian() @ out.qdot
        v = fr.tcp_jacobian() @ out.qdot
        if np.linalg.svd(out.terms["J_task"], compute_uv=False)[-1] > 0.1:  # away from singularities
            assert np.linalg.norm(w) < 1e-6 * max(1.0, np.linalg.norm(v)), (w, v)
            assert v[0] > 0
        # the posture term lives in the one remaining dimension of the null space
        assert np.linalg.matrix_rank(out.terms["N"], tol=1e-6) == 1


def test_the_pose_task_turns_towards_a_goal_orientation():
    arm = ArmKinematics(TREE, "iiwa_tool", (0.0, 0.0, 0.10), task=TASK_POSE, a_max=[3.0] * 7)
    q = np.radians([10, 40, -10, -70, 10, 60, 20])
    fr = arm.frames(q)
    a = 0.1
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    law = ControlLaw(arm, Gains(filter_tau_s=1e-9, k_w=0.8, w_max_rad_s=1.0, lambda_max_m=0.0))
    law.set_goal(fr.p_tcp, "conventional", R_goal_world=Rz @ fr.R_tcp)
    for _ in range(100):  # at the same joints: the acceleration limit lets the command grow to the task's
        out = law.step(q, [], 0.01)
    w = fr.angular_jacobian() @ out.qdot
    np.testing.assert_allclose(w, [0.0, 0.0, 0.8 * a], atol=1e-6)


def test_paper_mode_uses_the_relative_jacobian_for_a_self_pair():
    """The paper's body term, for a pair of two links: J~+ of J_a - J_b (a pair with a world point is unchanged)."""
    rng = np.random.default_rng(16)
    q = random_q(rng)
    p = self_pair(q, "iiwa_link_3", "iiwa_link_6", rng)
    if p.distance_m >= GAINS.rho_0_m:
        p = pair("iiwa_link_3", "iiwa_link_6", 0.1, p.point_a_world, p.direction_world, 0.03,
                 p.point_a_world - 0.1 * p.direction_world)
    _, out = one_step(q, [p], features=Features.paper())
    z = out.terms["z_body"]
    fr = ARM.frames(q)
    J_rel = fr.point_jacobian(p.a, p.point_a_world) - fr.point_jacobian(p.b, p.point_b_world)
    from clearance.controller.linalg import damped_pinv

    N = out.terms["N"]
    # the paper's law: one safety distance for every pair (Gains.safety_m), no filter
    eta = GAINS.eta_at(GAINS.safety_m, body=True)
    vf = out.terms["pairs"][0].n * eta * (1 / p.distance_m - 1 / GAINS.rho_0_m) / p.distance_m**2
    np.testing.assert_allclose(z, N @ damped_pinv(J_rel, GAINS.lambda_max_m, GAINS.eps_m) @ vf, atol=1e-9)


@pytest.mark.parametrize("mode", ["avoid", "paper"])
def test_a_pair_is_unordered_for_the_law(mode):
    """Either order of a pair gives the same command, over random configurations: an end-effector
    link against the base (which no joint moves) is an end-effector pair, its repulsion at the TCP,
    whichever side names it (the generated self pairs name it second: (link_0, tool)); against a
    link the joints move, a body pair either way."""
    rng = np.random.default_rng(14)
    seen_ee = 0
    for k in range(400):
        q = random_q(rng)
        a = "iiwa_link_0" if k % 2 else str(rng.choice(["iiwa_link_1", "iiwa_link_3", "iiwa_link_5"]))
        b = str(rng.choice(["iiwa_link_7", "iiwa_tool"]))
        if a == "iiwa_link_0":  # the base is never that near in random configurations: a point 3-20 cm from the tip
            tip = ARM.tcp_position(q)
            pa = tip + rng.uniform(0.03, 0.2) * unit(rng)
            d = float(np.linalg.norm(pa - tip))
            p = pair(a, b, d, pa, (pa - tip) / d, margin=0.03, point_b=tip)
        else:
            p = self_pair(q, a, b, rng)
        if not 0.01 < p.distance_m < 0.24:
            continue
        mirrored = pair(b, a, p.distance_m, p.point_b_world, -np.asarray(p.direction_world), margin=p.margin_m,
                        point_b=p.point_a_world)
        law_ab, law_ba = ControlLaw(ARM, GAINS), ControlLaw(ARM, GAINS)
        goal = ARM.tcp_position(q) + [0.05, 0.0, -0.05]
        try:
            law_ab.set_goal(goal, mode)
        except ValueError:  # out of reach from this configuration
            continue
        law_ba.set_goal(goal, mode)
        try:
            out_ab = law_ab.step(q, [p], 0.01)
        except NoSafeCommand:
            with pytest.raises(NoSafeCommand):
                law_ba.step(q, [mirrored], 0.01)
            continue
        out_ba = law_ba.step(q, [mirrored], 0.01)
        np.testing.assert_allclose(out_ab.qdot, out_ba.qdot, atol=1e-12)
        if mode == "paper":  # the plain sum (6): only an end-effector pair's repulsion is at the TCP
            ee = np.linalg.norm(out_ab.terms["ee_sum"]) > 0.0
            assert ee == (a == "iiwa_link_0"), (a, b)
            seen_ee += ee
    if mode == "paper":
        assert seen_ee >= 3
