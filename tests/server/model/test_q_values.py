"""The robot models take only numbers as joint values, in process too (scene.poses_from_joints,
the engine's callers): the crane's DH chain and a URDF tree, each naming the robot, the index and the type."""
from __future__ import annotations

import os

import numpy as np
import pytest

from clearance.proto.errors import InvalidInput
from clearance.server.scene import load_scene

IIWA_SCENE = os.path.join(os.path.dirname(__file__), "..", "..", "..", "server", "scenes", "iiwa_table.toml")
BAD = [(True, "bool True"), ("0.1", "str '0.1'"), ("nan", "str 'nan'"), (b"0.1", "bytes b'0.1'"), (None, "NoneType None")]


def test_the_crane_takes_numbers_only():
    crane = load_scene().robot("crane")
    assert crane.q_vector([0, 0.1, np.float32(0.0), np.int64(0)]).tolist() == [0.0, 0.1, 0.0, 0.0]
    for value, named in BAD:
        with pytest.raises(InvalidInput) as info:
            crane.q_vector([0.0, value, 0.0, 0.0])
        assert str(info.value) == f"q of robot 'crane': q[1]: expected a number (int or float), got {named}"
    with pytest.raises(InvalidInput, match="expected finite values"):
        crane.q_vector([0.0, float("nan"), 0.0, 0.0])


def test_a_urdf_tree_takes_numbers_only():
    scene = load_scene(IIWA_SCENE)
    name = next(iter(scene.robots))
    arm = scene.robot(name)
    q = [0.0] * arm.dof
    assert arm.q_vector(q).tolist() == q
    for value, named in BAD:
        bad = list(q)
        bad[3] = value
        with pytest.raises(InvalidInput) as info:
            scene.poses_from_joints(name, bad)
        assert str(info.value) == f"q of robot {name!r}: q[3]: expected a number (int or float), got {named}"
    with pytest.raises(InvalidInput, match="expected finite values, got .* = nan"):
        arm.q_vector([float("nan")] + q[1:])
