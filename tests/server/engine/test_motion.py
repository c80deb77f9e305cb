"""Certified motion checks against dense sampling: no segment called safe that sampling finds within the margin."""
from __future__ import annotations

import numpy as np
import pytest

from clearance.server.bench.trajectories import random_configurations
from clearance.server.engine import DistanceEngine
from clearance.server.engine.motion import check_segment
from clearance.server.model.motion_bounds import RobotMotion
from clearance.server.scene import load_scene

DENSE = 400


def _dense_min_clearance(engine, model, q0, q1, margin, n=DENSE):
    """(t (n,), min over pairs of distance - margin (n,), pair index (n,)) at n + 1 samples, one batch call."""
    t = np.linspace(0.0, 1.0, n + 1)
    per = [model.poses(q0 + s * (q1 - q0)) for s in t]
    res = engine.query_batch({k: np.stack([p[k] for p in per]) for k in per[0]}, margin_m=margin)
    margins = np.array([p.margin_m if margin is None else margin for p in res.specs])
    c = res.table[:, :, 1] - margins  # lower_bound = distance within range
    return t, c.min(axis=1), c.argmin(axis=1), res.specs


def _agree_with_sampling(engine, model, q0, q1, margin=None, resolution=1e-3):
    got = check_segment(engine, model, q0, q1, margin_m=margin, resolution=resolution)
    t, c, arg, specs = _dense_min_clearance(engine, model, q0, q1, margin)
    if got.status == "safe":
        assert (c > 0).all(), f"called safe, but sampling finds a pair within its margin at t = {t[c <= 0][0]}"
    elif got.status == "unsafe":
        # a real violation at t_unsafe ...
        one = engine.query(model.poses(q0 + got.t_unsafe * (q1 - q0)), pairs=[got.pair], margin_m=margin).table[0]
        m = [p.margin_m for p in specs if p.key == got.pair][0] if margin is None else margin
        assert one[0] <= m and one[0] == pytest.approx(got.distance_m, abs=1e-12)
        # ... and nothing before it (everything before is proven, unless a thin stretch came first)
        if got.t_undecided is None:
            assert (c[t < got.t_unsafe] > 0).all()
    else:
        assert got.t_undecided is not None
    return got, c


@pytest.fixture(scope="module")
def crane():
    scene = load_scene(None)
    return DistanceEngine.of_scene(scene), RobotMotion.of_scene(scene, "crane"), scene.robots["crane"]


def test_crane_segments_against_dense_sampling(crane):
    engine, motion, model = crane
    Q = random_configurations(model, 40, seed=11)
    seen = set()
    for i in range(0, 40, 2):
        for margin in (None, 0.3):
            got, c = _agree_with_sampling(engine, motion, Q[i], Q[i + 1], margin)
            seen.add(got.status)
            assert got.queries >= len(engine.state.pairs)
    assert {"safe", "unsafe"} <= seen  # both verdicts exercised


def test_a_static_segment_and_bad_input(crane):
    engine, motion, model = crane
    q = random_configurations(model, 1, seed=2)[0]
    got = check_segment(engine, motion, q, q)
    assert got.status in ("safe", "unsafe") and got.queries == len(engine.state.pairs)
    with pytest.raises(ValueError, match="q0, q1"):
        check_segment(engine, motion, q, q[:2])
    with pytest.raises(ValueError, match="resolution"):
        check_segment(engine, motion, q, q, resolution=0)


def test_the_sweep_radii_bound_every_point_motion(crane):
    """Over random small moves, no cloud point moves farther than sum_j r_j |dq_j|."""
    engine, motion, model = crane
    rng = np.random.default_rng(4)
    Q = random_configurations(model, 30, seed=5)
    worst = 0.0
    for q in Q:
        dq = rng.normal(size=model.dof) * 0.05
        P0, P1 = motion.poses(q), motion.poses(q + dq)
        for name, r in motion.sweep_radii.items():
            pts = engine.state.clouds[name].points_local
            w0 = pts @ P0[name][:3, :3].T + P0[name][:3, 3]
            w1 = pts @ P1[name][:3, :3].T + P1[name][:3, 3]
            bound = float(r @ np.abs(dq))
            moved = float(np.linalg.norm(w1 - w0, axis=1).max())
            assert moved <= bound + 1e-12, (name, moved, bound)
            if bound > 0:
                worst = max(worst, moved / bound)
    assert worst > 0.2  # the bound is not absurdly loose either


@pytest.mark.parametrize("margin", [None, 0.15])
def test_arm_segments_against_dense_sampling(margin):
    """The iiwa with its self pairs at their own 0.1 m range; a margin override above that range too."""
    pytest.importorskip("pybullet_data")
    from clearance.server.bench.arm_case import SELF_RANGE_M, engine_of, load_arm

    case = load_arm("iiwa", points_per_link=300, env_spacing_m=0.04)
    engine = engine_of(case, self_range_m=SELF_RANGE_M)
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(8):
        q0 = case.random_configurations(1, int(rng.integers(1 << 30)))[0]
        q1 = q0 + rng.normal(size=case.dof) * 0.3
        got, _ = _agree_with_sampling(engine, case, q0, np.clip(q1, case.lower, case.upper), margin)
        seen.add(got.status)
    assert seen & {"safe", "unsafe"}


def test_arm_sweep_radii_bound_every_point_motion():
    pytest.importorskip("pybullet_data")
    from clearance.server.bench.arm_case import load_arm

    for name in ("iiwa", "panda"):
        case = load_arm(name, points_per_link=200, env_spacing_m=0.05)
        rng = np.random.default_rng(6)
        for q in case.random_configurations(20, 7):
            dq = rng.normal(size=case.dof) * 0.05
            F0, F1 = case.fk(q)[0], case.fk(q + dq)[0]
            for i, link in enumerate(case.links):
                pts = case.clouds[link]
                w0 = pts @ F0[i, :3, :3].T + F0[i, :3, 3]
                w1 = pts @ F1[i, :3, :3].T + F1[i, :3, 3]
                bound = float(case.sweep_radii[link] @ np.abs(dq))
                assert np.linalg.norm(w1 - w0, axis=1).max() <= bound + 1e-12, (name, link)
