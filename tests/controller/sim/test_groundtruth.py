"""Ground truth against the true geometry (box, floor, link meshes), contact episodes, control messages."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.law import solve_tcp_ik
from clearance.controller.sim.groundtruth import ContactTracker, GroundTruth, truth_from_scene
from clearance.proto import control
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.model.meshes import grabber_mesh
from clearance.server.model.scenario import BoxObstacle
from clearance.server.scene import scene_table

M = DEFAULT_CRANE
BOX = BoxObstacle()  # x 2.2..2.6, y -0.6..0.6, z 0..1.3


def q_at(p):
    return solve_tcp_ik(M, p, (M.lower + M.upper) / 2)


def brute_clearance(q, box=BOX) -> float:
    """Oracle: the smallest distance of densely sampled grabber surface points to the solid box and floor.

    Outside the box the point-to-box distance is exact; inside, minus the point's depth
    (equal to the signed distance for a shallow penetration through one face).
    """
    T = link_poses(M, q)["grabber"]
    pts = np.asarray(grabber_mesh().sample(20000, seed=0)) @ T[:3, :3].T + T[:3, 3]
    lo, hi = box.lo, box.hi
    out = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    d_out = np.linalg.norm(out, axis=1)
    inside = np.all((pts > lo) & (pts < hi), axis=1)
    depth = np.min(np.minimum(pts - lo, hi - pts), axis=1)
    d_box = np.where(inside, -depth, d_out)
    return float(min(d_box.min(), pts[:, 2].min()))


def test_grabber_clearance_to_box_and_floor():
    gt = GroundTruth(M, [("grabber", "environment")])
    for p in ([1.8, 0.0, 1.0], [2.1, 0.9, 1.0], [2.165, 0.0, 1.0], [2.0, 0.0, 1.5], [2.3, 0.9, 1.2]):
        q = q_at(p)
        d = gt.clearances(q)[0]
        assert d == pytest.approx(brute_clearance(q), abs=0.01), p
    # hand-checked: grabber front face at x = 1.8 + 0.2 = 2.0 (slew 0), the box face at 2.2
    assert gt.clearances(q_at([1.8, 0.0, 1.0]))[0] == pytest.approx(0.2, abs=1e-6)
    # the conventional chord cuts into the box front: penetration 2.165 + 0.2 - 2.2
    assert gt.clearances(q_at([2.165, 0.0, 1.0]))[0] == pytest.approx(-0.165, abs=1e-3)
    # grabber bottom 0.6 below the TCP: 0.4 m over the floor, far from the box
    assert gt.clearances(q_at([1.5, 1.5, 1.0]))[0] == pytest.approx(0.4, abs=1e-6)


def test_deep_inside_the_box_is_a_contact():
    gt = GroundTruth(M, [("grabber", "environment")])
    # The grabber (0.4 m long, x 2.2..2.6) fully inside the 0.4 m deep box: the signed
    # distance is minus the shortest way out, 0.4 m along x (not the deepest point's 0.2 m).
    assert gt.clearances(q_at([2.4, 0.0, 1.1]))[0] == pytest.approx(-0.4, abs=1e-3)


def test_truth_from_the_paper_scene():
    gt = truth_from_scene(scene_table(None))
    assert gt.pair_names == ("grabber:environment", "boom:environment", "jib:environment",
                             "telescope:environment", "grabber:column", "grabber:boom")
    q = q_at([2.5 * math.cos(math.radians(30)), 2.5 * math.sin(math.radians(30)), 1.0])
    c = gt.clearances(q)
    assert np.all(c > 0.3)
    assert c[0] == pytest.approx(0.4, abs=0.02)  # the floor or the box edge, both about 0.4 m away


def test_contact_tracker_episodes():
    ct = ContactTracker(["a:b", "c:d"])
    assert ct.update(0.0, np.array([0.1, 0.2])) == []
    assert ct.update(0.1, np.array([-0.01, 0.2])) == [("contact_start", "a:b", 0.01)]
    assert ct.update(0.2, np.array([-0.05, 0.2])) == []
    assert ct.update(0.3, np.array([0.02, 0.2])) == [("contact_end", "a:b", 0.05)]
    assert ct.episodes == [{"pair": "a:b", "t_start_s": 0.1, "t_end_s": 0.3, "depth_m": 0.05}]


def test_control_messages_round_trip():
    st = control.JointState(3, 1.5, 100.0, (0.1, 0.2, 0.3, 0.4), (0.0, 0.0, 0.0, 0.0), 0.01, False, 99.5)
    assert control.JointState.decode(st.encode()) == st
    cmd = control.JointCommand(7, 101.0, (0.1, -0.1, 0.0, 0.05), True)
    assert control.JointCommand.decode(cmd.encode()) == cmd
    g = control.Goal((2.0, -1.0, 1.0), "conventional", "leg1")
    assert control.Goal.decode(g.encode()) == g
    with pytest.raises(Exception):
        control.Goal.decode(control.Goal((1.0, 2.0), "avoid").encode())
    with pytest.raises(Exception):
        control.JointCommand.decode(control.JointCommand(1, 0.0, (math.nan,)).encode())
    row = tuple(float(i) for i in range(len(control.TELEMETRY_FIELDS)))
    tel = control.Telemetry(1, "l", "avoid", row, (0.0,) * 4, (0.0,) * 4, (0.5, math.inf))
    assert control.Telemetry.decode(tel.encode()) == tel
    assert control.crane_key("paper", "crane", control.STATE) == "clearance/paper/v1/crane/crane/state"
