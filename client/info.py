"""`clearance info`: the server's objects, pairs, robots and stats."""
from __future__ import annotations

import argparse
import math

from clearance.client.query import _table
from clearance.proto.config import add_transport_arguments
from clearance.proto.lifecycle import one_shot


# ---------------------------------------------------------------------- info
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--timeout-s", type=float, default=2.0, help="how long to wait for each reply, seconds")
    parser.add_argument("--json", action="store_true", help="print objects and stats as JSON")
    add_transport_arguments(parser)


@one_shot("clearance info")
def run(args: argparse.Namespace) -> int:
    from clearance.client.client import Client
    from clearance.proto import codec

    with Client.from_args(args, timeout_s=args.timeout_s, use_querier=False) as c:
        o, s = c.objects(), c.stats()
    if args.json:
        print(codec.encode({"objects": o, "stats": s}, codec.JSON).decode())
        return 0
    print(f"scene {o.scene!r} version {o.scene_version}, protocol v{o.protocol_version}, range {o.range_m} m, "
          f"default method {o.default_method}")
    # speed_m_s: how fast the cloud's points can move unposed (older servers: "-")
    _table([("cloud", "frame", "points", "version", "sha256", "speed_m_s")]
           + [(c.name, c.frame, c.n_points, c.version, c.sha256[:16],
               "-" if c.speed_bound_m_s is None else f"{c.speed_bound_m_s:g}") for c in o.clouds])
    print()
    # range_m: how far the pair is computed (its own, else the server's range)
    _table([("pair a", "pair b", "margin_m", "range_m")]
           + [(p.a, p.b, f"{p.margin_m:.3f}", f"{o.range_of(p.a, p.b):.3f}") for p in o.pairs])
    if o.robots:
        print()
        _table([("robot", "kind", "joints", "clouds", "source")]
               + [(r.name, r.kind or "-", r.n_joints, ",".join(r.clouds), r.source or "-") for r in o.robots])
    for r in o.robots:
        _robot(r)
    print()
    ms = lambda x: "-" if math.isnan(x) else f"{x * 1e3:.3f}"  # noqa: E731
    print(f"uptime {s.uptime_s:.1f} s; requests {dict(s.requests)}; errors {dict(s.errors)}")
    print(f"distance server time over the last {s.window_n}: p50 {ms(s.distance_p50_s)} ms, "
          f"p99 {ms(s.distance_p99_s)} ms, max {ms(s.distance_max_s)} ms")
    return 0




def _limit(x: float | None) -> str:
    return "-" if x is None else f"{x:.6g}"


def _robot(r) -> None:
    """A robot's joints (the order of q) and the pairs generated for it, disabled ones with the reason."""
    if r.joints:
        print(f"\nrobot {r.name!r}: joints, in the order of q (rad / m; '-': none)")
        _table([("joint", "type", "lower", "upper", "velocity_max", "acceleration_max", "effort_max")]
               + [(j.name, j.type, _limit(j.lower), _limit(j.upper), _limit(j.velocity_max), _limit(j.acceleration_max),
                   _limit(j.effort_max)) for j in r.joints])
    if r.generated_pairs:
        kept = sum(g.monitored for g in r.generated_pairs)
        print(f"\nrobot {r.name!r}: {len(r.generated_pairs)} generated pairs, {kept} monitored, "
              f"{len(r.generated_pairs) - kept} disabled")
        _table([("pair a", "pair b", "kind", "monitored", "reason")]
               + [(g.a, g.b, g.kind, "yes" if g.monitored else "no", g.reason or "-") for g in r.generated_pairs])
