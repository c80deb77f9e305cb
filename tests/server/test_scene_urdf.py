"""URDF robots in scene files: link clouds, generated self and environment pairs, the options, the errors."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from urdf_helpers import IIWA, box_collision, joint, link, robot, write

from clearance.proto.errors import InvalidInput
from clearance.server.engine import DistanceEngine
from clearance.server.model.urdf import URDFError
from clearance.server.scene import SceneError, load_scene, robot_from_scene, scene_table, urdf_scene

IIWA_SCENE = os.path.join(os.path.dirname(__file__), "..", "..", "server", "scenes", "iiwa.toml")

# A small arm of boxes: base (fixed to the world), l1 turning about z, l2 about y at its top, a geometry-less tool0.
ARM = robot(
    link("base", box_collision("0.3 0.3 0.1", "0 0 0.05")),
    link("l1", box_collision("0.1 0.1 0.4", "0 0 0.2")),
    link("l2", box_collision("0.4 0.08 0.08", "0.2 0 0")),
    link("tool0"),
    joint("j1", "base", "l1", xyz="0 0 0.1", lo=-3.0, hi=3.0),
    joint("j2", "l1", "l2", xyz="0 0 0.4", axis="0 1 0", lo=-1.5, hi=1.5),
    joint("tool", "l2", "tool0", "fixed", xyz="0.4 0 0"),
    name="arm",
)
FLOOR = "[clouds.floor]\nfile = 'floor.npy'\n"


def _arm_files(tmp_path):
    write(tmp_path, ARM, "urdf/arm.urdf")
    rng = np.random.default_rng(0)
    np.save(tmp_path / "floor.npy", np.c_[rng.uniform(-1, 1, (800, 2)), np.zeros(800)])
    np.save(tmp_path / "wall.npy", np.c_[np.full(300, 0.9), rng.uniform(-1, 1, 300), rng.uniform(0, 1, 300)])


def _scene(tmp_path, robot_table: str, rest: str = FLOOR, name: str = "scene.toml"):
    p = tmp_path / name
    p.write_text(f"name = 'urdf'\nrange_m = 1.0\n{robot_table}\n{rest}")
    return load_scene(p)


ARM_TABLE = "[robots.arm]\nurdf = 'urdf/arm.urdf'\nspacing_m = 0.02\nself_collision_samples = 300\n"


@pytest.fixture(scope="module")
def iiwa():
    return load_scene(IIWA_SCENE)


def test_the_shipped_iiwa_scene(iiwa):
    r = iiwa.robots["iiwa"]
    assert r.kind == "urdf" and r.dof == 7 and r.source.endswith(os.path.join("kuka_iiwa", "model.urdf"))
    links = [f"lbr_iiwa_link_{i}" for i in range(8)]
    assert set(iiwa.clouds) == {"environment", *links}
    for name in links:
        c = iiwa.clouds[name]
        assert (c.frame, c.robot, c.link) == (f"iiwa.{name}", "iiwa", name) and 250 <= len(c.points_local) <= 1700
    gen = iiwa.generated_pairs["iiwa"]
    reasons = {}
    for g in gen:
        reasons[g.reason] = reasons.get(g.reason, 0) + 1
    # MoveIt's matrix of the iiwa: adjacent links, pairs that never touch, and the base against the wrist
    assert reasons == {"": 10, "adjacent": 7, "never": 18, "fixed": 1}, reasons
    assert {frozenset((g.a, g.b)) for g in gen if g.kind == "self"} == {
        frozenset((a, b)) for i, a in enumerate(links) for b in links[i + 1:]}
    fixed = next(g for g in gen if g.reason == "fixed")
    assert (fixed.a, fixed.b, fixed.kind) == ("lbr_iiwa_link_0", "environment", "environment")  # the base never moves
    monitored = {frozenset((g.a, g.b)) for g in gen if g.monitored}
    assert monitored == {frozenset((p.a, p.b)) for p in iiwa.pairs}
    assert {p.margin_m for p in iiwa.pairs if "environment" in (p.a, p.b)} == {0.10}
    assert {p.margin_m for p in iiwa.pairs if "environment" not in (p.a, p.b)} == {0.05}


def test_iiwa_poses_and_distances_equal_brute_force(iiwa):
    r = iiwa.robots["iiwa"]
    e = DistanceEngine.of_scene(iiwa)
    lo, hi = r.tree.sampling_bounds()
    near = 0
    for q in np.random.default_rng(3).uniform(lo, hi, size=(20, 7)):
        poses = iiwa.poses_from_joints("iiwa", q)
        F = r.tree.link_poses(q)
        assert all(np.array_equal(poses[n], F[n]) for n in poses)
        got, ref = e.query(poses), e.query(poses, method="brute")
        fin = np.isfinite(ref.table[:, 0])
        assert np.array_equal(np.isfinite(got.table[:, 0]), fin)
        np.testing.assert_allclose(got.table[fin, 0], ref.table[fin, 0], rtol=0, atol=1e-9)
        near += int(fin.sum())
    assert near > 50


def test_base_pose_prefix_margins_and_environment_options(tmp_path):
    _arm_files(tmp_path)
    base = ("base_xyz_m = [0.5, -0.2, 0.3]\nbase_rpy_deg = [10.0, -20.0, 30.0]\ncloud_prefix = 'a_'\n"
            "self_margin_m = 0.03\nenv_margin_m = 0.2\nenv_clouds = ['floor']\n")
    rest = FLOOR + "[clouds.wall]\nfile = 'wall.npy'\n"
    s = _scene(tmp_path, ARM_TABLE + base, rest)
    plain = _scene(tmp_path, ARM_TABLE, rest, "plain.toml")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10.0, -20.0, 30.0], degrees=True).as_matrix()  # URDF rpy: fixed axes
    T[:3, 3] = [0.5, -0.2, 0.3]
    q = [0.4, -0.7]
    moved, ref = s.poses_from_joints("arm", q), plain.poses_from_joints("arm", q)
    assert set(moved) == {"a_base", "a_l1", "a_l2"} and set(ref) == {"base", "l1", "l2"}
    for ln in ("base", "l1", "l2"):
        np.testing.assert_allclose(moved["a_" + ln], T @ ref[ln], atol=1e-14)
        assert s.clouds["a_" + ln].frame == f"arm.{ln}"
    pairs = {frozenset((p.a, p.b)): p.margin_m for p in s.pairs}
    assert pairs[frozenset(("a_l1", "floor"))] == 0.2 and pairs[frozenset(("a_l2", "floor"))] == 0.2
    assert not any("wall" in k for k in pairs)  # env_clouds: the floor only
    assert {p.margin_m for p in plain.pairs if "wall" in (p.a, p.b)} == {0.10}  # default: every world cloud
    assert all(m == 0.03 for k, m in pairs.items() if "floor" not in k)


def test_disable_pairs_and_scene_pairs_override_the_generated(tmp_path):
    _arm_files(tmp_path)
    table = ARM_TABLE + "disable_pairs = [['l2', 'floor']]\n"
    rest = FLOOR + "[[pairs]]\na = 'base'\nb = 'l2'\nmargin_m = 0.07\n[[pairs]]\na = 'floor'\nb = 'l1'\nmargin_m = 0.3\n"
    s = _scene(tmp_path, table, rest)
    gen = {frozenset((g.a, g.b)): g for g in s.generated_pairs["arm"]}
    pairs = {frozenset((p.a, p.b)): p.margin_m for p in s.pairs}
    assert gen[frozenset(("l2", "floor"))].reason == "scene" and not gen[frozenset(("l2", "floor"))].monitored
    assert frozenset(("l2", "floor")) not in pairs
    assert gen[frozenset(("base", "l1"))].reason == "adjacent"
    assert gen[frozenset(("base", "l2"))].monitored and gen[frozenset(("base", "l2"))].reason == "scene"
    assert pairs[frozenset(("base", "l2"))] == 0.07 and pairs[frozenset(("l1", "floor"))] == 0.3
    assert gen[frozenset(("base", "floor"))].reason == "fixed"


def test_self_and_environment_ranges_of_the_generated_pairs(tmp_path):
    """self_range_m / env_range_m give the generated pairs their own ranges; a [[pairs]] entry
    naming a generated pair is the whole word on it (its range_m, or none); without them, none."""
    _arm_files(tmp_path)
    plain = _scene(tmp_path, ARM_TABLE, name="plain.toml")
    assert plain.pair_ranges == ()
    table = ARM_TABLE + "self_margin_m = 0.03\nself_range_m = 0.1\nenv_range_m = 0.4\n"
    rest = FLOOR + "[clouds.wall]\nfile = 'wall.npy'\n[[pairs]]\na = 'wall'\nb = 'l1'\nmargin_m = 0.1\n"
    s = _scene(tmp_path, table, rest)
    ranges = {frozenset((a, b)): r for a, b, r in s.pair_ranges}
    kinds = {frozenset((g.a, g.b)): g.kind for g in s.generated_pairs["arm"] if g.monitored}
    assert any(k == "self" for k in kinds.values())
    for key, kind in kinds.items():
        if key == frozenset(("wall", "l1")):
            assert key not in ranges  # listed without a range: the scene's
        else:
            assert ranges[key] == (0.1 if kind == "self" else 0.4), key
    eng = DistanceEngine.of_scene(s)
    assert {frozenset(k): r for k, r in eng.state.ranges.items()} == ranges
    listed = _scene(tmp_path, table, rest.replace("margin_m = 0.1\n", "margin_m = 0.1\nrange_m = 0.6\n"), "l.toml")
    assert {frozenset((a, b)): r for a, b, r in listed.pair_ranges}[frozenset(("wall", "l1"))] == 0.6


def test_two_robots_from_one_urdf_need_a_prefix(tmp_path):
    _arm_files(tmp_path)
    two = ARM_TABLE + ARM_TABLE.replace("[robots.arm]", "[robots.arm2]") + "base_xyz_m = [1.5, 0, 0]\n"
    with pytest.raises(SceneError, match=r"robots.arm2: the cloud of link 'base' would be named 'base'.*cloud_prefix"):
        _scene(tmp_path, two)
    s = _scene(tmp_path, two + "cloud_prefix = 'b_'\n", name="two.toml")
    assert {"base", "b_base"} <= set(s.clouds) and s.clouds["b_l2"].frame == "arm2.l2"
    assert any({p.a, p.b} == {"b_l1", "floor"} for p in s.pairs)


def test_a_cloud_attached_to_a_urdf_link(tmp_path):
    _arm_files(tmp_path)
    np.save(tmp_path / "gripper.npy", np.random.default_rng(1).normal(scale=0.02, size=(40, 3)))
    rest = FLOOR + "[clouds.gripper]\nfile = 'gripper.npy'\nrobot = 'arm'\nlink = 'tool0'\n"
    s = _scene(tmp_path, ARM_TABLE, rest)
    assert s.clouds["gripper"].frame == "arm.tool0"  # a link without geometry: a tool flange
    q = [0.2, 0.9]
    np.testing.assert_array_equal(s.poses_from_joints("arm", q)["gripper"], s.robots["arm"].link_poses(q)["tool0"])


@pytest.mark.parametrize("table, rest, match", [
    ("[robots.arm]\nurdf = 'nope.urdf'\n", FLOOR, r"robots.arm.urdf: .*nope.urdf: no such URDF file"),
    ("[robots.arm]\nurdf = 'package://ghost_description/robot.urdf'\n", FLOOR,
     r"robots.arm.urdf: package://ghost_description/robot.urdf: unknown package 'ghost_description'"),
    (ARM_TABLE + "colour = 'red'\n", FLOOR, r"robots.arm: unknown field\(s\) \['colour'\]"),
    (ARM_TABLE + "env_margin_m = 2.0\n", FLOOR, r"robots.arm.env_margin_m: expected <= range_m = 1.0"),
    (ARM_TABLE + "self_range_m = 1.2\n", FLOOR, r"robots.arm.self_range_m: expected <= range_m = 1.0 m .*got 1.2"),
    (ARM_TABLE + "self_margin_m = 0.05\nself_range_m = 0.04\n", FLOOR,
     r"robots.arm.self_range_m: expected >= self_margin_m = 0.05 m .*got 0.04"),
    (ARM_TABLE + "env_range_m = 0.05\n", FLOOR, r"robots.arm.env_range_m: expected >= env_margin_m = 0.1 m .*got 0.05"),
    (ARM_TABLE + "env_range_m = -1\n", FLOOR, r"robots.arm.env_range_m: expected a finite number > 0"),
    (ARM_TABLE.replace("0.02", "-0.01"), FLOOR, r"robots.arm.spacing_m"),
    (ARM_TABLE + "disable_pairs = [['l1', 'tool0']]\n", FLOOR, r"robots.arm.disable_pairs\[0\]: \('l1', 'tool0'\) is not"),
    (ARM_TABLE + "env_clouds = ['l1']\n", FLOOR, r"robots.arm.env_clouds: 'l1' is not a world-frame cloud"),
    (ARM_TABLE + "base_rpy_deg = [0, 0]\n", FLOOR, r"robots.arm.base_rpy_deg"),
    (ARM_TABLE, FLOOR + "[clouds.x]\ngenerate = 'link:l1'\nrobot = 'arm'\n", r"clouds.x.generate: .*a URDF robot"),
    (ARM_TABLE, FLOOR + "[clouds.x]\nfile = 'floor.npy'\nrobot = 'arm'\nlink = 'hand'\n",
     r"clouds.x.link: robot 'arm' has no link 'hand'"),
])
def test_bad_urdf_robot_tables(tmp_path, table, rest, match):
    _arm_files(tmp_path)
    with pytest.raises(SceneError, match=match) as info:
        _scene(tmp_path, table, rest)
    assert str(info.value).startswith(str(tmp_path / "scene.toml") + ": ")


def test_an_error_in_the_urdf_names_the_scene_field_and_the_urdf_element(tmp_path):
    _arm_files(tmp_path)
    write(tmp_path, ARM.replace('<parent link="l1"/>', '<parent link="l9"/>'), "urdf/arm.urdf")
    with pytest.raises(SceneError) as info:
        _scene(tmp_path, ARM_TABLE)
    msg = str(info.value)
    assert msg.startswith(f"{tmp_path / 'scene.toml'}: robots.arm.urdf: {tmp_path / 'urdf' / 'arm.urdf'}: joint 'j2'"), msg
    assert "unknown link 'l9'" in msg


def test_the_controller_refuses_a_urdf_robot(tmp_path):
    with pytest.raises(InvalidInput, match="robots.iiwa: a URDF robot"):
        robot_from_scene(scene_table(IIWA_SCENE), "iiwa")


def test_urdf_scene_of_serve_urdf(tmp_path):
    from clearance.server.scan.pointfiles import write_points

    _arm_files(tmp_path)
    env = write_points(tmp_path / "scan.pcd", np.load(tmp_path / "floor.npy"))
    s = urdf_scene(tmp_path / "urdf" / "arm.urdf", environment=env)
    assert s.name == "arm" and list(s.robots) == ["arm"] and s.clouds["environment"].frame == "world"
    assert len(s.clouds["environment"].points_local) == 800
    assert any({p.a, p.b} == {"l2", "environment"} for p in s.pairs)
    assert urdf_scene(tmp_path / "urdf" / "arm.urdf", name="cell").name == "cell"
    # errors are the URDF's own line: <file>: <element>: <what is wrong>
    with pytest.raises(URDFError, match=r"arm.urdf: line 1, column"):
        write(tmp_path, "<robot name='x'><link name='a'></robot>", "urdf/arm.urdf")
        urdf_scene(tmp_path / "urdf" / "arm.urdf")


def test_a_urdf_named_by_an_installed_python_package():
    s = load_scene(IIWA_SCENE)  # urdf = "package://pybullet_data/kuka_iiwa/model.urdf"
    assert os.path.samefile(s.robots["iiwa"].source, IIWA)
    assert math.isclose(s.range_m, 1.0)


def test_self_collision_results_may_be_cached(tmp_path, monkeypatch):
    _arm_files(tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    a = _scene(tmp_path, ARM_TABLE + "self_collision_cache = true\n")
    assert len(list((tmp_path / "xdg" / "clearance").glob("self_collision-*.json"))) == 1
    b = _scene(tmp_path, ARM_TABLE + "self_collision_cache = 'cache'\n", name="local.toml")  # relative to the scene
    assert len(list((tmp_path / "cache").glob("self_collision-*.json"))) == 1
    assert a.generated_pairs == b.generated_pairs
