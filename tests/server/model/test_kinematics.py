"""Crane kinematics: DH forward kinematics, Jacobians against finite differences, limits."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.model.kinematics import (
    DEFAULT_CRANE,
    DEFAULT_CRANE_TABLE,
    CraneModel,
    check_joints,
    clip_to_limits,
    frame_poses,
    grabber_point_jacobian,
    is_within_limits,
    link_poses,
    point_jacobian,
    tcp_jacobian,
    tcp_position,
)

M = DEFAULT_CRANE
H = 1e-6


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return M.lower + rng.random((n, M.dof)) * (M.upper - M.lower)


def fd_jacobian(f, q: np.ndarray) -> np.ndarray:
    """Central finite differences of f: (dof,) -> (3,)."""
    J = np.zeros((3, len(q)))
    for j in range(len(q)):
        dq = np.zeros(len(q))
        dq[j] = H
        J[:, j] = (f(q + dq) - f(q - dq)) / (2 * H)
    return J


def body_point(link: str, q: np.ndarray, r_local: np.ndarray) -> np.ndarray:
    """World position of a point fixed in ``link``'s frame."""
    T = link_poses(M, q)[link]
    return T[:3, :3] @ r_local + T[:3, 3]


# ------------------------------------------------------------------ forward kinematics
def test_tcp_positions_of_control_md():
    np.testing.assert_allclose(tcp_position(M, [0, 0, 0, 0]), [2.5, 0.0, 0.9], atol=1e-12)
    np.testing.assert_allclose(tcp_position(M, [0, 0, 0, 0.8]), [3.3, 0.0, 0.9], atol=1e-12)


def test_slew_rotates_tcp_about_z():
    p = tcp_position(M, [math.radians(40), 0, 0, 0])
    np.testing.assert_allclose(p, [2.5 * math.cos(math.radians(40)), 2.5 * math.sin(math.radians(40)), 0.9], atol=1e-12)


def test_lift_raises_the_boom_and_tilt_raises_the_jib():
    assert tcp_position(M, [0, 0.3, 0, 0])[2] > 0.9
    assert tcp_position(M, [0, 0, 0.3, 0])[2] > 0.9
    o2 = frame_poses(M, [0, math.radians(30), 0, 0])[2][:3, 3]
    np.testing.assert_allclose(o2, [1.5 * math.cos(math.radians(30)), 0, 0.9 + 1.5 * math.sin(math.radians(30))], atol=1e-12)


def test_link_poses_frames_and_grabber():
    rng = np.random.default_rng(1)
    for q in random_q(rng, 20):
        T = link_poses(M, q)
        F = frame_poses(M, q)
        assert set(T) == {"base", "column", "boom", "jib", "telescope", "grabber"}
        for name, k in M.links:
            np.testing.assert_allclose(T[name], F[k])
        G = T["grabber"]
        np.testing.assert_allclose(G[:3, 3], tcp_position(M, q), atol=1e-12)
        np.testing.assert_allclose(G[:3, 2], [0, 0, 1], atol=1e-12)  # hangs vertically
        np.testing.assert_allclose(G[:3, 0], [math.cos(q[0]), math.sin(q[0]), 0], atol=1e-12)  # yaw follows the slew
        for Ti in T.values():
            np.testing.assert_allclose(Ti[:3, :3].T @ Ti[:3, :3], np.eye(3), atol=1e-12)


def test_base_pose_moves_everything():
    model = CraneModel.from_dict({**DEFAULT_CRANE_TABLE, "base_xyz_m": [1.0, 2.0, 0.5], "base_yaw_deg": 90.0})
    np.testing.assert_allclose(tcp_position(model, [0, 0, 0, 0]), [1.0, 2.0 + 2.5, 1.4], atol=1e-12)
    np.testing.assert_allclose(link_poses(model, np.zeros(4))["grabber"][:3, 0], [0, 1, 0], atol=1e-12)


def test_link_poses_returns_fresh_arrays():
    T = link_poses(M, np.zeros(4))
    T["base"][0, 3] = 99.0
    assert link_poses(M, np.zeros(4))["base"][0, 3] == 0.0


def test_link_poses_is_fast():
    q = np.array([0.3, 0.2, -0.4, 0.3])
    link_poses(M, q)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        link_poses(M, q)
    assert (time.perf_counter() - t0) / n < 200e-6  # typically ~15 us


# ------------------------------------------------------------------ Jacobians
@settings(max_examples=60, deadline=None)
@given(st.tuples(*(st.floats(j.lower, j.upper) for j in M.joints)))
def test_tcp_jacobian_matches_finite_differences(q):
    q = np.array(q)
    np.testing.assert_allclose(tcp_jacobian(M, q), fd_jacobian(lambda x: tcp_position(M, x), q), atol=1e-7)


@pytest.mark.parametrize("link", ["base", "column", "boom", "jib", "telescope", "grabber"])
def test_point_jacobian_matches_finite_differences(link):
    rng = np.random.default_rng(7)
    for q in random_q(rng, 25):
        r_local = rng.normal(scale=0.5, size=3)
        c = body_point(link, q, r_local)
        J = point_jacobian(M, q, link, c)
        np.testing.assert_allclose(J, fd_jacobian(lambda x: body_point(link, x, r_local), q), atol=1e-7)


def test_grabber_jacobian_is_tcp_plus_slew_term():
    rng = np.random.default_rng(3)
    for q in random_q(rng, 10):
        r_g = np.array([0.1, -0.05, -0.35])  # grabber frame
        c = body_point("grabber", q, r_g)
        J = grabber_point_jacobian(M, q, c)
        J_tcp = tcp_jacobian(M, q)
        Rz = link_poses(M, q)["grabber"][:3, :3]
        extra = np.cross([0, 0, 1], Rz @ r_g)
        np.testing.assert_allclose(J[:, 0], J_tcp[:, 0] + extra, atol=1e-12)
        np.testing.assert_allclose(J[:, 1:], J_tcp[:, 1:], atol=1e-12)


@pytest.mark.parametrize("link, n_moving", [("base", 0), ("column", 1), ("boom", 2), ("jib", 3), ("telescope", 4)])
def test_point_jacobian_zero_columns(link, n_moving):
    rng = np.random.default_rng(11)
    for q in random_q(rng, 5):
        c = rng.normal(size=3) + [2.0, 0.0, 1.0]
        J = point_jacobian(M, q, link, c)
        assert np.all(J[:, n_moving:] == 0.0)
        if n_moving:
            assert np.linalg.norm(J[:, n_moving - 1]) > 0.0


def test_telescope_column_only_on_the_extending_section():
    q = np.array([0.2, 0.3, -0.5, 0.4])
    c = tcp_position(M, q)
    z3 = frame_poses(M, q)[3][:3, 2]
    np.testing.assert_allclose(point_jacobian(M, q, "telescope", c)[:, 3], z3)
    np.testing.assert_allclose(tcp_jacobian(M, q)[:, 3], z3)
    assert np.all(point_jacobian(M, q, "jib", c)[:, 3] == 0.0)


def test_singular_when_tcp_on_slew_axis():
    # r = 1.5 cos q2 + (1 + q4) cos(q2 + q3) = 0 with q2 = 80 deg, q4 = 0.
    q2 = math.radians(80.0)
    q3 = math.acos(-1.5 * math.cos(q2) / 1.0) - q2
    q = np.array([0.4, q2, q3, 0.0])
    assert is_within_limits(M, q)
    p = tcp_position(M, q)
    assert math.hypot(p[0], p[1]) < 1e-12
    J = tcp_jacobian(M, q)
    assert np.linalg.norm(J[:, 0]) < 1e-12  # the slew column vanishes
    assert np.linalg.svd(J, compute_uv=False)[-1] < 1e-12
    # away from the axis the task is regular
    assert np.linalg.svd(tcp_jacobian(M, [0.4, 0.3, -0.3, 0.2]), compute_uv=False)[-1] > 0.1


# ------------------------------------------------------------------ checks and model data
@pytest.mark.parametrize("bad", [[0, 0, 0], [0, 0, 0, 0, 0], [0, float("nan"), 0, 0], [0, 0, float("inf"), 0], "abcd", None])
def test_bad_q_is_refused(bad):
    with pytest.raises(InvalidInput, match="q of robot 'crane'"):
        check_joints(M, bad)
    with pytest.raises(InvalidInput):
        link_poses(M, bad)
    with pytest.raises(InvalidInput):
        tcp_jacobian(M, bad)


def test_limits():
    q = np.array([0.0, math.radians(85.0), 0.0, 0.9])
    assert not is_within_limits(M, q)
    with pytest.raises(InvalidInput, match="lift.*telescope|outside the joint limits"):
        check_joints(M, q, within_limits=True)
    check_joints(M, q)  # positions beyond limits are still computable
    qc = clip_to_limits(M, q)
    assert is_within_limits(M, qc) and qc[3] == 0.8
    np.testing.assert_allclose(M.v_max, [0.30, 0.20, 0.25, 0.20])
    np.testing.assert_allclose(M.upper, [math.radians(170), math.radians(80), math.radians(30), 0.8])


def test_unknown_link_and_bad_point():
    with pytest.raises(UnknownObject, match="no link named 'arm'"):
        point_jacobian(M, np.zeros(4), "arm", np.zeros(3))
    with pytest.raises(InvalidInput, match="point_world"):
        point_jacobian(M, np.zeros(4), "boom", [0, 0])


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.pop("joints"), r"robots\.crane\.joints: missing"),
        (lambda t: t["joints"][1].update(type="spherical"), r"joints\[1\]\.type"),
        (lambda t: t["joints"][0].update(d_m="0.9"), r"joints\[0\]\.d_m: expected a finite number"),
        (lambda t: t["joints"][3].update(limits_m=[1.0, 0.0]), r"joints\[3\]\.limits_m: expected lower <= upper"),
        (lambda t: t["joints"][0].update(v_max=0), r"joints\[0\]\.v_max: expected a finite number > 0"),
        (lambda t: t["links"].update(hook=9), r"links\.hook: expected a DH frame index"),
        (lambda t: t.update(colour="red"), r"unknown field"),
    ],
)
def test_model_from_dict_errors(edit, match):
    import copy

    table = copy.deepcopy(DEFAULT_CRANE_TABLE)
    edit(table)
    with pytest.raises(InvalidInput, match=match):
        CraneModel.from_dict(table, name="crane")


def test_model_is_data():
    a = CraneModel.from_dict(DEFAULT_CRANE_TABLE, name="crane")
    assert a == DEFAULT_CRANE and hash(a) == hash(DEFAULT_CRANE)
    assert a.dof == 4 and a.link_names[-1] == "grabber"
    with pytest.raises(Exception):
        a.name = "x"  # frozen


def test_the_compiled_chain_equals_the_dh_product_in_numpy():
    """frame_poses runs server/native/kinematics.c; the reference is T_i = T_{i-1} A_i in numpy."""
    m = DEFAULT_CRANE
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.uniform(-1.5, 1.5, m.dof)
        T = m.T_world_base.copy()
        ref = [T]
        for qi, (rev, th, d, a, ca, sa) in zip(q, m._c.joint_consts):
            th, d = (th + qi, d) if rev else (th, d + qi)
            ct, st = math.cos(th), math.sin(th)
            T = T @ np.array(((ct, -st * ca, st * sa, a * ct), (st, ct * ca, -ct * sa, a * st), (0, sa, ca, d), (0, 0, 0, 1.0)))
            ref.append(T)
        got = frame_poses(m, q)
        assert len(got) == m.dof + 1 and all(F.shape == (4, 4) and F.flags.writeable for F in got)
        np.testing.assert_allclose(np.array(got), np.array(ref), rtol=0, atol=1e-12)
