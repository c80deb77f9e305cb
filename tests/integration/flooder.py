"""A flooding client, run as a process of its own by test_flood.py (its own Zenoh session and GIL).

Raw Zenoh and msgpack only (what a client in any language would do): bursts of
``--burst`` distance queries sent back to back without waiting, then the next
burst once every query of this one has its final (answered, refused or
dropped), for ``--duration-s``. With ``--client-id`` each query carries the
fairness id as the README's wire protocol says (selector parameter
``client=<id>``); without it the queries carry none, like a raw client that
never read that section. Prints one JSON line: sent, answered, busy (an error
reply ``busy``: dropped by the server's queue), other errors, no reply, the rate.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--client-id", default=None)
    ap.add_argument("--burst", type=int, default=200)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--start-at", type=float, default=0.0, help="time.time() to start at")
    ap.add_argument("--object", default="arm", help="the posed cloud of every query")
    ap.add_argument("--pair", nargs=2, default=None, metavar=("A", "B"),
                    help="query only this monitored pair (a pair subset)")
    args = ap.parse_args()
    T = np.eye(4)
    T[2, 3] = 0.3
    request = {"poses": {args.object: {"T": {"dtype": "<f8", "shape": [4, 4], "data": T.tobytes()}}}}
    if args.pair is not None:
        request["pairs"] = [list(args.pair)]
    payload = msgpack.packb(request)
    cfg = zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "connect": {"endpoints": [args.connect]}, "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"shared_memory": {"transport_optimization": {"messages": ["put"]}}}}))
    counts = {"sent": 0, "answered": 0, "busy": 0, "error": 0, "no_reply": 0}
    lock = threading.Lock()
    with zenoh.open(cfg) as session:
        time.sleep(max(0.0, args.start_at - time.time()))
        selector = args.key if args.client_id is None else f"{args.key}?client={args.client_id}"
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < args.duration_s:
            done = threading.Semaphore(0)
            pending = []
            for _ in range(args.burst):
                state = {"n": 0}

                def cb(r: zenoh.Reply, state: dict = state) -> None:
                    with lock:
                        state["n"] += 1
                        if r.ok is not None:
                            counts["answered"] += 1
                        elif b"busy" in r.err.payload.to_bytes():
                            counts["busy"] += 1
                        else:
                            counts["error"] += 1

                def final(state: dict = state) -> None:
                    with lock:
                        if state["n"] == 0:
                            counts["no_reply"] += 1
                    done.release()

                session.get(selector, zenoh.handlers.Callback(cb, final), payload=payload,
                            encoding="application/msgpack", timeout=2.0)
                pending.append(state)
            counts["sent"] += args.burst
            for _ in pending:
                done.acquire()
        elapsed = time.perf_counter() - t0
    counts["rate_hz"] = counts["sent"] / elapsed
    counts["elapsed_s"] = elapsed
    print(json.dumps(counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
