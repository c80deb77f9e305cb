"""The arm's ground truth (controller.sim.arm_truth) against brute force: dense samples of the true shapes.

Oracle: each link's collision shapes tessellated finely (server.model.link_geometry,
chord error 0.1 mm) and sampled at 12,000 points; against a world solid the exact
signed distance of every sample (a box's or an upright cylinder's SDF), against
another link the nearest pair of samples (a KD-tree). The samples can only
overestimate a positive distance, by at most their spacing (about 2 mm here).
"""
from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

from clearance.controller.arm_scene import load_arm
from clearance.controller.sim.arm_truth import ArmTruth, arm_truth, solid_shape
from clearance.server.model.link_geometry import link_meshes
from clearance.server.model.solids import BOX, CYLINDER, Solid
from clearance.server.model.urdf import load_urdf
from clearance.server.scene import scene_table

HERE = os.path.dirname(__file__)
SCENE = os.path.normpath(os.path.join(HERE, "..", "..", "..", "server", "scenes", "iiwa_table.toml"))
SAMPLE_ERR_M = 0.004
N_CONFIGS = 20


@pytest.fixture(scope="module")
def setup():
    return load_arm(scene_table(SCENE), "iiwa", SCENE)


@pytest.fixture(scope="module")
def samples(setup):
    model = load_urdf(setup.urdf_path)
    return {n: np.asarray(m.mesh.sample(12000, seed=0)) for n, m in link_meshes(model).items()}


def sdf(s: Solid, P: np.ndarray) -> np.ndarray:
    T = s.T_world_solid
    L = (P - T[:3, 3]) @ T[:3, :3]
    if s.kind == BOX:
        q = np.abs(L) - np.asarray(s.size_m) / 2
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    d = np.column_stack([np.hypot(L[:, 0], L[:, 1]) - s.radius_m, np.abs(L[:, 2]) - s.height_m / 2])
    return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)


def oracle(setup, samples, q, a, b, within_m=np.inf):
    """The sampled distance (inf when the link samples are all farther apart than within_m: a KD-tree
    query far from its points is slow, and only the nearest pair matters)."""
    P = setup.kin.link_poses(q)
    Pa = samples[a] @ P[a][:3, :3].T + P[a][:3, 3]
    if b in setup.world:
        return float(min(sdf(s, Pa).min() for s in setup.world[b]))
    Pb = samples[b] @ P[b][:3, :3].T + P[b][:3, 3]
    return float(cKDTree(Pb).query(Pa, distance_upper_bound=within_m)[0].min())


def test_every_monitored_pair_equals_brute_force_over_random_configurations(setup, samples):
    truth = arm_truth(setup)
    assert len(truth.pairs) == len(setup.pairs)  # every pair has a true geometry on both sides
    kin = setup.kin
    rng = np.random.default_rng(0)
    compared = penetrations = 0
    for _ in range(N_CONFIGS):
        q = kin.lower + rng.random(kin.dof) * (kin.upper - kin.lower)
        d = truth.clearances(q)
        for (a, b), dt in zip(truth.pairs, d):
            ref = oracle(setup, samples, q, a, b, within_m=max(dt, 0.0) + 2 * SAMPLE_ERR_M)
            if b in setup.world:  # an SDF oracle: the distance, or the sign of a penetration
                if ref > -SAMPLE_ERR_M:
                    assert dt == pytest.approx(ref, abs=SAMPLE_ERR_M), (a, b, q)
                else:  # inside: the surface samples' depth is capped by the thin table top, FCL's is not
                    assert dt <= ref + SAMPLE_ERR_M, (a, b, dt, ref)
                    penetrations += 1
            elif dt > 0.0:
                assert dt <= ref + 1e-9 and ref - dt < SAMPLE_ERR_M, (a, b, dt, ref)
            else:
                assert ref < SAMPLE_ERR_M, (a, b, dt, ref)  # overlapping links: samples meet
            compared += 1
    assert compared == N_CONFIGS * len(truth.pairs)
    assert penetrations >= 1  # random configurations go through the table: the sign is tested too


def test_a_moving_obstacle_is_placed_anew(setup, samples):
    box = Solid(BOX, (0.6, 0.0, 0.2), size_m=(0.1, 0.1, 0.4))
    truth = arm_truth(setup, extra_world={"intruder": [box]}, pairs=[("iiwa_tool", "intruder"), ("iiwa_link_4", "intruder")])
    assert truth.pair_names == ("iiwa_tool:intruder", "iiwa_link_4:intruder")
    q = np.radians([0, 40, 0, -70, 0, 60, 0])
    kin = setup.kin
    for x in (0.3, 0.5, 0.9):
        moved = Solid(BOX, (x, 0.0, 0.2), size_m=(0.1, 0.1, 0.4))
        truth.move_world("intruder", [solid_shape(moved)[1]])
        P = kin.link_poses(q)
        for (a, _), dt in zip(truth.pairs, truth.clearances(q)):
            Pa = samples[a] @ P[a][:3, :3].T + P[a][:3, 3]
            assert dt == pytest.approx(sdf(moved, Pa).min(), abs=SAMPLE_ERR_M)


def test_pairs_without_a_true_geometry_are_refused():
    with pytest.raises(ValueError, match="'nowhere' is neither a link with geometry nor a world solid"):
        ArmTruth(lambda q: {}, {"a": []}, {}, [("a", "nowhere")])


def test_cylinder_sdf_oracle_is_right():
    s = Solid(CYLINDER, (0.0, 0.0, 0.5), radius_m=0.1, height_m=1.0)
    np.testing.assert_allclose(sdf(s, np.array([[0.3, 0.0, 0.5], [0.0, 0.0, 1.2], [0.0, 0.0, 0.5]])), [0.2, 0.2, -0.1])
