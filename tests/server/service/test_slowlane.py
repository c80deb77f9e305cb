"""The slow-lane worker process mirrors the engine and answers like it; it survives being killed."""
from __future__ import annotations

import numpy as np
import pytest

from clearance.proto.errors import InternalError, InvalidInput, UnknownObject
from clearance.server.engine import DistanceEngine
from clearance.server.service.slowlane import SlowLane


def _pose(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


@pytest.fixture
def lane():
    rng = np.random.default_rng(5)
    e = DistanceEngine(range_m=1.0)
    e.put_cloud("arm", rng.normal(size=(300, 3)) * 0.1, frame="arm")
    e.put_cloud("env", np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)])
    e.set_pairs([("arm", "env", 0.1)])
    s = SlowLane(e)
    yield e, s
    s.close()


def _same(a, b) -> None:
    assert a.scene_version == b.scene_version
    assert [p.key for p in a.specs] == [p.key for p in b.specs]
    np.testing.assert_array_equal(a.table, b.table)


@pytest.mark.timeout(120)
def test_the_worker_answers_as_the_engine_and_follows_every_change(lane):
    e, s = lane
    for method, exact in (("brute", True), ("paper", False), ("fast", True), ("fcl", False)):
        _same(s.query({"arm": _pose(0.4)}, method=method, exact=exact), e.query({"arm": _pose(0.4)}, method=method, exact=exact))
    # changes after the worker started: a replaced cloud, a new cloud with pairs, pairs, a delete
    e.put_cloud("env", np.c_[np.random.default_rng(6).uniform(-1, 1, (500, 2)), np.full(500, 0.2)])
    e.put_cloud("box", np.random.default_rng(7).uniform(0.5, 0.8, (100, 3)), pairs=[("arm", "box", 0.05)])
    e.add_pairs([("arm", "env", 0.2)])
    _same(s.query({"arm": _pose(0.4)}, method="brute", exact=True), e.query({"arm": _pose(0.4)}, method="brute", exact=True))
    e.delete_cloud("box")
    _same(s.query({"arm": _pose(0.4)}, method="brute", exact=True), e.query({"arm": _pose(0.4)}, method="brute", exact=True))
    # errors come back typed
    with pytest.raises(UnknownObject):
        s.query({"ghost": np.eye(4)}, method="brute")
    with pytest.raises(InvalidInput, match="proper rotation"):
        s.query({"arm": np.diag([2.0, 1, 1, 1])}, method="brute")


@pytest.mark.timeout(120)
def test_a_killed_worker_is_replaced_with_the_current_scene(lane):
    e, s = lane
    s.query({"arm": _pose(0.4)}, method="brute", exact=True)
    pid = s.pid
    s._proc.kill()
    s._proc.join(5)
    e.put_cloud("env", np.c_[np.random.default_rng(8).uniform(-1, 1, (300, 2)), np.full(300, -0.1)])
    # the change finds the pipe broken (a new worker starts from a snapshot), or
    # the next query does (it fails with a clear error; the one after it works)
    try:
        s.query({"arm": _pose(0.4)}, method="brute", exact=True)
    except InternalError as exc:
        assert "slow-lane worker stopped" in str(exc)
    _same(s.query({"arm": _pose(0.4)}, method="brute", exact=True), e.query({"arm": _pose(0.4)}, method="brute", exact=True))
    assert s.pid != pid
