"""DistanceEngine.query_batch: k configurations in one compiled call, equal to k single queries."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.bench.trajectories import trajectory
from clearance.server.engine import DistanceEngine
from clearance.server.native import _native
from clearance.server.scene import load_scene


@pytest.fixture(scope="module")
def paper():
    scene = load_scene(None)
    return scene, DistanceEngine.of_scene(scene)


def _batch_poses(scene, Q):
    per = [scene.poses_from_joints("crane", q) for q in Q]
    return per, {n: np.stack([p[n] for p in per]) for n in per[0]}


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("exact", [False, True])
def test_a_batch_equals_single_queries_and_brute_force(paper, threads, exact):
    scene, engine = paper
    Q = trajectory(scene.robots["crane"], 30, seed=3)
    Q[::7] = Q[::-7]  # jumps too: warm starts from far configurations
    per, batch = _batch_poses(scene, Q)
    _native.set_threads(threads)
    try:
        got = engine.query_batch(batch, exact=exact, points=True)
    finally:
        _native.set_threads(1)
    assert got.table.shape == (len(Q), len(engine.state.pairs), 11)
    near = 0
    for c, poses in enumerate(per):
        single = engine.query(poses, exact=exact)
        oracle = engine.query(poses, method="brute", exact=exact)
        assert [p.key for p in got.specs] == [p.key for p in single.specs]
        d = got.distance_m[c]
        np.testing.assert_allclose(d, single.table[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(d, oracle.table[:, 0], rtol=0, atol=1e-9)
        fin = np.isfinite(d)
        near += int(fin.sum())
        # the points are real points at that distance; direction b -> a
        pa, pb = got.point_a_world[c][fin], got.point_b_world[c][fin]
        np.testing.assert_allclose(np.linalg.norm(pa - pb, axis=1), d[fin], atol=1e-12)
        assert (got.lower_bound_m[c][~fin] > engine.range_m).all()
        assert (got.within_margin[c] == (single.table[:, 0] <= [p.margin_m for p in single.specs])).all()
    assert near > 0  # the trajectory brings pairs within range: the check is not vacuous


def test_distances_only_and_broadcast_poses(paper):
    scene, engine = paper
    Q = trajectory(scene.robots["crane"], 20, seed=5)
    per, batch = _batch_poses(scene, Q)
    batch["base"] = per[0]["base"]  # (4, 4): the same in every configuration
    got = engine.query_batch(batch)
    assert got.table.shape == (20, len(engine.state.pairs), 2)
    for c, poses in enumerate(per):
        np.testing.assert_allclose(got.distance_m[c], engine.query(poses).table[:, 0], atol=1e-12)
    with pytest.raises(InvalidInput, match="closest points were not requested"):
        got.point_a_world


def test_a_pair_subset_and_margin(paper):
    scene, engine = paper
    Q = trajectory(scene.robots["crane"], 10, seed=8)
    per, batch = _batch_poses(scene, Q)
    got = engine.query_batch(batch, pairs=[("grabber", "environment")], margin_m=0.5)
    assert [p.margin_m for p in got.specs] == [0.5]
    for c, poses in enumerate(per):
        one = engine.query(poses, pairs=[("grabber", "environment")])
        assert got.distance_m[c, 0] == pytest.approx(one.table[0, 0], abs=1e-12) or (
            math.isinf(got.distance_m[c, 0]) and math.isinf(one.table[0, 0]))


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda b: b.update(grabber=b["grabber"][:3]), "same batch size k"),
        (lambda b: b.update({n: v[:0] for n, v in b.items()}), "k >= 1"),
        (lambda b: b.update(grabber=np.zeros((5, 3, 3))), "shape (k, 4, 4) or (4, 4), got (5, 3, 3)"),
        (lambda b: b.update(grabber="x"), "poses['grabber']"),
        (lambda b: b.pop("grabber"), "missing ['grabber']"),
    ],
)
def test_bad_batches_name_the_field_and_the_shapes(paper, edit, fragment):
    scene, engine = paper
    _, batch = _batch_poses(scene, trajectory(scene.robots["crane"], 5, seed=1))
    edit(batch)
    with pytest.raises(InvalidInput) as err:
        engine.query_batch(batch)
    assert fragment in str(err.value)


def test_a_bad_pose_inside_a_batch_is_named_with_its_index(paper):
    scene, engine = paper
    _, batch = _batch_poses(scene, trajectory(scene.robots["crane"], 5, seed=1))
    batch["boom"] = batch["boom"].copy()
    batch["boom"][3, 0, 0] = 2.0
    with pytest.raises(InvalidInput, match=r"poses\['boom'\]\[3\]"):
        engine.query_batch(batch)
    with pytest.raises(UnknownObject):
        engine.query_batch({**batch, "nope": np.eye(4)})


def test_pair_ranges_cut_the_computed_distances_and_reach_the_batch():
    rng = np.random.default_rng(0)
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("a", rng.normal(size=(300, 3)) * 0.05, frame="a")
    e.put_cloud("b", rng.normal(size=(300, 3)) * 0.05, frame="b")
    e.put_cloud("env", np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)])
    e.set_pairs([("a", "b", 0.02), ("a", "env", 0.05)])
    e.set_pair_ranges([("b", "a", 0.1)])  # either order
    assert e.state.ranges == {("a", "b"): 0.1}
    T = np.eye(4)
    poses = []
    for dz in (0.05, 0.3, 0.6):  # b's centre dz above a's, a 0.4 m over the floor
        Ta, Tb = T.copy(), T.copy()
        Ta[2, 3], Tb[2, 3] = 0.4, 0.4 + dz
        poses.append({"a": Ta, "b": Tb})
    for p in poses:
        got = e.query(p).pair("a", "b")
        true = e.query(p, method="brute", exact=True).pair("a", "b").distance_m
        if true <= 0.1:
            assert got.distance_m == pytest.approx(true, abs=1e-12)
        else:  # beyond the pair's own range: clear, with a bound beyond it
            assert math.isinf(got.distance_m) and got.lower_bound_m > 0.1
        env = e.query(p).pair("a", "env")
        assert env.distance_m == pytest.approx(e.query(p, method="brute").pair("a", "env").distance_m, abs=1e-12)
    batch = e.query_batch({n: np.stack([p[n] for p in poses]) for n in ("a", "b")})
    np.testing.assert_array_equal(np.isinf(batch.distance_m[:, 0]), [math.isinf(e.query(p).table[0, 0]) for p in poses])
    # a batch's own range: never below a pair's margin
    small = e.query_batch({n: np.stack([p[n] for p in poses]) for n in ("a", "b")}, range_m=0.001)
    assert np.isinf(small.distance_m[:, 1]).all() and (small.lower_bound_m[:, 1] > 0.05).all()  # env: 0.35 m down
    near = batch.distance_m[:, 0] <= 0.02
    np.testing.assert_array_equal(small.distance_m[near, 0], batch.distance_m[near, 0])
    with pytest.raises(UnknownObject):
        e.set_pair_ranges([("a", "nope", 0.1)])
    with pytest.raises(InvalidInput, match="expected <= the engine range"):
        e.set_pair_ranges([("a", "b", 2.0)])
    e.set_pairs([("a", "env", 0.05)])  # the pair went away, and its range with it
    assert e.state.ranges == {}
    # the slow lane mirrors the engine through snapshot / load_snapshot and the listener ops
    e.set_pairs([("a", "b", 0.02), ("a", "env", 0.05)])
    e.set_pair_ranges([("a", "b", 0.1)])
    mirror = DistanceEngine(range_m=1.0)
    mirror.load_snapshot(*e.snapshot())
    assert mirror.state.ranges == {("a", "b"): 0.1} and mirror.state.version == e.state.version
