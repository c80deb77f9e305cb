"""ROS 2 bags (MCAP and sqlite3, written by rosbags' own writer) read as point files, and `clearance upload` of one."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from clearance.server.scan.pointcloud2 import FrameTable
from clearance.server.scan.pointfiles import PointFileError, read_points

pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_JAZZY)  # a bag recorded on Jazzy; the reader uses its own (Kilted) store
T = TS.types


def pointcloud2(points, stamp_s, frame="os_sensor"):
    """x, y, z float32 at offsets 0, 4, 8 and an intensity at 16 (point_step 20), NaN rows kept (is_dense false)."""
    n = len(points)
    rec = np.zeros(n, dtype=np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                                      "offsets": [0, 4, 8, 16], "itemsize": 20}))
    rec["x"], rec["y"], rec["z"] = np.asarray(points, dtype=np.float32).T
    rec["intensity"] = 7.0
    fields = [T["sensor_msgs/msg/PointField"](name=c, offset=o, datatype=7, count=1)
              for c, o in (("x", 0), ("y", 4), ("z", 8), ("intensity", 16))]
    return T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(stamp_s), nanosec=250), frame_id=frame),
        height=1, width=n, fields=fields, is_bigendian=False, point_step=20, row_step=20 * n,
        data=np.frombuffer(rec.tobytes(), dtype=np.uint8), is_dense=False)


def joint_state():
    return T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""),
        name=["slew"], position=np.array([0.1]), velocity=np.zeros(0), effort=np.zeros(0))


def write_bag(path, clouds, plugin):
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=TS)
        j = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        w.write(j, 10, TS.serialize_cdr(joint_state(), j.msgtype))
        for k, pc in enumerate(clouds):
            w.write(c, 100 + k, TS.serialize_cdr(pc, c.msgtype))


@pytest.fixture
def clouds():
    rng = np.random.default_rng(8)
    out = []
    for k in range(3):
        p = rng.uniform(-3, 3, size=(400, 3))
        p[::37] = np.nan  # no returns
        out.append(p)
    return out


@pytest.mark.parametrize("plugin,suffix", [(StoragePlugin.MCAP, ".mcap"), (StoragePlugin.SQLITE3, ".db3")])
def test_bag_messages_read_as_points(tmp_path, clouds, plugin, suffix):
    bag = tmp_path / "rec"
    write_bag(bag, [pointcloud2(p, 1700000000 + k) for k, p in enumerate(clouds)], plugin)
    file = next(bag.glob(f"*{suffix}"))
    for path in (bag, file):  # the bag's folder, or its storage file alone
        for k in (0, 1, 2, -1):
            got = read_points(path, topic="/points", message=k)
            want = clouds[k][np.isfinite(clouds[k]).all(axis=1)].astype(np.float32).astype(np.float64)
            assert np.array_equal(got, want)
        assert np.array_equal(read_points(path), read_points(path, topic="/points"))  # the only PointCloud2 topic
    # placed by a frame pose (a 90 degree turn about z and a shift)
    frames = FrameTable.parse(["os_sensor=1,2,3,0,0,0.7071067811865476,0.7071067811865476"])
    got = read_points(file, topic="/points", message=1, frames=frames)
    p = clouds[1][np.isfinite(clouds[1]).all(axis=1)].astype(np.float32).astype(np.float64)
    assert np.allclose(got, np.c_[-p[:, 1] + 1, p[:, 0] + 2, p[:, 2] + 3], atol=1e-12)


def test_bag_errors_name_what_is_wrong(tmp_path, clouds):
    bag = tmp_path / "rec"
    write_bag(bag, [pointcloud2(clouds[0], 1, frame="lidar")], StoragePlugin.MCAP)
    cases = [
        (dict(topic="/scan"), "no topic '/scan' in the bag; it has ['/joint_states (sensor_msgs/msg/JointState)'"),
        (dict(topic="/joint_states"), "expected sensor_msgs/msg/PointCloud2 messages, got ['sensor_msgs/msg/JointState']"),
        (dict(topic="/points", message=5), "message index 5 out of range: it has 1 message(s)"),
        (dict(topic="/points", frames=FrameTable.parse(["os_sensor=0,0,0"])), "unknown frame_id 'lidar'"),
    ]
    for kw, says in cases:
        with pytest.raises(PointFileError) as e:
            read_points(bag, **kw)
        assert says in str(e.value) and str(bag) in str(e.value)
    # a message with a bad layout inside a bag
    bad = pointcloud2(clouds[0], 1)
    bad.row_step = 10
    bag2 = tmp_path / "bad"
    write_bag(bag2, [bad], StoragePlugin.MCAP)
    with pytest.raises(PointFileError, match="row_step 10 is inconsistent"):
        read_points(bag2, topic="/points")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(PointFileError, match="not a readable ROS 2 bag"):
        read_points(junk)
    with pytest.raises(PointFileError, match="applies to ROS 2 bags"):
        np.save(tmp_path / "a.npy", clouds[1][:3])
        read_points(tmp_path / "a.npy", topic="/points")


def test_upload_reads_a_bag(tmp_path, clouds):
    """`clearance upload rec.mcap --topic /points --dry-run --out`: the message's points, placed, downsampled."""
    bag = tmp_path / "rec"
    write_bag(bag, [pointcloud2(p, 1700000000 + k) for k, p in enumerate(clouds)], StoragePlugin.MCAP)
    out = tmp_path / "env.npy"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "upload", str(next(bag.glob("*.mcap"))),
                        "--topic", "/points", "--message", "-1", "--as", "environment", "--frame-pose",
                        "os_sensor=0,0,2", "--spacing-m", "0", "--dry-run", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "frame_id 'os_sensor' placed by --frame-pose" in r.stdout and "message -1 of 3" in r.stdout
    p = clouds[2][np.isfinite(clouds[2]).all(axis=1)].astype(np.float32).astype(np.float64)
    assert np.array_equal(np.load(out), p + [0, 0, 2])
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "upload", str(bag), "--topic", "/nope",
                        "--as", "environment", "--dry-run"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "no topic '/nope'" in r.stderr and "Traceback" not in r.stderr


def test_upload_self_filters_a_bags_cloud_at_its_stamp_from_the_bags_joint_states(tmp_path):
    """A recorded camera frame of the iiwa while it moves: the robot posed at the cloud's stamp by interpolating the
    bag's joint states (100 Hz, stamped), brute force over the message's points as the oracle."""
    import selffilter_oracle
    from scipy.spatial import cKDTree

    from clearance.server.scan.depth_image import Camera
    from clearance.server.scan.depth_render import DepthCamera, Solid, look_at, solids_of_pieces
    from clearance.server.scan.pointcloud2 import parse_frame_pose
    from clearance.server.scan.selffilter import BOX, SelfFilter
    from clearance.server.scene import load_scene, resolve_scene_path

    arm = load_scene(resolve_scene_path("iiwa_table")).robots["iiwa"]
    sf = SelfFilter(arm, padding_m=0.03)
    q_of = lambda t_s: np.deg2rad([0, 30, 0, -80, 0, 70, 0]) + 1.2 * (t_s - 1700000000.0)  # noqa: E731 (1.2 rad/s)
    stamps = 1700000000 * 10**9 + np.arange(60) * 10_000_000
    t_cloud = int(stamps[31] + 4_000_000)  # between two joint states
    cam = Camera(120, 90, 100.0, 100.0, 59.5, 44.5, "cam")
    T_txt = look_at([1.4, 0.6, 0.9], [0.3, 0.0, 0.45])
    from scipy.spatial.transform import Rotation

    pose = "cam=" + ",".join(f"{v:.17g}" for v in [*T_txt[:3, 3], *Rotation.from_matrix(T_txt[:3, :3]).as_quat()])
    T_world_cam = parse_frame_pose(pose)[1]
    dc = DepthCamera(cam, T_world_cam)
    table = np.eye(4)
    table[:3, 3] = (0.35, 0.0, -0.02)
    dc.static([Solid(BOX, (0.65, 0.8, 0.02), table)])
    z = dc.render(solids_of_pieces(sf.pieces, sf.link_frames(q_of(t_cloud * 1e-9)[None])[0], sf.links),
                  np.random.default_rng(1)).reshape(-1)
    p_cam = np.c_[cam.rays * z[:, None], z]
    pc = pointcloud2(p_cam, 0, frame="cam")
    pc.header.stamp = T["builtin_interfaces/msg/Time"](sec=t_cloud // 10**9, nanosec=t_cloud % 10**9)
    bag = tmp_path / "rec"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=TS)
        j = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        for t in stamps:
            js = T["sensor_msgs/msg/JointState"](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(t // 10**9),
                                                                                       nanosec=int(t % 10**9)), frame_id=""),
                name=list(arm.joint_names), position=q_of(t * 1e-9), velocity=np.zeros(0), effort=np.zeros(0))
            w.write(j, int(t), TS.serialize_cdr(js, j.msgtype))
        w.write(c, t_cloud + 50_000_000, TS.serialize_cdr(pc, c.msgtype))
    out = tmp_path / "env.npy"
    cmd = [sys.executable, "-m", "clearance.client.cli", "upload", str(bag), "--topic", "/points", "--as", "camera",
           "--frame-pose", pose, "--joint-topic", "/joint_states", "--scene", "iiwa_table", "--spacing-m", "0",
           "--dry-run", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "self-filter of robot 'iiwa' at the cloud's stamp" in r.stdout
    got = np.load(out)
    seen = p_cam[np.isfinite(z)].astype(np.float32).astype(np.float64) @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    i0 = np.searchsorted(stamps, t_cloud) - 1
    w_ = (t_cloud - stamps[i0]) / (stamps[i0 + 1] - stamps[i0])
    q = (1 - w_) * q_of(stamps[i0] * 1e-9) + w_ * q_of(stamps[i0 + 1] * 1e-9)
    codes, margin = selffilter_oracle.classify(sf, seen, q, T_world_cam[:3, 3])
    sure = margin > 1e-6
    assert (codes == 1).sum() > 100
    d, i = cKDTree(seen).query(got)
    assert d.max() < 1e-9 and not (sure[i] & (codes[i] != 0)).any()
    assert cKDTree(got).query(seen[sure & (codes == 0)])[0].max() < 1e-9
    bad = [sys.executable, "-m", "clearance.client.cli", "upload", str(bag), "--topic", "/points", "--as", "camera",
           "--frame-pose", pose, "--joint-topic", "/points", "--scene", "iiwa_table", "--dry-run"]
    r = subprocess.run(bad, capture_output=True, text=True, timeout=180)
    assert r.returncode == 1 and "expected sensor_msgs/msg/JointState messages" in r.stderr
