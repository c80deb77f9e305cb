"""An arm's scene as the controller reads it (controller.arm_scene): the shipped table scene, pairs, bad input."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from clearance.controller.arm_scene import (
    cloud_poses,
    default_scene_name,
    is_urdf_robot,
    link_clouds,
    load_arm,
    resolve_scene,
    world_clouds,
)
from clearance.proto.errors import InvalidInput, UnknownObject
from clearance.server.scene import scene_table

SCENE = resolve_scene("iiwa_table")


def _setup(**edit):
    t = scene_table(SCENE)
    for path, value in edit.items():
        *head, last = path.split("__")
        d = t
        for k in head:
            d = d[k]
        if value is None:
            d.pop(last)
        else:
            d[last] = value
    return load_arm(t, "iiwa", SCENE)


def test_the_shipped_scene_by_name_and_its_arm():
    assert SCENE.endswith(os.path.join("scenes", "iiwa_table.toml")) and os.path.isfile(SCENE)
    assert default_scene_name("iiwa_table") == "iiwa_table" and default_scene_name(None) == "paper"
    t = scene_table(SCENE)
    assert is_urdf_robot(t, "iiwa") and not is_urdf_robot(scene_table(None), "crane")
    s = load_arm(t, "iiwa", SCENE)
    k = s.kin
    assert (k.dof, k.tcp_link, k.task) == (7, "iiwa_tool", "position")
    np.testing.assert_allclose(k.tcp_offset_m, [0.0, 0.0, 0.10])
    np.testing.assert_allclose(np.degrees(k.v_max), 0.5 * np.array([85, 85, 100, 75, 130, 135, 135]))
    np.testing.assert_allclose(k.a_max, [3.0, 3.0, 3.0, 3.0, 4.0, 4.0, 4.0])
    np.testing.assert_allclose(np.degrees(k.q_centre), [0, 30, 0, -80, 0, 70, 0])
    assert s.gains["rho_0_m"] == 0.25 and s.range_m >= s.gains["rho_0_m"]


def test_pairs_every_link_with_geometry_against_the_world_and_the_self_pairs():
    s = _setup()
    env = {(a, b): m for a, b, m in s.pairs if b in ("table", "obstacles")}
    links = [f"iiwa_link_{i}" for i in range(8)] + ["iiwa_tool"]  # iiwa_link_ee has no geometry
    moving = [x for x in links if x != "iiwa_link_0"]  # the base is fixed: its distances never change
    assert set(env) == {(l, w) for l in moving for w in ("table", "obstacles")} - {("iiwa_link_1", "table")}
    assert set(env.values()) == {0.05}
    self_pairs = {(a, b): m for a, b, m in s.pairs if b not in ("table", "obstacles")}
    assert ("iiwa_link_0", "iiwa_link_5") in self_pairs and ("iiwa_link_5", "iiwa_link_7") in self_pairs
    assert set(self_pairs.values()) == {0.03}
    assert not any(abs(int(a[-1]) - int(b[-1])) == 1 for a, b in self_pairs if b[-1].isdigit())  # no adjacent links
    assert s.link_clouds_names == tuple(sorted(links))


def test_the_world_clouds_and_the_link_clouds_the_server_gets():
    s = _setup()
    w = world_clouds(s)
    assert set(w) == {"table", "obstacles"} and all(len(p) > 1000 for p in w.values())
    assert w["table"][:, 2].max() == pytest.approx(0.0) and w["table"][:, 2].min() == pytest.approx(-0.04)
    c = link_clouds(s)
    assert set(c) == set(s.link_clouds_names)
    assert c["iiwa_link_3"].frame == "iiwa.iiwa_link_3" and len(c["iiwa_link_3"].points_link) > 500
    P = cloud_poses(s, np.zeros(7))
    np.testing.assert_allclose(P["iiwa_link_4"][:3, 3], [0.0, 0.0, 0.78])  # 0.36 + 0.42: the elbow


def test_the_server_reads_the_arm_scene_into_the_controllers_very_model():
    """server.scene.load_scene of the arm's scene (its URDF robot, generate = "solids", the
    controller's [control] / [demo] tables accepted): the same pairs at the same margins and
    the same points, link and world clouds, as the controller's model (what the demo checks
    against the running server by sha256)."""
    from clearance.server.scene import load_scene

    setup = load_arm(scene_table(SCENE), "iiwa", SCENE)
    scene = load_scene(SCENE)
    server_pairs = {frozenset((p.a, p.b)): p.margin_m for p in scene.pairs}
    assert server_pairs == {frozenset((a, b)): m for a, b, m in setup.pairs}
    assert len(server_pairs) >= 20
    links = link_clouds(setup)
    world = world_clouds(setup)
    assert set(scene.clouds) == set(links) | set(world)
    for name, cloud in links.items():
        assert scene.clouds[name].frame == cloud.frame == f"iiwa.{cloud.link}"
        np.testing.assert_array_equal(scene.clouds[name].points_local, cloud.points_link)
    for name, pts in world.items():
        assert scene.clouds[name].frame == "world"
        np.testing.assert_array_equal(scene.clouds[name].points_local, pts)


@pytest.mark.parametrize("cloud, msg", [
    ({"generate": "solids", "frame": "world", "solids": []}, "clouds.w.solids"),
    ({"generate": "solids", "frame": "world", "solids": [{"kind": "box", "name": "b", "centre_m": [0, 0, 0],
                                                          "size_m": [1, 1, 1]}], "spacing_m": -1}, "clouds.w.spacing_m"),
    ({"generate": "solids", "frame": "world", "colour": "red",
      "solids": [{"kind": "box", "name": "b", "centre_m": [0, 0, 0], "size_m": [1, 1, 1]}]}, "colour"),
])
def test_a_bad_solids_cloud_is_refused_by_the_server_naming_the_field(cloud, msg):
    from clearance.server.scene import parse_scene

    with pytest.raises(InvalidInput, match=msg):
        parse_scene({"name": "s", "clouds": {"w": cloud}})


@pytest.mark.parametrize("edit,exc,msg", [
    ({"control__iiwa__tcp_link": "flange"}, UnknownObject, r"robot 'iiwa' has no TCP link 'flange'; links: iiwa_link_0"),
    ({"control__iiwa__tcp_link": "iiwa_link_2"}, InvalidInput,
     r"^robot 'iiwa': the chain to 'iiwa_link_2' has 2 joints \(iiwa_joint_1, iiwa_joint_2\), the position task needs at least 3$"),
    ({"control__iiwa__task": "pose", "control__iiwa__tcp_link": "iiwa_link_5"}, InvalidInput,
     r"the chain to 'iiwa_link_5' has 5 joints .* the pose task needs at least 6"),
    ({"control__iiwa": None}, InvalidInput, r"control\.iiwa: missing \(expected a table with tcp_link"),
    ({"control__iiwa__a_max": [1.0, 2.0]}, InvalidInput, r"control\.iiwa\.a_max: expected a list of 7 numbers"),
    ({"control__iiwa__speed": 1.0}, InvalidInput, r"control\.iiwa: unknown field\(s\) \['speed'\]"),
    ({"robots__iiwa__disable_pairs": [["iiwa_link_9", "table"]]}, InvalidInput,
     r"robots\.iiwa\.disable_pairs\[0\]: \('iiwa_link_9', 'table'\) is not a generated pair of robot 'iiwa'"),
    ({"robots__iiwa__cloud_prefix": "arm_"}, InvalidInput, r"robots\.iiwa\.cloud_prefix: .* not supported"),
    ({"robots__iiwa__urdf": "missing.urdf"}, InvalidInput, r"missing\.urdf: file: cannot read"),
])
def test_bad_scene_input_is_one_line_naming_the_field(edit, exc, msg):
    with pytest.raises(exc, match=msg) as e:
        _setup(**edit)
    assert "\n" not in str(e.value)


def test_the_controller_and_the_simulator_refuse_a_bad_tcp_link_at_start_with_one_line(tmp_path):
    text = open(SCENE).read().replace('urdf = "iiwa14/iiwa14.urdf"', f'urdf = "{os.path.dirname(SCENE)}/iiwa14/iiwa14.urdf"')
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('tcp_link = "iiwa_tool"', 'tcp_link = "iiwa_gripper"'))
    for module in ("clearance.controller.loop", "clearance.controller.sim.simulator"):
        r = subprocess.run([sys.executable, "-m", module, "--scene", str(bad), "--robot", "iiwa", "--listen",
                            "tcp/127.0.0.1:0"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 1, (module, r.stdout, r.stderr)
        lines = [x for x in (r.stdout + r.stderr).splitlines() if "cannot start" in x]
        assert len(lines) == 1 and "robot 'iiwa' has no TCP link 'iiwa_gripper'" in lines[0], r.stderr
    few = tmp_path / "few.toml"
    few.write_text(text.replace('tcp_link = "iiwa_tool"', 'tcp_link = "iiwa_link_2"'))
    r = subprocess.run([sys.executable, "-m", "clearance.controller.loop", "--scene", str(few), "--robot", "iiwa"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "the position task needs at least 3" in r.stderr
