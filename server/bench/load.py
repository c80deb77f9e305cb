"""`clearance load-bench`: N client processes querying at 100 Hz each while the environment is replaced, with a report.

Starts its own `clearance serve --empty` on a free loopback port (or uses
``--connect``), uploads a floor cloud ``env`` (world frame) and an ``arm``
(posed) paired with it, then runs ``--clients`` worker processes, each with
its own Zenoh session, querying the distance of arm-env at ``--rate-hz`` on
a fixed schedule (a late query is sent at once, never bunched up), while the
main process replaces ``env`` with a new cloud ``--replace-hz`` times a
second. A query with no reply within ``--timeout-s`` is *lost*; one slower
than ``--deadline-ms`` is a *deadline miss* (it still counts as answered).
Every answer is checked: finite distance, scene version never going back.

    clearance load-bench                    # 8 clients x 100 Hz, 60 s
    clearance load-bench --duration-s 5     # the CI run (tests/integration/test_load.py)

Prints one JSON report (``--json FILE`` also writes it): requests, lost,
error replies, client round-trip p50 / p99 / max, deadline misses, the
server's own p50 / p99 / max, and the puts' count and durations.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from clearance.proto.config import command_main
from clearance.proto.lifecycle import free_port

SCENE = "load"


@dataclass(frozen=True)
class LoadConfig:
    """clients : worker processes; rate_hz : queries per second of each.
    duration_s : length of the measured run; replace_hz : env replacements per second.
    env_points : size of each replacement env cloud; arm_points : size of the posed cloud.
    timeout_s : a query without a reply by then is lost; deadline_ms : the controller's cycle.
    connect : an existing server's endpoint (None: start one); scene : its scene name.
    """

    clients: int = 8
    rate_hz: float = 100.0
    duration_s: float = 60.0
    replace_hz: float = 1.0
    env_points: int = 20_000
    arm_points: int = 500
    timeout_s: float = 1.0
    deadline_ms: float = 10.0
    connect: str | None = None
    scene: str = SCENE


def env_cloud(n: int, k: int) -> Any:
    """(n, 3) metres, world frame: version k of a 2 m x 2 m floor, rough by +-5 mm, raised 1 mm per version mod 50."""
    import numpy as np

    rng = np.random.default_rng(1000 + k)
    return np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.005, 0.005, n) + 0.001 * (k % 50)]


def arm_cloud(n: int) -> Any:
    """(n, 3) metres in the arm frame: a 0.1 m blob."""
    import numpy as np

    return np.random.default_rng(0).normal(scale=0.05, size=(n, 3))


# ------------------------------------------------------------------ worker
def worker(idx: int, endpoint: str, cfg: LoadConfig, start_at: float, out: Any) -> None:
    """One client process: its own session (opened after the fork), queries on a fixed schedule."""
    import numpy as np

    from clearance.proto import keys
    from clearance.proto.config import TransportConfig
    from clearance.proto.errors import NoServer, RequestTimeout, ServerError
    from clearance.proto.messages import DistanceReply, DistanceRequest
    from clearance.proto.rpc import Requester

    rng = np.random.default_rng(idx)
    period = 1.0 / cfg.rate_hz
    n_max = int(cfg.duration_s * cfg.rate_hz) + 1
    rtt = np.full(n_max, np.nan)
    lost = errors = insane = late_start = 0
    last_version = -1
    first_err = ""
    with Requester(transport=TransportConfig.client(endpoint), scene=cfg.scene, timeout_s=cfg.timeout_s) as c:
        c.wait_for_server(10.0)  # connected
        querier = c.declare_querier(keys.distance(cfg.scene))
        T = np.eye(4)
        while time.time() < start_at:
            time.sleep(0.001)
        t_next = time.perf_counter()
        t_end = t_next + cfg.duration_s
        i = 0
        while i < n_max:
            now = time.perf_counter()
            if now >= t_end:
                break
            if now < t_next:
                time.sleep(t_next - now)
            elif now - t_next > period:
                late_start += 1
                t_next = now  # behind schedule: go on from now, do not send a burst
            T[2, 3] = 0.15 + 0.2 * rng.random()
            t0 = time.perf_counter()
            try:
                r = DistanceReply.decode(c.call(keys.distance(cfg.scene), DistanceRequest({"arm": T}).encode(), querier=querier))
                rtt[i] = time.perf_counter() - t0
                d = r.min_distance_m
                if not (d >= 0.0) or r.scene_version < last_version:  # NaN, negative, or time going back
                    insane += 1
                last_version = max(last_version, r.scene_version)
            except (NoServer, RequestTimeout) as exc:
                lost += 1
                first_err = first_err or f"{type(exc).__name__}: {exc}"
            except ServerError as exc:
                errors += 1
                first_err = first_err or f"{type(exc).__name__}: {exc}"
            i += 1
            t_next += period
        querier.undeclare()
    out.put({"idx": idx, "sent": i, "rtt_s": rtt[:i][~np.isnan(rtt[:i])].tolist(), "lost": lost, "errors": errors,
             "insane": insane, "late_start": late_start, "first_error": first_err})


# ------------------------------------------------------------------ driver


def start_server(log_path: Path, scene: str) -> tuple[subprocess.Popen, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = open(log_path, "ab")
    proc = subprocess.Popen([sys.executable, "-m", "clearance.client.cli", "serve", "--empty", "--listen", endpoint,
                             "--scene-name", scene, "--log-level", "WARNING"],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return proc, endpoint


def run_load(cfg: LoadConfig, *, log_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    import numpy as np

    from clearance.proto import keys
    from clearance.proto.config import TransportConfig
    from clearance.proto.messages import Empty, StatsReply
    from clearance.proto.rpc import Requester
    from clearance.server.scan.upload import put_cloud

    proc = None
    endpoint = cfg.connect
    if endpoint is None:
        log_path = Path(log_dir or tempfile.gettempdir()) / f"clearance-load-bench-server-{os.getpid()}.log"
        proc, endpoint = start_server(log_path, cfg.scene)
    try:
        with Requester(transport=TransportConfig.client(endpoint), scene=cfg.scene, timeout_s=30.0) as w:
            w.wait_for_server(30.0, alive=lambda: proc is None or proc.poll() is None)
            put_cloud(w, "env", env_cloud(cfg.env_points, 0))
            put_cloud(w, "arm", arm_cloud(cfg.arm_points), frame="arm", pairs=[("arm", "env", 0.3)])
            ctx = mp.get_context("spawn")  # a Zenoh session does not survive fork
            out = ctx.Queue()
            start_at = time.time() + 3.0 + 0.3 * cfg.clients  # all connected by then
            procs = [ctx.Process(target=worker, args=(i, endpoint, cfg, start_at, out), daemon=True)
                     for i in range(cfg.clients)]
            for p in procs:
                p.start()
            while time.time() < start_at:
                time.sleep(0.01)
            put_s: list[float] = []
            put_fail = 0
            k = 0
            t_end = time.perf_counter() + cfg.duration_s
            t_next = time.perf_counter() + 1.0 / cfg.replace_hz
            while True:
                now = time.perf_counter()
                if t_next >= t_end:
                    break
                time.sleep(max(0.0, t_next - now))
                k += 1
                t0 = time.perf_counter()
                try:
                    put_cloud(w, "env", env_cloud(cfg.env_points, k))
                    put_s.append(time.perf_counter() - t0)
                except Exception:
                    put_fail += 1
                t_next += 1.0 / cfg.replace_hz
            results = [out.get(timeout=cfg.duration_s + 60.0) for _ in procs]
            for p in procs:
                p.join(timeout=10.0)
            st = StatsReply.decode(w.call(keys.stats(cfg.scene), Empty().encode()))
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
    rtt = np.concatenate([np.asarray(r["rtt_s"], float) for r in results]) if results else np.zeros(0)
    sent = sum(r["sent"] for r in results)
    ms = lambda x: round(float(x) * 1e3, 3)  # noqa: E731
    report = {
        "config": asdict(cfg),
        "endpoint": endpoint,
        "requests": sent,
        "answered": int(rtt.size),
        "lost": sum(r["lost"] for r in results),
        "error_replies": sum(r["errors"] for r in results),
        "insane_replies": sum(r["insane"] for r in results),
        "late_starts": sum(r["late_start"] for r in results),
        "achieved_hz_per_client": round(sent / max(1, len(results)) / cfg.duration_s, 2),
        "rtt_p50_ms": ms(np.median(rtt)) if rtt.size else None,
        "rtt_p99_ms": ms(np.percentile(rtt, 99)) if rtt.size else None,
        "rtt_max_ms": ms(rtt.max()) if rtt.size else None,
        "deadline_misses": int((rtt > cfg.deadline_ms / 1e3).sum()),
        "server_p50_ms": None if math.isnan(st.distance_p50_s) else ms(st.distance_p50_s),
        "server_p99_ms": None if math.isnan(st.distance_p99_s) else ms(st.distance_p99_s),
        "server_max_ms": None if math.isnan(st.distance_max_s) else ms(st.distance_max_s),
        "server_errors": dict(st.errors),
        "env_replacements": len(put_s),
        "env_replacement_failures": put_fail,
        "put_p50_ms": ms(np.median(put_s)) if put_s else None,
        "put_max_ms": ms(max(put_s)) if put_s else None,
        "first_errors": [r["first_error"] for r in results if r["first_error"]][:3],
    }
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LoadConfig()
    parser.add_argument("--clients", type=int, default=d.clients, help=f"client processes (default {d.clients})")
    parser.add_argument("--rate-hz", type=float, default=d.rate_hz, help=f"queries per second per client (default {d.rate_hz:g})")
    parser.add_argument("--duration-s", type=float, default=d.duration_s, help=f"measured run (default {d.duration_s:g} s)")
    parser.add_argument("--replace-hz", type=float, default=d.replace_hz, help=f"env replacements per second (default {d.replace_hz:g})")
    parser.add_argument("--env-points", type=int, default=d.env_points, help=f"points of each env cloud (default {d.env_points})")
    parser.add_argument("--timeout-s", type=float, default=d.timeout_s, help=f"a query unanswered by then is lost (default {d.timeout_s:g} s)")
    parser.add_argument("--deadline-ms", type=float, default=d.deadline_ms, help=f"deadline of a query (default {d.deadline_ms:g} ms)")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help="use the server there (an --empty one; default: start one on loopback)")
    parser.add_argument("--scene-name", default=SCENE, help=f"scene name of --connect's server (default {SCENE})")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the report here")


def run(args: argparse.Namespace) -> int:
    cfg = LoadConfig(clients=args.clients, rate_hz=args.rate_hz, duration_s=args.duration_s, replace_hz=args.replace_hz,
                     env_points=args.env_points, timeout_s=args.timeout_s, deadline_ms=args.deadline_ms,
                     connect=args.connect, scene=args.scene_name)
    report = run_load(cfg)
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0 if report["lost"] == 0 and report["insane_replies"] == 0 and report["error_replies"] == 0 else 1


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance load-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
