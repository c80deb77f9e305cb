"""`clearance query`: one distance query, printed as a table or JSON."""
from __future__ import annotations

import argparse
import math
from typing import Any

from clearance.proto.config import add_transport_arguments
from clearance.proto.lifecycle import one_shot
from clearance.proto.messages import METHODS


# --------------------------------------------------------------------- query
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pose", action="append", default=[], metavar="NAME=NUMBERS",
                        help="T_world_NAME as 16 comma-separated numbers (4x4 row-major), or 7: "
                             "x,y,z,qx,qy,qz,qw (metres, quaternion xyzw); repeatable")
    parser.add_argument("--robot", help="robot model of the server whose joints pose its clouds")
    parser.add_argument("--q", help="joint vector for --robot, comma-separated (rad / m), in the robot's joint "
                                    "order or as NAME=VALUE pairs (clearance info lists the joints)")
    parser.add_argument("--pair", action="append", default=None, metavar="A:B", help="only this pair; repeatable")
    parser.add_argument("--margin-m", type=float, default=None, help="margin override, metres")
    parser.add_argument("--exact", action="store_true", help="true distance however far (no range cutoff)")
    parser.add_argument("--method", choices=METHODS, default=None,
                        help="distance method (default: the server's, fast); the others are slower references")
    parser.add_argument("--timeout-s", type=float, default=2.0, help="how long to wait for the reply, seconds")
    parser.add_argument("--json", action="store_true", help="print the reply as JSON")
    add_transport_arguments(parser)


def _parse_pose(text: str) -> tuple[str, Any]:
    import numpy as np

    from clearance.proto.messages import quat_xyzw_to_matrix

    name, sep, nums = text.partition("=")
    if not sep:
        raise SystemExit(f"--pose: expected NAME=NUMBERS, got {text!r}")
    try:
        v = [float(x) for x in nums.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--pose {name}: expected 16 or 7 comma-separated numbers, got {nums!r}") from None
    if len(v) == 16:
        return name, np.array(v).reshape(4, 4)
    if len(v) == 7:
        T = np.eye(4)
        q = np.array(v[3:])
        T[:3, :3] = quat_xyzw_to_matrix(q / np.linalg.norm(q))
        T[:3, 3] = v[:3]
        return name, T
    raise SystemExit(f"--pose {name}: expected 16 or 7 numbers, got {len(v)}")


def _parse_q(text: str) -> list[float] | dict[str, float]:
    """--q: "0.1,0.2,..." (the joint order) or "joint_1=0.1,joint_2=0.2,..." (a map joint name -> value)."""
    items = [x.strip() for x in text.split(",") if x.strip()]
    try:
        if any("=" in x for x in items):
            return {k.strip(): float(v) for k, _, v in (x.partition("=") for x in items)}
        return [float(x) for x in items]
    except ValueError:
        raise SystemExit(f"--q: expected numbers or NAME=VALUE pairs, comma-separated, got {text!r}") from None


def _fmt_m(x: float) -> str:
    return "clear" if math.isinf(x) else "nan" if math.isnan(x) else f"{x:.4f}"


@one_shot("clearance query")
def run(args: argparse.Namespace) -> int:
    from clearance.client.client import Client

    poses = dict(_parse_pose(p) for p in args.pose)
    q = None if args.q is None else _parse_q(args.q)
    pairs = None if args.pair is None else [tuple(p.split(":", 1)) for p in args.pair]
    with Client.from_args(args, timeout_s=args.timeout_s, use_querier=False) as c:
        r = c.distance(poses, robot=args.robot, q=q, pairs=pairs, margin_m=args.margin_m, exact=args.exact,
                       method=args.method)
    if args.json:
        from clearance.proto import codec

        print(codec.encode(r, codec.JSON).decode())
        return 0
    print(f"scene version {r.scene_version}, method {r.method}, compute {r.compute_s * 1e3:.3f} ms, "
          f"server {r.server_s * 1e3:.3f} ms")
    rows = [("a", "b", "distance_m", "margin_m", "within", "point_a_world", "point_b_world")]
    for p in r.pairs:
        pa = "-" if p.clear else ",".join(f"{x:.3f}" for x in p.point_a_world)
        pb = "-" if p.clear else ",".join(f"{x:.3f}" for x in p.point_b_world)
        rows.append((p.a, p.b, _fmt_m(p.distance_m), f"{p.margin_m:.3f}", "YES" if p.within_margin else "no", pa, pb))
    _table(rows)
    print(f"min distance: {_fmt_m(r.min_distance_m)} m")
    return 0


def _table(rows: list[tuple]) -> None:
    w = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(str(x).ljust(w[i]) for i, x in enumerate(r)).rstrip())


