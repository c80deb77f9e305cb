"""Null-space terms cannot close a near pair, over random configurations: the posture /
centring / limit-push term and the body term, on the crane (1 redundant DOF) and the 7-DOF arm (4: the
null-space rotation of its end-effector links), for any number of pairs inside their influence distance.
And closed loop: the TCP held at its goal, the centring term at work, a pair near an end-effector link and
one near a body link never come closer (the joints' own model, exact distances)."""
from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.arm import ArmKinematics
from clearance.controller.law import ControlLaw, Gains
from clearance.controller.nullspace import keep_pairs_open
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

HERE = os.path.dirname(__file__)
IIWA14 = os.path.normpath(os.path.join(HERE, "..", "..", "server", "scenes", "iiwa14", "iiwa14.urdf"))
ARM = ArmKinematics(KinematicTree.from_robot(load_urdf(IIWA14), name="iiwa"), "iiwa_tool", (0.0, 0.0, 0.10),
                    a_max=[3.0] * 7)
ARM_GAINS = Gains(rho_0_m=0.25, filter_tau_s=1e-9, lambda_max_m=0.02, eps_m=0.04)
CRANE_LINKS = ("grabber", "boom", "jib", "telescope")
ARM_LINKS = ("iiwa_link_3", "iiwa_link_4", "iiwa_link_5", "iiwa_link_6", "iiwa_link_7", "iiwa_tool")


def pair(a, d, pa, n, margin):
    return SimpleNamespace(a=a, b="environment", distance_m=d, lower_bound_m=d, point_a_world=pa,
                           point_b_world=pa - d * n, direction_world=n, margin_m=margin)


def _robot(name):
    if name == "crane":
        return DEFAULT_CRANE, Gains(filter_tau_s=1e-9), CRANE_LINKS, lambda q: link_poses(DEFAULT_CRANE, q), 0.1
    return ARM, ARM_GAINS, ARM_LINKS, ARM.link_poses, 0.05


def test_the_projection_is_the_closest_motion_that_opens_every_row():
    """keep_pairs_open (NNLS on the dual) against the primal QP solved by DAQP, random cones and wanted motions."""
    qpsolvers = pytest.importorskip("qpsolvers")
    rng = np.random.default_rng(0)
    for _ in range(300):
        n, k, m = 7, int(rng.integers(1, 5)), int(rng.integers(1, 6))
        basis = np.linalg.qr(rng.normal(size=(n, k)))[0]
        G = rng.normal(size=(m, n))
        z = basis @ rng.normal(size=k)
        got = keep_pairs_open(z, basis, G)
        assert np.all(G @ got >= -1e-12)
        np.testing.assert_allclose(basis @ (basis.T @ got), got, atol=1e-12)  # in the null space
        A = G @ basis
        y = qpsolvers.solve_qp(np.eye(k), -(basis.T @ z), -A, np.zeros(m), solver="daqp")  # min |y - B^T z|^2, A y >= 0
        np.testing.assert_allclose(got, basis @ y, atol=1e-7)


@pytest.mark.parametrize("robot", ["crane", "arm"])
def test_no_null_space_term_closes_a_near_pair(robot):
    """1 to 4 pairs inside the influence distance on random links, the TCP's goal where it is (the task at
    rest: what moves is the null space): neither the posture term nor the body term has a negative rate on
    any of them, and neither moves the TCP."""
    model, gains, links, poses, margin = _robot(robot)
    rng = np.random.default_rng(5 if robot == "crane" else 6)
    held, checked = 0, 0
    for _ in range(600):
        q = model.lower + (0.1 + 0.8 * rng.random(model.dof)) * (model.upper - model.lower)
        pairs = []
        for link in rng.choice(links, size=int(rng.integers(1, 5))):
            T = poses(q)[str(link)]
            c = T[:3, :3] @ rng.normal(scale=0.1, size=3) + T[:3, 3]
            n = rng.normal(size=3)
            pairs.append(pair(str(link), rng.uniform(margin, gains.rho_0_m), c, n / np.linalg.norm(n), margin))
        law = ControlLaw(model, gains)
        law.set_goal(law.kin.frames(q).p_tcp)
        out = law.step(q, pairs, 0.01)
        J = out.terms["J_G"]
        for term in ("z_post", "z_body"):
            z = out.terms[term]
            assert np.linalg.norm(J @ z) < 1e-9
            for c in out.terms["pairs"]:
                if c.view.distance_m < c.rho_0_m:
                    assert float(c.grad @ z) >= -1e-12, (term, c.view.key)
                    checked += 1
        held += len(out.terms["pairs"]) >= 2 and np.linalg.norm(out.terms["z_post"]) > 1e-6
    assert checked > 1000 and held > 50, (checked, held)


@pytest.mark.parametrize("robot", ["crane", "arm"])
def test_tcp_held_the_centring_term_closes_no_near_pair_in_closed_loop(robot):
    """The TCP at its goal away from the posture's centre; a point of a link at the TCP and one of a body
    link each 1.5 safety distances from an obstacle point placed where the centring motion would take them.
    Integrated on the law's commands for 2 s: the exact distances never shrink (beyond 1e-6 m)."""
    model, gains, links, poses, margin = _robot(robot)
    rng = np.random.default_rng(7 if robot == "crane" else 8)
    # the crane's grabber hangs from the TCP (the null space cannot move it): the telescope's far end, then
    ee, body = (("telescope", "boom") if robot == "crane" else ("iiwa_tool", "iiwa_link_4"))
    runs = 0
    for _ in range(25):
        q = model.lower + (0.15 + 0.7 * rng.random(model.dof)) * (model.upper - model.lower)
        law = ControlLaw(model, gains)
        law.set_goal(law.kin.frames(q).p_tcp)
        z = law.step(q, [], 0.01).terms["z_post"]
        if np.linalg.norm(z) < 1e-3:
            continue
        fr = law.kin.frames(q)
        local, obst = {}, {}
        for link in (ee, body):
            T = poses(q)[link]
            c = T[:3, 3] + T[:3, :3] @ rng.normal(scale=0.05, size=3)
            u = fr.point_jacobian(link, c) @ z  # where the centring takes this point
            if np.linalg.norm(u) < 1e-4:
                break
            local[link] = T[:3, :3].T @ (c - T[:3, 3])
            obst[link] = c + 1.5 * margin * u / np.linalg.norm(u)
        if len(local) < 2:
            continue
        runs += 1
        law = ControlLaw(model, gains)
        law.set_goal(fr.p_tcp)
        d0 = None
        for _ in range(200):
            P = poses(q)
            pts = {k: P[k][:3, :3] @ local[k] + P[k][:3, 3] for k in local}
            d = {k: float(np.linalg.norm(pts[k] - obst[k])) for k in local}
            d0 = d0 or d
            assert all(d[k] >= d0[k] - 1e-6 for k in d), (d0, d)
            ps = [pair(k, d[k], pts[k], (pts[k] - obst[k]) / d[k], margin) for k in local]
            q = np.clip(q + 0.01 * law.step(q, ps, 0.01).qdot, model.lower, model.upper)
    assert runs >= 8, runs
