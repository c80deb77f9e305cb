"""The engine's boundary: clear errors for bad input, pairs and margins, atomic replacement."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from clearance.proto.errors import ClearanceError, InvalidInput, UnknownObject
from clearance.server.engine import DistanceEngine, PairSpec


@pytest.fixture
def engine():
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("grabber", np.random.default_rng(0).normal(size=(50, 3)) * 0.1, frame="grabber")
    e.put_cloud("env", np.c_[np.random.default_rng(1).uniform(-1, 1, (200, 2)), np.zeros(200)])
    e.set_pairs([PairSpec("grabber", "env", 0.1)])
    return e


def _pose(z):
    T = np.eye(4)
    T[2, 3] = z
    return T


@pytest.mark.parametrize(
    "points, fragment",
    [
        (np.zeros((0, 3)), "at least one point"),
        (np.zeros((5, 2)), "shape (n, 3)"),
        (np.zeros(3), "shape (n, 3)"),
        ([[0, 0, math.nan]], "finite"),
        ([[0, 0, math.inf]], "finite"),
        ([["a", "b", "c"]], "array of floats"),
        ([[1, 2, 3], [1, 2]], "array of floats"),
    ],
)
def test_bad_points_are_refused_with_what_was_expected(engine, points, fragment):
    with pytest.raises(InvalidInput, match="expected") as err:
        engine.put_cloud("x", points)
    assert fragment in str(err.value)
    assert "x" not in engine.state.clouds  # nothing half-added


@pytest.mark.parametrize(
    "pose, fragment",
    [
        (np.eye(3), "shape (4, 4)"),
        (np.full((4, 4), math.nan), "finite"),
        (np.diag([2.0, 1, 1, 1]), "proper rotation"),
        (np.diag([-1.0, 1, 1, 1]), "proper rotation"),  # a reflection
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row"),
        ("nope", "array of floats"),
    ],
)
def test_bad_poses_are_refused(engine, pose, fragment):
    with pytest.raises(InvalidInput, match="expected") as err:
        engine.query({"grabber": pose})
    assert fragment in str(err.value)


def test_unknown_names_and_missing_poses(engine):
    with pytest.raises(UnknownObject, match="no cloud named 'ghost'"):
        engine.query({"ghost": np.eye(4)})
    with pytest.raises(InvalidInput, match="missing \\['grabber'\\]"):
        engine.query({})  # the grabber is posed; the env (world frame) defaults to identity
    with pytest.raises(UnknownObject, match="no monitored pair"):
        engine.query({"grabber": np.eye(4)}, pairs=[("env", "ghost")])
    with pytest.raises(UnknownObject):
        engine.delete_cloud("ghost")
    with pytest.raises(UnknownObject):
        engine.set_pairs([("grabber", "ghost", 0.1)])
    with pytest.raises(InvalidInput, match="method"):
        engine.query({"grabber": np.eye(4)}, method="magic")
    # both error kinds share one base, and are ValueError / KeyError
    assert issubclass(InvalidInput, ValueError) and issubclass(UnknownObject, KeyError)
    assert issubclass(InvalidInput, ClearanceError) and issubclass(UnknownObject, ClearanceError)


def test_bad_names_and_pairs(engine):
    for name in ["", "a/b", "*", "x" * 65, ".hidden", None, "pallet\n", "pallet\n\n"]:  # a trailing newline too
        with pytest.raises(InvalidInput, match="expected"):
            engine.put_cloud(name, np.zeros((1, 3)))
    with pytest.raises(InvalidInput, match="itself"):
        engine.set_pairs([("env", "env", 0.1)])
    with pytest.raises(InvalidInput, match="listed twice"):
        engine.set_pairs([("grabber", "env", 0.1), ("env", "grabber", 0.1)])
    with pytest.raises(InvalidInput, match="engine range"):
        engine.set_pairs([("grabber", "env", 1.5)])
    with pytest.raises(InvalidInput, match="metres"):
        engine.set_pairs([("grabber", "env", -0.1)])
    assert engine.state.pairs == (PairSpec("grabber", "env", 0.1),)  # unchanged after the failures


def test_margin_override_and_pair_subset(engine):
    r = engine.query({"grabber": _pose(0.5)})
    d = r.pairs[0].distance_m
    assert 0.1 < d < 1.0 and not r.pairs[0].within_margin
    r2 = engine.query({"grabber": _pose(0.5)}, margin_m=d + 1e-6)
    assert r2.pairs[0].within_margin and r2.pairs[0].margin_m == d + 1e-6
    assert engine.query({"grabber": _pose(0.5)}, pairs=[]).pairs == ()
    with pytest.raises(InvalidInput, match="engine range"):
        engine.query({"grabber": _pose(0.5)}, margin_m=2.0)
    assert engine.query({"grabber": _pose(0.5)}, margin_m=2.0, exact=True).pairs[0].within_margin


def test_delete_removes_its_pairs_and_versions_increase(engine):
    v0 = engine.state.version
    c = engine.put_cloud("grabber", np.zeros((3, 3)), frame="grabber")
    assert c.version == 2 and engine.state.version == v0 + 1
    engine.delete_cloud("env")
    assert engine.state.pairs == () and "env" not in engine.state.clouds


def test_a_query_sees_one_scene_version_while_clouds_are_replaced():
    # The grabber is one point at the origin; each replacement of "env" is a
    # single point at height k. A torn read would pair one version's pair list
    # or cloud with another's; every answer must equal its own version's height.
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("g", np.zeros((1, 3)), frame="g")
    e.put_cloud("env", [[0, 0, 0.5]])
    e.set_pairs([("g", "env", 0.1)])
    base = e.state.version
    stop = threading.Event()

    def writer():
        k = 0
        while not stop.is_set():
            k += 1
            e.put_cloud("env", [[0, 0, 0.5 + (k % 40) * 0.01]])

    t = threading.Thread(target=writer)
    t.start()
    try:
        for _ in range(3000):
            r = e.query({"g": np.eye(4)}, method="fast")
            k = r.scene_version - base
            assert r.pairs[0].distance_m == pytest.approx(0.5 + (k % 40) * 0.01, abs=1e-12)
    finally:
        stop.set()
        t.join()


def test_a_pose_given_for_a_world_frame_cloud_is_used(engine):
    from clearance.server.engine.methods.brute import closest_pair

    T_g = _pose(0.5)
    g = engine.state.clouds["grabber"].points_local + [0, 0, 0.5]
    env = engine.state.clouds["env"].points_local
    d0 = engine.query({"grabber": T_g}).pairs[0].distance_m
    assert d0 == pytest.approx(closest_pair(g, env)[2], abs=1e-12)
    truth = closest_pair(g, env + [0, 0, 0.2])[2]  # the environment raised by 0.2 m
    for method in ("fast", "brute", "paper"):
        r = engine.query({"grabber": T_g, "env": _pose(0.2)}, method=method)
        assert r.pairs[0].distance_m == pytest.approx(truth, abs=1e-9), method
    assert engine.query({"grabber": T_g, "env": np.eye(4)}).pairs[0].distance_m == pytest.approx(d0, abs=1e-12)
    assert engine.query({"grabber": T_g}).pairs[0].distance_m == pytest.approx(d0, abs=1e-12)  # identity again
