"""The one-call build of a URDF robot for a scene: its parts agree with each other."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from urdf_helpers import PANDA, R2D2

from clearance.server.model.urdf_robot import build_urdf_robot


def test_build_urdf_robot_parts_fit_together(tmp_path):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix()
    T[:3, 3] = [1.0, 0.0, 0.2]
    r = build_urdf_robot(PANDA, name="arm", T_world_base=T, spacing_m=0.03, self_collision_samples=200, cache_dir=tmp_path)
    assert r.name == "arm" and r.tree.name == "arm" and set(r.build_s) == {"load", "meshes", "clouds", "self_collision"}
    assert all(c.frame == f"arm.{c.link}" for c in r.clouds.values())
    links_in_pairs = {x for p in list(r.self_collision.checked) + list(r.self_collision.disabled) for x in p}
    assert links_in_pairs == set(r.clouds)  # pairs over exactly the links that have clouds
    q = dict.fromkeys(r.tree.joint_names, 0.0)
    q["panda_joint4"] = -1.0
    poses = r.poses_from_joints(q)
    assert set(poses) == set(r.clouds)
    np.testing.assert_allclose(poses["panda_link0"], T, atol=1e-15)  # the base link sits at the base pose
    table = r.joint_table()
    assert [j["name"] for j in table] == list(r.tree.joint_names)
    assert table[3] == {"name": "panda_joint4", "type": "revolute", "lower": -3.1416, "upper": 0.0, "velocity_max": 2.175,
                        "acceleration_max": None, "effort_max": 87.0}
    assert any(tmp_path.iterdir())  # the self-collision result was cached


def test_joint_table_says_none_for_no_limit():
    r = build_urdf_robot(R2D2, spacing_m=0.05, self_collision_samples=50)
    wheel = next(j for j in r.joint_table() if j["name"] == "right_front_wheel_joint")
    assert wheel["type"] == "continuous" and wheel["lower"] is None and wheel["upper"] is None
