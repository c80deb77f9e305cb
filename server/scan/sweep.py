"""`clearance scan --simulate`: a simulated rotating 2D laser scan of the paper's scene, processed, saved or sent.

The scanner (server/scan/scanner.py) ray casts the scene's true geometry, line by
line; the lines are cropped, self-filtered and downsampled as they come
(server/scan/cloudproc.py). Outputs: a point file (--out, --raw-out), a cloud put
to the server after each sweep (--put NAME), or the raw lines streamed to a
server's live environment (--stream NAME; `clearance serve-live`).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

from clearance.proto.config import add_transport_arguments, command_main
from clearance.proto.lifecycle import one_shot
from clearance.server.scan.upload import (
    _floats,
    add_processing_arguments,
    crop_from_args,
    put_cloud,
    requester_from_args,
    spacing_from_args,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--simulate", action="store_true", required=True,
                        help="simulate the scanner (the only source built in; real scanners stream ScanLineMessages)")
    g = parser.add_argument_group("simulated scene and scanner (world frame, metres)")
    g.add_argument("--box", action="append", metavar="CX,CY,SX,SY,SZ",
                   help="a box on the floor: footprint centre and size; repeatable (default: the paper's 2.4,0,0.4,1.2,1.3)")
    g.add_argument("--no-box", action="store_true", help="the floor only")
    g.add_argument("--move-box", metavar="DX,DY", default=None, help="move the first box by this after each sweep")
    g.add_argument("--crane-q", metavar="Q1,Q2,Q3,Q4", default=None,
                   help="the crane's joint state during the scan, rad / m (default: parked out of view)")
    g.add_argument("--no-crane", action="store_true", help="no crane in the scene")
    g.add_argument("--mount-xyz", metavar="X,Y,Z", default=None, help="scanner position (default 0,-0.5,2.0)")
    g.add_argument("--mount-yaw-deg", type=float, default=0.0, help="heading of the scanner's mount about z")
    g.add_argument("--encoder-deg", metavar="START,END", default=None, help="the sweep's encoder range (default 8,62)")
    g.add_argument("--noise-m", type=float, default=None, help="range noise sigma (default 0.006)")
    g.add_argument("--seed", type=int, default=0, help="range noise seed")
    g.add_argument("--sweeps", type=int, default=1, help="sweeps to scan (back and forth; default 1)")
    g.add_argument("--realtime", action="store_true", help="pace the lines at the scan rate (25 Hz)")
    o = parser.add_argument_group("output")
    o.add_argument("--out", metavar="FILE", help="write the processed cloud of the last sweep (.ply .pcd .xyz .csv .npy)")
    o.add_argument("--raw-out", metavar="FILE", help="write every echo of the last sweep, unprocessed")
    o.add_argument("--put", metavar="NAME", help="put the processed cloud to the server as NAME after each sweep")
    o.add_argument("--stream", metavar="NAME", help="stream the raw lines to the server's live cloud NAME")
    o.add_argument("--robot", default="crane",
                   help="the server's robot whose points it filters out, sent with each streamed line with the "
                        "joint state (default crane; 'none' for a server without robots)")
    o.add_argument("--timeout-s", type=float, default=30.0,
                   help="how long to wait for each --put to be stored, seconds")
    add_processing_arguments(parser, default_area=True)
    parser.add_argument("--self-padding-m", type=float, default=0.10, help="padding of the crane self-filter boxes")
    add_transport_arguments(parser)


def build_scanner(args: argparse.Namespace) -> Any:
    from dataclasses import replace

    from clearance.server.model.scenario import BoxObstacle
    from clearance.server.scan.scanner import ScannerParams, SimulatedScanner, SimWorld

    params = ScannerParams()
    if args.mount_xyz is not None:
        params = replace(params, mount_xyz_m=_floats(args.mount_xyz, 3, "--mount-xyz"))
    if args.mount_yaw_deg:
        params = replace(params, mount_yaw_rad=math.radians(args.mount_yaw_deg))
    if args.encoder_deg is not None:
        a, b = _floats(args.encoder_deg, 2, "--encoder-deg")
        params = replace(params, encoder_start_rad=math.radians(a), encoder_end_rad=math.radians(b))
    if args.noise_m is not None:
        params = replace(params, range_noise_m=args.noise_m)
    world = SimWorld()
    if args.no_box:
        world = world.with_boxes()
    elif args.box:
        boxes = []
        for b in args.box:
            cx, cy, sx, sy, sz = _floats(b, 5, "--box")
            boxes.append(BoxObstacle((cx, cy), (sx, sy, sz)))
        world = world.with_boxes(*boxes)
    if args.no_crane:
        world = replace(world, crane=None)
    elif args.crane_q is not None:
        world = replace(world, crane_q=tuple(float(x) for x in args.crane_q.split(",")))
    return SimulatedScanner(params, world, args.seed)


@one_shot("clearance scan")
def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from clearance.proto.errors import InvalidInput, RequestError
    from clearance.server.model.scenario import BoxObstacle
    from clearance.server.scan.cloudproc import ScanPipeline, SelfFilter
    from clearance.server.scan.pointfiles import write_points

    prog = "clearance scan"
    try:
        scanner = build_scanner(args)
        crop = crop_from_args(args, default_area=True)
        spacing = spacing_from_args(args)
        world = scanner.world
        sf = SelfFilter(world.crane, padding_m=args.self_padding_m) if world.crane is not None else None
    except (InvalidInput, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    move = _floats(args.move_box, 2, "--move-box") if args.move_box else None
    requester = pub = None
    if args.put or args.stream:
        import zenoh

        from clearance.proto import keys
        from clearance.server.scan.scanner import scan_line_message

        requester = requester_from_args(args)
        if args.stream:
            pub = requester.session.declare_publisher(keys.scan(requester.scene, args.stream), encoding="application/msgpack",
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
    params = scanner.params
    period = 1.0 / params.scan_rate_hz
    robot = None if args.robot in ("", "none") else args.robot
    # Streaming alone leaves the processing to the server: do not pay for it here too.
    process = not (args.stream and not (args.out or args.put))
    # Streaming an unchanging world in real time: the lines of each direction are
    # cast once and replayed, so that the simulation's CPU does not compete with
    # the server (a real scanner is a separate device).
    replay: dict[bool, list] | None = {} if (not process and args.realtime and move is None) else None
    try:
        t_scene = 0.0
        for k in range(args.sweeps):
            if k > 0 and move is not None and world.boxes:  # the obstacle moved between sweeps
                b = world.boxes[0]
                nb = BoxObstacle((b.centre_xy_m[0] + move[0], b.centre_xy_m[1] + move[1]), b.size_m)
                world = world.with_boxes(nb, *world.boxes[1:])
                scanner.world = world
            pipe = ScanPipeline(params, crop, sf, spacing)
            raw = [] if args.raw_out else None
            t0 = time.perf_counter()
            wall0 = time.monotonic()
            reverse = bool(k % 2)
            if replay is not None and reverse in replay:  # an unchanged world: send the same lines again, re-stamped
                lines = [replace(ln, t_s=ln.t_s + t_scene - replay[reverse][0].t_s) for ln in replay[reverse]]
            else:
                lines = scanner.sweep(t_scene, reverse=reverse)
                if replay is not None:  # cast the whole sweep before pacing it out: a steady 25 Hz, no casting bursts
                    lines = replay[reverse] = list(lines)
            for i, line in enumerate(lines):
                if args.realtime:
                    time.sleep(max(0.0, wall0 + i * period - time.monotonic()))
                if process:
                    pipe.add_line(line)
                if raw is not None:
                    raw.append(line.points_world(params))
                if pub is not None:
                    pub.put(scan_line_message(line, params, robot).encode())
            dt = time.perf_counter() - t0
            t_scene += params.sweep_s
            if not process:
                print(f"sweep {k + 1}/{args.sweeps}: {params.n_lines} lines streamed to {args.stream!r} ({dt:.2f} s)", flush=True)
                continue
            cloud = pipe.cloud()
            st = pipe.stats
            print(f"sweep {k + 1}/{args.sweeps}: {st.lines} lines, {st.beams} beams, {st.echoes} echoes, "
                  f"{st.cropped} in the crop, {st.filtered} after the self-filter, {len(cloud)} kept "
                  f"({dt:.2f} s, processing {st.busy_s:.3f} s)", flush=True)
            if args.put:
                info = put_cloud(requester, args.put, cloud, frame="world")
                print(f"  put cloud {info.name!r}: {info.n_points} points, version {info.version}", flush=True)
        if args.out and process:
            write_points(args.out, cloud)
            print(f"wrote {len(cloud)} points to {args.out}")
        if args.raw_out:
            import numpy as np

            write_points(args.raw_out, np.concatenate(raw))
            print(f"wrote {sum(len(r) for r in raw)} raw points to {args.raw_out}")
    except InvalidInput as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    except RequestError as exc:
        print(f"{prog}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if pub is not None:
            pub.undeclare()
        if requester is not None:
            requester.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance scan", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
