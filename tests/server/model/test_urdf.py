"""URDF loading: the model read from real robots, package:// resolution, and every kind of bad input."""
from __future__ import annotations

import dataclasses
import math
import os
import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from urdf_helpers import IIWA, PANDA, R2D2, XARM6, box_collision, joint, link, robot, write

from clearance.proto.errors import InvalidInput
from clearance.server.model.link_geometry import link_meshes
from clearance.server.model.ros_packages import PackageSearch
from clearance.server.model.urdf import (
    CONTINUOUS,
    FIXED,
    PRISMATIC,
    REVOLUTE,
    EmptyMesh,
    JointCycle,
    MeshFileMissing,
    SeveralRoots,
    TwoParents,
    UnknownLink,
    UnknownPackage,
    URDFError,
    URDFMeshError,
    URDFParseError,
    load_urdf,
)

MESH = '<collision><geometry><mesh filename="{}"/></geometry></collision>'


def test_iiwa_model():
    r = load_urdf(IIWA)
    assert r.name == "lbr_iiwa" and r.base_link == "lbr_iiwa_link_0"
    assert r.link_names == tuple(f"lbr_iiwa_link_{i}" for i in range(8))
    assert r.actuated_joints == tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
    j2 = r.joint("lbr_iiwa_joint_2")
    assert (j2.type, j2.parent, j2.child) == (REVOLUTE, "lbr_iiwa_link_1", "lbr_iiwa_link_2")
    # <origin xyz="0 0 0.2025" rpy="1.57079632679 0 3.14159265359"/>: fixed-axis X, Y, Z
    R = Rotation.from_euler("xyz", [1.57079632679, 0.0, 3.14159265359]).as_matrix()
    np.testing.assert_allclose(j2.T_parent_origin[:3, :3], R, atol=1e-15)
    np.testing.assert_allclose(j2.T_parent_origin[:3, 3], [0.0, 0.0, 0.2025], atol=0)
    np.testing.assert_array_equal(j2.axis, [0.0, 0.0, 1.0])
    assert (j2.lower, j2.upper, j2.velocity_max, j2.effort_max) == (-2.09439510239, 2.09439510239, 10.0, 300.0)
    for i, l in enumerate(r.links):
        (g,) = l.collisions
        assert g.kind == "mesh" and g.mesh_path == os.path.join(os.path.dirname(IIWA), "meshes", f"link_{i}.stl")
        np.testing.assert_array_equal(g.scale, [1.0, 1.0, 1.0])
    assert r.parent_joint("lbr_iiwa_link_0") is None and r.parent_joint("lbr_iiwa_link_3").name == "lbr_iiwa_joint_3"
    assert len(r.sha256) == 64


def test_panda_fixed_prismatic_mimic_and_package_uris():
    r = load_urdf(PANDA)
    assert r.actuated_joints == tuple(f"panda_joint{i}" for i in range(1, 8)) + ("panda_finger_joint1",)
    f2 = r.joint("panda_finger_joint2")
    assert f2.type == PRISMATIC and not f2.actuated
    assert (f2.mimic.joint, f2.mimic.multiplier, f2.mimic.offset) == ("panda_finger_joint1", 1.0, 0.0)
    np.testing.assert_array_equal(f2.axis, [0.0, -1.0, 0.0])
    assert r.joint("panda_joint8").type == FIXED
    assert r.link("panda_link8").collisions == () and r.link("panda_grasptarget").collisions == ()
    # package://meshes/collision/link0.obj: the URDF's folder holds "meshes"
    assert r.link("panda_link0").collisions[0].mesh_path == os.path.join(os.path.dirname(PANDA), "meshes", "collision", "link0.obj")


def test_xarm_root_without_geometry_and_named_package():
    r = load_urdf(XARM6)
    assert r.base_link == "world" and r.link("world").collisions == ()
    g = r.link("link1").collisions[0]
    assert g.mesh_uri == "package://xarm_description/meshes/xarm6/collision/link1_vhacd.obj"
    assert os.path.isfile(g.mesh_path) and os.path.dirname(XARM6) in g.mesh_path


def test_r2d2_continuous_and_primitives():
    r = load_urdf(R2D2)
    types = {j.name: j.type for j in r.joints}
    assert types["right_front_wheel_joint"] == CONTINUOUS and types["gripper_extension"] == PRISMATIC
    wheel = r.joint("right_front_wheel_joint")
    assert (wheel.lower, wheel.upper) == (-math.inf, math.inf)
    kinds = {g.kind for l in r.links for g in l.collisions}
    assert {"box", "cylinder"} <= kinds


def test_model_is_immutable():
    r = load_urdf(IIWA)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.name = "x"
    with pytest.raises(ValueError):
        r.joints[0].T_parent_origin[0, 3] = 1.0
    with pytest.raises(ValueError):
        r.joints[0].axis[0] = 1.0


def test_tree_order_parents_first_actuated_in_document_order(tmp_path):
    # links and joints listed child first: the model orders links parents first, q keeps document order
    text = robot(link("c"), link("b"), link("a"),
                 joint("j_bc", "b", "c"), joint("j_ab", "a", "b"))
    r = load_urdf(write(tmp_path, text))
    assert r.link_names == ("a", "b", "c")
    assert [j.name for j in r.joints] == ["j_ab", "j_bc"]
    assert r.actuated_joints == ("j_bc", "j_ab")


# ------------------------------------------------------------------ bad input
def _bad(tmp_path, text):
    return write(tmp_path, text)


CASES = {
    "malformed": ('<robot name="r"><link name="a"></robot>', URDFParseError, "line 1, column", "not well-formed XML"),
    "not_robot": ('<model name="r"/>', URDFParseError, "<model>", "expected the root element <robot>"),
    "robot_without_name": ("<robot><link name='a'/></robot>", URDFParseError, "<robot>", "missing the attribute name"),
    "link_without_name": (robot("<link/>"), URDFParseError, "<link>", "missing the attribute name"),
    "joint_without_child": (robot(link("a"), '<joint name="j" type="fixed"><parent link="a"/></joint>'),
                            URDFParseError, "joint 'j'", "missing the element <child"),
    "bad_number": (robot(link("a"), link("b"), joint("j", "a", "b", rpy="0 0 x")), URDFParseError,
                   "joint 'j' <origin> rpy", "expected 3 finite number(s), got '0 0 x'"),
    "two_numbers": (robot(link("a"), link("b"), joint("j", "a", "b", xyz="0 1")), URDFParseError,
                    "joint 'j' <origin> xyz", "got '0 1'"),
    "bad_type": (robot(link("a"), link("b"), joint("j", "a", "b", "hinge")), URDFParseError, "joint 'j'", "unsupported type 'hinge'"),
    "floating": (robot(link("a"), link("b"), joint("j", "a", "b", "floating")), URDFParseError, "joint 'j'", "unsupported type 'floating'"),
    "no_limit": (robot(link("a"), link("b"), '<joint name="j" type="revolute"><parent link="a"/><child link="b"/></joint>'),
                 URDFParseError, "joint 'j'", "needs <limit"),
    "lower_above_upper": (robot(link("a"), link("b"), joint("j", "a", "b", lo=1.0, hi=-1.0)), URDFParseError,
                          "joint 'j' <limit>", "expected lower <= upper"),
    "zero_axis": (robot(link("a"), link("b"), joint("j", "a", "b", axis="0 0 0")), URDFParseError,
                  "joint 'j' <axis xyz>", "non-zero axis"),
    "geometry_missing": (robot(link("a", "<collision><origin xyz='0 0 0'/></collision>")), URDFParseError,
                         "link 'a' <collision 0>", "expected <geometry> holding one of"),
    "capsule": (robot(link("a", "<visual><geometry><capsule radius='1' length='1'/></geometry></visual>")), URDFParseError,
                "link 'a' <visual 0>", "got <capsule>"),
    "negative_box": (robot(link("a", box_collision("1 -1 1"))), URDFParseError, "link 'a' <collision 0> <box size>", "positive"),
    "duplicate_link": (robot(link("a"), link("a")), URDFParseError, "link 'a'", "defined twice"),
    "duplicate_joint": (robot(link("a"), link("b"), link("c"), joint("j", "a", "b"), joint("j", "a", "c")), URDFParseError,
                        "joint 'j'", "defined twice"),
    "unknown_child": (robot(link("a"), joint("j", "a", "zzz")), UnknownLink, "joint 'j' <child link='zzz'>", "unknown link 'zzz' (links: a)"),
    "unknown_parent": (robot(link("a"), joint("j", "zzz", "a")), UnknownLink, "joint 'j' <parent link='zzz'>", "unknown link 'zzz'"),
    "two_parents": (robot(link("a"), link("b"), link("c"), joint("j1", "a", "c"), joint("j2", "b", "c")), TwoParents,
                    "joint 'j2'", "link 'c' already has a parent, joint 'j1'"),
    "cycle_without_root": (robot(link("a"), link("b"), link("c"), joint("j1", "a", "b"), joint("j2", "b", "c"), joint("j3", "c", "a")),
                           JointCycle, "<robot>", "no root link"),
    "cycle_off_the_root": (robot(link("r"), link("a"), link("b"), joint("j0", "r", "a"), joint("j1", "a", "b"), joint("j2", "b", "a")),
                           TwoParents, "joint 'j2'", "link 'a' already has a parent"),
    "detached_cycle": (robot(link("r"), link("a"), link("b"), joint("j1", "a", "b"), joint("j2", "b", "a")),
                       JointCycle, "joint", "closes a cycle of joints (a -> b -> a)"),
    "self_loop": (robot(link("a"), link("b"), joint("j", "a", "b"), joint("k", "b", "b")), TwoParents, "joint 'k'", "already has a parent"),
    "two_roots": (robot(link("a"), link("b")), SeveralRoots, "<robot>", "2 root links ('a', 'b')"),
    "mimic_unknown": (robot(link("a"), link("b"), joint("j", "a", "b", extra='<mimic joint="nope"/>')), URDFParseError,
                      "joint 'j' <mimic joint='nope'>", "unknown joint 'nope'"),
    "mimic_fixed": (robot(link("a"), link("b"), link("c"), joint("f", "a", "b", "fixed"), joint("m", "b", "c", extra='<mimic joint="f"/>')),
                    URDFParseError, "joint 'm' <mimic joint='f'>", "is fixed"),
    "mimic_loop": (robot(link("a"), link("b"), link("c"), joint("m1", "a", "b", extra='<mimic joint="m2"/>'),
                         joint("m2", "b", "c", extra='<mimic joint="m1"/>')), URDFParseError, "joint 'm1'", "in a loop (m1 -> m2 -> m1)"),
    "missing_mesh": (robot(link("a", MESH.format("meshes/nope.stl"))), MeshFileMissing,
                     "link 'a' <collision 0> <mesh filename='meshes/nope.stl'>", "no such mesh file"),
    "unknown_package": (robot(link("a", MESH.format("package://no_such_pkg/m.stl"))), UnknownPackage,
                        "link 'a' <collision 0> <mesh filename='package://no_such_pkg/m.stl'>", "unknown package 'no_such_pkg'"),
    "unknown_scheme": (robot(link("a", MESH.format("http://example.com/m.stl"))), URDFParseError,
                       "<mesh filename='http://example.com/m.stl'>", "unsupported URI scheme 'http'"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_urdf_message_names_file_element_and_problem(tmp_path, case):
    text, kind, element, problem = CASES[case]
    path = _bad(tmp_path, text)
    with pytest.raises(kind) as info:
        load_urdf(path, env={})
    e = info.value
    assert isinstance(e, InvalidInput) and isinstance(e, URDFError)
    msg = str(e)
    assert msg.startswith(f"{path}: ") and msg == f"{e.file}: {e.element}: {e.problem}", msg
    assert element in e.element and problem in e.problem, msg
    again = pickle.loads(pickle.dumps(e))  # errors cross process boundaries (the slow lane)
    assert type(again) is type(e) and str(again) == msg


def test_unreadable_file(tmp_path):
    with pytest.raises(URDFParseError, match=r"nope\.urdf: file: cannot read"):
        load_urdf(tmp_path / "nope.urdf")


def _stl_box(path, size=(1.0, 1.0, 1.0)):
    import trimesh

    trimesh.creation.box(extents=size).export(path)


def test_mesh_that_loads_as_nothing(tmp_path):
    with open(tmp_path / "empty.obj", "w") as f:
        f.write("# only vertices\nv 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with open(tmp_path / "flat.obj", "w") as f:  # a triangle without area
        f.write("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    for name in ("empty.obj", "flat.obj"):
        path = write(tmp_path, robot(link("a", MESH.format(name))))
        r = load_urdf(path)  # the file is there: found at load time, loaded by link_meshes
        with pytest.raises(EmptyMesh) as info:
            link_meshes(r)
        assert str(info.value).startswith(f"{path}: link 'a' <collision 0> <mesh filename='{name}'>: ")
        assert "loads as nothing" in str(info.value)


def test_corrupt_mesh(tmp_path):
    with open(tmp_path / "bad.stl", "wb") as f:
        f.write(b"\x00\x01garbage" * 10)
    path = write(tmp_path, robot(link("a", MESH.format("bad.stl"))))
    with pytest.raises(URDFMeshError, match=r"link 'a' <collision 0> <mesh filename='bad.stl'>: "):
        link_meshes(load_urdf(path))


# ------------------------------------------------------------------ mesh URIs
def _package(root, name, *, xml=True):
    d = os.path.join(os.fspath(root), name)
    os.makedirs(os.path.join(d, "meshes"), exist_ok=True)
    if xml:
        with open(os.path.join(d, "package.xml"), "w") as f:
            f.write(f"<package><name>{name}</name></package>")
    _stl_box(os.path.join(d, "meshes", "m.stl"))
    return d


def _mesh_path(path, **kw):
    return load_urdf(path, **kw).link("a").collisions[0].mesh_path


def test_package_from_explicit_paths_and_environment(tmp_path):
    ws = tmp_path / "ws" / "src"
    pkg = _package(ws / "repo", "my_robot")  # two levels down, found through its package.xml
    urdf = write(tmp_path / "elsewhere", robot(link("a", MESH.format("package://my_robot/meshes/m.stl"))))
    want = os.path.join(pkg, "meshes", "m.stl")
    with pytest.raises(UnknownPackage):
        _mesh_path(urdf, env={})
    assert _mesh_path(urdf, package_paths=[ws], env={}) == want       # a folder holding it (nested)
    assert _mesh_path(urdf, package_paths=[pkg], env={}) == want      # the package folder itself
    assert _mesh_path(urdf, env={"ROS_PACKAGE_PATH": f"/nonexistent{os.pathsep}{ws}"}) == want
    prefix = tmp_path / "install"
    share_pkg = _package(prefix / "share", "my_robot", xml=False)
    assert _mesh_path(urdf, env={"AMENT_PREFIX_PATH": str(prefix)}) == os.path.join(share_pkg, "meshes", "m.stl")
    # explicit folders come before the environment's
    assert _mesh_path(urdf, package_paths=[pkg], env={"AMENT_PREFIX_PATH": str(prefix)}) == want


def test_unknown_package_lists_the_searched_folders(tmp_path):
    urdf = write(tmp_path, robot(link("a", MESH.format("package://ghost/m.stl"))))
    with pytest.raises(UnknownPackage) as info:
        load_urdf(urdf, package_paths=[tmp_path / "p1"], env={"ROS_PACKAGE_PATH": str(tmp_path / "p2")})
    assert str(tmp_path / "p1") in str(info.value) and str(tmp_path / "p2") in str(info.value)


def test_an_installed_python_package_is_the_last_resort(tmp_path, monkeypatch):
    """package://<pkg>/... names an installed Python package when no ROS package of that name is found
    (pybullet_data ships robots that way); found without importing it, and after every other rule."""
    import importlib
    import sys

    site = tmp_path / "site"
    pkg = _package(site, "robot_meshes_pkg", xml=False)
    with open(os.path.join(pkg, "__init__.py"), "w") as f:
        f.write("raise RuntimeError('imported')\n")  # finding it must not run it
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    urdf = write(tmp_path / "elsewhere", robot(link("a", MESH.format("package://robot_meshes_pkg/meshes/m.stl"))))
    assert _mesh_path(urdf, env={}) == os.path.join(pkg, "meshes", "m.stl")
    assert "robot_meshes_pkg" not in sys.modules
    ros = _package(tmp_path / "ws", "robot_meshes_pkg")  # a ROS package of that name comes first
    assert _mesh_path(urdf, env={"ROS_PACKAGE_PATH": str(tmp_path / "ws")}) == os.path.join(ros, "meshes", "m.stl")


def test_description_package_layout_needs_no_setup(tmp_path):
    pkg = _package(tmp_path, "arm_description")
    urdf = write(os.path.join(pkg, "urdf"), robot(link("a", MESH.format("package://arm_description/meshes/m.stl"))))
    assert _mesh_path(urdf, env={}) == os.path.join(pkg, "meshes", "m.stl")


def test_file_uris_and_relative_paths(tmp_path):
    _stl_box(tmp_path / "abs.stl")
    os.makedirs(tmp_path / "sub" / "meshes")
    _stl_box(tmp_path / "sub" / "meshes" / "rel.stl")
    d = tmp_path / "sub"
    for uri, want in [(f"file://{tmp_path}/abs.stl", tmp_path / "abs.stl"),
                      ("file://meshes/rel.stl", d / "meshes" / "rel.stl"),
                      ("meshes/rel.stl", d / "meshes" / "rel.stl"),
                      ("./meshes/../meshes/rel.stl", d / "meshes" / "rel.stl"),
                      (str(tmp_path / "abs.stl"), tmp_path / "abs.stl")]:
        urdf = write(d, robot(link("a", MESH.format(uri))))
        assert _mesh_path(urdf, env={}) == str(want), uri


def test_package_search_order_is_explicit_then_ros_then_ament(tmp_path):
    s = PackageSearch.from_sources([tmp_path / "x"], env={"ROS_PACKAGE_PATH": f"{tmp_path}/r1:{tmp_path}/r2",
                                                          "AMENT_PREFIX_PATH": f"{tmp_path}/install"})
    assert s.package_dirs == (str(tmp_path / "x"), str(tmp_path / "r1"), str(tmp_path / "r2"), str(tmp_path / "install" / "share"))


# ------------------------------------------------------------------ robots we did not ship
def test_a_package_whose_folder_and_package_xml_names_differ(tmp_path):
    """example-robot-data's wheel: share/example-robot-data holds a package.xml named example_robot_descriptions,
    and the URDFs say package://example-robot-data/...: found by the ament index's name (a share folder or a
    prefix, through --package-path or AMENT_PREFIX_PATH) and by folder name (pinocchio's package_dirs), as ROS
    tools and pinocchio find it; a package.xml's own name still finds its folder."""
    prefix = tmp_path / "prefix"
    share = prefix / "share"
    pkg = _package(share, "example-robot-data", xml=False)
    with open(os.path.join(pkg, "package.xml"), "w") as f:
        f.write("<package><name>example_robot_descriptions</name></package>")
    urdf = write(tmp_path / "elsewhere", robot(link("a", MESH.format("package://example-robot-data/meshes/m.stl"))))
    want = os.path.join(pkg, "meshes", "m.stl")
    assert _mesh_path(urdf, package_paths=[share], env={}) == want  # a folder of that name under a package path
    index = share / "ament_index" / "resource_index" / "packages"
    os.makedirs(index)
    (index / "example-robot-data").write_text("")
    for kw in ({"package_paths": [share]}, {"package_paths": [prefix]}, {"env": {"AMENT_PREFIX_PATH": str(prefix)}}):
        assert _mesh_path(urdf, **{"env": {}, **kw}) == want, kw
    by_xml = write(tmp_path / "other", robot(link("a", MESH.format("package://example_robot_descriptions/meshes/m.stl"))))
    assert _mesh_path(by_xml, package_paths=[share], env={}) == want


def test_an_ament_index_entry_wins_over_a_folder_of_that_name(tmp_path):
    """In one package path, the ament index's entry (rule a) before a folder of that name (b) before a package.xml (c)."""
    prefix = tmp_path / "install"
    listed = _package(prefix / "share", "arm", xml=False)
    index = prefix / "share" / "ament_index" / "resource_index" / "packages"
    os.makedirs(index)
    (index / "arm").write_text("")
    stray = _package(prefix, "arm", xml=False)  # install/arm: a folder of that name, not in the index
    _package(prefix / "src", "other")
    with open(os.path.join(prefix, "src", "other", "package.xml"), "w") as f:
        f.write("<package><name>arm</name></package>")
    urdf = write(tmp_path / "elsewhere", robot(link("a", MESH.format("package://arm/meshes/m.stl"))))
    assert _mesh_path(urdf, package_paths=[prefix], env={}) == os.path.join(listed, "meshes", "m.stl")
    os.remove(index / "arm")
    assert _mesh_path(urdf, package_paths=[prefix], env={}) == os.path.join(stray, "meshes", "m.stl")
    import shutil

    shutil.rmtree(stray)
    shutil.rmtree(prefix / "share")
    assert _mesh_path(urdf, package_paths=[prefix], env={}) == os.path.join(prefix, "src", "other", "meshes", "m.stl")


def test_an_unknown_package_says_where_it_was_looked_for(tmp_path):
    urdf = write(tmp_path / "robot" / "urdf", robot(link("a", MESH.format("package://ghost/m.stl"))))
    with pytest.raises(UnknownPackage) as info:
        load_urdf(urdf, package_paths=[tmp_path / "p1"], env={"AMENT_PREFIX_PATH": str(tmp_path / "install")})
    msg = str(info.value)
    assert "unknown package 'ghost'" in msg
    assert f"package paths [{tmp_path / 'p1'}, {tmp_path / 'install' / 'share'}]" in msg
    assert "an ament index listing 'ghost', a folder named 'ghost', a package.xml naming it" in msg
    assert f"the URDF's folder and its ancestors [{tmp_path / 'robot' / 'urdf'}, {tmp_path / 'robot'}" in msg
    assert "the installed Python packages" in msg


def test_a_mimic_tag_on_a_fixed_joint_is_ignored_with_one_warning(tmp_path, caplog):
    """talos_reduced.urdf's gripper joints: pinocchio and yourdfpy load it; a fixed joint has no value to follow."""
    path = write(tmp_path, robot(link("a"), link("b"), link("c"), link("d"), joint("j", "a", "b"),
                                 joint("f1", "b", "c", "fixed", extra='<mimic joint="j" multiplier="2"/>'),
                                 joint("f2", "c", "d", "fixed", extra='<mimic joint="j"/>')))
    with caplog.at_level("WARNING", logger="clearance.server.model.urdf"):
        r = load_urdf(path)
    assert r.joint("f1").mimic is None and r.joint("f2").mimic is None and r.actuated_joints == ("j",)
    warnings = [rec.getMessage() for rec in caplog.records if rec.levelname == "WARNING"]
    assert len(warnings) == 1 and "2 fixed joint(s) carry a <mimic> tag" in warnings[0]
    assert "'f1', 'f2'" in warnings[0] and warnings[0].startswith(path)
