"""`clearance upload`: server/scan/upload.py's point-file upload, with the robot of a scene file for --joint-topic.

A bag's cloud self-filtered at its stamp from the bag's joint states needs the
scene's robot; the scene file is read at this layer (above the scan layer, which
knows no scene), and the rest is the scan layer's upload.
"""
from __future__ import annotations

import argparse
from typing import Any

from clearance.server.scan.upload import add_arguments  # noqa: F401  (the command's flags)


def scene_robot(scene: str | None, name: str | None) -> Any:
    """A scene's robot (a CraneModel or a UrdfRobot) by name, or its only one; InvalidInput otherwise."""
    from clearance.proto.errors import InvalidInput
    from clearance.server.scene import load_scene, resolve_scene_path

    robots = dict(load_scene(None if scene is None else resolve_scene_path(scene)).robots)
    if name is None:
        if len(robots) != 1:
            raise InvalidInput(f"--robot: the scene has {len(robots)} robots ({sorted(robots)}): name one")
        name = next(iter(robots))
    if name not in robots:
        raise InvalidInput(f"--robot {name!r}: the scene has no such robot; it has {sorted(robots)}")
    return robots[name]


def run(args: argparse.Namespace) -> int:
    from clearance.server.scan import upload

    return upload.run(args, robot_of=scene_robot)
