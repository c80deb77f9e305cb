"""The joint-state buffer: the robot at a stamp, interpolated, from subsets merged by name."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.proto.errors import InvalidInput
from clearance.server.scan.joint_buffer import JointStateBuffer, StampOutOfRange

MS = 1_000_000


def test_linear_motion_is_recovered_between_and_at_the_samples():
    rng = np.random.default_rng(0)
    buf = JointStateBuffer(("a", "b"), horizon_s=1.0)
    t0 = 10**18  # ROS stamps: nanoseconds since the epoch
    times = t0 + np.cumsum(rng.integers(5 * MS, 15 * MS, 300))  # 100 Hz with jitter, ~3 s
    for t in times:  # two publishers, one joint each, each at its own times
        buf.add(int(t), {"a": 0.5 + 1.5 * (t - t0) * 1e-9})
        buf.add(int(t + 3 * MS), {"b": -0.2 - 0.7 * (t + 3 * MS - t0) * 1e-9, "other": 1.0})
    s = rng.integers(times[-1] - 900 * MS, times[-1], 200)
    Q = buf.at_many(s)
    assert np.allclose(Q[:, 0], 0.5 + 1.5 * (s - t0) * 1e-9, atol=1e-9)
    assert np.allclose(Q[:, 1], -0.2 - 0.7 * (s - t0) * 1e-9, atol=1e-9)
    assert np.allclose(buf.at(int(times[-5]))[0], 0.5 + 1.5 * (times[-5] - t0) * 1e-9, atol=1e-12)


def test_the_newest_is_held_a_little_and_old_stamps_are_refused():
    buf = JointStateBuffer(("a",), horizon_s=1.0, ahead_s=0.05, max_gap_s=0.1)
    for k in range(400):  # 4 s at 100 Hz: the first ~3 s leave the buffer
        buf.add(k * 10 * MS, {"a": float(k)})
    assert buf.at(3990 * MS + 40 * MS)[0] == 399.0  # 40 ms past the newest: held
    with pytest.raises(StampOutOfRange) as e:
        buf.at(3990 * MS + 60 * MS)
    assert e.value.cause == "too_new" and "0.060 s past the newest state of joint 'a'" in str(e.value)
    with pytest.raises(StampOutOfRange) as e:
        buf.at(500 * MS)
    assert e.value.cause == "too_old" and "1 s buffer" in str(e.value)
    assert buf.at(3000 * MS + 5 * MS)[0] == pytest.approx(300.5)  # 1 s back: still there
    buf.add(4500 * MS, {"a": 0.0})  # half a second without states
    with pytest.raises(StampOutOfRange) as e:
        buf.at(4200 * MS)
    assert e.value.cause == "gap"


def test_a_continuous_joint_goes_the_short_way_round_and_order_is_kept():
    buf = JointStateBuffer(("w", "r"), continuous=("w",))
    buf.add(0, {"w": math.pi - 0.1, "r": 3.0})
    buf.add(10 * MS, {"w": -math.pi + 0.1, "r": -3.0})
    q = buf.at(5 * MS)
    assert abs(abs(q[0]) - math.pi) < 1e-12 and q[1] == pytest.approx(0.0)
    buf.add(5 * MS, {"w": 0.0})  # older than the newest: refused
    assert buf.out_of_order == 1
    with pytest.raises(StampOutOfRange) as e:
        JointStateBuffer(("x",)).at(0)
    assert e.value.cause == "no_joint_state"
    assert JointStateBuffer(("x", "y")).newest_ns() is None and buf.newest_ns() == 10 * MS


def test_a_buffer_shorter_than_a_second_is_refused():
    with pytest.raises(InvalidInput, match="horizon_s: expected a finite number of seconds >= 1"):
        JointStateBuffer(("a",), horizon_s=0.5)
