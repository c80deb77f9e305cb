"""Limits on what goes out: in every mode (but the paper's equations as written, the
baseline: test_law_properties.test_paper_mode_is_the_equations_as_written), and with no goal, the final command is within
the joint speed limits and its change within the joint and TCP acceleration limits of the previous command,
over random configurations, previous commands and pairs (static and moving), on the crane and the arm."""
from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.arm import ArmKinematics
from clearance.controller.law import MODES, ControlLaw, Gains
from clearance.server.model.kinematics import DEFAULT_CRANE
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

HERE = os.path.dirname(__file__)
IIWA14 = os.path.normpath(os.path.join(HERE, "..", "..", "server", "scenes", "iiwa14", "iiwa14.urdf"))
ARM = ArmKinematics(KinematicTree.from_robot(load_urdf(IIWA14), name="iiwa"), "iiwa_tool", (0.0, 0.0, 0.10),
                    a_max=[3.0] * 7)
LIMITED = tuple(m for m in MODES if m != "paper")
ROBOTS = {"crane": (DEFAULT_CRANE, Gains(), ("grabber", "boom", "jib", "telescope"), 0.1),
          "arm": (ARM, Gains(rho_0_m=0.25, tcp_acc_max_m_s2=0.8, brake_m_s2=0.8), ("iiwa_link_4", "iiwa_link_6",
                                                                                   "iiwa_tool"), 0.05)}


@pytest.mark.parametrize("robot", list(ROBOTS))
def test_the_final_command_is_within_the_speed_and_acceleration_limits_in_every_mode(robot):
    model, gains, links, margin = ROBOTS[robot]
    rng = np.random.default_rng(31 if robot == "crane" else 32)
    law0 = ControlLaw(model, gains)
    v_max, a_max = law0.v_max, law0.a_max
    counts = {}
    for k in range(800):
        mode = (*LIMITED, None)[k % (len(LIMITED) + 1)]
        q = law0.lower + rng.random(law0.kin.dof) * (law0.upper - law0.lower)
        law = ControlLaw(model, gains)
        fr = law.kin.frames(q)
        goal = None if mode is None else fr.p_tcp + rng.normal(scale=0.8 if robot == "crane" else 0.15, size=3)
        try:
            law.set_goal(goal, mode or "avoid")
        except ValueError:  # out of reach: refused (test_arm_law), another case
            continue
        prev = rng.uniform(-1.0, 1.0, size=law.kin.dof) * v_max
        law._qdot_prev = prev.copy()
        pairs = []
        for link in rng.choice(links, size=int(rng.integers(0, 4))):
            T = law.kin.link_poses(q)[str(link)]
            c = T[:3, :3] @ rng.normal(scale=0.1, size=3) + T[:3, 3]
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            d = rng.uniform(0.3 * margin, gains.rho_0_m)
            pairs.append(SimpleNamespace(a=str(link), b="environment", distance_m=d, lower_bound_m=d,
                                         point_a_world=c, point_b_world=c - d * n, direction_world=n,
                                         margin_m=margin, obstacle_speed_m_s=float(rng.choice([0.0, 0.2, 0.6]))))
        out = law.step(q, pairs, 0.01)
        dq = out.qdot - prev
        assert np.all(np.abs(out.qdot) <= v_max + 1e-9), (mode, out.qdot)
        assert np.all(np.abs(dq) <= a_max * 0.01 + 1e-9), (mode, dq / (a_max * 0.01))
        assert np.linalg.norm(fr.tcp_jacobian() @ dq) <= gains.tcp_acc_max_m_s2 * 0.01 + 1e-9, mode
        counts[(mode, out.state)] = counts.get((mode, out.state), 0) + 1
    assert all(any(m == mode for m, _ in counts) for mode in (*LIMITED, None)), counts
