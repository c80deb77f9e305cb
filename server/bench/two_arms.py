"""Server time of a distance request for one arm, same run: the one-arm cell (two_iiwa without the right arm: the
left arm and the table) on the compiled hot path, against the two-arm cell's request for the left arm with the right
arm's cross pairs at its state (the Python path). In-process Services, msgpack, the same joints for both:

    chrt -f 20 python -m clearance.server.bench.two_arms
"""
from __future__ import annotations

import os
import time

import numpy as np

from clearance.proto import codec
from clearance.proto.messages import DistanceReply, DistanceRequest
from clearance.server.engine import DistanceEngine
from clearance.server.scene import load_scene, parse_scene, resolve_scene_path, scene_table
from clearance.server.service.handlers import Service

PATH = resolve_scene_path("two_iiwa")
N, WARM = 400, 50


def services() -> tuple[Service, Service]:
    """(the one-arm cell's Service, the two-arm cell's), each on its own engine."""
    two = load_scene(PATH)
    table = scene_table(PATH)
    one_t = {**table, "name": "one_iiwa", "robots": {"left": table["robots"]["left"]},
             "control": {"left": table["control"]["left"]}}
    one = parse_scene(one_t, base_dir=os.path.dirname(os.path.abspath(PATH)), path=PATH)
    out = []
    for name, s in (("one_iiwa", one), ("two_iiwa", two)):
        svc = Service(DistanceEngine.of_scene(s), scene_name=name, scene=s)
        svc.warm_up(None)
        out.append(svc)
    return out[0], out[1]


def timed(svc: Service, q: np.ndarray, hot: bool) -> tuple[float, int, bool]:
    """(server_s, pairs, whether the compiled path answered) of one joint request for the left arm."""
    data = DistanceRequest(robot="left", q=q).encode()
    t0 = time.perf_counter()
    out = svc.distance_hot(data, codec.MSGPACK, t0) if hot else None
    compiled = out is not None
    if out is None:
        out = svc.handle("distance", "k", data, codec.MSGPACK, t0).payload
    rep = DistanceReply.decode(out)
    return rep.server_s, len(rep.pairs), compiled


def main() -> None:
    one, two = services()
    lean = np.radians([0.0, 70.0, 0.0, -30.0, 0.0, 30.0, 0.0])
    two.handle("distance", "k", DistanceRequest(robot="right", q=lean).encode(), codec.MSGPACK)  # its state
    rng = np.random.default_rng(0)
    rows = {"one-arm cell, compiled hot path": [], "two-arm cell, with the cross pairs (Python path)": [],
            "one-arm cell, Python path": []}
    info = {}
    for _ in range(N):  # interleaved: the same load for both
        q = np.clip(lean + rng.uniform(-0.4, 0.4, 7), -2.9, 2.9)
        for (label, ts), (svc, hot) in zip(rows.items(), ((one, True), (two, True), (one, False))):
            s, n, compiled = timed(svc, q, hot)
            ts.append(s)
            info[label] = (n, compiled)
    print(f"load average {open('/proc/loadavg').read().split()[:3]}")
    med = {}
    for label, ts in rows.items():
        a = np.array(ts[WARM:]) * 1e3
        med[label] = float(np.median(a))
        n, compiled = info[label]
        print(f"{label}: {n} pairs, compiled {compiled}, server_s median {med[label]:.3f} ms, "
              f"p99 {np.percentile(a, 99):.3f} ms")
    a, b, c = med.values()
    print(f"two-arm with cross pairs / one-arm compiled: {b / a:.2f}; / one-arm Python path: {b / c:.2f}")


if __name__ == "__main__":
    main()
