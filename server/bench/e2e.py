"""`clearance bench --e2e`: round trip of distance queries through a real server over Zenoh.

Three processes on loopback: the server daemon (the paper scene), a bare Zenoh
echo queryable (same receive loop, a canned reply of the server's reply size),
and the client (``clearance.client.roundtrip``, a process of its own, as the
controller is), which queries both at 100 Hz like the controller, interleaved
(server at each 10 ms tick, echo 5 ms later), so both see the same conditions.
This process makes the requests (the scene's poses along a trajectory),
starts the others and reports. The server's own overhead (decode, engine query, encode) is the
difference of the raw round trips; "client" adds the client library's encode /
decode, i.e. what the controller sees. ``--baseline-python-path`` adds a second
server with ``--no-hot-path`` and alternates the raw queries between the two.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

#: Targets on the 2-core reference machine, milliseconds.
TARGET_P50_MS = 0.4
TARGET_P99_MS = 1.5
TARGET_OVERHEAD_P50_MS = 0.15

ECHO_SERVER = r"""
import sys, threading, zenoh
from clearance.proto.config import TransportConfig, zenoh_config
endpoint, key, size = sys.argv[1], sys.argv[2], int(sys.argv[3])
sys.setswitchinterval(0.0005)
reply = bytes(size)
session = zenoh.open(zenoh_config(TransportConfig.server(endpoint), role="server"))
qbl = session.declare_queryable(key, zenoh.handlers.RingChannel(16), complete=True)
h = qbl.handler
def loop():
    while True:
        try:
            q = h.recv()
        except Exception:
            return
        with q:
            q.payload.to_bytes()
            q.reply(q.key_expr, reply, encoding="application/msgpack")
t = threading.Thread(target=loop, daemon=True)
t.start()
print("ready", flush=True)
sys.stdin.readline()
qbl.undeclare()  # closes the channel: the loop's recv() raises and it returns
t.join(5)
session.close()
"""


def add_e2e_arguments(p: argparse.ArgumentParser) -> None:
    """The e2e flags (beside `clearance bench`'s --queries, --seed, --scene, --json)."""
    from clearance.proto.config import add_transport_arguments

    g = p.add_argument_group("end-to-end (--e2e)")
    g.add_argument("--rate-hz", type=float, default=100.0, help="query rate, Hz (default 100, the controller's)")
    g.add_argument("--e2e-queries", type=int, default=3000, help="queries to the server, and to the echo (default 3000)")
    g.add_argument("--joints", action="store_true", help="send joint vectors ({robot, q}) instead of link poses")
    g.add_argument("--warmup", type=int, default=100, help="queries before measuring (default 100)")
    g.add_argument("--timeout-ms", type=float, default=100.0, help="per-request timeout, ms (a miss counts as lost)")
    g.add_argument("--baseline-python-path", action="store_true",
                   help="also start a server with --no-hot-path and alternate the raw-bytes queries between the "
                        "two: the compiled hot path against the Python path in the same run")
    add_transport_arguments(p)


def _percentiles(xs: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(xs) * 1e3
    if a.size == 0:
        return {"n": 0, "p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()), "mean_ms": float(a.mean())}


def run_e2e(args: argparse.Namespace) -> int:
    import tempfile

    from clearance.proto import codec, keys
    from clearance.proto.config import TransportConfig
    from clearance.proto.messages import DistanceRequest
    from clearance.proto.rpc import Requester
    from clearance.server.bench.trajectories import scene_path_joints
    from clearance.server.scene import load_scene

    scene_path = getattr(args, "scene", None)
    seed = getattr(args, "seed", 7)
    n = args.e2e_queries
    scene = load_scene(scene_path)
    robot, Q = scene_path_joints(scene, n + args.warmup, seed)
    timeout_s = args.timeout_ms / 1e3
    procs: list[subprocess.Popen] = []
    tc = TransportConfig.from_args(args)
    own_server = not tc.connect
    name = args.scene_name or scene.name

    def request(k: int) -> DistanceRequest:
        if args.joints:
            return DistanceRequest({}, robot, tuple(Q[k]))
        return DistanceRequest(scene.poses_from_joints(robot, Q[k]))

    payloads = [request(k).encode() for k in range(n + args.warmup)]
    from clearance.proto.lifecycle import free_port

    try:
        baseline = bool(getattr(args, "baseline_python_path", False)) and own_server
        py_ep = f"tcp/127.0.0.1:{free_port()}" if baseline else None
        if own_server:
            ep = f"tcp/127.0.0.1:{free_port()}"
            for listen, extra in ((ep, []), (py_ep, ["--no-hot-path"])):
                if listen is None:
                    continue
                cmd = [sys.executable, "-m", "clearance.client.cli", "serve", "--listen", listen, "--log-level",
                       "WARNING", *extra]
                if scene_path:
                    cmd += ["--scene", scene_path]
                procs.append(subprocess.Popen(cmd))
            tc = TransportConfig.client(ep)
        with Requester(transport=tc, scene=name, timeout_s=2.0) as rpc:
            rpc.wait_for_server()
            # the echo: same request bytes, a reply of the server's reply size
            reply_size = len(rpc.call(keys.distance(name), payloads[0]))
            echo_ep = f"tcp/127.0.0.1:{free_port()}"
            echo_key = f"clearance/e2e-echo/{os.getpid()}"
            echo = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, echo_ep, echo_key, str(reply_size)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            procs.append(echo)
            assert echo.stdout.readline().strip() == "ready"
            plan = {
                "server": {"endpoint": tc.connect[0], "scene": name},
                "python_server": {"endpoint": py_ep, "scene": name} if baseline else None,
                "echo": {"endpoint": echo_ep, "key": echo_key},
                "requests": payloads, "warmup": args.warmup, "rate_hz": args.rate_hz, "timeout_s": timeout_s,
            }
            with tempfile.NamedTemporaryFile(suffix=".msgpack", delete=False) as f:
                f.write(codec.dumps(plan, codec.MSGPACK))
            try:
                # the measuring client is a process of its own, as the controller is
                out = subprocess.run([sys.executable, "-m", "clearance.client.roundtrip", f.name],
                                     capture_output=True, text=True, check=True)
            finally:
                os.unlink(f.name)
            got = json.loads(out.stdout)
    finally:
        for p in procs:
            if p.poll() is None:
                if p.stdin:
                    try:
                        p.stdin.write("\n")
                        p.stdin.flush()
                    except OSError:
                        pass
                else:
                    p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()

    rtt, lost = got["rtt_s"], got["lost"]
    fig = {
        "scene": name, "rate_hz": args.rate_hz, "queries": n, "payload": "joints" if args.joints else "poses",
        "request_bytes": len(payloads[0]), "reply_bytes": reply_size, "pairs": len(scene.pairs),
        "server_client_lib": _percentiles(rtt["client"]), "server_raw": _percentiles(rtt["raw"]),
        "echo": _percentiles(rtt["echo"]), "server_side": _percentiles(got["server_s"]),
        "compute": _percentiles(got["compute_s"]), "lost": lost, "server_errors": got["server_errors"],
    }
    if rtt["raw_python_path"]:
        fig["server_raw_python_path"] = _percentiles(rtt["raw_python_path"])
        fig["overhead_python_path_p50_ms"] = fig["server_raw_python_path"]["p50_ms"] - fig["echo"]["p50_ms"]
    fig["overhead_p50_ms"] = fig["server_raw"]["p50_ms"] - fig["echo"]["p50_ms"]
    fig["overhead_p99_ms"] = fig["server_raw"]["p99_ms"] - fig["echo"]["p99_ms"]
    best = fig["server_client_lib"]
    fig["targets"] = {
        "p50_ms": [TARGET_P50_MS, best["p50_ms"] <= TARGET_P50_MS],
        "p99_ms": [TARGET_P99_MS, best["p99_ms"] <= TARGET_P99_MS],
        "overhead_p50_ms": [TARGET_OVERHEAD_P50_MS, fig["overhead_p50_ms"] <= TARGET_OVERHEAD_P50_MS],
        "no_reply_lost": [0, sum(lost.values()) == 0],
    }
    _print(fig)
    out = getattr(args, "json", None)
    if out:
        with open(out, "w") as f:
            json.dump(fig, f, indent=2)
        print(f"wrote {out}")
    return 0


def _print(fig: dict) -> None:
    print(f"end-to-end round trip, scene {fig['scene']!r}, {fig['rate_hz']:g} Hz, {fig['queries']} queries "
          f"(half via the client library, half raw), {fig['payload']}: request {fig['request_bytes']} B, "
          f"reply {fig['reply_bytes']} B, {fig['pairs']} pairs")
    print(f"{'':34}{'n':>6}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for key, label in (("server_client_lib", "server, through Client.distance"), ("server_raw", "server, raw bytes"),
                       ("server_raw_python_path", "server --no-hot-path, raw bytes"),
                       ("echo", "bare Zenoh echo, same sizes"), ("server_side", "server-side (decode+compute)"),
                       ("compute", "engine compute")):
        r = fig.get(key)
        if r is None:
            continue
        print(f"{label:34}{r['n']:>6}{r['p50_ms']:>9.3f}{r.get('p90_ms', float('nan')):>9.3f}{r['p99_ms']:>9.3f}{r['max_ms']:>9.3f}")
    print(f"server overhead over the echo: p50 {fig['overhead_p50_ms']:.3f} ms, p99 {fig['overhead_p99_ms']:.3f} ms")
    if "overhead_python_path_p50_ms" in fig:
        print(f"  (the --no-hot-path server's: p50 {fig['overhead_python_path_p50_ms']:.3f} ms)")
    print(f"lost replies: {fig['lost']}; server error replies: {fig['server_errors'] or 'none'}")
    print("targets: " + ", ".join(f"{k} <= {v[0]}: {'ok' if v[1] else 'MISSED'}" for k, v in fig["targets"].items()))


def main(argv: list[str] | None = None) -> int:
    from clearance.proto.config import HelpFormatter

    p = argparse.ArgumentParser(prog="clearance bench --e2e", description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--scene", default=None, help="scene file (default: the shipped paper scene)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    add_e2e_arguments(p)
    return run_e2e(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
