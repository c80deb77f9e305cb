"""Per-pair ranges from a scene file in a real `clearance serve` over real Zenoh.

The shipped arm scene (iiwa_table) computes the arm's self pairs out to self_range_m = 0.1 m only, the
environment pairs out to the scene's range_m = 0.3 m. Over random configurations, the server's answers
(the compiled hot path of joint requests, and pose requests) give every pair the distance of an
in-process engine without pair ranges (brute force) up to the pair's range, and beyond it clear with a
lower bound of at least that range; `objects` lists the ranges.
"""
from __future__ import annotations

import math

import numpy as np

from clearance.server.engine import DistanceEngine
from clearance.server.scene import load_scene

SELF_RANGE_M, RANGE_M = 0.1, 0.3


def test_the_scene_s_pair_ranges_reach_the_running_server(daemon_factory, client_factory):
    scene = load_scene("iiwa_table")
    full = DistanceEngine(scene.range_m)  # the same scene without pair ranges: the oracle
    for c in scene.clouds.values():
        full.put_cloud(c.name, c.points_local, frame=c.frame, solid=c.solid)  # the solids: a link in one penetrates
    full.set_pairs(scene.pairs)
    d = daemon_factory("--scene", "iiwa_table", scene="iiwa_table")
    c = client_factory(d)

    o = c.objects()
    links = set(next(r for r in o.robots if r.name == "iiwa").links)
    self_pairs = {frozenset((p.a, p.b)) for p in o.pairs if p.a in links and p.b in links}
    assert len(self_pairs) >= 3 and o.range_m == RANGE_M
    assert {frozenset((p.a, p.b)): p.range_m for p in o.pair_ranges} == {k: SELF_RANGE_M for k in self_pairs}
    for p in o.pairs:
        assert o.range_of(p.a, p.b) == o.range_of(p.b, p.a) == (SELF_RANGE_M if frozenset((p.a, p.b)) in self_pairs
                                                                  else RANGE_M)

    robot = scene.robots["iiwa"]
    lo, hi = (np.array([j[k] for j in robot.joint_table()]) for k in ("lower", "upper"))
    rng = np.random.default_rng(12)
    counts = {(case, kind): 0 for case in ("self_near", "self_cut", "env_near") for kind in ("joints", "poses")}
    # 24 configurations (the brute-force reference: 0.4-0.6 s each): every case class comes up in both request
    # kinds, each at least twice (asserted below)
    for k in range(24):
        q = lo + rng.random(7) * (hi - lo)
        poses = scene.poses_from_joints("iiwa", q)
        ref = {frozenset((p.a, p.b)): p for p in full.query(poses, method="brute").pairs}
        kind = "joints" if k % 2 else "poses"
        reply = c.distance(robot="iiwa", q=q.tolist()) if kind == "joints" else c.distance(poses)
        assert len(reply.pairs) == len(ref)
        for p in reply.pairs:
            key = frozenset((p.a, p.b))
            r = SELF_RANGE_M if key in self_pairs else RANGE_M
            true = ref[key].distance_m
            if true <= r:
                assert abs(p.distance_m - true) < 1e-9, (p.a, p.b)
                counts["self_near" if key in self_pairs else "env_near", kind] += 1
            else:
                assert math.isinf(p.distance_m) and r <= p.lower_bound_m <= ref[key].lower_bound_m + 1e-9, (p, true)
                if key in self_pairs and true <= RANGE_M:
                    counts["self_cut", kind] += 1  # the scene range would have computed it: the pair's own is in force
    assert all(v >= 2 for v in counts.values()), counts


def test_the_arm_demo_refuses_a_server_that_computes_a_pair_less_far_than_the_law_needs(
        tmp_path, daemon_factory, client_factory):
    """check_server_model (the arm demo's start-up check): the same clouds and margins, but the server's
    scene computes the self pairs out to 0.05 m only, less than the law's rho_0_self_m = 0.1 m: refused at
    start, naming the pairs; the shipped scene's server passes."""
    import os

    import pytest

    from clearance.controller.arm_scene import link_clouds, load_arm, resolve_scene
    from clearance.controller.experiment.arm_demo import check_server_model
    from clearance.server.scene import scene_table

    path = resolve_scene("iiwa_table")
    setup = load_arm(scene_table(path), "iiwa", path)
    clouds = link_clouds(setup)
    text = open(path).read()
    assert "self_range_m = 0.1 " in text
    short = tmp_path / "iiwa_table.toml"
    short.write_text(text.replace("self_range_m = 0.1 ", "self_range_m = 0.05 ", 1).replace(
        'urdf = "iiwa14/iiwa14.urdf"', f'urdf = "{os.path.join(os.path.dirname(path), "iiwa14", "iiwa14.urdf")}"'))
    good = daemon_factory("--scene", "iiwa_table", scene="iiwa_table")
    bad = daemon_factory("--scene", str(short), scene="iiwa_table")
    client_factory(good), client_factory(bad)
    check_server_model(setup, good.endpoint, clouds)
    with pytest.raises(RuntimeError, match=r"the server computes 6 pair\(s\) less far than the law's influence "
                                           r"distance .*\(iiwa_link_0, iiwa_link_5\): range 0.05 m < influence "
                                           r"distance 0.1 m"):
        check_server_model(setup, bad.endpoint, clouds)
