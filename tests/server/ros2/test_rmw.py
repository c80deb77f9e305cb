"""rmw_zenoh's wire format (rmw.py) against zenoh-ros2-sdk, an implementation no one here wrote, over real Zenoh on loopback."""
from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh_ros2_sdk")

import zenoh  # noqa: E402
import zenoh.ext as zext  # noqa: E402
from ros2sdk import HASHES, publish, sdk_peer  # noqa: E402

from clearance.proto.config import TransportConfig, zenoh_config  # noqa: E402
from clearance.proto.errors import InvalidInput  # noqa: E402
from clearance.server.ros2 import messages as rmsg  # noqa: E402
from clearance.server.ros2.rmw import Ros2Node, gid_of, qos_string, resolve_name  # noqa: E402


def wait_until(cond, timeout_s=10.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def session():
    s = zenoh.open(zenoh_config(TransportConfig.client(sdk_peer().endpoint)))
    yield s
    s.close()


def sdk_topic_info(topic):
    from zenoh_ros2_sdk.discovery import get_topic_info

    peer = sdk_peer()
    return get_topic_info(topic, router_port=peer.port, verbose=True)


def test_the_sdk_computes_the_same_type_hashes_from_its_definitions():
    """The SDK's own RIHS01 (from the .msg files), the tests' constants, and rosbags' (what rmw.py uses) agree."""
    from zenoh_ros2_sdk.utils import get_type_hash, load_dependencies_recursive

    from clearance.server.ros2.rmw import typestore

    sdk_peer()
    from zenoh_ros2_sdk.message_registry import get_registry

    from clearance.server.ros2.control_bridge import register_joint_jog

    reg = get_registry()
    stores = [typestore("kilted"), typestore("jazzy")]
    for store in stores:  # control_msgs/msg/JointJog is not among rosbags' core types: the bridge registers it
        register_joint_jog(store)
    for t, h in HASHES.items():
        definition = reg.get_msg_file_path(t).read_text()
        deps = load_dependencies_recursive(t, definition, reg)
        assert get_type_hash(t, msg_definition=definition, dependencies=deps) == h, t
        assert stores[0].hash_rihs01(t) == h == stores[1].hash_rihs01(t), t


def test_the_graph_sees_our_node_its_topics_types_and_qos(session):
    node = Ros2Node(session, node="clearance_probe", namespace="/cell1")
    pub = node.publisher("markers", rmsg.MARKER_ARRAY)  # relative: in the node's namespace
    sub = node.subscription("/points", rmsg.POINTCLOUD2, lambda raw, info: None, reliable=False, depth=1)
    from zenoh_ros2_sdk.keyexpr import topic_keyexpr

    assert pub.key == topic_keyexpr(0, "/cell1/markers", "visualization_msgs::msg::dds_::MarkerArray_",
                                    HASHES[rmsg.MARKER_ARRAY])
    assert sub.key == topic_keyexpr(0, "/points", "sensor_msgs::msg::dds_::PointCloud2_", HASHES[rmsg.POINTCLOUD2])
    wait_until(lambda: sdk_topic_info("/cell1/markers") is not None, what="the publisher token")
    info = sdk_topic_info("/cell1/markers")
    assert info.topic_types == [rmsg.MARKER_ARRAY] and info.publisher_count == 1
    p = info.publishers[0]
    assert (p.node_name, p.node_namespace, p.type_hash, p.qos) == ("clearance_probe", "/cell1",
                                                                   HASHES[rmsg.MARKER_ARRAY], "::,10:,:,:,,")
    wait_until(lambda: sdk_topic_info("/points") is not None, what="the subscription token")
    s = sdk_topic_info("/points").subscribers[0]
    assert (s.node_name, s.qos) == ("clearance_probe", "2::,1:,:,:,,")  # best effort, depth 1
    # the node's own token, as `ros2 node list` reads it
    nn = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None]
    zid = str(session.info.zid())
    assert f"@ros2_lv/0/{zid}/0/0/NN/%/%cell1/clearance_probe" in nn
    node.close()
    wait_until(lambda: sdk_topic_info("/cell1/markers") is None, what="the tokens to go")


def test_an_sdk_publisher_reaches_our_subscription(session):
    peer = sdk_peer()
    T = peer.types
    got = []
    node = Ros2Node(session)
    node.subscription("/rmw_test/joint_states", rmsg.JOINT_STATE, lambda raw, info: got.append((raw, info)))
    pub = peer.publisher("/rmw_test/joint_states", rmsg.JOINT_STATE, "rmw_test_js")
    try:
        time.sleep(0.5)
        for k in range(3):
            publish(pub, T[rmsg.JOINT_STATE](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=100 + k, nanosec=7), frame_id="base"),
                name=["slew", "lift"], position=np.array([0.5 + k, -1.25]), velocity=np.zeros(0), effort=np.zeros(0)))
            time.sleep(0.05)
        wait_until(lambda: len(got) == 3, what="3 joint states")
    finally:
        pub.close()
        node.close()
    seqs = []
    for k, (raw, info) in enumerate(got):
        msg = node.decode(raw, rmsg.JOINT_STATE)
        assert raw[:4] == b"\x00\x01\x00\x00"
        assert msg.header.stamp.sec == 100 + k and list(msg.name) == ["slew", "lift"]
        assert np.array_equal(msg.position, [0.5 + k, -1.25])
        assert info.gid == bytes(pub.publisher_gid) and abs(info.source_ns - time.time_ns()) < 60e9
        seqs.append(info.seq)
    assert seqs == [seqs[0], seqs[0] + 1, seqs[0] + 2]


def test_our_publisher_reaches_an_sdk_subscriber_with_rmw_zenohs_attachment(session):
    from clearance.proto.messages import PairResult

    peer = sdk_peer()
    node = Ros2Node(session, node="rmw_test_pub")
    pub = node.publisher("/rmw_test/markers", rmsg.MARKER_ARRAY)
    got, raw_samples = [], []
    sub = peer.subscriber("/rmw_test/markers", rmsg.MARKER_ARRAY, got.append, "rmw_test_sub")
    raw_sub = session.declare_subscriber(pub.key, lambda s: raw_samples.append((s.payload.to_bytes(), s.attachment.to_bytes())))
    pairs = [PairResult("grabber", "environment", 0.15, 0.15, np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 2.85]),
                        np.array([0.0, 0.0, 1.0]), 0.1, False),
             PairResult("boom", "environment", float("inf"), 1.2, np.full(3, np.nan), np.full(3, np.nan), np.zeros(3), 0.1, False)]
    try:
        time.sleep(0.5)
        for _ in range(3):
            pub.publish(rmsg.marker_array(node.types, pairs, 2, 1_700_000_000_123_456_789, "world"))
            time.sleep(0.05)
        wait_until(lambda: len(got) == 3 and len(raw_samples) == 3, what="3 marker arrays")
    finally:
        sub.close()
        raw_sub.undeclare()
        node.close()
    m = got[-1].markers
    assert [(x.ns, x.id, x.type, x.action) for x in m] == [
        ("clearance/distance", 0, 5, 0), ("clearance/label", 0, 9, 0), ("clearance/distance", 1, 5, 2), ("clearance/label", 1, 9, 2)]
    assert [(p.x, p.y, p.z) for p in m[0].points] == [(1.0, 2.0, 3.0), (1.0, 2.0, 2.85)]
    assert m[1].text == "0.150 m" and (m[1].pose.position.x, m[1].pose.position.z) == (1.0, 2.925)
    assert m[0].header.frame_id == "world" and (m[0].header.stamp.sec, m[0].header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert (m[0].color.r, m[0].color.g, m[0].color.b) == (1.0, 1.0, 0.0)  # 1.5x the margin: yellow
    for k, (payload, att) in enumerate(raw_samples):
        assert payload[:4] == b"\x00\x01\x00\x00" and len(att) == 33
        seq, ts, gid = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(att))  # zenoh-ext's reading
        assert seq == k + 1 and abs(ts - time.time_ns()) < 60e9 and gid == gid_of(pub.liveliness_key)


def test_a_publisher_with_another_type_hash_is_reported_once(session):
    node = Ros2Node(session)
    got, mismatches = [], []
    sub = node.subscription("/rmw_test/points", rmsg.POINTCLOUD2, lambda raw, info: got.append(raw),
                            on_type_mismatch=mismatches.append)
    other = sub.key.rsplit("/", 1)[0] + "/RIHS01_" + "ab" * 32
    try:  # puts of the same session reach its own subscribers
        for _ in range(3):
            session.put(other, b"\x00\x01\x00\x00")
        session.put(sub.key, b"\x00\x01\x00\x00right")
        wait_until(lambda: len(got) == 1, what="the right sample")
    finally:
        node.close()
    assert got == [b"\x00\x01\x00\x00right"]
    assert len(mismatches) == 1 and "RIHS01_abab" in mismatches[0] and HASHES[rmsg.POINTCLOUD2] in mismatches[0]


def test_the_ros2dds_style_is_the_bare_topic_without_attachment_or_tokens(session):
    node = Ros2Node(session, node="bridge_style", style="ros2dds")
    pub = node.publisher("/rmw_test2/markers", rmsg.MARKER_ARRAY)
    got = []
    node.subscription("/rmw_test2/points", rmsg.POINTCLOUD2, lambda raw, info: got.append((raw, info)))
    samples = []
    raw_sub = session.declare_subscriber("rmw_test2/markers", lambda s: samples.append(s.attachment))
    try:
        pub.publish(rmsg.marker_array(node.types, None, 1, 0, "world"))
        session.put("rmw_test2/points", b"\x00\x01\x00\x00cdr")
        wait_until(lambda: samples and got, what="bridge-style samples")
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok is not None]
    finally:
        raw_sub.undeclare()
        node.close()
    assert pub.key == "rmw_test2/markers" and samples == [None]
    assert got[0][0] == b"\x00\x01\x00\x00cdr" and got[0][1].seq is None
    assert not [t for t in tokens if "bridge_style" in t]


def test_names_and_qos_strings():
    assert qos_string() == "::,10:,:,:,,"  # rclcpp's default, as in rmw_zenoh's design.md
    assert qos_string(depth=7) == "::,7:,:,:,,"
    assert qos_string(reliable=False, depth=5) == "2::,5:,:,:,,"  # SensorDataQoS
    assert qos_string(transient_local=True, depth=1) == ":1:,1:,:,:,,"
    assert qos_string(depth=42) == "::,:,:,:,,"  # every field rmw_zenoh's default: all empty
    assert resolve_name("points", "/robot1") == "/robot1/points" and resolve_name("/a/b", "/x") == "/a/b"
    for bad in ("", "a//b", "/a/", "/1a", "/a b", "/a-b"):
        with pytest.raises(InvalidInput):
            resolve_name(bad)
