"""The compiled hot path honours the engine's per-pair ranges: byte-equal to the Python path."""
from __future__ import annotations

import math
import time

import msgpack
import numpy as np
from helpers import random_pose

from clearance.proto import codec
from clearance.proto.messages import DistanceReply, DistanceRequest
from clearance.server.engine import DistanceEngine, PairSpec
from clearance.server.service import hotpath


def test_pair_ranges_reach_the_hot_path():
    rng = np.random.default_rng(5)
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("environment", np.c_[rng.uniform(-2, 2, (400, 2)), rng.uniform(-0.1, 0.1, 400)])
    for n in ("l0", "l1", "l2"):
        e.put_cloud(n, rng.normal(size=(60, 3)) * 0.15, frame=n)
    e.set_pairs([PairSpec("l0", "environment", 0.05), PairSpec("l1", "environment", 0.05), PairSpec("l0", "l2", 0.02)])
    e.set_pair_ranges([("l0", "l2", 0.15), ("l1", "environment", 0.3)])
    cut = {("l0", "environment"): 1.0, ("l1", "environment"): 0.3, ("l0", "l2"): 0.15}
    beyond_own = 0
    for k in range(80):
        poses = {n: random_pose(rng, 0.5) for n in ("l0", "l1", "l2")}
        data = DistanceRequest(poses).encode(codec.MSGPACK)
        got = hotpath.reply(e, data, time.perf_counter())
        assert got is not None
        d = msgpack.unpackb(got)
        res = e.query(poses)
        want = DistanceReply.from_table(res.specs, res.table, res.scene_version, d["compute_s"], res.method,
                                        d["server_s"]).encode(codec.MSGPACK)
        assert got == want
        brute = e.query(poses, method="brute", exact=True)
        for p, row in zip(res.specs, res.table):
            true = brute.pair(p.a, p.b).distance_m
            if true <= cut[p.key]:
                assert abs(row[0] - true) <= 1e-12
            else:
                assert math.isinf(row[0]) and row[1] > cut[p.key]
                beyond_own += true <= 1.0
    assert beyond_own > 0  # some pairs were clear only because of their own range
