"""The bridge's messages: markers coloured by margin, diagnostics by level, joint states merged by name."""
from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags")

from clearance.proto.errors import InvalidInput  # noqa: E402
from clearance.proto.messages import PairResult  # noqa: E402
from clearance.server.ros2 import messages as rmsg  # noqa: E402
from clearance.server.ros2.bridge import JointStates  # noqa: E402
from clearance.server.ros2.rmw import typestore  # noqa: E402


def pair(d, margin=0.1, a=(0.0, 0.0, 1.0), b=(0.0, 0.0, 0.0)):
    if math.isinf(d):
        return PairResult("g", "env", d, 1.0, np.full(3, np.nan), np.full(3, np.nan), np.zeros(3), margin, False)
    return PairResult("g", "env", d, d, np.array(a), np.array(b), np.array([0.0, 0.0, 1.0]), margin, d <= margin)


def test_margin_colours():
    assert rmsg.margin_colour(0.05, 0.1) == (1.0, 0.0, 0.0) == rmsg.margin_colour(0.1, 0.1)
    assert rmsg.margin_colour(0.15, 0.1) == pytest.approx((1.0, 1.0, 0.0))
    assert rmsg.margin_colour(0.2, 0.1) == (0.0, 1.0, 0.0) == rmsg.margin_colour(5.0, 0.1)
    ratios = np.sort(np.random.default_rng(0).uniform(0.0, 3.0, 500))
    cs = np.array([rmsg.margin_colour(r * 0.1, 0.1) for r in ratios])
    assert (np.diff(cs[:, 0]) <= 1e-12).all() and (np.diff(cs[:, 1]) >= -1e-12).all()  # red falls, green rises


@pytest.mark.parametrize("distro", ["jazzy", "kilted"])
def test_markers_and_diagnostics_serialise_and_say_what_they_should(distro):
    ts = typestore(distro)
    pairs = [pair(0.05), pair(0.3, a=(1, 2, 3), b=(1, 2, 2.7)), pair(math.inf)]
    ma = rmsg.marker_array(ts, pairs, 3, 5_000_000_123, "world", lifetime_s=0.25)
    back = ts.deserialize_cdr(bytes(ts.serialize_cdr(ma, rmsg.MARKER_ARRAY)), rmsg.MARKER_ARRAY)
    lines = {m.id: m for m in back.markers if m.ns == rmsg.LINE_NS}
    labels = {m.id: m for m in back.markers if m.ns == rmsg.LABEL_NS}
    assert lines[0].action == rmsg.ADD and (lines[0].color.r, lines[0].color.g) == (1.0, 0.0)
    assert [(p.x, p.y, p.z) for p in lines[1].points] == [(1, 2, 3), (1, 2, 2.7)] and lines[1].color.g == 1.0
    assert labels[1].text == "0.300 m" and labels[1].pose.position.z == pytest.approx(2.85)
    assert lines[2].action == labels[2].action == rmsg.DELETE  # clear: nothing to draw
    assert (lines[0].lifetime.sec, lines[0].lifetime.nanosec) == (0, 250_000_000)
    assert (back.markers[0].header.stamp.sec, back.markers[0].header.stamp.nanosec) == (5, 123)
    specs = [("g", "env", 0.1)] * 3
    da = rmsg.diagnostic_array(ts, specs, pairs, 0, scene="paper", scene_version=7)
    back = ts.deserialize_cdr(bytes(ts.serialize_cdr(da, rmsg.DIAGNOSTIC_ARRAY)), rmsg.DIAGNOSTIC_ARRAY)
    assert [s.level for s in back.status] == [rmsg.WARN, rmsg.OK, rmsg.OK]
    vals = [{kv.key: kv.value for kv in s.values} for s in back.status]
    assert vals[0]["distance_m"] == "0.050000" and vals[0]["within_margin"] == "true" and vals[0]["scene_version"] == "7"
    assert vals[2]["distance_m"] == "inf" and "clear" in back.status[2].message and back.status[0].name == "g -> env"
    stale = rmsg.diagnostic_array(ts, specs, None, 0, scene="paper", level=rmsg.STALE, message="no joint state")
    assert [s.level for s in stale.status] == [rmsg.STALE] * 3 and stale.status[0].message == "no joint state"
    with pytest.raises(InvalidInput):
        rmsg.diagnostic_array(ts, specs, None, 0, scene="paper", level=rmsg.OK)
    gone = rmsg.marker_array(ts, None, 2, 0, "world")
    assert [m.action for m in gone.markers] == [rmsg.DELETE] * 4


def js(names, pos, sec=1):
    return SimpleNamespace(name=names, position=np.asarray(pos, float),
                           header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=0)))


def test_joint_states_merge_by_name_and_go_stale():
    j = JointStates(("slew", "lift", "tilt"), {"arm_lift": "lift"})
    assert j.update(js(["slew", "gripper"], [0.1, 9.0])) == ["lift", "tilt"]  # another robot's joint is ignored
    assert j.latest(1.0) is None  # incomplete
    assert j.update(js(["tilt", "arm_lift"], [0.3, 0.2], sec=2)) == []
    q, stamp = j.latest(1.0)
    assert np.array_equal(q, [0.1, 0.2, 0.3]) and stamp == 1_000_000_000  # the oldest joint's stamp
    time.sleep(0.06)
    assert j.latest(0.05) is None and j.latest(5.0) is not None
    with pytest.raises(InvalidInput, match="one position per name"):
        j.update(js(["slew", "tilt"], [0.1]))
    with pytest.raises(InvalidInput, match="finite"):
        j.update(js(["slew"], [math.nan]))
    with pytest.raises(InvalidInput, match="not joints of the robot"):
        JointStates(("slew",), {"x": "nope"})
