"""Sensing for a URDF arm through `clearance ros2`: depth images and clouds self-filtered at their stamps.

Real processes over real Zenoh on loopback: `clearance serve` with the iiwa_table scene, `clearance ros2`, and
zenoh-ros2-sdk (ROBOTIS) as the camera, the LiDAR and the robot's joint-state publisher. The arm moves (about
1 rad/s a joint) while a simulated depth camera (server/scan/depth_render.py: rays cast against the table, the box
and the arm's own collision primitives) sees it; each frame is stamped in the past (a camera's latency). Oracle:
brute force (tests/selffilter_oracle.py) over the frame's points as the bridge decodes them, with the arm posed at
the frame's stamp by linear interpolation of the joint states the test published: the server's layer must be
exactly the points it keeps.
"""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh_ros2_sdk")

import selffilter_oracle  # noqa: E402
from integration.conftest import Daemon  # noqa: E402
from integration.test_ros2 import Bridge, wait_until  # noqa: E402
from ros2sdk import publish, sdk_peer  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from clearance.client.client import Client  # noqa: E402
from clearance.proto.messages import LIVE_SPEED_BOUND_M_S  # noqa: E402
from clearance.server.scan.depth_image import Camera  # noqa: E402
from clearance.server.scan.depth_render import DepthCamera, Solid, depth_u16, look_at, solids_of_pieces  # noqa: E402
from clearance.server.scan.pointcloud2 import parse_frame_pose  # noqa: E402
from clearance.server.scan.selffilter import BOX, CYLINDER, SelfFilter  # noqa: E402
from clearance.server.scene import load_scene, resolve_scene_path  # noqa: E402

SCENE_FILE = resolve_scene_path("iiwa_table")
CAM = Camera(160, 120, 130.0, 130.0, 79.5, 59.5, "cam_optical")
_T = look_at([1.5, 0.75, 1.0], [0.35, 0.0, 0.45])
FRAME_POSE = "cam_optical=" + ",".join(f"{v:.17g}" for v in [*_T[:3, 3], *Rotation.from_matrix(_T[:3, :3]).as_quat()])
T_WORLD_CAM = parse_frame_pose(FRAME_POSE)[1]  # as the bridge reads it
# A wrist camera on iiwa_link_7: beside the link's cylinder (r 5 cm; its origin inside the 1 cm shadow padding, so
# that piece is left out of the shadow test), looking along the tool, tilted 20 degrees toward it (the tool in view).
_R_LINK_WRIST = Rotation.from_euler("y", -20.0, degrees=True)
WRIST_LINK = "wrist_optical=iiwa_link_7:0.055,0,0.04," + ",".join(f"{v:.17g}" for v in _R_LINK_WRIST.as_quat())
T_LINK7_WRIST = parse_frame_pose("x=" + WRIST_LINK.split(":", 1)[1])[1]
TOPICS = {"depth": "/s/cam/depth/image_rect_raw", "info": "/s/cam/depth/camera_info", "points": "/s/points",
          "joints": "/s/joint_states", "markers": "/s/markers", "distances": "/s/distances"}
Q0 = np.deg2rad([10.0, 30.0, -10.0, -80.0, 10.0, 60.0, 0.0])
AMP = np.array([0.4, 0.3, 0.5, 0.4, 0.6, 0.4, 0.7])  # rad
OMEGA = 2.0  # rad/s: peak joint speeds 0.6-1.4 rad/s
PHASE = np.arange(7) * 0.9  # the joints out of step: the arm never stands still
T_START = time.time_ns()
PAD = 0.03
LATENCY_NS = 35_000_000  # each frame is stamped this long before it is sent
BLOCK_NS = 40_000_000  # the LiDAR's column blocks, apart in time


def q_true(t_ns):
    return Q0 + AMP * np.sin(OMEGA * (np.asarray(t_ns, dtype=np.float64)[..., None] - T_START) * 1e-9 + PHASE)


def scene_solids():
    def at(x, y, z):
        T = np.eye(4)
        T[:3, 3] = (x, y, z)
        return T

    return [Solid(BOX, (0.65, 0.8, 0.02), at(0.35, 0.0, -0.02)), Solid(BOX, (0.08, 0.10, 0.15), at(0.58, 0.0, 0.15)),
            Solid(CYLINDER, (0.03, 0.225, 0.0), at(0.85, -0.55, 0.225)), Solid(BOX, (4.0, 4.0, 0.01), at(0, 0, -0.76))]


class Robot:
    """The SDK's joint-state publisher at 100 Hz (q_true at each stamp), every sample recorded for the oracle."""

    def __init__(self, peer, names) -> None:
        self.T = peer.types
        self.pub = peer.publisher(TOPICS["joints"], "sensor_msgs/msg/JointState", "itest_arm")
        self.names = list(names)
        self.samples: list[tuple[int, np.ndarray]] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def header(self, t_ns, frame_id=""):
        return self.T["std_msgs/msg/Header"](stamp=self.T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9,
                                                                                          nanosec=t_ns % 10**9),
                                             frame_id=frame_id)

    def _loop(self) -> None:
        while not self._stop.wait(0.01):
            t = time.time_ns()
            q = q_true(t)
            with self.lock:
                self.samples.append((t, q))
            publish(self.pub, self.T["sensor_msgs/msg/JointState"](header=self.header(t), name=self.names, position=q,
                                                                   velocity=np.zeros(0), effort=np.zeros(0)))

    def q_interpolated(self, stamps_ns) -> np.ndarray:
        """(G, dof): each joint interpolated linearly between the published samples around each stamp."""
        with self.lock:  # times relative to T_START in integer ns first: float64 epoch ns are 256 ns coarse
            t = (np.array([s[0] for s in self.samples], dtype=np.int64) - T_START).astype(np.float64)
            Q = np.array([s[1] for s in self.samples])
        s = (np.asarray(stamps_ns, dtype=np.int64).reshape(-1) - T_START).astype(np.float64)
        assert t[0] <= s.min() and s.max() <= t[-1]
        return np.stack([np.interp(s, t, Q[:, k]) for k in range(Q.shape[1])], axis=1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.pub.close()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sensing")
    scene = load_scene(SCENE_FILE)
    arm = scene.robots["iiwa"]
    daemon = Daemon(tmp / "daemon.log", "--scene", SCENE_FILE).start(60)
    peer = sdk_peer()
    robot = Robot(peer, arm.joint_names)
    pubs = {"depth": peer.publisher(TOPICS["depth"], "sensor_msgs/msg/Image", "itest_camera"),
            "info": peer.publisher(TOPICS["info"], "sensor_msgs/msg/CameraInfo", "itest_camera_info"),
            "points": peer.publisher(TOPICS["points"], "sensor_msgs/msg/PointCloud2", "itest_lidar")}
    bridge = Bridge(Path(tmp / "bridge.log"), daemon, "--ros-connect", peer.endpoint, "--scene", SCENE_FILE,
                    "--robot", "iiwa", "--frame-pose", FRAME_POSE, "--no-crop", "--spacing-m", "0",
                    "--self-padding-m", str(PAD), "--pairs-like", "table", "--rate-hz", "5", "--frame-link", WRIST_LINK,
                    "--depth-topic", TOPICS["depth"], "--cloud-topic", TOPICS["points"], "--cloud", "lidar",
                    "--joint-topic", TOPICS["joints"], "--markers-topic", TOPICS["markers"],
                    "--distances-topic", TOPICS["distances"])
    client = Client.open(daemon.transport(), scene=daemon.scene)
    client.wait_for_server(10)
    camera = DepthCamera(CAM, T_WORLD_CAM, noise_m=0.01)
    camera.static(scene_solids())
    yield {"daemon": daemon, "robot": robot, "pubs": pubs, "bridge": bridge, "client": client, "arm": arm,
           "camera": camera, "sf": SelfFilter(arm, padding_m=PAD), "peer": peer}
    client.close()
    robot.close()
    for p in pubs.values():
        p.close()
    if bridge.proc.poll() is None:
        bridge.proc.kill()
    daemon.stop()


def camera_info(T, frame_id=CAM.frame_id, k=None):
    k = [CAM.fx, 0.0, CAM.cx, 0.0, CAM.fy, CAM.cy, 0.0, 0.0, 1.0] if k is None else k
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=frame_id),
        height=CAM.height, width=CAM.width, distortion_model="plumb_bob", d=np.zeros(5), k=np.asarray(k, float),
        r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0, binning_y=0, roi=roi)


def depth_image(world, t_ns, *, encoding="16UC1", step=None, data=None):
    sf, robot = world["sf"], world["robot"]
    frames = sf.link_frames(q_true(t_ns)[None])[0]
    depth = world["camera"].render(solids_of_pieces(sf.pieces, frames, sf.links), np.random.default_rng(t_ns % 2**32))
    raw = depth_u16(depth).tobytes() if data is None else data
    T = robot.T
    return T["sensor_msgs/msg/Image"](header=robot.header(t_ns, CAM.frame_id), height=CAM.height, width=CAM.width,
                                      encoding=encoding, is_bigendian=0, step=CAM.width * 2 if step is None else step,
                                      data=np.frombuffer(raw, dtype=np.uint8)), depth


def layer(client, name):
    return next((c for c in client.objects().clouds if c.name == name), None)


def assert_pairs_move(world, name):
    """Every answered pair of layer ``name`` carries the walking speed as its obstacle's speed."""
    r = world["client"].distance(robot="iiwa", q=Q0.tolist())
    speeds = [p.obstacle_speed_m_s for p in r.pairs if name in (p.a, p.b)]
    assert speeds and all(v == LIVE_SPEED_BOUND_M_S for v in speeds), speeds


def put_and_get(world, name, send):
    client = world["client"]
    before = layer(client, name)
    send()
    def newer():
        c = layer(client, name)
        return c is not None and (before is None or c.version > before.version)

    wait_until(newer, 30, f"the {name} layer")
    return client.get_cloud(name)[1]


def assert_layer_is_the_oracles(world, got, pts_world, Q, group=None):
    """The layer holds exactly the points brute force keeps at Q (per group); returns the oracle's codes."""
    sf = world["sf"]
    codes = np.zeros(len(pts_world), np.uint8)
    margin = np.zeros(len(pts_world))
    for g in range(len(Q)):
        mine = np.ones(len(pts_world), bool) if group is None else group == g
        codes[mine], margin[mine] = selffilter_oracle.classify(sf, pts_world[mine], Q[g], T_WORLD_CAM[:3, 3])
    sure = margin > 1e-6
    d, i = cKDTree(pts_world).query(got)
    assert d.max() < 1e-9  # every kept point is an input point
    assert not (sure[i] & (codes[i] != 0)).any()  # none the oracle removes
    want = np.flatnonzero(sure & (codes == 0))
    assert cKDTree(got).query(pts_world[want])[0].max() < 1e-9  # every one it keeps
    return codes


def test_a_depth_image_becomes_its_layer_without_the_arm_at_its_stamp(world):
    robot, pubs = world["robot"], world["pubs"]
    wait_until(lambda: len(robot.samples) > 50, 10, "joint states")
    publish(pubs["info"], camera_info(robot.T))
    time.sleep(0.5)
    t_f = time.time_ns() - LATENCY_NS
    img, depth = depth_image(world, t_f)
    got = put_and_get(world, "camera", lambda: publish(pubs["depth"], img))
    # the image as the bridge decodes it: millimetres, the pinhole rays of K, placed by the frame pose
    z = np.frombuffer(img.data.tobytes(), "<u2").astype(np.float32) * np.float32(0.001)
    ok = z > 0
    zv = z[ok].astype(np.float64)
    p_cam = np.c_[CAM.rays[ok, 0] * zv, CAM.rays[ok, 1] * zv, zv]
    p_world = p_cam @ T_WORLD_CAM[:3, :3].T + T_WORLD_CAM[:3, 3]
    Q = robot.q_interpolated([t_f])
    codes = assert_layer_is_the_oracles(world, got, p_world, Q)
    assert (codes == 1).sum() > 300 and (codes == 2).sum() > 0  # the arm was in view, and its padded silhouette
    # Its own surface is gone at the stamp; the latest joint state (the old filter) would have left part of it.
    truth = SelfFilter(world["arm"], padding_m=0.01)
    on_arm = truth.classify(got, q_true(t_f)) == 1
    assert not on_arm.any()
    latest = world["sf"].classify(p_world, robot.q_interpolated([robot.samples[-1][0]])[0], origin_world=None) == 0
    assert (truth.classify(p_world[latest], q_true(t_f)) == 1).sum() > 20
    # the layer is monitored as the table is: against every arm link the table is paired with
    pairs = {frozenset((p.a, p.b)) for p in world["client"].objects().pairs}
    assert {frozenset(("camera", "iiwa_link_3")), frozenset(("camera", "iiwa_link_7"))} <= pairs
    # a new cloud the server would read as static: the bridge puts it with the walking speed, its pairs carry it
    assert layer(world["client"], "camera").speed_bound_m_s == LIVE_SPEED_BOUND_M_S
    assert_pairs_move(world, "camera")


def test_a_spinning_lidars_points_are_filtered_at_their_own_times(world):
    """An organised cloud whose column blocks were seen 40 ms apart (field t, ns since the stamp: a 6 Hz sweep in
    four blocks), the arm moving."""
    robot = world["robot"]
    t_f = time.time_ns() - 4 * BLOCK_NS - LATENCY_NS
    blocks = 4
    cols = np.arange(CAM.width) * blocks // CAM.width  # the block of each column
    depth = np.empty((CAM.height, CAM.width), np.float32)
    for b in range(blocks):
        depth[:, cols == b] = depth_image(world, t_f + b * BLOCK_NS)[1][:, cols == b]
    z = depth.reshape(-1)
    p_cam = np.c_[CAM.rays[:, 0] * z, CAM.rays[:, 1] * z, z].astype(np.float32)  # NaN where no return
    t_rel = np.tile(cols * BLOCK_NS + 1000, CAM.height).astype("<u4")
    dt = np.dtype({"names": ["x", "y", "z", "t"], "formats": ["<f4", "<f4", "<f4", "<u4"], "offsets": [0, 4, 8, 12],
                   "itemsize": 16})
    rec = np.zeros(len(z), dt)
    rec["x"], rec["y"], rec["z"], rec["t"] = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2], t_rel
    T = robot.T
    PF = T["sensor_msgs/msg/PointField"]
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=robot.header(t_f, CAM.frame_id), height=CAM.height, width=CAM.width,
        fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                          ("t", 12, 6))],
        is_bigendian=False, point_step=16, row_step=16 * CAM.width, data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=False)
    got = put_and_get(world, "lidar", lambda: publish(world["pubs"]["points"], msg))
    ok = np.isfinite(p_cam).all(axis=1)
    p_world = p_cam[ok].astype(np.float64) @ T_WORLD_CAM[:3, :3].T + T_WORLD_CAM[:3, 3]
    block = cols[np.tile(np.arange(CAM.width), CAM.height)][ok]
    # the bridge's 5 ms blocks of t hold one column block each here, each posed at its points' (one) time
    Q = robot.q_interpolated(t_f + np.arange(blocks) * BLOCK_NS + 1000)
    codes = assert_layer_is_the_oracles(world, got, p_world, Q, group=block)
    assert (codes == 1).sum() > 300
    # posed at the stamp alone, the later blocks would have been filtered otherwise (the arm had moved); how many of
    # their points that changes depends on which links the blocks see at the frame's phase of the motion (19 in one
    # run), and the oracle is exact: a handful is a difference
    at_stamp = world["sf"].classify(p_world, Q[0], origin_world=T_WORLD_CAM[:3, 3])
    assert ((at_stamp != codes) & (block > 0)).sum() > 5
    assert layer(world["client"], "lidar").speed_bound_m_s == LIVE_SPEED_BOUND_M_S
    assert_pairs_move(world, "lidar")


# ------------------------------------------------------------------ a camera on the robot
def link7_oracle(world, Q):
    """T_world_iiwa_link_7 (G, 4, 4) from pinocchio (kinematics we did not write) at joint states Q (G, dof)."""
    from urdf_oracles import pinocchio_frames

    arm = world["arm"]
    F = pinocchio_frames(arm.robot.path, arm.tree, np.asarray(Q))
    return F[:, arm.tree.link_index("iiwa_link_7")]


def wrist_depth(world, t_ns):
    """A depth image of the wrist camera at the arm's true pose at t_ns (the scene and the arm seen from the wrist)."""
    sf, robot = world["sf"], world["robot"]
    q = q_true(t_ns)
    cam = DepthCamera(CAM, link7_oracle(world, q[None])[0] @ T_LINK7_WRIST, noise_m=0.01)
    cam.static(scene_solids())
    frames = sf.link_frames(q[None])[0]
    depth = cam.render(solids_of_pieces(sf.pieces, frames, sf.links), np.random.default_rng(t_ns % 2**32))
    T = robot.T
    return T["sensor_msgs/msg/Image"](header=robot.header(t_ns, "wrist_optical"), height=CAM.height, width=CAM.width,
                                      encoding="16UC1", is_bigendian=0, step=CAM.width * 2,
                                      data=np.frombuffer(depth_u16(depth).tobytes(), dtype=np.uint8))


def test_a_wrist_camera_is_placed_by_its_link_at_the_images_stamp_and_its_arm_filtered(world):
    """--frame-link: the image's points placed by iiwa_link_7 posed at the stamp (interpolated joint states; the
    link's pose from pinocchio), the arm's own points (the tool in view) removed point for point as brute force does
    from the moving camera's origin; the link holding the camera is left out of the shadow test."""
    robot, pubs = world["robot"], world["pubs"]
    wait_until(lambda: len(robot.samples) > 50, 10, "joint states")
    publish(pubs["info"], camera_info(robot.T))
    time.sleep(0.3)
    t_f = time.time_ns() - LATENCY_NS
    img = wrist_depth(world, t_f)
    got = put_and_get(world, "camera", lambda: publish(pubs["depth"], img))
    z = np.frombuffer(img.data.tobytes(), "<u2").astype(np.float32) * np.float32(0.001)
    ok = z > 0
    zv = z[ok].astype(np.float64)
    p_cam = np.c_[CAM.rays[ok, 0] * zv, CAM.rays[ok, 1] * zv, zv]
    Q = robot.q_interpolated([t_f])
    T_world_wrist = link7_oracle(world, Q)[0] @ T_LINK7_WRIST
    p_world = p_cam @ T_world_wrist[:3, :3].T + T_world_wrist[:3, 3]
    sf = world["sf"]
    codes = np.zeros(len(p_world), np.uint8)
    codes[:], margin = selffilter_oracle.classify(sf, p_world, Q[0], T_world_wrist[:3, 3])
    sure = margin > 1e-6
    d, i = cKDTree(p_world).query(got)
    assert d.max() < 1e-9  # every kept point is an input point, placed where the link was at the stamp
    assert not (sure[i] & (codes[i] != 0)).any()
    want = np.flatnonzero(sure & (codes == 0))
    assert cKDTree(got).query(p_world[want])[0].max() < 1e-9
    assert (codes == 1).sum() > 100  # the tool was in view and is gone
    sf.classify(p_world[:1], Q[0], origin_world=T_world_wrist[:3, 3])
    assert any("iiwa_link_7" in s for s in sf.origin_inside)  # the camera's own link: no shadow test from inside it
    # placed by the frame pose at the latest state instead, the image would sit elsewhere: the stamp mattered
    T_late = link7_oracle(world, robot.q_interpolated([robot.samples[-1][0]]))[0] @ T_LINK7_WRIST
    assert np.abs(T_late[:3, 3] - T_world_wrist[:3, 3]).max() > 0.003


def test_a_lidar_on_the_arm_places_each_time_block_by_its_own_link_pose(world):
    """A PointCloud2 in the wrist frame whose column blocks were seen 40 ms apart: each block placed by the link at
    its own time, and filtered there from that block's origin."""
    robot = world["robot"]
    t_f = time.time_ns() - 4 * BLOCK_NS - LATENCY_NS
    blocks = 4
    cols = np.arange(CAM.width) * blocks // CAM.width
    depth = np.full((CAM.height, CAM.width), np.nan, np.float32)
    for b in range(blocks):  # each block as the wrist camera saw it at its time (the link moved in between)
        raw = np.frombuffer(wrist_depth(world, t_f + b * BLOCK_NS).data.tobytes(), "<u2").reshape(CAM.height, -1)
        zb = raw.astype(np.float32) * np.float32(0.001)
        zb[raw == 0] = np.nan
        depth[:, cols == b] = zb[:, cols == b]
    z = depth.reshape(-1)
    p_cam = np.c_[CAM.rays[:, 0] * z, CAM.rays[:, 1] * z, z].astype(np.float32)
    t_rel = np.tile(cols * BLOCK_NS + 1000, CAM.height).astype("<u4")
    dt = np.dtype({"names": ["x", "y", "z", "t"], "formats": ["<f4", "<f4", "<f4", "<u4"], "offsets": [0, 4, 8, 12],
                   "itemsize": 16})
    rec = np.zeros(len(z), dt)
    rec["x"], rec["y"], rec["z"], rec["t"] = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2], t_rel
    T = robot.T
    PF = T["sensor_msgs/msg/PointField"]
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=robot.header(t_f, "wrist_optical"), height=CAM.height, width=CAM.width,
        fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                          ("t", 12, 6))],
        is_bigendian=False, point_step=16, row_step=16 * CAM.width, data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=False)
    got = put_and_get(world, "lidar", lambda: publish(world["pubs"]["points"], msg))
    ok = np.isfinite(p_cam).all(axis=1)
    block = cols[np.tile(np.arange(CAM.width), CAM.height)][ok]
    Q = robot.q_interpolated(t_f + np.arange(blocks) * BLOCK_NS + 1000)
    T_blocks = link7_oracle(world, Q) @ T_LINK7_WRIST
    pc = p_cam[ok].astype(np.float64)
    p_world = np.einsum("nij,nj->ni", T_blocks[block, :3, :3], pc) + T_blocks[block, :3, 3]
    sf = world["sf"]
    codes, margin = np.zeros(len(pc), np.uint8), np.zeros(len(pc))
    for g in range(blocks):
        mine = block == g
        codes[mine], margin[mine] = selffilter_oracle.classify(sf, p_world[mine], Q[g], T_blocks[g, :3, 3])
    sure = margin > 1e-6
    d, i = cKDTree(p_world).query(got)
    assert d.max() < 1e-9
    assert not (sure[i] & (codes[i] != 0)).any()
    want = np.flatnonzero(sure & (codes == 0))
    assert cKDTree(got).query(p_world[want])[0].max() < 1e-9
    assert (codes == 1).sum() > 100
    # placed by the stamp's link pose alone, the later blocks would have been elsewhere
    T0 = T_blocks[0]
    at_stamp = pc @ T0[:3, :3].T + T0[:3, 3]
    assert np.linalg.norm(at_stamp[block == 3] - p_world[block == 3], axis=1).min() > 1e-3


def test_a_wrist_image_its_link_cannot_be_posed_for_is_dropped_and_logged(world):
    bridge, pubs, client = world["bridge"], world["pubs"], world["client"]
    before = layer(client, "camera")
    publish(pubs["depth"], wrist_depth(world, time.time_ns() - 5 * 10**9))
    wait_until(lambda: "cannot be placed" in bridge.log(), 10, "the wrist frame's drop")
    line = next(ln for ln in bridge.log().splitlines() if "cannot be placed" in ln)
    assert "frame 'wrist_optical' on link 'iiwa_link_7'" in line and "(mount_too_old;" in line
    after = layer(client, "camera")
    assert (after.version, after.sha256) == (before.version, before.sha256)


def test_bad_images_are_dropped_and_logged_once_each_and_the_layer_stays(world):
    robot, pubs, bridge, client = world["robot"], world["pubs"], world["bridge"], world["client"]
    before = layer(client, "camera")
    assert before is not None
    good, _ = depth_image(world, time.time_ns() - LATENCY_NS)
    raw = good.data.tobytes()
    nan_k = [CAM.fx, 0.0, math.nan, 0.0, CAM.fy, CAM.cy, 0.0, 0.0, 1.0]
    steps = [
        ("camera_info", lambda: publish(pubs["info"], camera_info(robot.T, k=nan_k)), "expected a finite 3 x 3 K"),
        ("no_camera_info", lambda: publish(pubs["depth"], good), "no usable CameraInfo"),
        (None, lambda: publish(pubs["info"], camera_info(robot.T)), None),
        ("encoding", lambda: publish(pubs["depth"], depth_image(world, time.time_ns(), encoding="rgb8")[0]),
         "encoding 'rgb8': expected a depth image"),
        ("size", lambda: publish(pubs["depth"], depth_image(world, time.time_ns(), data=raw[:-CAM.width * 2])[0]),
         "expected step x height = 320 x 120 = 38400 bytes, got 38080"),
        ("step", lambda: publish(pubs["depth"], depth_image(world, time.time_ns(), step=200, data=raw[:200 * 120])[0]),
         "step 200 is too small"),
        ("stamp_too_old", lambda: publish(pubs["depth"], depth_image(world, time.time_ns() - 5 * 10**9)[0]),
         "before the oldest state of joint"),
    ]
    for cause, send, text in steps:
        for _ in range(1 if cause is None else 2):  # the second of a cause is counted, not logged
            send()
            time.sleep(0.4)
        if cause is not None:
            wait_until(lambda: f"({cause};" in bridge.log(), 10, f"the {cause} log line")
    log = bridge.log()
    for cause, _, text in steps:
        if cause is None:
            continue
        lines = [ln for ln in log.splitlines() if f"({cause};" in ln]
        assert len(lines) == 1 and text in lines[0] and "WARNING" in lines[0], (cause, lines)
    after = layer(client, "camera")
    assert (after.version, after.sha256) == (before.version, before.sha256)  # still the last good frame
    publish(pubs["depth"], depth_image(world, time.time_ns() - LATENCY_NS)[0])
    wait_until(lambda: layer(client, "camera").version > before.version, 20, "a good image after the bad ones")
    stats = bridge.stop()
    assert stats["dropped_by_cause"]["encoding"] == 2 and stats["dropped_by_cause"]["stamp_too_old"] == 2
    assert stats["filter_n"] >= 3 and stats["self_contained_last"] > 0
