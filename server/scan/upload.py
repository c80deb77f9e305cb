"""`clearance upload FILE --as NAME`: a point file (PLY, PCD, XYZ, CSV, NPY, LAS / LAZ, E57, a ROS 2 bag) cropped, downsampled and put to the server.

LAS / LAZ and E57 files are read in chunks (pointfiles.PointStream), each
moved by the origin (``--offset`` / ``--origin auto``, float64, first), scaled,
cropped and fed to one streaming spacing filter (cloudproc.process_chunks):
a survey of any size costs one chunk of memory plus the kept points.

A ROS 2 bag (``recording.mcap``, ``recording.db3`` or the bag's folder) gives
one sensor_msgs/msg/PointCloud2 message of ``--topic`` (``--message`` picks
which; rosbag.py): its x, y, z in the message's frame, or placed in the world
by ``--frame-pose FRAME=x,y,z[,qx,qy,qz,qw]``.
"""
from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from clearance.proto.config import add_transport_arguments, command_main
from clearance.proto.config import floats_arg as _floats
from clearance.proto.lifecycle import one_shot


# ------------------------------------------------------------------ the server, over Zenoh
def requester_from_args(args: argparse.Namespace) -> Any:
    """A proto.rpc.Requester from the shared transport flags and --timeout-s (scene: --scene-name, or the one
    scene whose server answers on the network: proto.discovery)."""
    from clearance.proto.config import TransportConfig
    from clearance.proto.discovery import scene_from_args
    from clearance.proto.rpc import Requester

    return Requester(transport=TransportConfig.from_args(args), scene=scene_from_args(args), timeout_s=args.timeout_s)


def put_cloud(requester: Any, name: str, points: Any, *, frame: str = "world", pairs: Any = (),
              speed_bound_m_s: float | None = None) -> Any:
    """Put cloud ``name`` ((n, 3) metres in ``frame``; pairs (a, b, margin_m); speed_bound_m_s: how fast
    its points can move, m/s, None: the server's rule); its CloudInfo once stored."""
    from clearance.proto import keys
    from clearance.proto.messages import CloudReply, CloudRequest, Pair

    req = CloudRequest("put", points, frame, tuple(p if isinstance(p, Pair) else Pair(*p) for p in pairs),
                       speed_bound_m_s)
    data = requester.call(keys.cloud(requester.scene, name), req.encode(requester.fmt), write=True)
    return CloudReply.decode(data, requester.fmt).cloud


# ------------------------------------------------------------------ shared processing flags
def add_processing_arguments(parser: argparse.ArgumentParser, *, default_area: bool) -> None:
    """--spacing-m, --area / --no-crop, --crop-box, --z-range (shared with `clearance scan`)."""
    g = parser.add_argument_group("processing (world frame, metres)")
    g.add_argument("--spacing-m", type=float, default=0.03 if default_area else None,
                   help="downsample so that no two points are closer than this (0 = keep all; "
                        f"default {'0.03, the paper' if default_area else 'keep all'})")
    g.add_argument("--area", metavar="R_MIN,R_MAX,HALF_DEG", default=None,
                   help="crop to an annulus sector about the slew axis (world z), +-HALF_DEG about +x"
                        + (" (default: the paper's 1.8,2.8,45)" if default_area else ""))
    if default_area:
        g.add_argument("--no-crop", action="store_true", help="keep the points outside the working area")
    g.add_argument("--crop-box", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX", default=None, help="crop to this box")
    g.add_argument("--z-range", metavar="ZMIN,ZMAX", default=None, help="keep this height band (default -0.1,4.0 with a crop)")


def crop_from_args(args: argparse.Namespace, *, default_area: bool) -> Any:
    """A cloudproc.Crop, or None for no cropping at all."""
    from clearance.server.model.scenario import WorkingArea
    from clearance.server.scan.cloudproc import Crop

    area = None
    if args.area is not None:
        r0, r1, half = _floats(args.area, 3, "--area")
        if not 0 <= r0 < r1 or not 0 < half <= 180:
            raise SystemExit(f"--area: expected 0 <= R_MIN < R_MAX and 0 < HALF_DEG <= 180, got {args.area!r}")
        area = WorkingArea(r0, r1, math.radians(half))
    elif default_area and not getattr(args, "no_crop", False):
        area = WorkingArea()
    lo = hi = None
    if args.crop_box is not None:
        b = _floats(args.crop_box, 6, "--crop-box")
        lo, hi = b[:3], b[3:]
    if args.z_range is not None:
        z0, z1 = _floats(args.z_range, 2, "--z-range")
    elif area is not None or lo is not None:
        z0, z1 = -0.10, 4.0
    else:
        z0, z1 = -math.inf, math.inf
    if area is None and lo is None and math.isinf(z0) and math.isinf(z1):
        return None
    return Crop(area=area, box_lo_m=lo, box_hi_m=hi, z_min_m=z0, z_max_m=z1)


def spacing_from_args(args: argparse.Namespace) -> float | None:
    s = args.spacing_m
    if s is None or s == 0:
        return None
    if not (math.isfinite(s) and s > 0):
        raise SystemExit(f"--spacing-m: expected a number of metres >= 0, got {s}")
    return float(s)


def stream_options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """open_points options from --offset, --origin, --las-classes."""
    out: dict[str, Any] = {}
    if getattr(args, "topic", None) is not None:
        out["topic"] = args.topic
    if getattr(args, "message", 0):
        out["message"] = args.message
    if getattr(args, "frame_pose", None):
        from clearance.server.scan.pointcloud2 import FrameTable

        out["frames"] = FrameTable.parse(args.frame_pose, world_frame=args.world_frame)
    if getattr(args, "offset", None) is not None:
        out["offset_m"] = _floats(args.offset, 3, "--offset")
    if getattr(args, "origin", None) is not None:
        out["origin"] = args.origin
    if getattr(args, "las_classes", None) is not None:
        try:
            out["las_classes"] = [int(c) for c in args.las_classes.split(",")]
        except ValueError:
            raise SystemExit(f"--las-classes: expected comma-separated integer codes, got {args.las_classes!r}") from None
    return out


def parse_pairs(items: list[str] | None, name: str) -> list[tuple[str, str, float]]:
    out = []
    for it in items or []:
        other, sep, margin = it.partition(":")
        if not sep:
            raise SystemExit(f"--pair: expected OTHER:MARGIN_M, got {it!r}")
        out.append((name, other, float(margin)))
    return out


# ------------------------------------------------------------------ upload
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from clearance.server.scan.pointfiles import FORMATS

    parser.add_argument("file", metavar="FILE", help="point file: .ply .pcd .xyz/.txt/.pts .csv .npy .las .laz .e57, "
                                                     "or a ROS 2 bag (.mcap, .db3, or its folder)")
    parser.add_argument("--as", dest="name", required=True, metavar="NAME", help="cloud name on the server")
    parser.add_argument("--frame", default="world",
                        help="frame of the points: 'world' (static; default) or the frame the cloud moves with, "
                             "e.g. crane.grabber (crop and spacing apply in that frame)")
    parser.add_argument("--format", choices=FORMATS, default=None, help="file format (default: from the suffix)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="multiply coordinates by this, after the offset (0.001: mm -> m)")
    g = parser.add_argument_group("survey coordinates (LAS / LAZ, E57; any format)")
    o = g.add_mutually_exclusive_group()
    o.add_argument("--offset", metavar="X,Y,Z", default=None,
                   help="subtract this point (the file's units, e.g. UTM easting, northing, height) from every "
                        "point, in float64, before anything else: the site's frame origin in survey coordinates")
    o.add_argument("--origin", choices=("auto",), default=None,
                   help="auto: subtract the file's bounding-box centre (x, y) and bottom (z), rounded to whole "
                        "metres (LAS: the header's box; other formats: the first chunk's); printed, for reuse "
                        "as --offset")
    g.add_argument("--las-classes", metavar="C1,C2,...", default=None,
                   help="keep only LAS points of these classification codes (e.g. 2,6: ground, building)")
    b = parser.add_argument_group("ROS 2 bags (rosbag2: MCAP or sqlite3; needs the [ros2] extra)")
    b.add_argument("--topic", default=None,
                   help="the sensor_msgs/msg/PointCloud2 topic to read (default: the bag's only one)")
    b.add_argument("--message", type=int, default=0,
                   help="which message of the topic, by its index in time order (0 the first, -1 the last)")
    b.add_argument("--frame-pose", action="append", metavar="FRAME=x,y,z[,qx,qy,qz,qw]", default=None,
                   help="place the message's frame_id in the world (metres; quaternion scalar last); repeatable; "
                        "without it the points stay in the message's own frame")
    b.add_argument("--world-frame", default="world", help="the frame_id that needs no --frame-pose")
    j = parser.add_argument_group("the robot's own points out of a bag's cloud, at its stamp (ROS 2 bags)")
    j.add_argument("--joint-topic", default=None,
                   help="the bag's sensor_msgs/msg/JointState topic: self-filter the cloud at its stamp from them")
    j.add_argument("--scene", default=None, help="the scene file (or a shipped scene's name) with the robot")
    j.add_argument("--robot", default=None, help="the scene's robot (default: its only one)")
    j.add_argument("--self-padding-m", type=float, default=None,
                   help="padding of its links (default 0.1 m for a DH crane, 0.03 m for a URDF robot)")
    j.add_argument("--no-shadow", action="store_true", help="no shadow test from the cloud's frame origin")
    parser.add_argument("--pair", action="append", metavar="OTHER:MARGIN_M",
                        help="also monitor (NAME, OTHER) with this margin; repeatable")
    parser.add_argument("--speed-bound-m-s", type=float, default=None, metavar="M_S",
                        help="how fast the cloud's points can move, m/s (a tracked obstacle); default: the server's "
                             "rule (0 for a new cloud, 1.6 for a world cloud it replaces)")
    parser.add_argument("--dry-run", action="store_true", help="read and process only; print the counts")
    parser.add_argument("--out", metavar="FILE", help="also write the processed cloud to FILE")
    parser.add_argument("--timeout-s", type=float, default=30.0,
                        help="how long to wait for the server to store the cloud, seconds")
    add_processing_arguments(parser, default_area=False)
    add_transport_arguments(parser)


def self_filtered_bag_cloud(args: argparse.Namespace, stream: Any, crop: Any, robot_of: Any) -> Any:
    """The bag's cloud with the robot's own points out, posed at its stamp (per time block when its points carry
    times) from the bag's joint states: cropped, self-filtered (scan/sensing.py), downsampled; (n, 3) world points.

    robot_of : (scene, robot name or None) -> the robot model (the scene layer reads scene files, above this one).
    """
    from clearance.proto.errors import InvalidInput
    from clearance.server.scan.joint_buffer import JointStateBuffer, StampOutOfRange
    from clearance.server.scan.pointcloud2 import CloudMessageError, FrameTable, time_field_of, timed_points_world
    from clearance.server.scan.rosbag import bag_joint_states
    from clearance.server.scan.selffilter import SelfFilter, default_padding_m
    from clearance.server.scan.sensing import SensorFrame, StampedFilter, process

    bag = getattr(stream, "_source", None)
    if stream.fmt != "rosbag" or bag is None:
        raise InvalidInput(f"--joint-topic: {args.file} is not a ROS 2 bag")
    if args.offset is not None or args.origin is not None or args.scale != 1.0:
        raise InvalidInput("--joint-topic: the cloud is filtered in the world frame: --offset, --origin and --scale "
                           "do not apply")
    if robot_of is None:
        raise InvalidInput("--joint-topic: run it as `clearance upload` (the robot comes from the scene file)")
    model = robot_of(args.scene, args.robot)
    fail = lambda what: InvalidInput(f"{args.file}: {what}")  # noqa: E731
    buffer = JointStateBuffer(model.joint_names, horizon_s=3600.0, ahead_s=0.05)  # the whole bag is at hand
    states = bag_joint_states(args.file, args.joint_topic, fail)
    for stamp, positions in sorted(states, key=lambda s: s[0]):
        buffer.add(stamp, positions)
    msg = bag.read_message()
    frames = bag.frames or FrameTable(world_frame=str(msg.header.frame_id))
    try:
        p, n_bad, t_rel = timed_points_world(msg, frames, time_field_of(msg, "auto"))
        T = frames.T_world(str(msg.header.frame_id))
    except CloudMessageError as exc:
        raise fail(f"topic {bag.topic!r} message {bag.message}: {exc}") from None
    bag.n_read, bag.n_dropped = len(p) + n_bad, n_bad
    pad = default_padding_m(model) if args.self_padding_m is None else args.self_padding_m
    stamped = StampedFilter(SelfFilter(model, padding_m=pad), buffer, shadow=not args.no_shadow)
    try:
        res = process(SensorFrame(p, bag.stamp_ns, T[:3, 3].copy(), t_rel, n_bad), crop=crop,
                      spacing_m=spacing_from_args(args), stamped=stamped)
    except StampOutOfRange as exc:
        raise fail(f"the robot cannot be posed at the cloud's stamp from {args.joint_topic!r} ({len(states)} joint "
                   f"states): {exc}") from None
    print(f"  self-filter of robot {model.name!r} at the cloud's stamp: {res.n_contained} points on it, "
          f"{res.n_shadowed} seen through it, removed")
    return res.points_world


@one_shot("clearance upload")
def run(args: argparse.Namespace, robot_of: Any = None) -> int:
    """The upload; robot_of (scene, robot) -> model gives the robot of --joint-topic (see self_filtered_bag_cloud)."""
    import time

    from clearance.proto.checks import check_name
    from clearance.proto.errors import InvalidInput
    from clearance.server.scan.cloudproc import process_chunks
    from clearance.server.scan.pointfiles import open_points, write_points

    prog = "clearance upload"
    try:
        check_name(args.name, "--as")
        check_name(args.frame, "--frame")
        if args.speed_bound_m_s is not None:
            from clearance.proto.checks import check_speed

            check_speed(args.speed_bound_m_s, "--speed-bound-m-s")
        scale = float(args.scale)
        if not (math.isfinite(scale) and scale > 0):
            raise InvalidInput(f"--scale: expected a finite number > 0, got {args.scale}")
        options = stream_options_from_args(args)
        crop = crop_from_args(args, default_area=False)
        t0 = time.perf_counter()
        with open_points(args.file, args.format, **options) as stream:
            if args.joint_topic is not None:
                pts = self_filtered_bag_cloud(args, stream, crop, robot_of)
            else:
                chunks = stream if scale == 1.0 else (c * scale for c in stream)
                pts = process_chunks(chunks, crop=crop, spacing_m=spacing_from_args(args))
        if not len(pts):
            raise InvalidInput(f"{args.file}: no points left after cropping ({stream.n_points} read)")
        dt = time.perf_counter() - t0
        if args.out:
            write_points(args.out, pts)
    except InvalidInput as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    read = f"{stream.n_points} points read" + (f" ({stream.n_read} before the class filter)"
                                               if stream.classes is not None else "")
    print(f"{args.file}: {read}, {len(pts)} after crop / downsampling ({dt:.3f} s)")
    bag = getattr(stream, "_source", None)
    if stream.fmt == "rosbag" and bag is not None:
        placed = "placed by --frame-pose" if options.get("frames") else "kept in that frame (no --frame-pose)"
        print(f"  topic {bag.topic!r} message {bag.message} of {bag.n_messages}: frame_id {bag.frame_id!r} {placed}, "
              f"stamp {bag.stamp_ns / 1e9:.9f} s, {bag.n_dropped} non-finite points dropped")
    if options.get("origin") == "auto":
        o = stream.origin_m
        print(f"origin auto: subtracted {o[0]:.0f},{o[1]:.0f},{o[2]:.0f} (reuse with --offset {o[0]:.0f},{o[1]:.0f},{o[2]:.0f})")
    if args.dry_run:
        return 0
    with requester_from_args(args) as r:
        info = put_cloud(r, args.name, pts, frame=args.frame, pairs=parse_pairs(args.pair, args.name),
                         speed_bound_m_s=args.speed_bound_m_s)
    speed = "" if info.speed_bound_m_s is None else f", speed bound {info.speed_bound_m_s:g} m/s"
    print(f"cloud {info.name!r}: {info.n_points} points in frame {info.frame!r}, version {info.version}, "
          f"sha256 {info.sha256[:12]}{speed}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance upload", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
