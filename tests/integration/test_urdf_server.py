"""A URDF robot in a real server over real Zenoh.

The kuka_iiwa of pybullet_data, loaded by `clearance serve` from a scene file (with a base pose) or by
`--urdf`. Oracles we did not write: pinocchio (float64) and pybullet (float32, in a child process) for the
link frames, brute force (scipy's cdist over every point pair) for the distances. The server's link frames
are read back over Zenoh through clouds attached to the links at run time: one-point clouds at each link's
origin and 0.1 m along its x and y axes, each paired with a world point, so every joint request's reply
carries each link's frame (point_a_world) as the compiled path computed it.
"""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation
from urdf_helpers import IIWA, joint, link, robot, write
from urdf_oracles import pinocchio_frames, pybullet_frames

from clearance.proto.errors import ServerError
from clearance.server.model.tree_kinematics import KinematicTree
from clearance.server.model.urdf import load_urdf

LINKS = [f"lbr_iiwa_link_{i}" for i in range(8)]
BASE_XYZ, BASE_YAW_DEG = (0.3, -0.2, 0.1), 30.0
PROBE_M = 0.1
N_CONFIGS = 100


def _iiwa_scene(tmp_path) -> str:
    p = tmp_path / "iiwa_fk.toml"
    p.write_text(f"""name = "fk"
range_m = 2.0
[robots.iiwa]
urdf = "{IIWA}"
base_xyz_m = {list(BASE_XYZ)}
base_rpy_deg = [0.0, 0.0, {BASE_YAW_DEG}]
[clouds.environment]
generate = "environment_grid"
spacing_m = 0.05
box_centre_xy_m = [0.9, -0.2]
box_size_m = [0.3, 0.6, 0.5]
area_r_min_m = 0.3
area_r_max_m = 1.0
area_half_angle_deg = 180.0
scanner_xyz_m = false
""")
    return str(p)


def _frame_errors(F, ref):
    pos = np.linalg.norm(F[..., :3, 3] - ref[..., :3, 3], axis=-1).max()
    rot = max(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()
              for a, b in zip(F.reshape(-1, 4, 4), ref.reshape(-1, 4, 4)))
    return float(pos), float(rot)


def test_link_frames_and_distances_of_the_server_over_zenoh(tmp_path, daemon_factory, client_factory):
    d = daemon_factory("--scene", _iiwa_scene(tmp_path), scene="fk")
    c = client_factory(d)
    c.put_cloud("anchor", [[0.0, 0.0, 0.5]])
    probes = {"o": (0.0, 0.0, 0.0), "x": (PROBE_M, 0.0, 0.0), "y": (0.0, PROBE_M, 0.0)}
    for k, ln in enumerate(LINKS):  # attached at run time: posed by the robot's joints from now on
        for tag, p in probes.items():
            c.put_cloud(f"p{k}{tag}", [p], frame=f"iiwa.{ln}", pairs=[(f"p{k}{tag}", "anchor", 0.0)])
    info = next(r for r in c.objects().robots if r.name == "iiwa")
    assert {f"p{k}{t}" for k in range(8) for t in probes} <= set(info.clouds)

    tree = KinematicTree.from_robot(load_urdf(IIWA))  # maps q onto the oracles' joints only
    lo, hi = tree.sampling_bounds()
    Q = np.random.default_rng(16).uniform(lo, hi, size=(N_CONFIGS, tree.dof))
    F = np.tile(np.eye(4), (N_CONFIGS, len(LINKS), 1, 1))
    replies = []
    for b, q in enumerate(Q):
        r = c.distance(robot="iiwa", q=q.tolist())  # {"poses": {}, "robot", "q": [...]}: the compiled path's form
        replies.append(r)
        for k in range(len(LINKS)):
            o, x, y = (r.pair(f"p{k}{t}", "anchor").point_a_world for t in probes)
            ex, ey = (x - o) / PROBE_M, (y - o) / PROBE_M
            F[b, k, :3, :3] = np.column_stack([ex, ey, np.cross(ex, ey)])
            F[b, k, :3, 3] = o

    T_base = np.eye(4)
    T_base[:3, :3] = Rotation.from_euler("z", BASE_YAW_DEG, degrees=True).as_matrix()
    T_base[:3, 3] = BASE_XYZ
    pin_F = T_base @ pinocchio_frames(IIWA, tree, Q)
    pb_F = pybullet_frames(IIWA, tree, Q, T_base)
    pin_err, pb_err = _frame_errors(F, pin_F), _frame_errors(F, pb_F)
    print(f"\nserver link frames over {N_CONFIGS} configurations x {len(LINKS)} links: vs pinocchio "
          f"{pin_err[0]:.2e} m / {pin_err[1]:.2e} rad, vs pybullet (float32) {pb_err[0]:.2e} m / {pb_err[1]:.2e} rad")
    assert pin_err[0] <= 1e-9 and pin_err[1] <= 1e-9, pin_err
    assert pb_err[0] <= 1e-6 and pb_err[1] <= 2e-6, pb_err

    # distances of the server's link clouds (fetched over Zenoh) posed by pinocchio's frames, by brute force
    pts = {n: c.get_cloud(n)[1] for n in LINKS + ["environment"]}
    monitored = [(p.a, p.b) for p in c.objects().pairs if p.a in pts and p.b in pts]
    assert len(monitored) == 10  # 3 self pairs + 7 moving links x the environment
    worst, checked = 0.0, 0
    for b, r in enumerate(replies):
        world = {n: pts[n] @ pin_F[b, k, :3, :3].T + pin_F[b, k, :3, 3] for k, n in enumerate(LINKS)}
        world["environment"] = pts["environment"]
        for a, bb in monitored:
            want = float(np.sqrt(cdist(world[a], world[bb], "sqeuclidean").min()))
            got = r.pair(a, bb).distance_m
            worst = max(worst, abs(got - want))
            checked += 1
    print(f"{checked} pair distances against brute force: max error {worst:.2e} m")
    assert worst <= 1e-9
    assert "Traceback" not in d.log()


def test_a_load_put_into_the_cranes_grabber_is_posed_by_its_joints(daemon_factory, client_factory):
    from clearance.server.bench.trajectories import scene_path_joints
    from clearance.server.scene import load_scene

    d = daemon_factory(scene="paper")
    c = client_factory(d)
    load = np.random.default_rng(5).normal(scale=0.08, size=(200, 3)) + [0.0, 0.0, -0.55]  # under the grabber
    c.put_cloud("load", load, frame="crane.grabber", pairs=[("load", "environment", 0.1)])
    assert "load" in next(r for r in c.objects().robots if r.name == "crane").clouds
    scene = load_scene(None)
    env = c.get_cloud("environment")[1]
    _, Q = scene_path_joints(scene, 60, 3)
    near = 0
    for q in Q:
        got = c.distance(robot="crane", q=q.tolist()).pair("load", "environment")
        T = scene.poses_from_joints("crane", q)["grabber"]
        want = float(np.sqrt(cdist(load @ T[:3, :3].T + T[:3, 3], env, "sqeuclidean").min()))
        if want <= scene.range_m:
            assert abs(got.distance_m - want) <= 1e-9
            near += 1
        else:
            assert got.clear
    assert near > 10
    with pytest.raises(ServerError) as info:  # a frame naming the robot but none of its links
        c.put_cloud("hook", load, frame="crane.hook")
    assert info.value.code == "invalid_argument" and "no link 'hook'" in info.value.message


def test_serve_urdf_lists_joints_and_generated_pairs_and_checks_joints(tmp_path, daemon_factory, client_factory):
    import yourdfpy

    from clearance.server.scan.pointfiles import write_points

    rng = np.random.default_rng(2)
    env = write_points(tmp_path / "scan.pcd", np.c_[rng.uniform(-1, 1, (3000, 2)), np.zeros(3000)])
    d = daemon_factory("--urdf", IIWA, "--environment", str(env), scene="lbr_iiwa")
    c = client_factory(d)
    (info,) = c.objects().robots
    u = yourdfpy.URDF.load(IIWA, load_meshes=False)
    assert info.kind == "urdf" and info.n_joints == 7 and [j.name for j in info.joints] == list(u.actuated_joint_names)
    for j in info.joints:
        lim = u.joint_map[j.name].limit
        assert j.type == "revolute" and (j.lower, j.upper) == (lim.lower, lim.upper)
    gen = {(g.a, g.b): g for g in info.generated_pairs}
    assert gen[("lbr_iiwa_link_0", "lbr_iiwa_link_1")].reason == "adjacent"
    assert gen[("lbr_iiwa_link_5", "lbr_iiwa_link_7")].reason == "never"
    assert gen[("lbr_iiwa_link_0", "environment")].reason == "fixed"
    assert gen[("lbr_iiwa_link_0", "lbr_iiwa_link_6")].monitored
    # clearance info shows the same
    out = subprocess.run([sys.executable, "-m", "clearance.client.cli", "info", "--connect", d.endpoint,
                          "--scene-name", "lbr_iiwa"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for frag in ("lbr_iiwa_joint_7  revolute  -3.05433  3.05433", "36 generated pairs, 10 monitored, 26 disabled",
                 "never", "adjacent", "fixed"):
        assert frag in out.stdout, (frag, out.stdout)
    # joints by name, in any order; an unknown name is named with the known ones; limits name the joint
    q = dict(zip([j.name for j in info.joints], [0.1, 0.2, 0.3, -0.4, 0.5, 0.6, 0.7]))
    by_name = c.distance(robot="lbr_iiwa", q=dict(reversed(list(q.items()))))
    by_list = c.distance(robot="lbr_iiwa", q=list(q.values()))
    assert [p.distance_m for p in by_name.pairs] == [p.distance_m for p in by_list.pairs]
    with pytest.raises(ServerError) as err:
        c.distance(robot="lbr_iiwa", q={**q, "wrist": 0.0})
    assert err.value.code == "invalid_argument" and "'wrist'" in err.value.message
    assert all(n in err.value.message for n in q)
    with pytest.raises(ServerError) as err:
        c.distance(robot="lbr_iiwa", q=[0.0, 3.0, 0, 0, 0, 0, 0])
    assert err.value.code == "invalid_argument" and "lbr_iiwa_joint_2 = 3.0 rad not in" in err.value.message
    assert d.alive and "Traceback" not in d.log()


# ------------------------------------------------------------------ bad URDFs at start
MESH = '<collision><geometry><mesh filename="{}"/></geometry></collision>'


def _bad_urdfs(tmp) -> list[tuple[str, list[str], list[str]]]:
    """(label, serve arguments, fragments of the one `cannot start:` line)."""
    (tmp / "empty.obj").write_text("# vertices only\nv 0 0 0\nv 1 0 0\nv 0 1 0\n")
    two = [link("a"), link("b"), link("c")]
    cases = {
        "not XML": ("<robot name='r'><link name='a'></robot>", ["line 1, column", "not well-formed XML"]),
        "missing mesh": (robot(link("a", MESH.format("meshes/gone.stl"))),
                         ["link 'a' <collision 0> <mesh filename='meshes/gone.stl'>", "no such mesh file"]),
        "unknown package": (robot(link("a", MESH.format("package://ghost_description/m.stl"))),
                            ["<mesh filename='package://ghost_description/m.stl'>", "unknown package 'ghost_description'"]),
        "joint cycle": (robot(*two, joint("j1", "a", "b"), joint("j2", "b", "c"), joint("j3", "c", "b")),
                        ["joint ", "cycle"]),
        "two parents": (robot(*two, joint("j1", "a", "b"), joint("j2", "c", "b"), joint("j3", "a", "c")),
                        ["joint 'j2'", "link 'b' already has a parent, joint 'j1'"]),
        "unknown link": (robot(link("a"), joint("j1", "a", "hand")), ["joint 'j1' <child link='hand'>", "unknown link 'hand'"]),
        "empty mesh": (robot(link("a", MESH.format("empty.obj"))),
                       ["link 'a' <collision 0> <mesh filename='empty.obj'>", "loads as nothing"]),
    }
    out = []
    for label, (text, frags) in cases.items():
        path = write(tmp, text, label.replace(" ", "_") + ".urdf")
        out.append((label, ["--urdf", path], [f"cannot start: {path}: ", *frags]))
    # the same URDF error from a scene file names the scene file and the field first
    scene = tmp / "scene.toml"
    scene.write_text(f"name = 's'\n[robots.r]\nurdf = '{tmp / 'unknown_link.urdf'}'\n")
    out.append(("in a scene file", ["--scene", str(scene)],
                [f"cannot start: {scene}: robots.r.urdf: {tmp / 'unknown_link.urdf'}: joint 'j1'", "unknown link 'hand'"]))
    # the flags: one scene per server; --environment belongs to --urdf
    out.append(("urdf and scene", ["--urdf", IIWA, "--scene", str(scene)], ["give --urdf, --scene or --empty, not two"]))
    out.append(("environment alone", ["--environment", str(tmp / "scan.pcd")], ["--environment and --package-path go with --urdf"]))
    return out


def test_bad_urdfs_are_refused_at_start_with_one_line(tmp_path):
    from integration.conftest import free_port

    cases = _bad_urdfs(tmp_path)
    procs = []
    for label, args, frags in cases:  # started together: each spends its time importing
        cmd = [sys.executable, "-m", "clearance.client.cli", "serve", "--listen", f"tcp/127.0.0.1:{free_port()}", *args]
        procs.append((label, frags, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
        if len(procs) % 4 == 0:
            time.sleep(1.0)
    failures = []
    for label, frags, p in procs:
        _, err = p.communicate(timeout=120)
        lines = [ln for ln in err.splitlines() if "cannot start" in ln]
        if p.returncode != 1 or len(lines) != 1 or not all(f in lines[0] for f in frags) or "Traceback" in err:
            failures.append(f"{label}: rc {p.returncode}, expected one line with {frags} in:\n{err[-800:]}")
    assert not failures, "\n\n".join(failures)
