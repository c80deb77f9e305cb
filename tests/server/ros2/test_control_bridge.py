"""The bridge's decisions (server/ros2/control_bridge.py) at given times: joint orders, forward, zero / hold, the ramp.

Over real Zenoh with zenoh-ros2-sdk: tests/integration/test_ros2_control.py. Here the messages the gate would send
are kept in a list, with explicit clock values, so every timing rule is exact.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags")

from clearance.proto.errors import InvalidInput  # noqa: E402
from clearance.server.ros2.bridge import CauseLog  # noqa: E402
from clearance.server.ros2.control_bridge import (  # noqa: E402
    STOP_RAMP,
    TRAJECTORY,
    VELOCITY,
    CommandGate,
    JointOrder,
)
from clearance.server.ros2.rmw import typestore  # noqa: E402

MODEL = ("slew", "lift", "tilt", "telescope")
TYPES = typestore()


def gate(command_type=VELOCITY, **kw):
    sent = []
    order = JointOrder(MODEL, ("telescope", "slew", "tilt", "lift"))
    kw = {"timeout_s": 0.05, "lead_s": 0.05, "joint_timeout_s": 0.1, "causes": CauseLog(), **kw}
    g = CommandGate(order, TYPES, sent.append, command_type=command_type, **kw)
    return g, sent


def test_joint_order_picks_joints_by_name_renamed_and_refuses_what_is_not_the_robot():
    order = JointOrder(MODEL, None, {"crane_slew": "slew"})
    assert order.driver_joints == ("crane_slew", "lift", "tilt", "telescope")
    q, qdot = order.state(["tilt", "other", "crane_slew", "telescope", "lift"], [3.0, 9.0, 1.0, 4.0, 2.0], [])
    assert q == (1.0, 2.0, 3.0, 4.0) and qdot == (0.0,) * 4
    for names, pos, vel, cause in [(["crane_slew", "lift", "tilt"], [1, 2, 3], [], "missing"),
                                   (["crane_slew", "lift", "tilt", "telescope"], [1, math.nan, 3, 4], [], "nonfinite"),
                                   (["crane_slew", "lift", "tilt", "telescope"], [1, 2, 3, 4], [0, 0, math.inf, 0],
                                    "nonfinite"),
                                   (["crane_slew", "lift", "tilt", "telescope"], [1, 2, 3], [], "shape"),
                                   (["crane_slew", "crane_slew", "lift", "tilt", "telescope"], [1, 1, 2, 3, 4], [],
                                    "duplicate")]:
        with pytest.raises(InvalidInput) as e:
            order.state(names, pos, vel)
        assert e.value.cause == cause
    for bad in (("slew", "lift", "tilt"), ("slew", "lift", "tilt", "tilt"), ("slew", "lift", "tilt", "boom")):
        with pytest.raises(InvalidInput, match="--joint-names"):
            JointOrder(MODEL, bad)


def test_velocity_commands_are_reordered_and_a_stop_is_zero_at_once_and_every_tick():
    g, sent = gate()
    g.command((0.1, 0.2, 0.3, 0.4), False, 1.0)
    assert list(sent[-1].data) == [0.4, 0.1, 0.3, 0.2]
    g.tick(1.01)
    assert len(sent) == 1  # a fresh command: nothing added by the watchdog
    g.command((0.09, 0.18, 0.27, 0.36), True, 1.02)  # a stop ramp's first step: zero mode does not follow it
    assert list(sent[-1].data) == [0.0] * 4
    n = len(sent)
    g.tick(1.03)
    g.tick(1.04)
    assert len(sent) == n + 2 and all(not np.any(m.data) for m in sent[n:])


def test_silence_beyond_the_timeout_gives_zeros_every_tick_until_commands_return():
    g, sent = gate()
    g.command((0.1, 0.2, 0.3, 0.4), False, 1.0)
    g.tick(1.049)  # inside the timeout
    assert len(sent) == 1
    g.tick(1.051)
    g.tick(1.061)
    assert len(sent) == 3 and not np.any(sent[1].data) and not np.any(sent[2].data)
    assert g.counts["timeouts"] == 1
    g.command((0.1, 0.2, 0.3, 0.4), False, 1.07)
    assert list(sent[-1].data) == [0.4, 0.1, 0.3, 0.2]
    g2, sent2 = gate()
    g2.tick(g2.started_s + 0.06)  # no command ever
    assert len(sent2) == 1 and not np.any(sent2[0].data)


def test_the_ramp_mode_forwards_a_braking_stop_ramp_and_zeros_anything_else():
    g, sent = gate(stop_command=STOP_RAMP)
    g.command((0.1, 0.2, -0.3, 0.4), False, 1.0)
    g.command((0.05, 0.1, -0.15, 0.2), True, 1.01)  # braking: forwarded
    assert list(sent[-1].data) == [0.2, 0.05, -0.15, 0.1]
    g.tick(1.015)
    assert len(sent) == 2  # the ramp is the controller's to send while it lasts
    g.command((0.06, 0.1, -0.15, 0.2), True, 1.02)  # slew faster than the last: not braking
    assert list(sent[-1].data) == [0.0] * 4
    g.command((0.0, 0.0, 0.0, 0.0), False, 1.03)
    g.command((0.1, 0.0, 0.0, 0.0), False, 1.04)
    g.command((-0.05, 0.0, 0.0, 0.0), True, 1.05)  # reversing: not braking
    assert list(sent[-1].data) == [0.0] * 4
    g.tick(1.06)  # at rest and stopped: the watchdog repeats the zero
    assert len(sent) == 7 and not np.any(sent[-1].data)


def test_trajectory_points_lead_the_measured_joints_and_the_hold_keeps_where_the_stop_began():
    g, sent = gate(TRAJECTORY)
    g.command((0.1, 0.2, 0.3, 0.4), False, 1.0)  # no joint state yet: cannot be placed, and nothing to hold
    assert sent == [] and "hold_unknown" in g.causes.counts and "no_joint_state" in g.causes.counts
    g.joint_state((1.0, 2.0, 3.0, 4.0), 1.0)
    g.command((0.1, 0.2, 0.3, 0.4), False, 1.01)
    p = sent[-1].points[0]
    assert list(sent[-1].joint_names) == ["telescope", "slew", "tilt", "lift"]
    assert list(p.positions) == pytest.approx([4.02, 1.005, 3.015, 2.01]) and list(p.velocities) == [0.4, 0.1, 0.3, 0.2]
    g.command((0.1, 0.2, 0.3, 0.4), True, 1.02)
    g.joint_state((1.1, 2.1, 3.1, 4.1), 1.03)  # the robot coasts on: the hold stays where the stop began
    g.tick(1.04)
    for m in sent[-2:]:
        assert list(m.points[0].positions) == [4.0, 1.0, 3.0, 2.0] and not np.any(m.points[0].velocities)
    g.command((0.1, 0.2, 0.3, 0.4), False, 1.2)  # the joint state is 0.17 s old (> 0.1): hold, not a guess
    assert list(sent[-1].points[0].positions) == [4.0, 1.0, 3.0, 2.0]
