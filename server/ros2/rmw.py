"""ROS 2 over Zenoh without ROS: rmw_zenoh's wire format on eclipse-zenoh, CDR by rosbags.

What a ROS 2 node on rmw_zenoh_cpp (Jazzy >= 0.2.4, Kilted) writes, after its
``docs/design.md`` and ``liveliness_utils.cpp`` / ``attachment_helpers.cpp``:

- data key ``<domain>/<topic without its outer slashes>/<pkg>::msg::dds_::<Name>_/RIHS01_<sha256 hex>``;
  the type hash (REP 2016) must match exactly, or nothing is delivered;
- a liveliness token per node and per endpoint, ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN | MP | MS>/
  <enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`` with every ``/`` inside a name as ``%``
  (this is what ``ros2 topic list`` / ``ros2 node list`` read);
- on every sample a 33-byte attachment: sequence number (int64 LE, from 1), source timestamp (int64 LE, ns
  since the epoch), then the GID as a zenoh-ext sequence (length byte 0x10, 16 bytes). The GID is
  XXH3-128 of the endpoint's liveliness key, low 64 bits first;
- the payload: classic CDR (XCDR1) little-endian with its 4-byte encapsulation ``00 01 00 00``, exactly
  what rosbags' ``serialize_cdr`` writes.

The other style, ``ros2dds``, is what zenoh-bridge-ros2dds routes to and from
DDS: the key is the topic name without its leading slash (a bridge run with a
namespace puts it in front: give the topic with it), the same CDR payload, no
attachment and no liveliness tokens (the bridge's own are for bridge-to-bridge
routing).

Publishers use congestion control DROP and reliable transport, as rmw_zenoh
does for a RELIABLE / KEEP_LAST publisher: a slow subscriber loses samples, it
never blocks the publisher.
"""
from __future__ import annotations

import itertools
import logging
import re
import struct
import time
from dataclasses import dataclass
from typing import Any, Callable

from clearance.proto.errors import InvalidInput

log = logging.getLogger("clearance.server.ros2")

STYLES = ("rmw_zenoh", "ros2dds")
#: The ROS 2 distributions whose message definitions (and so type hashes) the typestore carries.
DISTROS = {"jazzy": "ROS2_JAZZY", "kilted": "ROS2_KILTED"}
ADMIN_SPACE = "@ros2_lv"
ATTACHMENT_BYTES = 33
_GID_BYTES = 16
_TOKEN_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def typestore(distro: str = "kilted") -> Any:
    """The rosbags typestore of a ROS 2 distribution: message classes, CDR, RIHS01 hashes."""
    from rosbags.typesys import Stores, get_typestore

    if distro not in DISTROS:
        raise InvalidInput(f"ROS distribution: expected one of {sorted(DISTROS)}, got {distro!r}")
    return get_typestore(getattr(Stores, DISTROS[distro]))


# ------------------------------------------------------------------ names
def resolve_name(name: str, namespace: str = "/", what: str = "topic") -> str:
    """The fully qualified ROS name of ``name`` (absolute, or relative to ``namespace``), checked.

    Rules of ROS 2 names: tokens of [A-Za-z0-9_] not starting with a digit, separated by single '/'.
    """
    ns = check_namespace(namespace)
    if not isinstance(name, str) or not name:
        raise InvalidInput(f"{what}: expected a ROS name such as /points, got {name!r}")
    full = name if name.startswith("/") else (ns.rstrip("/") + "/" + name)
    tokens = full[1:].split("/")
    if not all(_TOKEN_RE.fullmatch(t) for t in tokens):
        raise InvalidInput(f"{what}: expected a ROS name of '/'-separated tokens of [A-Za-z0-9_] (not starting with a "
                           f"digit, no empty token), got {name!r}")
    return full


def check_namespace(namespace: str) -> str:
    if namespace == "/":
        return namespace
    if not isinstance(namespace, str) or not namespace.startswith("/") or not all(
            _TOKEN_RE.fullmatch(t) for t in namespace[1:].split("/")):
        raise InvalidInput(f"namespace: expected '/' or an absolute ROS name such as /robot1, got {namespace!r}")
    return namespace


def check_node_name(name: str) -> str:
    if not isinstance(name, str) or not _TOKEN_RE.fullmatch(name):
        raise InvalidInput(f"node name: expected one token of [A-Za-z0-9_] not starting with a digit, got {name!r}")
    return name


def dds_type(ros_type: str) -> str:
    """``sensor_msgs/msg/PointCloud2`` -> ``sensor_msgs::msg::dds_::PointCloud2_`` (rmw_zenoh's type name)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """rmw_zenoh's mangle_name: every '/' becomes '%' (names inside a liveliness key)."""
    return name.replace("/", "%")


def qos_string(*, reliable: bool = True, transient_local: bool = False, keep_all: bool = False, depth: int = 10) -> str:
    """rmw_zenoh's qos_to_keyexpr: a field equal to rmw_zenoh's default (RELIABLE, VOLATILE, KEEP_LAST, depth 42,
    infinite deadline / lifespan / lease, AUTOMATIC liveliness) is left empty. Default profile: ``::,10:,:,:,,``."""
    rel = "" if reliable else "2"  # rmw BEST_EFFORT = 2
    dur = "1" if transient_local else ""  # rmw TRANSIENT_LOCAL = 1
    hist = "2" if keep_all else ""  # rmw KEEP_ALL = 2
    dep = "" if depth == 42 else str(int(depth))
    return f"{rel}:{dur}:{hist},{dep}:,:,:,,"


def data_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The rmw_zenoh data key of a (fully qualified) topic."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type(ros_type)}/{type_hash}"


def bridge_key(topic: str) -> str:
    """The zenoh-bridge-ros2dds key of a (fully qualified) topic: the name without its leading slash."""
    return topic.strip("/")


def gid_of(liveliness_key: str) -> bytes:
    """16 bytes: rmw_zenoh's GID of an endpoint, XXH3-128 of its liveliness key, low 64 bits first (little endian)."""
    import xxhash

    h = xxhash.xxh3_128_intdigest(liveliness_key.encode())
    return struct.pack("<QQ", h & 0xFFFF_FFFF_FFFF_FFFF, h >> 64)


def attachment(seq: int, source_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of rmw_zenoh >= 0.2.4 (zenoh-ext serialisation of int64, int64, uint8[16])."""
    if len(gid) != _GID_BYTES:
        raise InvalidInput(f"GID: expected {_GID_BYTES} bytes, got {len(gid)}")
    return struct.pack("<qqB", seq, source_ns, _GID_BYTES) + gid


def parse_attachment(raw: bytes | None) -> tuple[int, int, bytes] | None:
    """(sequence number, source timestamp ns, GID) of an attachment; None when absent or not rmw_zenoh's."""
    if raw is None or len(raw) != ATTACHMENT_BYTES or raw[16] != _GID_BYTES:
        return None
    seq, ts = struct.unpack_from("<qq", raw)
    return seq, ts, bytes(raw[17:])


# ------------------------------------------------------------------ the node
@dataclass(frozen=True)
class SampleInfo:
    """What came with a sample: its key, the publisher's sequence number, source timestamp (ns) and GID
    (None in the ros2dds style, or from a publisher that sent no attachment)."""

    key: str
    seq: int | None
    source_ns: int | None
    gid: bytes | None
    received_ns: int


class Ros2Node:
    """One ROS 2 node on a Zenoh session: its liveliness token, its publishers and subscriptions.

    session : an open zenoh.Session (not closed here). node, namespace : the node's name and namespace
    (topic names resolve against it). domain_id : ROS_DOMAIN_ID (the key prefix, rmw_zenoh style).
    style : "rmw_zenoh" or "ros2dds" (module docstring). distro : the typestore's ROS 2 distribution.
    """

    def __init__(self, session: Any, *, node: str = "clearance", namespace: str = "/", domain_id: int = 0,
                 style: str = "rmw_zenoh", distro: str = "kilted", enclave: str = "/") -> None:
        if style not in STYLES:
            raise InvalidInput(f"key style: expected one of {STYLES}, got {style!r}")
        if not (isinstance(domain_id, int) and 0 <= domain_id <= 232):
            raise InvalidInput(f"ROS domain id: expected an integer 0..232, got {domain_id!r}")
        self.session = session
        self.node = check_node_name(node)
        self.namespace = check_namespace(namespace)
        self.domain_id = domain_id
        self.style = style
        self.enclave = enclave
        self.types = typestore(distro)
        self.zid = str(session.info.zid())
        self._ids = itertools.count(0)
        self.node_id = next(self._ids)
        self._entities: list[Any] = []
        self._token = None
        if style == "rmw_zenoh":
            self._token = session.liveliness().declare_token(self._liveliness("NN", self.node_id))

    def _liveliness(self, kind: str, entity_id: int, tail: str = "") -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/{mangle(self.enclave)}/"
                f"{mangle(self.namespace)}/{self.node}{tail}")

    def type_hash(self, ros_type: str) -> str:
        return self.types.hash_rihs01(ros_type)

    def key(self, topic: str, ros_type: str) -> str:
        """The data key of a fully qualified topic, in this node's style."""
        if self.style == "ros2dds":
            return bridge_key(topic)
        return data_key(self.domain_id, topic, ros_type, self.type_hash(ros_type))

    def endpoint_token(self, kind: str, topic: str, ros_type: str, qos: str) -> tuple[Any, str, bytes]:
        """(token or None, liveliness key, GID) of a publisher ("MP") or subscription ("MS")."""
        eid = next(self._ids)
        key = self._liveliness(kind, eid, f"/{mangle(topic)}/{dds_type(ros_type)}/{self.type_hash(ros_type)}/{qos}")
        token = self.session.liveliness().declare_token(key) if self.style == "rmw_zenoh" else None
        return token, key, gid_of(key)

    def publisher(self, topic: str, ros_type: str, *, depth: int = 10) -> "Publisher":
        p = Publisher(self, resolve_name(topic, self.namespace), ros_type, depth)
        self._entities.append(p)
        return p

    def subscription(self, topic: str, ros_type: str, callback: Callable[[bytes, SampleInfo], None], *,
                     reliable: bool = True, depth: int = 10,
                     on_type_mismatch: Callable[[str], None] | None = None) -> "Subscription":
        s = Subscription(self, resolve_name(topic, self.namespace), ros_type, callback, reliable, depth, on_type_mismatch)
        self._entities.append(s)
        return s

    def decode(self, raw: bytes, ros_type: str) -> Any:
        """A rosbags message object from CDR bytes."""
        return self.types.deserialize_cdr(raw, ros_type)

    def close(self) -> None:
        for e in reversed(self._entities):
            e.close()
        self._entities.clear()
        if self._token is not None:
            _undeclare(self._token)
            self._token = None


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception as exc:  # the session may be closing already
        log.debug("undeclare: %s", exc)


class Publisher:
    """A ROS 2 publisher: ``publish(msg)`` serialises a rosbags message object and puts it with the attachment."""

    def __init__(self, node: Ros2Node, topic: str, ros_type: str, depth: int) -> None:
        import zenoh

        self.node, self.topic, self.ros_type = node, topic, ros_type
        self.key = node.key(topic, ros_type)
        self.qos = qos_string(depth=depth)
        self._token, self.liveliness_key, self.gid = node.endpoint_token("MP", topic, ros_type, self.qos)
        self._pub = node.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP,
                                                   reliability=zenoh.Reliability.RELIABLE)
        self.seq = 0

    def publish(self, msg: Any) -> int:
        """Serialise and put ``msg``; the number of CDR bytes sent."""
        return self.publish_cdr(bytes(self.node.types.serialize_cdr(msg, self.ros_type)))

    def publish_cdr(self, payload: bytes | bytearray) -> int:
        """Put an already serialised message (CDR with its encapsulation header, of this publisher's type)."""
        self.seq += 1  # rmw_zenoh's first sample carries 1
        if self.node.style == "ros2dds":
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=attachment(self.seq, time.time_ns(), self.gid))
        return len(payload)

    def close(self) -> None:
        for e in (self._pub, self._token):
            if e is not None:
                _undeclare(e)
        self._pub = self._token = None


class Subscription:
    """A ROS 2 subscription: ``callback(cdr_bytes, SampleInfo)`` on Zenoh's thread (keep it short).

    rmw_zenoh style: it listens on every type hash of the topic's type (the last key chunk a wildcard),
    delivers the samples of the expected hash and reports each other hash once to ``on_type_mismatch``
    (a publisher built with other message definitions: rmw_zenoh itself would drop them silently).
    """

    def __init__(self, node: Ros2Node, topic: str, ros_type: str, callback: Callable[[bytes, SampleInfo], None],
                 reliable: bool, depth: int, on_type_mismatch: Callable[[str], None] | None) -> None:
        self.node, self.topic, self.ros_type = node, topic, ros_type
        self.key = node.key(topic, ros_type)
        self.qos = qos_string(reliable=reliable, depth=depth)
        self._token, self.liveliness_key, self.gid = node.endpoint_token("MS", topic, ros_type, self.qos)
        self._mismatched: set[str] = set()
        listen = self.key if node.style == "ros2dds" else self.key.rsplit("/", 1)[0] + "/*"

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            if key != self.key:
                h = key.rsplit("/", 1)[-1]
                if h not in self._mismatched:
                    self._mismatched.add(h)
                    if on_type_mismatch is not None:
                        on_type_mismatch(f"{topic}: a publisher sends {ros_type} with type hash {h}, expected "
                                         f"{self.key.rsplit('/', 1)[-1]} (other message definitions: its samples "
                                         "are dropped)")
                return
            att = sample.attachment
            meta = parse_attachment(att.to_bytes() if att is not None else None)
            seq, ts, gid = meta if meta is not None else (None, None, None)
            callback(sample.payload.to_bytes(), SampleInfo(key, seq, ts, gid, time.time_ns()))

        self._sub = node.session.declare_subscriber(listen, on_sample)

    def close(self) -> None:
        for e in (self._sub, self._token):
            if e is not None:
                _undeclare(e)
        self._sub = self._token = None
