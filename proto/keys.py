"""Key expressions of the wire protocol: one versioned prefix per scene.

Every key lives under ``clearance/<scene>/v<PROTOCOL_VERSION>/``. Within a
version only fields with defaults are added; anything incompatible bumps
PROTOCOL_VERSION (and so every key).
"""
from __future__ import annotations

from clearance.proto.checks import check_name

#: The one place the protocol version is written down.
PROTOCOL_VERSION = 1
ROOT = "clearance"

#: Leaf names under the prefix (queryables unless noted).
DISTANCE = "distance"  # distance query (hot path)
DISTANCE_BATCH = "distance_batch"  # k configurations in one request (planners, MPC)
MOTION_CHECK = "motion_check"  # is a joint-space segment clear, proven (planners)
PLAN = "plan"  # a collision-free joint-space path and its trajectory, planned on the server's checks
CLOUD = "cloud"  # cloud/<name>: put / delete / get of one cloud (the server answers cloud/**)
OBJECTS = "objects"  # list clouds, pairs, robots
STATS = "stats"  # server counters and latency percentiles
ALIVE = "alive"  # liveliness token of a running server
JOINT_STATE = "joint_state"  # joint_state/<robot>: a robot's latest joints (Zenoh put / subscriber, not a query)
SCAN = "scan"  # scan/<cloud>: scan lines of a live environment (Zenoh put / subscriber, not a query)
#: The selector parameter carrying a requester's client id (``.../distance?client=<id>``): the
#: server queues distance queries per id (fair service; README "Wire protocol", "Fair service").
CLIENT_PARAMETER = "client"


def prefix(scene: str) -> str:
    """``clearance/<scene>/v1``."""
    return f"{ROOT}/{check_name(scene, 'scene name')}/v{PROTOCOL_VERSION}"


def distance(scene: str) -> str:
    return f"{prefix(scene)}/{DISTANCE}"


def distance_batch(scene: str) -> str:
    return f"{prefix(scene)}/{DISTANCE_BATCH}"


def motion_check(scene: str) -> str:
    return f"{prefix(scene)}/{MOTION_CHECK}"


def plan(scene: str) -> str:
    return f"{prefix(scene)}/{PLAN}"


def cloud(scene: str, name: str = "**") -> str:
    """``.../cloud/<name>``; the default ``**`` is what the server declares: it answers every key
    below, so a name that breaks the rules (``a/b``) gets invalid_argument, not silence."""
    return f"{prefix(scene)}/{CLOUD}/{name if name == '**' else check_name(name, 'cloud name')}"


def objects(scene: str) -> str:
    return f"{prefix(scene)}/{OBJECTS}"


def stats(scene: str) -> str:
    return f"{prefix(scene)}/{STATS}"


def alive(scene: str) -> str:
    return f"{prefix(scene)}/{ALIVE}"


def scan(scene: str, cloud: str = "*") -> str:
    """``.../scan/<cloud>``; the default ``*`` is what a live server subscribes to."""
    return f"{prefix(scene)}/{SCAN}/{cloud if cloud == '*' else check_name(cloud, 'cloud name')}"


def joint_state(scene: str, robot: str = "*") -> str:
    """``.../joint_state/<robot>``; the default ``*`` is what the server subscribes to."""
    return f"{prefix(scene)}/{JOINT_STATE}/{robot if robot == '*' else check_name(robot, 'robot name')}"


def robot_name_from_key(key: str) -> str:
    """The ``<robot>`` of a ``.../joint_state/<robot>`` key (validated)."""
    head, sep, name = str(key).rpartition(f"/{JOINT_STATE}/")
    if not sep:
        from clearance.proto.errors import InvalidInput

        raise InvalidInput(f"key: expected .../{JOINT_STATE}/<robot>, got {key!r}")
    return check_name(name, "robot name (from the key)")


def cloud_name_from_key(key: str) -> str:
    """The ``<name>`` of a ``.../cloud/<name>`` key (validated)."""
    head, sep, name = str(key).rpartition(f"/{CLOUD}/")
    if not sep:
        from clearance.proto.errors import InvalidInput

        raise InvalidInput(f"key: expected .../{CLOUD}/<name>, got {key!r}")
    return check_name(name, "cloud name (from the key)")
