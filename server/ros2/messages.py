"""The ROS 2 messages of the bridge: joint states in; markers and distances out (rosbags message objects).

Out, per monitoring tick (one distance answer of the server):

- ``visualization_msgs/msg/MarkerArray``: per monitored pair ``i`` a LINE_LIST
  marker (namespace ``clearance/distance``, id ``i``) from the pair's closest
  point on a to the one on b, and a TEXT_VIEW_FACING marker (namespace
  ``clearance/label``, id ``i``) at its middle saying the distance in metres.
  Colour by the margin: red at or within it, yellow to green from 1x to 2x the
  margin, green beyond. A clear pair (nothing within the server's range) or a
  tick with no trusted answer deletes its markers (action DELETE). Every
  marker lives ``lifetime`` seconds, so a stopped bridge leaves nothing in RViz.
- ``diagnostic_msgs/msg/DiagnosticArray`` (the distances, documented in the
  README): one DiagnosticStatus per pair, name ``<a> -> <b>``, hardware_id the
  scene, level OK (farther than the margin), WARN (within the margin), ERROR
  (no answer from the server: the message says why), STALE (no recent joint
  state: the distance would be of a pose the robot may have left); values
  ``distance_m`` (``inf`` when clear), ``lower_bound_m``, ``margin_m``,
  ``within_margin``, ``point_a_world``, ``point_b_world`` (x y z), ``scene_version``.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from clearance.proto.errors import InvalidInput

MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
JOINT_STATE = "sensor_msgs/msg/JointState"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
LINE_NS, LABEL_NS = "clearance/distance", "clearance/label"
OK, WARN, ERROR, STALE = 0, 1, 2, 3  # diagnostic_msgs/msg/DiagnosticStatus levels
LINE_LIST, TEXT_VIEW_FACING = 5, 9  # visualization_msgs/msg/Marker types
ADD, DELETE = 0, 2


def margin_colour(distance_m: float, margin_m: float) -> tuple[float, float, float]:
    """(r, g, b) in 0..1: red within the margin, through yellow (1.5x) to green at 2x the margin and beyond."""
    if not distance_m > margin_m:
        return (1.0, 0.0, 0.0)
    t = min((distance_m - margin_m) / margin_m, 1.0) if margin_m > 0 else 1.0
    return (min(1.0, 2.0 * (1.0 - t)), min(1.0, 2.0 * t), 0.0)


def ros_time(types: Any, t_ns: int) -> Any:
    return types.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def header(types: Any, t_ns: int, frame_id: str) -> Any:
    return types.types["std_msgs/msg/Header"](stamp=ros_time(types, t_ns), frame_id=frame_id)


def _marker(types: Any, hdr: Any, ns: str, mid: int, kind: int, action: int, *, points: Sequence[Any] = (),
            colour: tuple[float, float, float] = (1.0, 1.0, 1.0), scale: tuple[float, float, float] = (0.0, 0.0, 0.0),
            position: Any = None, text: str = "", lifetime_s: float = 0.0) -> Any:
    T = types.types
    P, Q, V = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    pos = P(x=0.0, y=0.0, z=0.0) if position is None else P(x=float(position[0]), y=float(position[1]), z=float(position[2]))
    life_ns = int(round(lifetime_s * 1e9))
    return T["visualization_msgs/msg/Marker"](
        header=hdr, ns=ns, id=int(mid), type=kind, action=action,
        pose=T["geometry_msgs/msg/Pose"](position=pos, orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)),
        scale=V(x=scale[0], y=scale[1], z=scale[2]),
        color=T["std_msgs/msg/ColorRGBA"](r=colour[0], g=colour[1], b=colour[2], a=1.0),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=life_ns // 1_000_000_000, nanosec=life_ns % 1_000_000_000),
        frame_locked=False, points=[P(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points], colors=[],
        texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=hdr, format="", data=np.zeros(0, dtype=np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
        mesh_use_embedded_materials=False)


def marker_array(types: Any, pairs: Sequence[Any] | None, n_pairs: int, t_ns: int, frame_id: str, *,
                 line_width_m: float = 0.01, text_height_m: float = 0.05, lifetime_s: float = 0.5) -> Any:
    """A MarkerArray of a tick: ``pairs`` the answer's PairResults (None: no trusted answer: delete all ``n_pairs``)."""
    hdr = header(types, t_ns, frame_id)
    out = []
    for i in range(n_pairs):
        p = pairs[i] if pairs is not None else None
        if p is None or not math.isfinite(p.distance_m):
            out.append(_marker(types, hdr, LINE_NS, i, LINE_LIST, DELETE))
            out.append(_marker(types, hdr, LABEL_NS, i, TEXT_VIEW_FACING, DELETE))
            continue
        c = margin_colour(p.distance_m, p.margin_m)
        a, b = np.asarray(p.point_a_world, float), np.asarray(p.point_b_world, float)
        out.append(_marker(types, hdr, LINE_NS, i, LINE_LIST, ADD, points=(a, b), colour=c,
                           scale=(line_width_m, 0.0, 0.0), lifetime_s=lifetime_s))
        out.append(_marker(types, hdr, LABEL_NS, i, TEXT_VIEW_FACING, ADD, colour=c, position=(a + b) / 2.0,
                           scale=(0.0, 0.0, text_height_m), text=f"{p.distance_m:.3f} m", lifetime_s=lifetime_s))
    return types.types[MARKER_ARRAY](markers=out)


def _xyz(v: Any) -> str:
    return " ".join(f"{float(x):.6f}" for x in v)


def diagnostic_array(types: Any, specs: Sequence[tuple[str, str, float]], pairs: Sequence[Any] | None, t_ns: int, *,
                     scene: str, level: int | None = None, message: str = "", scene_version: int | None = None) -> Any:
    """A DiagnosticArray of a tick: one status per pair (a, b, margin_m) of ``specs``.

    pairs : the answer's PairResults in the order of specs; None with ``level`` ERROR or STALE and a ``message``.
    """
    T = types.types
    KV, St = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"]
    out = []
    for i, (a, b, margin_m) in enumerate(specs):
        p = pairs[i] if pairs is not None else None
        if p is None:
            if level not in (ERROR, STALE):
                raise InvalidInput("diagnostic_array: no answer needs level ERROR or STALE")
            out.append(St(level=level, name=f"{a} -> {b}", message=message, hardware_id=scene,
                          values=[KV(key="margin_m", value=f"{margin_m:g}")]))
            continue
        d = p.distance_m
        within = bool(p.within_margin)
        text = "clear (nothing within the range)" if math.isinf(d) else (
            f"{d:.4f} m, {'within' if within else 'outside'} the margin {p.margin_m:g} m")
        values = [("distance_m", "inf" if math.isinf(d) else f"{d:.6f}"),
                  ("lower_bound_m", "inf" if math.isinf(p.lower_bound_m) else f"{p.lower_bound_m:.6f}"),
                  ("margin_m", f"{p.margin_m:g}"), ("within_margin", "true" if within else "false"),
                  ("point_a_world", _xyz(p.point_a_world)), ("point_b_world", _xyz(p.point_b_world))]
        if scene_version is not None:
            values.append(("scene_version", str(scene_version)))
        out.append(St(level=WARN if within else OK, name=f"{a} -> {b}", message=text, hardware_id=scene,
                      values=[KV(key=k, value=v) for k, v in values]))
    return T[DIAGNOSTIC_ARRAY](header=header(types, t_ns, ""), status=out)


class JointMap:
    """The names of sensor_msgs/msg/JointState for a robot's joint vector.

    joints : the model's joint names in order. rename : ROS joint name -> model joint name (for robots whose
    URDF names differ). Names the robot does not have are ignored (a JointState may carry several robots).
    """

    def __init__(self, joints: Sequence[str], rename: dict[str, str] | None = None) -> None:
        self.joints = tuple(joints)
        unknown = sorted(set((rename or {}).values()) - set(self.joints))
        if unknown:
            raise InvalidInput(f"joint names: {unknown} are not joints of the robot; its joints: {list(self.joints)}")
        self.rename = dict(rename or {})
