"""Sensor frames mounted on a robot link: T_world_frame = T_world_link(q at the frame's time) @ T_link_frame.

A wrist camera's images, a LiDAR on a mobile base: their frame moves with a link
of the served robot, so a frame is placed by that link's pose at the frame's
stamp (the joint states interpolated there, scan/joint_buffer.py), and a
spinning LiDAR's time blocks each at their own time. ``--frame-link
FRAME=LINK:x,y,z[,qx,qy,qz,qw]`` gives T_link_frame (metres, a unit quaternion
scalar last, as ``--frame-pose``). The link is any link of the robot's
kinematics (a URDF's tree, geometry or not: a camera's optical frame link; a DH
crane's links with geometry and its grabber).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.server.scan.pointcloud2 import parse_frame_pose


@dataclass(frozen=True, eq=False)
class FrameLink:
    """A frame fixed to a robot link: frame_id, link, T_link_frame (4, 4) float64."""

    frame_id: str
    link: str
    T_link_frame: np.ndarray


def parse_frame_link(text: str) -> FrameLink:
    """``FRAME=LINK:x,y,z[,qx,qy,qz,qw]`` -> FrameLink; InvalidInput saying what was expected."""
    name, sep, rest = str(text).partition("=")
    link, sep2, pose = rest.partition(":")
    if not sep or not name or not sep2 or not link:
        raise InvalidInput(f"frame link: expected FRAME=LINK:x,y,z[,qx,qy,qz,qw], got {text!r}")
    _, T = parse_frame_pose(f"{name}={pose}")
    return FrameLink(name, link, T)


def _link_names(model: Any) -> tuple[str, ...]:
    """Every link a frame may be fixed to: a URDF robot's tree links, a DH crane's posed links."""
    if getattr(model, "kind", "dh") == "urdf":
        return tuple(model.tree.link_names)
    return tuple(model.link_names)


@dataclass(frozen=True)
class LinkFrames:
    """The frames mounted on one robot's links (see the module docstring); model : a UrdfRobot or a CraneModel."""

    model: Any
    frames: Mapping[str, FrameLink] = field(default_factory=dict)

    @classmethod
    def parse(cls, model: Any, items: Iterable[str], *, taken: Iterable[str] = ()) -> "LinkFrames":
        """From ``--frame-link`` strings; InvalidInput for a link the robot lacks or a frame given twice (taken:
        the frames ``--frame-pose`` places already, and the world frame)."""
        links = _link_names(model)
        seen = set(taken)
        out: dict[str, FrameLink] = {}
        for it in items:
            fl = parse_frame_link(it)
            if fl.frame_id in seen or fl.frame_id in out:
                raise InvalidInput(f"frame link {fl.frame_id!r}: the frame is placed twice (by --frame-pose, another "
                                   "--frame-link, or it is the world frame)")
            if fl.link not in links:
                raise InvalidInput(f"frame link {fl.frame_id!r}: robot {model.name!r} has no link {fl.link!r}; its "
                                   f"links: {', '.join(links)}")
            out[fl.frame_id] = fl
        return cls(model, out)

    def __contains__(self, frame_id: str) -> bool:
        return frame_id.lstrip("/") in self.frames

    def T_world(self, frame_id: str, Q: np.ndarray) -> np.ndarray:
        """T_world_frame (G, 4, 4) of a mounted frame for joint states Q (G, dof): its link's pose, each state."""
        fl = self.frames[frame_id.lstrip("/")]
        Q = np.asarray(Q, dtype=np.float64).reshape(-1, self.model.dof)
        if getattr(self.model, "kind", "dh") == "urdf":
            tree = self.model.tree
            F = tree.frames_batch(Q, check_limits=False)[:, tree.link_index(fl.link)]  # measured: a hair past a limit
        else:
            F = np.array([self.model.link_poses(q)[fl.link] for q in Q])
        return F @ fl.T_link_frame
