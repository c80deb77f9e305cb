"""The client side of `clearance bench --e2e`: distance queries at a fixed rate, each round trip timed.

Run by the benchmark as its own process (``python -m clearance.client.roundtrip
PLAN``), so that what it measures is a client of its own, as the controller is.
PLAN is a msgpack map written by the benchmark:

- ``server``: {endpoint, scene} of the server under test; ``python_server``: the
  same of a ``--no-hot-path`` server, or nil; ``echo``: {endpoint, key} of a
  bare Zenoh echo queryable;
- ``requests``: msgpack DistanceRequests, one per tick (the first ``warmup``
  are not measured); ``rate_hz``, ``timeout_s``.

Each tick sends one request to the server -- alternately through
``Client.distance`` (typed encode and decode, what the controller sees) and as
raw bytes (every other raw one to the python server, if there is one) -- and
half a period later the same bytes to the echo, so both see the same
conditions. Prints one JSON map: the round trips in seconds per kind, the
server-side and compute times the replies carried, the lost queries per kind
and the server's error counters.
"""
from __future__ import annotations

import json
import sys
import time
from typing import Any

import zenoh

from clearance.client.client import Client
from clearance.client.errors import ClientError
from clearance.proto import codec, keys
from clearance.proto.config import TransportConfig, zenoh_config
from clearance.proto.messages import DistanceRequest


def _raw(querier: Any, payload: bytes) -> bytes | None:
    """The reply bytes of one raw query, or None when it was lost (an error or no reply)."""
    for r in querier.get(payload=payload, encoding=codec.MSGPACK):
        return r.ok.payload.to_bytes() if r.ok is not None else None
    return None


def measure(plan: dict[str, Any]) -> dict[str, Any]:
    """Run the plan (see the module docstring); the figures as a JSON-able map."""
    timeout_s = float(plan["timeout_s"])
    period = 1.0 / float(plan["rate_hz"])
    warmup = int(plan["warmup"])
    srv, py, echo = plan["server"], plan.get("python_server"), plan["echo"]
    requests = [DistanceRequest.decode(b) for b in plan["requests"]]
    payloads = list(plan["requests"])
    client = Client.open(TransportConfig.client(srv["endpoint"]), scene=srv["scene"], timeout_s=timeout_s)
    esess = zenoh.open(zenoh_config(TransportConfig.client(echo["endpoint"])))
    pclient = pquerier = None
    try:
        client.wait_for_server()
        equerier = esess.declare_querier(echo["key"], timeout=timeout_s)
        if py is not None:  # the --no-hot-path server, through its own session
            pclient = Client.open(TransportConfig.client(py["endpoint"]), scene=py["scene"], timeout_s=timeout_s)
            pclient.wait_for_server()
            pquerier = pclient.session.declare_querier(keys.distance(py["scene"]), timeout=timeout_s)
        squerier = client.session.declare_querier(keys.distance(srv["scene"]), timeout=timeout_s)
        deadline = time.monotonic() + 10
        while not equerier.matching_status and time.monotonic() < deadline:
            time.sleep(0.05)
        rtt: dict[str, list[float]] = {"client": [], "raw": [], "raw_python_path": [], "echo": []}
        server_s: list[float] = []
        compute_s: list[float] = []
        lost = {"client": 0, "raw": 0, "echo": 0, **({"raw_python_path": 0} if py is not None else {})}
        t_next = time.perf_counter()
        for k, (req, payload) in enumerate(zip(requests, payloads)):
            measure_it = k >= warmup
            t0 = time.perf_counter()
            if k % 2 == 0:  # through the client library
                try:
                    r = client.distance(req.pose_matrices(), robot=req.robot, q=req.q)
                    dt = time.perf_counter() - t0
                    if measure_it:
                        rtt["client"].append(dt)
                        server_s.append(r.server_s)
                        compute_s.append(r.compute_s)
                except ClientError:
                    lost["client"] += measure_it
            else:  # raw bytes; with a python server, every other one there
                kind = "raw_python_path" if py is not None and (k // 2) % 2 == 1 else "raw"
                got = _raw(pquerier if kind == "raw_python_path" else squerier, payload)
                dt = time.perf_counter() - t0
                if measure_it:
                    if got is None:
                        lost[kind] += 1
                    else:
                        rtt[kind].append(dt)
            t_next += period / 2
            time.sleep(max(0.0, t_next - time.perf_counter()))
            t0 = time.perf_counter()
            got = _raw(equerier, payload)
            dt = time.perf_counter() - t0
            if measure_it:
                if got is None:
                    lost["echo"] += 1
                else:
                    rtt["echo"].append(dt)
            t_next += period / 2
            time.sleep(max(0.0, t_next - time.perf_counter()))
        errors = dict(client.stats().errors)
        squerier.undeclare()
        equerier.undeclare()
        if pquerier is not None:
            pquerier.undeclare()
    finally:
        if pclient is not None:
            pclient.close()
        esess.close()
        client.close()
    return {"rtt_s": rtt, "server_s": server_s, "compute_s": compute_s, "lost": lost, "server_errors": errors}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m clearance.client.roundtrip PLAN.msgpack", file=sys.stderr)
        return 2
    with open(argv[0], "rb") as f:
        plan = codec.loads(f.read(), codec.MSGPACK)
    json.dump(measure(plan), sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
