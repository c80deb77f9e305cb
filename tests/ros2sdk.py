"""zenoh-ros2-sdk (ROBOTIS, PyPI) as the tests' ROS 2 peer: an rmw_zenoh implementation no one here wrote.

Its Zenoh session is a process-wide singleton, so there is one peer per test
process (``sdk_peer()``): it listens on a free loopback port (scouting and
gossip off, connecting nowhere) and the processes under test connect to it.
Message definitions are local .msg files written from rosbags' typestore
(the SDK would otherwise git-clone them at run time); every publisher and
subscriber is given its type hash explicitly (the SDK computes a wrong one,
silently, when a dependency's .msg file is missing): the RIHS01 values below
are the ones rmw_zenoh puts in its keys (also seen in captures of live Jazzy
systems), written down here rather than computed by the code under test.
"""
from __future__ import annotations

import os
import socket
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable

#: RIHS01 type hashes (REP 2016) of the types the tests exchange.
HASHES = {
    "sensor_msgs/msg/PointCloud2": "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CameraInfo": "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "visualization_msgs/msg/MarkerArray": "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf",
    "diagnostic_msgs/msg/DiagnosticArray": "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "std_msgs/msg/Float64MultiArray": "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
    "trajectory_msgs/msg/JointTrajectory": "RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e",
    "geometry_msgs/msg/PointStamped": "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897",
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    # (no capture of a live system at hand: rosbags' RIHS01 of control_msgs' definition, EXTRA_MSGS below)
    "control_msgs/msg/JointJog": "RIHS01_ba249455a20f70168a1acb7bf43b776b72ff1f7eb5fc4cfea443f749e963c6e7",
}
#: Definitions of types outside rosbags' core ROS 2 store (control_msgs/msg/JointJog, ros-controls/control_msgs).
EXTRA_MSGS = {"control_msgs/msg/JointJog": "std_msgs/Header header\nstring[] joint_names\nfloat64[] displacements\n"
                                           "float64[] velocities\nfloat64 duration\n"}
_SEP = "=" * 80 + "\n"
_peer: "SdkPeer | None" = None
_lock = threading.Lock()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_msg_files(out: Path, types: list[str]) -> None:
    """<out>/<pkg>/msg/<Name>.msg for each type and everything it uses, from rosbags' Kilted store."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_KILTED)
    for t in types:
        if t in EXTRA_MSGS:  # (its std_msgs/Header comes with the core types that use it)
            pkg, _, msg = t.split("/")
            (out / pkg / "msg").mkdir(parents=True, exist_ok=True)
            (out / pkg / "msg" / f"{msg}.msg").write_text(EXTRA_MSGS[t])
            continue
        text, _ = ts.generate_msgdef(t, ros_version=2)
        blocks = text.split(_SEP)
        names = [t] + [b.split("\n", 1)[0].removeprefix("MSG: ") for b in blocks[1:]]
        bodies = [blocks[0]] + [b.split("\n", 1)[1] for b in blocks[1:]]
        for name, body in zip(names, bodies):
            pkg, *_, msg = name.split("/")
            p = out / pkg / "msg" / f"{msg}.msg"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(body.rstrip("\n") + "\n")


class SdkPeer:
    """The SDK's session: ``endpoint`` to connect to; publishers / subscribers; its message classes."""

    def __init__(self) -> None:
        root = Path(tempfile.mkdtemp(prefix="clearance-ros2sdk-"))
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        os.environ["ZENOH_ROS2_SDK_CACHE"] = str(root / "cache")  # never the user's cache
        os.environ["GIT_TERMINAL_PROMPT"] = "0"
        os.environ["ZENOH_CONFIG_OVERRIDE"] = (
            "scouting/multicast/enabled=false;scouting/gossip/enabled=false;"
            f'listen/endpoints=["tcp/127.0.0.1:{self.port}"];connect/endpoints=[]')
        self.msgs = root / "msgs"
        write_msg_files(self.msgs, list(HASHES))
        from zenoh_ros2_sdk.message_registry import get_registry

        get_registry(str(self.msgs))  # the first call fixes the registry's folder: before any other SDK call
        from zenoh_ros2_sdk.session import ZenohSession

        self.session = ZenohSession.get_instance("127.0.0.1", self.port)

    @property
    def types(self) -> dict[str, Any]:
        """The SDK's own message classes (rosbags dataclasses built from the .msg files)."""
        return self.session.store.types

    def publisher(self, topic: str, msg_type: str, node_name: str, **kw: Any) -> Any:
        from zenoh_ros2_sdk import ROS2Publisher

        return ROS2Publisher(topic=topic, msg_type=msg_type, node_name=node_name, router_ip="127.0.0.1",
                             router_port=self.port, type_hash=HASHES[msg_type], **kw)

    def subscriber(self, topic: str, msg_type: str, callback: Callable[[Any], None], node_name: str, **kw: Any) -> Any:
        from zenoh_ros2_sdk import ROS2Subscriber

        return ROS2Subscriber(topic=topic, msg_type=msg_type, callback=callback, node_name=node_name,
                              router_ip="127.0.0.1", router_port=self.port, type_hash=HASHES[msg_type], **kw)


def sdk_peer() -> SdkPeer:
    global _peer
    with _lock:
        if _peer is None:
            _peer = SdkPeer()
        return _peer


def publish(pub: Any, msg: Any) -> None:
    """Publish a message object through an SDK publisher (its ``publish`` takes the fields)."""
    pub.publish(**{f: getattr(msg, f) for f in msg.__dataclass_fields__})
