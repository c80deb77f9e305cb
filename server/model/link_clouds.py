"""Link clouds of a URDF robot: each link's surface sampled evenly, in the link's frame.

A link's cloud is its shape (link_geometry: collision geometry, visual where it
has none) sampled by ``poisson_disk_surface`` at ``spacing_m``: no two points
closer than the spacing, no surface point farther than 1.1 × spacing from a
point. The cloud is named after the link, its frame is ``<robot>.<link>`` (the
engine poses it with ``T_world_<link>``). Links without geometry get no cloud.

DEFAULT_LINK_SPACING_M gives a 7-DOF arm's links about 1000 points each: the
iiwa's 8 links (1.02 m² of surface) get 8,260 points at 9 mm, from 270 (the
flange, 0.05 m²) to 1,640 (the base, 0.20 m²); the count is about 0.6 A / d².
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from clearance.proto.checks import check_name
from clearance.proto.errors import InvalidInput
from clearance.server.model.link_geometry import LinkMesh, link_meshes
from clearance.server.model.poisson_disk import poisson_disk_surface
from clearance.server.model.urdf import Robot, URDFError
from clearance.server.native.solids import Solid

#: Default spacing of link clouds, metres (about 1000 points per link of a 7-DOF arm).
DEFAULT_LINK_SPACING_M = 0.009
#: Refuse clouds larger than this (a spacing far too fine for the link; sampling takes ~33 candidates per point), points.
MAX_POINTS_PER_LINK = 200_000


@dataclass(frozen=True, eq=False)
class LinkCloud:
    """One link's cloud.

    name : the cloud's name (the link's); link : the URDF link; frame : "<robot>.<link>".
    points_link : (n, 3) float64, metres, in the link's frame (read-only).
    source : "collision" or "visual"; spacing_m : the sampling spacing.
    solid : the closed solid the points sample (link_geometry's LinkMesh.solid), link frame, or None.
    """

    name: str
    link: str
    frame: str
    points_link: np.ndarray
    source: str
    spacing_m: float
    solid: Solid | None = None


def link_frame_name(robot_name: str, link: str) -> str:
    """The engine frame of a robot link: ``<robot>.<link>``."""
    return f"{robot_name}.{link}"


def link_clouds(
    robot: Robot,
    *,
    robot_name: str | None = None,
    spacing_m: float = DEFAULT_LINK_SPACING_M,
    seed: int = 0,
    meshes: Mapping[str, LinkMesh] | None = None,
) -> dict[str, LinkCloud]:
    """link name -> LinkCloud for every link with geometry, in the robot's link order.

    robot_name : the robot's name in the scene (default: the URDF's ``<robot name>``), for the frames.
    meshes : link_meshes(robot), when the caller has them already (self-collision uses the same).
    seed : each link's sampling is seeded from it and the link's name, so a link's cloud
        does not change when another link does.
    Raises InvalidInput for a bad spacing, a link name that cannot name a cloud, or a link whose
    cloud would exceed MAX_POINTS_PER_LINK.
    """
    if isinstance(spacing_m, bool) or not isinstance(spacing_m, (int, float)) or not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise InvalidInput(f"spacing_m: expected a positive number of metres, got {spacing_m!r}")
    robot_name = robot_name or robot.name
    meshes = link_meshes(robot) if meshes is None else meshes
    out: dict[str, LinkCloud] = {}
    for link in robot.link_names:
        lm = meshes.get(link)
        if lm is None:
            continue
        _check_link_name(robot, link)
        expected = 0.6 * lm.mesh.area / spacing_m**2
        if expected > MAX_POINTS_PER_LINK:
            raise URDFError(robot.path, f"link {link!r}", f"a spacing of {spacing_m} m would give about {expected:.3g} points "
                            f"(at most {MAX_POINTS_PER_LINK}): choose a larger spacing")
        pts = poisson_disk_surface(np.asarray(lm.mesh.triangles), float(spacing_m), seed=_link_seed(seed, link))
        pts.setflags(write=False)
        out[link] = LinkCloud(link, link, link_frame_name(robot_name, link), pts, lm.source, float(spacing_m), lm.solid)
    return out


def _link_seed(seed: int, link: str) -> int:
    return int(np.random.SeedSequence([int(seed), zlib.crc32(link.encode())]).generate_state(1)[0])


def _check_link_name(robot: Robot, link: str) -> None:
    try:
        check_name(link, "link name")
    except InvalidInput as exc:
        raise URDFError(robot.path, f"link {link!r}", f"cannot name a cloud ({exc})") from None
