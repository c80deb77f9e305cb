"""ROS 2 bags (rosbag2: MCAP or sqlite3) as point files: one sensor_msgs/msg/PointCloud2 message of a topic.

Read with rosbags (pure Python): ``rosbags.rosbag2.Reader`` opens a bag folder
(``metadata.yaml`` beside the storage files) or a single ``.mcap`` / ``.db3``
file; the message's CDR is deserialised by rosbags' typestore, then
pointcloud2.points_world decodes x, y, z (any layout), drops the NaN points
and places them in the world by the frame table (none given: the points are
taken as they are, in the message's own frame).

``message`` picks the message of the topic by its index in the bag's order
(time): 0 the first (the default), -1 the last.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Iterator

import numpy as np

from clearance.server.scan.pointcloud2 import CloudMessageError, FrameTable, points_world, xyz_local

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: The typestore of the CDR payloads (PointCloud2 has not changed since ROS 2 began).
TYPESTORE = "ROS2_KILTED"
Fail = Callable[[str], Exception]


def is_bag(path: str) -> bool:
    """A rosbag2 folder (metadata.yaml inside) or an .mcap / .db3 file."""
    if os.path.isdir(path):
        return os.path.isfile(os.path.join(path, "metadata.yaml"))
    return os.path.splitext(path)[1].lower() in (".mcap", ".db3")


def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(getattr(Stores, TYPESTORE))


class BagSource:
    """One PointCloud2 message of a bag: ``chunks(origin_m)`` yields its world points once.

    topic : the topic (None: the bag's only PointCloud2 topic). message : index among the topic's messages.
    frames : a FrameTable placing the message's frame_id; None = the points as they are.
    After reading: ``frame_id``, ``stamp_ns``, ``n_dropped`` (non-finite points), ``n_read``.
    """

    def __init__(self, path: str, fail: Fail, topic: str | None, message: int = 0,
                 frames: FrameTable | None = None) -> None:
        try:
            from rosbags.rosbag2 import Reader
        except ImportError:
            raise fail("reading ROS 2 bags needs rosbags: pip install 'clearance[ros2]'") from None
        self.path, self._fail, self.message, self.frames = path, fail, int(message), frames
        self.n_read = 0
        self.n_dropped = 0
        self.frame_id: str | None = None
        self.stamp_ns: int | None = None
        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError, yaml and sqlite errors
            raise fail(f"not a readable ROS 2 bag ({type(exc).__name__}: {exc})") from None
        try:
            self._select(topic)
        except BaseException:
            self.close()
            raise
        self.n_declared = None

    def _select(self, topic: str | None) -> None:
        fail, conns_all = self._fail, self._reader.connections
        clouds = sorted({c.topic for c in conns_all if c.msgtype == POINTCLOUD2})
        if topic is None:
            if len(clouds) != 1:
                raise fail(f"expected --topic: the bag has {len(clouds)} {POINTCLOUD2} topics ({clouds})")
            topic = clouds[0]
        conns = [c for c in conns_all if c.topic == topic]
        if not conns:
            topics = sorted({f"{c.topic} ({c.msgtype})" for c in conns_all})
            raise fail(f"no topic {topic!r} in the bag; it has {topics}")
        if any(c.msgtype != POINTCLOUD2 for c in conns):
            raise fail(f"topic {topic!r}: expected {POINTCLOUD2} messages, got {sorted({c.msgtype for c in conns})}")
        self.topic, self._conns = topic, conns
        self.n_messages = sum(int(c.msgcount) for c in conns)
        if not -self.n_messages <= self.message < self.n_messages:
            raise fail(f"topic {topic!r}: message index {self.message} out of range: it has {self.n_messages} "
                       f"message(s)")

    def _raw(self) -> bytes:
        want = self.message % self.n_messages
        for k, (_, _, raw) in enumerate(self._reader.messages(connections=self._conns)):
            if k == want:
                return bytes(raw)
        raise self._fail(f"topic {self.topic!r}: message {self.message} not found (the bag holds fewer than its index)")

    def read_message(self) -> Any:
        """The selected PointCloud2 message, deserialised (frame_id and stamp_ns set)."""
        raw = self._raw()
        try:
            msg = typestore().deserialize_cdr(raw, POINTCLOUD2)
        except Exception as exc:
            raise self._fail(f"topic {self.topic!r} message {self.message}: not a decodable {POINTCLOUD2} "
                             f"({type(exc).__name__}: {exc})") from None
        self.frame_id = str(msg.header.frame_id)
        self.stamp_ns = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
        return msg

    def chunks(self, origin_m: np.ndarray) -> Iterator[np.ndarray]:
        msg = self.read_message()
        try:
            if self.frames is None:
                pts, self.n_dropped = xyz_local(msg)
            else:
                pts, self.n_dropped = points_world(msg, self.frames)
        except CloudMessageError as exc:
            raise self._fail(f"topic {self.topic!r} message {self.message}: {exc}") from None
        self.n_read = len(pts) + self.n_dropped
        yield pts - origin_m if origin_m.any() else pts

    def close(self) -> None:
        r = getattr(self, "_reader", None)
        if r is not None:
            try:
                r.close()
            except Exception:
                pass
            self._reader = None


JOINT_STATE = "sensor_msgs/msg/JointState"


def bag_joint_states(path: str, topic: str, fail: Fail) -> list[tuple[int, dict[str, float]]]:
    """Every sensor_msgs/msg/JointState of ``topic`` in a bag: (stamp ns, joint name -> position), in bag order.

    A message without a stamp (0) is dated by the bag's receive time.
    """
    from rosbags.rosbag2 import Reader

    out = []
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise fail(f"--joint-topic {topic!r}: no such topic in the bag; it has "
                       f"{sorted({f'{c.topic} ({c.msgtype})' for c in reader.connections})}")
        if any(c.msgtype != JOINT_STATE for c in conns):
            got = sorted({c.msgtype for c in conns})
            raise fail(f"--joint-topic {topic!r}: expected {JOINT_STATE} messages, got {got}")
        ts = typestore()
        for _, t_bag, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(bytes(raw), JOINT_STATE)
            stamp = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
            pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
            if len(pos) != len(msg.name) or not np.isfinite(pos).all():
                raise fail(f"--joint-topic {topic!r}: a JointState with {len(msg.name)} names and {len(pos)} positions "
                           "(or a non-finite one)")
            out.append((stamp or int(t_bag), dict(zip(msg.name, pos.tolist()))))
    return out
