"""`clearance ros2` between a real `clearance serve` and zenoh-ros2-sdk (ROBOTIS), over real Zenoh on loopback.

The SDK is the ROS 2 side (an rmw_zenoh implementation no one here wrote): it
publishes PointCloud2 and JointState and subscribes to the bridge's
MarkerArray and DiagnosticArray. Oracles: the input points themselves (the
environment the server holds is a subset of them, with the spacing and
coverage guarantees), brute force for every distance.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh_ros2_sdk")

from integration.conftest import SCENE, Daemon, free_port  # noqa: E402
from ros2sdk import publish, sdk_peer  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.distance import cdist  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import selffilter_oracle  # noqa: E402

from clearance.client.client import Client  # noqa: E402
from clearance.server.scan.selffilter import SelfFilter  # noqa: E402
from clearance.server.scene import load_scene  # noqa: E402

Q = np.array([math.radians(10.0), 0.25, -1.0, 0.3])  # the grabber about 0.5 m above the floor
JOINTS = ("slew", "lift", "tilt", "telescope")
R_WORLD_OS = Rotation.from_euler("xyz", [0.05, -0.1, 0.6])
T_WORLD_OS = np.eye(4)
T_WORLD_OS[:3, :3], T_WORLD_OS[:3, 3] = R_WORLD_OS.as_matrix(), [0.4, -0.3, 2.1]
FRAME_POSE = "os_sensor=" + ",".join(f"{v:.17g}" for v in [*T_WORLD_OS[:3, 3], *R_WORLD_OS.as_quat()])
CROP_LO, CROP_HI = np.array([0.8, -1.6, -0.1]), np.array([3.4, 1.6, 3.0])
SPACING_M = 0.03
TOPICS = {"cloud": "/itest/points", "joints": "/itest/joint_states", "markers": "/itest/markers",
          "distances": "/itest/distances"}
PC2, JS = "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/JointState"


def wait_until(cond, timeout_s=20.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


class Ros2World:
    """The SDK's publishers and subscribers of the bridge's topics; a JointState stream at 20 Hz."""

    def __init__(self) -> None:
        self.peer = sdk_peer()
        self.T = self.peer.types
        self.cloud_pub = self.peer.publisher(TOPICS["cloud"], PC2, "itest_lidar")
        self.joint_pub = self.peer.publisher(TOPICS["joints"], JS, "itest_joints")
        self.markers: list = []
        self.diagnostics: list = []
        self.subs = [self.peer.subscriber(TOPICS["markers"], "visualization_msgs/msg/MarkerArray", self.markers.append, "itest_rviz"),
                     self.peer.subscriber(TOPICS["distances"], "diagnostic_msgs/msg/DiagnosticArray",
                                          self.diagnostics.append, "itest_monitor")]
        self.joints_on = threading.Event()
        self.joints_on.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._joint_loop, daemon=True)
        self._thread.start()

    def header(self, frame_id: str, t_ns: int | None = None):
        t_ns = time.time_ns() if t_ns is None else t_ns
        return self.T["std_msgs/msg/Header"](stamp=self.T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
                                             frame_id=frame_id)

    def joint_state(self, names=JOINTS + ("finger",), position=None):
        pos = np.r_[Q, 0.02] if position is None else position
        return self.T[JS](header=self.header(""), name=list(names), position=np.asarray(pos, float), velocity=np.zeros(0),
                          effort=np.zeros(0))

    def _joint_loop(self) -> None:
        while not self._stop.wait(0.05):
            if self.joints_on.is_set():
                publish(self.joint_pub, self.joint_state())

    def cloud(self, points_os, *, frame="os_sensor", height=4, fields=None, row_step=None, data=None):
        """An Ouster-like organised cloud: x, y, z float32 at 0, 4, 8; intensity, t, ring after; point_step 32."""
        p = np.asarray(points_os, dtype=np.float64)
        n = len(p)
        width = n // height
        dt = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"], "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
                       "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})
        rec = np.zeros(height * width, dtype=dt)
        rec["x"], rec["y"], rec["z"] = p[: height * width].T
        rec["ring"] = np.repeat(np.arange(height), width)
        PF = self.T["sensor_msgs/msg/PointField"]
        if fields is None:
            fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6), ("ring", 24, 4)]
        raw = rec.tobytes() if data is None else data
        return self.T[PC2](header=self.header(frame), height=height, width=width,
                           fields=[PF(name=a, offset=o, datatype=d, count=1) for a, o, d in fields], is_bigendian=False,
                           point_step=32, row_step=32 * width if row_step is None else row_step,
                           data=np.frombuffer(raw, dtype=np.uint8), is_dense=False)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for e in (self.cloud_pub, self.joint_pub, *self.subs):
            e.close()


class Bridge:
    def __init__(self, log_path: Path, daemon: Daemon, *args: str) -> None:
        self.log_path, self.stats_path = log_path, log_path.with_suffix(".json")
        cmd = [sys.executable, "-m", "clearance.client.cli", "ros2", "--connect", daemon.endpoint, "--scene-name", SCENE,
               "--stats-out", str(self.stats_path), *args]
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        wait_until(lambda: "; ready" in self.log() or self.proc.poll() is not None, 60, "the bridge")
        assert self.proc.poll() is None, self.log()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> dict:
        self.proc.terminate()
        rc = self.proc.wait(20)
        self._log.close()
        assert rc == 0, self.log()
        return json.loads(self.stats_path.read_text())


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2")
    daemon = Daemon(tmp / "daemon.log").start()
    world = Ros2World()
    bridge = Bridge(tmp / "bridge.log", daemon, "--ros-connect", sdk_peer().endpoint, "--frame-pose", FRAME_POSE,
                    "--no-crop", "--crop-box=" + ",".join(f"{v:g}" for v in [*CROP_LO, *CROP_HI]),
                    "--spacing-m", str(SPACING_M), "--rate-hz", "20", "--cloud-topic", TOPICS["cloud"],
                    "--joint-topic", TOPICS["joints"], "--markers-topic", TOPICS["markers"],
                    "--distances-topic", TOPICS["distances"])
    client = Client.open(daemon.transport(), scene=SCENE)
    client.wait_for_server(10)
    yield daemon, world, bridge, client
    client.close()
    world.close()
    if bridge.proc.poll() is None:
        bridge.proc.kill()
    daemon.stop()


@pytest.fixture(scope="module")
def scene():
    return load_scene()


def robot_points_world(scene, q):
    """Every robot cloud posed at q: name -> (n, 3) world points."""
    out = {}
    for name, T in scene.poses_from_joints("crane", q).items():
        p = scene.clouds[name].points_local
        out[name] = p @ T[:3, :3].T + T[:3, 3]
    return out


def make_environment(scene, rng):
    """World points: a floor around the grabber, a wall, points on the grabber itself, points outside the crop."""
    g = robot_points_world(scene, Q)["grabber"]
    cx, cy = g[:, :2].mean(axis=0)
    floor = np.c_[rng.uniform(cx - 1.0, cx + 1.0, (6000, 2)), rng.normal(0.0, 0.002, 6000)]
    wall = np.c_[np.full(1500, cx + 0.45), rng.uniform(cy - 0.6, cy + 0.6, 1500), rng.uniform(0.0, 1.2, 1500)]
    on_robot = g[rng.choice(len(g), 300)] + rng.normal(0, 0.003, (300, 3))
    outside = np.c_[rng.uniform(5, 8, (400, 2)), rng.uniform(0, 1, 400)]
    return np.vstack([floor, wall, on_robot, outside]), on_robot


def to_sensor(p_world):
    return R_WORLD_OS.inv().apply(p_world - T_WORLD_OS[:3, 3])


def env_info(client):
    return next(c for c in client.objects().clouds if c.name == "environment")


def test_a_point_cloud_becomes_the_environment_and_distances_come_back_as_markers(setup, scene):
    daemon, world, bridge, client = setup
    rng = np.random.default_rng(21)
    p_world, on_robot = make_environment(scene, rng)
    p_os = to_sensor(p_world)
    p_os[rng.random(len(p_os)) < 0.05] = np.nan  # no returns
    before = env_info(client)
    publish(world.cloud_pub, world.cloud(p_os))
    info = wait_until(lambda: (lambda c: c if c.version > before.version else None)(env_info(client)), 20, "the swap")
    _, env = client.get_cloud("environment")
    # The input as the bridge saw it: float32 in the sensor frame, NaN rows dropped, placed by the frame pose.
    seen = p_os.astype(np.float32).astype(np.float64)
    seen = seen[np.isfinite(seen).all(axis=1)]
    seen = seen @ T_WORLD_OS[:3, :3].T + T_WORLD_OS[:3, 3]
    d_in, _ = cKDTree(seen).query(env)
    assert d_in.max() < 1e-9  # every kept point is an input point
    assert ((env >= CROP_LO) & (env <= CROP_HI)).all()  # cropped
    assert cKDTree(env).query(env, k=2)[0][:, 1].min() >= SPACING_M - 1e-12  # the spacing
    robot = np.vstack(list(robot_points_world(scene, Q).values()))
    assert cKDTree(robot).query(env)[0].min() > 0.02  # the robot's own points are gone (self-filter)
    inside = seen[((seen >= CROP_LO) & (seen <= CROP_HI)).all(axis=1)]
    # what the sensor could not have seen (behind the crane from its origin) is removed too: the shadow test
    codes, _ = selffilter_oracle.classify(SelfFilter(scene.robots["crane"]), inside, Q, T_WORLD_OS[:3, 3])
    assert (codes == 2).sum() > 50
    far = inside[(cKDTree(robot).query(inside)[0] > 0.4) & (codes == 0)]
    assert len(far) > 500 and cKDTree(env).query(far)[0].max() <= SPACING_M  # coverage of what was kept
    # The distances of that environment, at the joint state, against brute force.
    grabber = robot_points_world(scene, Q)["grabber"]
    brute = cdist(grabber, env).min()

    def answered():
        for m in reversed(world.diagnostics):
            st = {s.name: s for s in m.status}.get("grabber -> environment")
            vals = {kv.key: kv.value for kv in st.values} if st is not None else {}
            if vals.get("scene_version") and int(vals["scene_version"]) >= info.version:
                return m
        return None

    diag = wait_until(answered, 10, "distances of the new environment")
    names = [s.name for s in diag.status]
    k = names.index("grabber -> environment")
    vals = {kv.key: kv.value for kv in diag.status[k].values}
    assert abs(float(vals["distance_m"]) - brute) < 2e-6
    assert diag.status[k].level == (1 if brute <= 0.1 else 0)
    n_markers = len(world.markers)
    wait_until(lambda: len(world.markers) > n_markers + 2, 10, "markers")
    line = next(m for m in world.markers[-1].markers if m.ns == "clearance/distance" and m.id == k)
    a, b = (np.array([p.x, p.y, p.z]) for p in line.points)
    assert abs(np.linalg.norm(a - b) - brute) < 1e-9 and line.action == 0
    assert cdist([a], grabber).min() < 1e-9 and cdist([b], env).min() < 1e-9  # the closest points themselves


def test_the_graph_lists_the_bridges_topics(setup):
    from zenoh_ros2_sdk.discovery import get_topic_info

    port = sdk_peer().port
    for topic, kind, t in ((TOPICS["markers"], "publishers", "visualization_msgs/msg/MarkerArray"),
                           (TOPICS["distances"], "publishers", "diagnostic_msgs/msg/DiagnosticArray"),
                           (TOPICS["cloud"], "subscribers", PC2), (TOPICS["joints"], "subscribers", JS)):
        info = wait_until(lambda: get_topic_info(topic, router_port=port, verbose=True), 10, topic)
        assert t in info.topic_types
        assert "clearance" in [e.node_name for e in getattr(info, kind)], (topic, kind)


def test_bad_messages_are_logged_once_per_cause_and_the_environment_stays(setup, scene):
    daemon, world, bridge, client = setup
    before = env_info(client)
    good = to_sensor(make_environment(scene, np.random.default_rng(5))[0])
    bad = {
        "fields": world.cloud(good, fields=[("x", 0, 7), ("y", 4, 7), ("intensity", 16, 7)]),
        "row_step": world.cloud(good, row_step=100),
        "truncated": world.cloud(good, data=world.cloud(good).data.tobytes()[:-64]),
        "frame": world.cloud(good, frame="velodyne"),
    }
    says = {"fields": "expected fields x, y, z", "row_step": "row_step 100 is inconsistent",
            "truncated": "(truncated)", "frame": "unknown frame_id 'velodyne'"}
    for cause, msg in bad.items():
        for _ in range(2):  # the second of a cause is counted, not logged
            publish(world.cloud_pub, msg)
            wait_until(lambda: f"({cause};" in bridge.log(), 10, f"the {cause} log line")
            time.sleep(0.2)
    publish(world.joint_pub, world.joint_state(position=[0.1, 0.2]))  # 5 names, 2 positions
    wait_until(lambda: "(joint_state;" in bridge.log(), 10, "the joint state log line")
    from zenoh_ros2_sdk import ROS2Publisher  # a driver built with other message definitions: another type hash

    other = ROS2Publisher(topic=TOPICS["cloud"], msg_type=PC2, node_name="itest_old_lidar", router_ip="127.0.0.1",
                          router_port=world.peer.port, type_hash="RIHS01_" + "0" * 64)
    try:
        for _ in range(3):
            publish(other, world.cloud(good))
            time.sleep(0.1)
        wait_until(lambda: "(type_hash;" in bridge.log(), 10, "the type hash log line")
    finally:
        other.close()
    says["type_hash"] = "type hash RIHS01_0000"
    log = bridge.log()
    for cause, text in says.items():
        lines = [ln for ln in log.splitlines() if f"({cause};" in ln]
        assert len(lines) == 1 and text in lines[0] and "WARNING" in lines[0], (cause, lines)
    after = env_info(client)
    assert (after.version, after.sha256) == (before.version, before.sha256)  # still the previous environment
    publish(world.cloud_pub, world.cloud(good))  # and a good one is taken again
    wait_until(lambda: env_info(client).version > before.version, 20, "a good cloud after the bad ones")


def test_without_fresh_joint_states_the_distances_are_stale(setup):
    daemon, world, bridge, client = setup
    world.joints_on.clear()
    try:
        def stale():
            m = world.diagnostics[-1] if world.diagnostics else None
            return m is not None and all(s.level == 3 for s in m.status) and "no joint state" in m.status[0].message

        wait_until(stale, 10, "stale diagnostics")
        n = len(world.markers)
        wait_until(lambda: len(world.markers) > n, 5, "markers")
        assert all(m.action == 2 for m in world.markers[-1].markers)  # deleted: nothing trusted to show
    finally:
        world.joints_on.set()
    wait_until(lambda: all(s.level in (0, 1) for s in world.diagnostics[-1].status), 10, "fresh again")


def test_the_bridges_counters(setup):
    daemon, world, bridge, client = setup
    stats = bridge.stop()
    assert stats["clouds_swapped"] >= 2 and stats["dropped_by_cause"]["fields"] == 2
    assert stats["dropped_by_cause"]["frame"] == 2 and stats["joint_states_in"] > 20
    assert stats["age_n"] == stats["clouds_swapped"] and 0 < stats["age_p50_s"] < 5.0


def test_the_ros2dds_key_style(tmp_path):
    """zenoh-bridge-ros2dds's keys: the bare topic, CDR without attachment; a raw Zenoh peer stands in for the bridge."""
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    from clearance.proto.config import TransportConfig, zenoh_config

    ts = get_typestore(Stores.ROS2_KILTED)
    daemon = Daemon(tmp_path / "daemon.log", "--empty").start()
    ros_port = free_port()
    with Client.open(daemon.transport(), scene=SCENE) as c:
        c.wait_for_server(10)
        c.put_cloud("probe", np.array([[0.0, 0.0, 0.6]]))
        bridge = Bridge(tmp_path / "bridge.log", daemon, "--key-style", "ros2dds", "--ros-listen", f"tcp/127.0.0.1:{ros_port}",
                        "--robot", "", "--cloud", "env", "--pair", "probe:0.5", "--no-crop", "--spacing-m", "0",
                        "--cloud-topic", "/bot1/points", "--markers-topic", "/bot1/markers")
        s = zenoh.open(zenoh_config(TransportConfig.client(f"tcp/127.0.0.1:{ros_port}")))
        got = []
        sub = s.declare_subscriber("bot1/markers", lambda smp: got.append((smp.payload.to_bytes(), smp.attachment)))
        try:
            T = ts.types
            pts = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [np.nan, 0, 0]], dtype=np.float32)
            msg = T[PC2](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="world"),
                         height=1, width=3, fields=[T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
                                                    for i, n in enumerate("xyz")],
                         is_bigendian=False, point_step=12, row_step=36, data=np.frombuffer(pts.tobytes(), np.uint8), is_dense=False)
            time.sleep(0.5)
            s.put("bot1/points", bytes(ts.serialize_cdr(msg, PC2)))  # what the bridge routes from DDS
            wait_until(lambda: any(ci.name == "env" for ci in c.objects().clouds), 20, "the env cloud")
            _, env = c.get_cloud("env")
            assert np.array_equal(env, pts[:2].astype(np.float64))

            def near():
                for payload, att in reversed(got):
                    m = ts.deserialize_cdr(payload, "visualization_msgs/msg/MarkerArray")
                    if m.markers and m.markers[0].action == 0:
                        return m, att
                return None

            m, att = wait_until(near, 10, "a marker of the pair")
            assert att is None and abs(m.markers[1].pose.position.z - 0.3) < 1e-12  # half way: (0,0,0) to (0,0,0.6)
            assert m.markers[1].text == "0.600 m"
        finally:
            sub.undeclare()
            s.close()
            bridge.stop()
            daemon.stop()


def test_the_bench_runs(tmp_path):
    """`clearance ros2-bench`, small and short (the figures come from the full run, see the README)."""
    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "ros2-bench", "--rings", "16", "--columns", "512",
                        "--frames", "2", "--block-s", "2", "--blocks", "1", "--query-hz", "50", "--json", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    b = json.loads(out.read_text())
    assert b["points_per_cloud"] == 16 * 512 and b["clouds_swapped"] >= 5 and b["clouds_dropped"] == 0
    assert b["query_idle_n"] == b["query_clouds_n"] == 100 and b["query_clouds_versions_seen"] >= 5
    assert b["query_idle_versions_seen"] == 1  # no cloud, no swap
    assert 0 < b["age_p50_ms"] <= b["age_p99_ms"] < 5000


def test_without_a_server_the_bridge_says_so_and_exits_1():
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "ros2", "--connect", f"tcp/127.0.0.1:{free_port()}",
                        "--wait-s", "1", "--ros-listen", f"tcp/127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "cannot start: no server answered" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "clearance.client.cli", "ros2", "--frame-pose", "lidar=1,2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "frame pose 'lidar': expected 3 or 7" in r.stderr
