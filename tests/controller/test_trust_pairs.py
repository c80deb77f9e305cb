"""The pairs of an answer against the monitored ones (controller.trust.check_pairs): answered once, in the
scene's order, none from outside the request; over seeded random answers and every kind of mutation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.trust import UntrustedDistance, check_pairs
from clearance.proto.messages import PairResult

LINKS = frozenset({"grabber", "boom", "jib", "telescope", "column", "base"})
MONITORED = {("grabber", "environment"): 0.1, ("boom", "environment"): 0.1, ("jib", "environment"): 0.1,
             ("telescope", "environment"): 0.1, ("grabber", "column"): 0.05, ("grabber", "boom"): 0.05}


def _result(a, b, d, margin, rng):
    if math.isinf(d):
        nan = np.full(3, math.nan)
        return PairResult(a, b, d, 1.0, nan, nan, np.zeros(3), margin, False)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    pb = rng.normal(size=3)
    return PairResult(a, b, d, d, pb + d * n, pb, n, margin, d <= margin)


def _answer(rng):
    return [_result(a, b, float(rng.choice([rng.uniform(0.0, 0.9), math.inf])), m, rng)
            for (a, b), m in MONITORED.items()]


def _mutate(kind, pairs, rng, i=None):
    """``pairs`` with mutation ``kind`` of pair i (default: a random one)."""
    pairs = list(pairs)
    i = int(rng.integers(len(pairs))) if i is None else i
    p = pairs[i]
    if kind == "duplicate near and clear":  # the clear copy must not pass for the near one, in either position
        near, clear = _result(p.a, p.b, 0.01, p.margin_m, rng), _result(p.a, p.b, math.inf, p.margin_m, rng)
        pairs[i:i + 1] = [near, clear] if rng.random() < 0.5 else [clear, near]
    elif kind == "duplicate mirrored":
        pairs.insert(int(rng.integers(len(pairs) + 1)), p.mirrored())
    elif kind == "names swapped":  # geometry as it was: the repulsion would point the wrong way
        pairs[i] = PairResult(p.b, p.a, p.distance_m, p.lower_bound_m, p.point_a_world, p.point_b_world,
                              p.direction_world, p.margin_m, p.within_margin)
    elif kind == "mirrored":  # consistent, but not in the scene's order
        pairs[i] = p.mirrored()
    elif kind == "dropped":
        pairs.pop(i)
    elif kind == "outside the request":
        pairs.append(_result("environment", "pole", 0.2, 0.1, rng))
    elif kind == "other margin":
        pairs[i] = _result(p.a, p.b, p.distance_m, p.margin_m + 0.01, rng)
    else:
        raise AssertionError(kind)
    return pairs


KINDS = ("duplicate near and clear", "duplicate mirrored", "names swapped", "mirrored", "dropped",
         "outside the request", "other margin")
WHY = {"duplicate near and clear": "answered twice", "duplicate mirrored": "answered twice",
       "names swapped": "answered as", "mirrored": "answered as", "dropped": "missing from the answer",
       "outside the request": "names none of the robot's links", "other margin": "is not the controller's"}


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_of_mutated_answer_is_refused_with_its_reason(kind):
    rng = np.random.default_rng(sum(map(ord, kind)))
    for _ in range(50):
        good = _answer(rng)
        assert len(check_pairs(good, seen_range_m=0.6, expected=MONITORED, links=LINKS)) == len(MONITORED)
        bad = _mutate(kind, good, rng)
        with pytest.raises(UntrustedDistance, match=WHY[kind]):
            check_pairs(bad, seen_range_m=0.6, expected=MONITORED, links=LINKS)


def test_random_combinations_pass_only_when_nothing_was_mutated():
    rng = np.random.default_rng(99)
    for _ in range(300):
        pairs = _answer(rng)
        kinds = [k for k in KINDS if rng.random() < 0.2]
        # each on a pair of its own (two on one pair can undo each other: swapped names, then mirrored, are
        # the right names over swapped points, which check_sides catches), from the last one down
        where = sorted(rng.choice(len(pairs), size=len(kinds), replace=False).tolist(), reverse=True)
        for k, i in zip(kinds, where):
            pairs = _mutate(k, pairs, rng, i)
        if kinds:
            with pytest.raises(UntrustedDistance):
                check_pairs(pairs, seen_range_m=0.6, expected=MONITORED, links=LINKS)
        else:
            check_pairs(pairs, seen_range_m=0.6, expected=MONITORED, links=LINKS)


def test_a_cloud_put_at_run_time_with_pairs_to_the_links_is_accepted():
    rng = np.random.default_rng(4)
    extra = [_result("grabber", "intruder", 0.3, 0.1, rng), _result("intruder", "jib", math.inf, 0.1, rng)]
    views = check_pairs(_answer(rng) + extra, seen_range_m=0.6, expected=MONITORED, links=LINKS)
    assert {v.key for v in views} >= {("grabber", "intruder"), ("intruder", "jib")}
    # without the links (the loop's call before it passes them) a pair outside the monitored set is not judged
    check_pairs(_answer(rng) + [_result("environment", "pole", 0.2, 0.1, rng)], seen_range_m=0.6, expected=MONITORED)


def test_a_pair_answered_twice_is_refused_in_either_order_and_position():
    """A server's answer (checked against the monitored pairs): a near copy and a clear copy never pass. (The
    law's own call, without them, takes several views of one pair: its tests feed it several contact points.)"""
    rng = np.random.default_rng(5)
    near = _result("grabber", "environment", 0.02, 0.1, rng)
    clear = _result("environment", "grabber", math.inf, 0.1, rng)
    rest = [p for p in _answer(rng) if p.a != "grabber" or p.b != "environment"]
    for twice in ([near, clear], [clear, near], [near, near]):
        with pytest.raises(UntrustedDistance, match="answered twice"):
            check_pairs(twice + rest, seen_range_m=0.6, expected=MONITORED)
        with pytest.raises(UntrustedDistance, match="answered twice"):
            check_pairs(rest + twice, seen_range_m=0.6, expected=list(MONITORED))
    assert len(check_pairs([near, near], seen_range_m=0.6)) == 2


@pytest.mark.parametrize("scene, robot", [("paper", "crane"), ("iiwa_table", "iiwa")])
def test_the_server_lists_every_pair_in_the_order_the_controller_expects(scene, robot):
    """The order check stands on this: the server (server.scene) and the controller (its monitored pairs: the
    scene file's for the crane, controller.arm_scene's rules for an arm) read one scene file into one order."""
    from clearance.controller.arm_scene import is_urdf_robot, load_arm, resolve_scene
    from clearance.server.scene import load_scene, scene_table

    path = resolve_scene(scene)
    table = scene_table(path)
    if is_urdf_robot(table, robot):
        expected = [(a, b) for a, b, _ in load_arm(table, robot, path).pairs]
    else:
        expected = [(p["a"], p["b"]) for p in table["pairs"]]
    served = {frozenset((p.a, p.b)): (p.a, p.b) for p in load_scene(path).pairs}
    assert expected and [served.get(frozenset(k)) for k in expected] == expected
