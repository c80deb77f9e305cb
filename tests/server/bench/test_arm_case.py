"""The benchmarks' URDF arms: forward kinematics against pybullet, the pairs, and the fast method against brute force."""
from __future__ import annotations

import math

import numpy as np
import pytest

pybullet = pytest.importorskip("pybullet")

from clearance.server.bench import arm, arm_case  # noqa: E402
from clearance.server.native import _native  # noqa: E402


@pytest.fixture(scope="module")
def small():
    """Arms with small clouds (the tests' speed), built once."""
    return {n: arm_case.load_arm(n, points_per_link=250, env_spacing_m=0.05) for n in arm_case.ARMS}


@pytest.mark.parametrize("name", sorted(arm_case.ARMS))
def test_forward_kinematics_matches_pybullet(small, name):
    case = small[name]
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(case.urdf_path, useFixedBase=True, physicsClientId=cid)
        info = [pybullet.getJointInfo(body, i, physicsClientId=cid) for i in range(pybullet.getNumJoints(body, physicsClientId=cid))]
        joint_index = {i[1].decode(): i[0] for i in info}
        link_index = {i[12].decode(): i[0] for i in info}
        Q = case.random_configurations(40, seed=1)
        F = case.fk(Q)
        worst_t = worst_r = 0.0
        for k, q in enumerate(Q):
            for jname, v in case.joint_values(q[None]).items():  # mimic joints too: pybullet ignores <mimic>
                pybullet.resetJointState(body, joint_index[jname], float(v[0]), physicsClientId=cid)
            for li, link in enumerate(case.links):
                if link == case.root:
                    continue
                st = pybullet.getLinkState(body, link_index[link], computeForwardKinematics=True, physicsClientId=cid)
                R = np.array(pybullet.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                worst_t = max(worst_t, float(np.abs(np.array(st[4]) - F[k, li, :3, 3]).max()))
                worst_r = max(worst_r, float(np.abs(R - F[k, li, :3, :3]).max()))
    finally:
        pybullet.disconnect(cid)
    # pybullet computes in single precision (link_1 z = float32(0.1575))
    assert worst_t < 1e-6 and worst_r < 2e-6


def test_pairs_and_clouds(small):
    iiwa = small["iiwa"]
    assert len(iiwa.links) == 8 and iiwa.dof == 7
    env = [p for p in iiwa.pairs if p[1] == arm_case.ENVIRONMENT]
    self_pairs = [p for p in iiwa.pairs if p[1] != arm_case.ENVIRONMENT]
    assert len(env) == 8 and len(self_pairs) == 21  # C(8, 2) less the 7 adjacent
    links = list(iiwa.links)
    assert all(abs(links.index(a) - links.index(b)) >= 2 for a, b, _ in self_pairs)
    panda = small["panda"]  # link7 - hand are adjacent through the geometry-less link8
    assert ("panda_link7", "panda_hand") not in {(a, b) for a, b, _ in panda.pairs}
    assert ("panda_leftfinger", "panda_rightfinger") in {(a, b) for a, b, _ in panda.pairs}
    full = arm_case.load_arm("iiwa")
    sizes = [len(full.clouds[n]) for n in full.links]
    assert 750 <= min(sizes) and max(sizes) <= 1150  # "about 1000 points" per link


@pytest.mark.parametrize("name", ["iiwa", "panda"])
@pytest.mark.parametrize("threads", [1, 2])
def test_fast_equals_brute_force_on_the_arm(small, name, threads):
    case = small[name]
    engine = arm_case.engine_of(case)
    views = np.concatenate([case.trajectory(25, seed=2), case.random_configurations(25, seed=3)])
    within = 0
    _native.set_threads(threads)
    try:
        for q in views:
            poses = case.poses(q)
            for exact in (False, True):
                got = engine.query(poses, exact=exact).table
                ref = engine.query(poses, method="brute", exact=exact).table
                fin = np.isfinite(ref[:, 0])
                within += int(fin.sum())
                assert np.array_equal(fin, np.isfinite(got[:, 0])), "a pair within the range was missed (or invented)"
                assert np.abs(got[fin, 0] - ref[fin, 0]).max() <= 1e-9
                assert (got[~fin, 1] > engine.range_m).all()  # clear: a proven bound beyond the range
    finally:
        _native.set_threads(1)
    assert within > 100


def test_the_bench_view_runs_every_method_and_checks_them(small):
    case = small["iiwa"]
    engine = arm_case.engine_of(case)
    coal = pytest.importorskip("coal")  # noqa: F841
    engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
    v = arm.run_view(case, engine, arm_case.engine_of(case), arm.CoalPairs(case.clouds, case.pairs),
                     case.trajectory(8, seed=4), 4, threads=2)
    rows = v["methods"]
    assert {"fast", "fast, 2 threads", "fast, exact=True", "fcl", "paper", "coal", "brute"} <= rows.keys()
    for label in ("fast", "fast, exact=True", "fcl", "paper", "coal"):
        assert rows[label]["missed_within_range"] == 0 and rows[label]["max_error_m"] <= 1e-9, label
    assert math.isfinite(v["coal_over_fast_p50"])


def test_the_motion_bench_agrees_with_dense_sampling(small):
    case = small["iiwa"]
    engine = arm_case.engine_of(case, self_range_m=arm_case.SELF_RANGE_M)
    rng = np.random.default_rng(1)
    Q0 = case.random_configurations(4, 5)
    Q1 = np.clip(Q0 + rng.normal(size=Q0.shape) * 0.3, case.lower, case.upper)
    r = arm.run_motion(engine, case, list(zip(Q0, Q1)), dense=200)
    assert r["segments"] == 4 and sum(r["verdicts"].values()) == 4
    assert r["disagreements_with_sampling"] == 0


def test_the_crane_batch_range_is_the_crane_controllers_influence_distance():
    """The batch bench's rho_0 row asks for the controller's influence distance (the server cannot import it)."""
    from clearance.controller.law import Gains

    assert arm.CRANE_RHO_0_M == Gains().rho_0_m
