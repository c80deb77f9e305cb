"""The walking person (controller/sim/person.py): seeded paths, poses, and the true distance to the arm.

Oracle of the distance: the person's surface sampled at 5 mm, each sample's exact distance to the arm's collision
primitives (tests/selffilter_oracle.py's closed forms, not fcl), the smallest over them.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.arm_scene import load_arm, resolve_scene
from clearance.controller.sim.person import SPEED_RANGE_M_S, Person, PersonTruth, walk_in_and_out
from clearance.server.scan.selffilter import SelfFilter
from clearance.server.scene import load_scene, scene_table

TABLE_XY = (-0.30, -0.80, 1.00, 0.80)


@pytest.fixture(scope="module")
def setup():
    path = resolve_scene("iiwa_table")
    return load_arm(scene_table(path), "iiwa", path, with_self_pairs=False)


def test_paths_are_seeded_walk_in_to_the_workspace_and_out_clear_of_the_table():
    speeds = []
    for seed in range(40):
        p = walk_in_and_out(np.random.default_rng(seed))
        again = walk_in_and_out(np.random.default_rng(seed))
        assert np.array_equal(p.waypoints_xy_m, again.waypoints_xy_m) and p.speed_m_s == again.speed_m_s
        speeds.append(p.speed_m_s)
        t = np.linspace(-1.0, p.end_s + 1.0, 4000)
        xy = p.xy(t)
        r = np.linalg.norm(xy, axis=1)
        assert r[0] > 3.0 and r[-1] > 3.0  # from far away, and back out
        assert 1.05 - 1e-9 <= r.min() <= 1.30 + 1e-9  # in to the approach point: within the arm's reach of the body
        x0, y0, x1, y1 = TABLE_XY
        clear = (xy[:, 0] < x0 - 0.23) | (xy[:, 0] > x1 + 0.23) | (xy[:, 1] < y0 - 0.23) | (xy[:, 1] > y1 + 0.23)
        assert clear.all()  # the body (18 cm) never touches the table
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)
        corner_s = p.start_s + np.linalg.norm(p.waypoints_xy_m[1] - p.waypoints_xy_m[0]) / p.speed_m_s
        walking = (t[1:] > p.start_s + 0.01) & (t[1:] < p.end_s - 0.01) & (np.abs(t[1:] - corner_s) > 0.01)
        np.testing.assert_allclose(step[walking], p.speed_m_s, rtol=1e-6)  # constant speed along the path
        assert step[~walking].max() <= p.speed_m_s + 1e-6
    assert SPEED_RANGE_M_S[0] <= min(speeds) and max(speeds) <= SPEED_RANGE_M_S[1]
    assert max(speeds) - min(speeds) > 0.3  # the seed draws the speed too


def test_the_persons_shapes_stand_on_the_floor():
    p = Person(np.array([[0.0, -2.0], [0.0, 2.0]]), 1.2, start_s=1.0, floor_z_m=-0.76)
    body, head = p.poses(1.0 + 2.0 / 1.2)
    np.testing.assert_allclose(body[:3, 3], [0.0, 0.0, -0.76 + 0.725], atol=1e-12)
    np.testing.assert_allclose(head[:3, 3], [0.0, 0.0, -0.76 + 1.45 + 0.11], atol=1e-12)
    np.testing.assert_allclose(p.xy(0.0), [0.0, -2.0])  # standing before the start
    np.testing.assert_allclose(p.velocity_xy(2.0), [0.0, 1.2], atol=1e-9)
    assert not p.velocity_xy(10.0).any()
    with pytest.raises(ValueError, match="speed"):
        Person(np.zeros((2, 2)), 0.0)


def _surface_samples(p: Person, t_s: float, step: float = 0.005) -> np.ndarray:
    body, head = p.poses(t_s)
    c = body[:3, 3]
    n_a = int(2 * math.pi * p.body_radius_m / step)
    a = np.linspace(0, 2 * math.pi, n_a, endpoint=False)
    z = np.arange(-0.5 * p.shoulder_m, 0.5 * p.shoulder_m + 1e-9, step)
    side = np.c_[np.repeat(np.cos(a), len(z)) * p.body_radius_m, np.repeat(np.sin(a), len(z)) * p.body_radius_m,
                 np.tile(z, n_a)] + c
    rr = np.arange(0, p.body_radius_m + 1e-9, step)
    disc = np.array([(r * math.cos(t), r * math.sin(t)) for r in rr
                     for t in np.linspace(0, 2 * math.pi, max(1, int(2 * math.pi * r / step)))])
    caps = [np.c_[disc + c[:2], np.full(len(disc), c[2] + s * 0.5 * p.shoulder_m)] for s in (-1, 1)]
    u = np.random.default_rng(0).normal(size=(40_000, 3))
    sphere = u / np.linalg.norm(u, axis=1, keepdims=True) * p.head_radius_m + head[:3, 3]
    return np.vstack([side, *caps, sphere])


def test_the_true_distance_is_the_closest_surface_points_exact_distance_to_the_arm(setup):
    import selffilter_oracle

    arm = load_scene(setup.scene_path).robots["iiwa"]
    sf = SelfFilter(arm, padding_m=0.0)
    rng = np.random.default_rng(4)
    q0 = setup.kin.q_centre
    apart = 0
    truth = PersonTruth(setup, Person(np.zeros((1, 2)), 1.0, floor_z_m=-0.76))  # the arm's shapes, loaded once
    # the person beside the arm, the arm reaching toward them: distances from contact-near to a metre
    for k in range(6):
        xy = np.array([-0.55 - 0.1 * k, rng.uniform(-0.6, 0.6)])
        p = Person(xy[None, :], 1.0, floor_z_m=-0.76)
        q = q0 + rng.uniform(-0.5, 0.5, len(q0))
        q[0] = rng.choice([-1.0, 1.0]) * 2.8  # turned toward -x, where the person stands (within the joint's limits)
        q = np.clip(q, setup.kin.lower, setup.kin.upper)
        truth.person = p  # the same body and head, elsewhere
        d, link = truth.distance(0.0, q)
        pts = _surface_samples(p, 0.0)
        brute = selffilter_oracle.distance_to_robot(sf, pts, q).min()
        if brute == 0.0:  # a link inside the person: fcl's signed distance is a penetration depth
            assert d < 0, (k, d)
            continue
        apart += 1
        # fcl's GJK stops within ~10 um; the samples are 5 mm apart: the truth within 4 mm below their closest
        assert d <= brute + 1e-5 and brute - d < 0.004, (k, d, brute, link)
        assert truth.links[int(np.argmin(truth.distances(0.0, q)))] == link
        dm, ml = truth.distance(0.0, q, moving_only=True)
        assert dm >= d and ml != "iiwa_link_0"
    assert apart >= 3
