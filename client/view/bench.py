"""`clearance view-bench`: does an open view slow the server's 100 Hz answers? Its p99 with and without one.

Starts `clearance serve` (the paper scene) and `clearance sim` (joint states at
100 Hz; the bench commands its slew to swing to and fro, so the view has a moving
crane to follow and asks the server at its full rate) on free loopback ports, and
a probe process that does what the
controller does: every 10 ms (absolute schedule) one distance query at the newest
joint state (the compiled hot path's request), each round trip timed and the
server time its reply carries (``server_s``) kept. Then, in turns of
``--phase-s`` seconds, without a view and with one: `clearance view` started,
and a browser on it -- ``--browser ws`` (default) a raw websocket reader that
takes every message viser sends, as a browser on another machine would;
``chromium`` headless Chromium rendering in software on this machine (it takes
1-1.5 of the 2 cores here, so it measures the machine more than the view). The
view is started before its turn and measured only once it updates. As in
`clearance demo`, server, simulator and probe run under SCHED_FIFO when permitted
(``--no-realtime``: not), the view and the reader at normal priority.

Prints one JSON report (``--json FILE`` writes it too): per condition the
probe's round trip and the server time p50 / p99 / max, lost queries, the
view's update rate (panel updates per second the reader got), its distance
requests per second (the server's count, less the probe's) and its CPU, each
turn's p99, and the p99 ratios with / without.

    clearance view-bench                          # 3 turns of 20 s each way
    clearance view-bench --browser chromium
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from clearance.proto.config import command_main
from clearance.proto.lifecycle import free_port, realtime_permitted, realtime_preexec, wait_for_log

SCENE = "viewbench"


def _percentiles_ms(xs: list[float]) -> dict[str, float]:
    import numpy as np

    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1e3
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4), "max_ms": round(float(a.max()), 4)}


# ------------------------------------------------------------------ the probe
def probe(endpoints: str, scene: str, duration_s: float, out_path: str) -> None:
    """The controller's queries at 100 Hz for duration_s; writes rows [t_send, rtt_s, server_s] (NaN: lost).

    endpoints : comma-separated, the server's and the simulator's (the joint states)."""
    import numpy as np

    from clearance.client.client import Client
    from clearance.client.errors import ClientError
    from clearance.proto import control
    from clearance.proto.config import TransportConfig

    latest: list[Any] = [None]
    tc = TransportConfig(listen=(), connect=tuple(endpoints.split(",")))
    with Client.open(tc, scene=scene, timeout_s=0.05) as c:
        sub = c.session.declare_subscriber(control.crane_key(scene, "crane", control.STATE),
                                           lambda s: latest.__setitem__(0, control.JointState.decode(s.payload.to_bytes())))
        c.wait_for_server(30.0)
        while latest[0] is None:
            time.sleep(0.01)
        rows = []
        period = 0.01
        t_next = time.monotonic()
        t_end = t_next + duration_s
        while t_next < t_end:
            t0 = time.monotonic()
            try:
                r = c.distance(robot="crane", q=latest[0].q)
                rows.append((t0, time.monotonic() - t0, r.server_s))
            except ClientError:
                rows.append((t0, math.nan, math.nan))
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()  # late: send at once, never bunch up
        sub.undeclare()
    np.save(out_path, np.asarray(rows, dtype=np.float64))


# ------------------------------------------------------------------ readers
def _payload(m: bytes | str) -> bytes:
    """The msgpack of one viser websocket message: a u64 LE uncompressed length, a u64 compressed
    length, then a zstd frame (viser 1.1's framing, read from its source)."""
    import zstandard

    if isinstance(m, str):
        return m.encode()
    n = int.from_bytes(m[:8], "little")
    try:
        return zstandard.ZstdDecompressor().decompress(m[16:], max_output_size=n)
    except zstandard.ZstdError:
        return bytes(m)


class WsReader:
    """A raw websocket client of the view: reads every message viser sends (as a remote browser's
    socket would) and counts the panel updates, in a thread of its own."""

    def __init__(self, port: int, keep: tuple[bytes, ...] = ()) -> None:
        self.port = port
        self.keep = keep
        self.kept: list[bytes] = []  # the payloads that hold any of ``keep``
        self.messages = 0
        self.bytes = 0
        self.footer_updates: list[float] = []  # monotonic times of the panel's "updates:" line changing
        self._stop = threading.Event()
        self._t = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._t.start()

    async def _run(self) -> None:
        import viser
        import websockets

        while not self._stop.is_set():
            try:
                async with websockets.connect(f"ws://127.0.0.1:{self.port}", max_size=None,
                                              subprotocols=[f"viser-v{viser.__version__}"]) as ws:
                    while not self._stop.is_set():
                        try:
                            m = await asyncio.wait_for(ws.recv(), 0.2)
                        except asyncio.TimeoutError:
                            continue
                        self.messages += 1
                        self.bytes += len(m)
                        data = _payload(m)
                        if b"updates: " in data:
                            self.footer_updates.append(time.monotonic())
                        if any(k in data for k in self.keep):
                            self.kept.append(data)
            except (OSError, websockets.exceptions.WebSocketException):
                await asyncio.sleep(0.2)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=5)


class ChromiumReader:
    """Headless Chromium (software WebGL) showing the page; counts nothing, renders everything."""

    def __init__(self, port: int) -> None:
        self.profile = tempfile.mkdtemp(prefix="clearance-bench-chromium-")
        self.proc = subprocess.Popen(
            ["chromium", "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
             "--disable-dev-shm-usage", f"--user-data-dir={self.profile}", "--window-size=1280,800",
             f"http://127.0.0.1:{port}/"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.footer_updates: list[float] = []

    def close(self) -> None:
        import shutil

        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)


class Mover:
    """Joint velocity commands to the simulator at 50 Hz: the slew swings at up to 0.3 rad/s (period 8 s),
    so the crane never rests and every update of the view asks the server (a crane at rest is asked once a
    second)."""

    def __init__(self, sim_endpoint: str, scene: str) -> None:
        import zenoh

        from clearance.proto.config import TransportConfig, zenoh_config

        self.session = zenoh.open(zenoh_config(TransportConfig.client(sim_endpoint)))
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(scene,), daemon=True)
        self._t.start()

    def _run(self, scene: str) -> None:
        from clearance.proto import control

        pub = self.session.declare_publisher(control.crane_key(scene, "crane", control.COMMAND))
        t0, seq = time.monotonic(), 0
        while not self._stop.wait(0.02):
            seq += 1
            w = 0.3 * math.sin(2.0 * math.pi * (time.monotonic() - t0) / 8.0)
            pub.put(control.JointCommand(seq, time.monotonic(), (w, 0.0, 0.0, 0.0)).encode())
        pub.undeclare()

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=5)
        self.session.close()


# ------------------------------------------------------------------ the run
#: SCHED_FIFO priorities, as `clearance demo` gives them (the view gets none: it runs as a user's
#: program would, beside the real-time processes)
PRIORITY = {"server": 20, "sim": 30, "probe": 40}


def _start(argv: list[str], log: Path, priority: int | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *argv], stdout=open(log, "ab"), stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), preexec_fn=realtime_preexec(priority))


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _distance_requests(client: Any) -> int:
    return int(client.stats().requests.get("distance", 0))


def run_bench(phase_s: float, turns: int, browser: str, out_dir: Path, realtime: bool = True) -> dict[str, Any]:
    import numpy as np

    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig

    out_dir.mkdir(parents=True, exist_ok=True)
    rt = PRIORITY if realtime and realtime_permitted() else {}
    ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "sim")}
    server = _start(["clearance.client.cli", "serve", "--listen", ep["server"], "--scene-name", SCENE],
                    out_dir / "server.log", rt.get("server"))
    procs = [server]
    windows: list[tuple[str, float, float, float]] = []  # (condition, t0, t1, view updates/s)
    try:
        wait_for_log(out_dir / "server.log", "listening on", server, 60)
        procs.append(_start(["clearance.client.cli", "sim", "--listen", ep["sim"], "--connect", ep["server"],
                             "--scene-name", SCENE, "--no-truth", "--tcp0", "2.17,1.25,1.0"], out_dir / "sim.log",
                            rt.get("sim")))
        wait_for_log(out_dir / "sim.log", "period", procs[-1], 60)
        total = turns * 2 * (phase_s + 8.0) + 10.0  # the probe outlives every turn
        rows_path = out_dir / "probe.npy"
        probe_p = subprocess.Popen([sys.executable, "-m", "clearance.client.view.bench", "--probe", f"{ep['server']},{ep['sim']}", SCENE,
                                    str(total), str(rows_path)], stdout=open(out_dir / "probe.log", "ab"),
                                   stderr=subprocess.STDOUT, preexec_fn=realtime_preexec(rt.get("probe")))
        procs.append(probe_p)
        mover = Mover(ep["sim"], SCENE)  # the crane slews to and fro: the view asks at its full rate
        stats_client = Client.open(TransportConfig.client(ep["server"]), scene=SCENE, timeout_s=2.0)
        view_asked: list[tuple[float, float, int]] = []  # (t0, t1, distance requests the server answered)
        view_cpu: list[float] = []  # % of one core the view process used in its turns
        time.sleep(5.0)  # the probe connects and settles
        for k in range(turns):
            t0 = time.monotonic()
            time.sleep(phase_s)
            windows.append(("without view", t0, time.monotonic(), math.nan))
            port = free_port()
            view = _start(["clearance.client.cli", "view", "--connect", ep["server"], "--connect", ep["sim"],
                           "--scene-name", SCENE, "--port", str(port), "--log-level", "WARNING"],
                          out_dir / f"view{k}.log")
            reader: Any = None
            try:
                wait_for_log(out_dir / f"view{k}.log", "clearance view: open", view, 60)
                reader = WsReader(port) if browser == "ws" else ChromiumReader(port)
                time.sleep(4.0)  # connected and updating (a browser renders the clouds first)
                n0, c0 = _distance_requests(stats_client), _cpu_s(view.pid)
                t0 = time.monotonic()
                time.sleep(phase_s)
                t1 = time.monotonic()
                n1, c1 = _distance_requests(stats_client), _cpu_s(view.pid)
                view_cpu.append(round(100.0 * (c1 - c0) / (t1 - t0), 1))
                n = sum(t0 <= t <= t1 for t in reader.footer_updates)
                windows.append(("with view", t0, t1, n / (t1 - t0) if browser == "ws" else math.nan))
                view_asked.append((t0, t1, n1 - n0))
            finally:
                if reader is not None:
                    reader.close()
                _stop(view)
            time.sleep(1.0)
        probe_p.wait(timeout=total + 60)
        mover.close()
        stats_client.close()
    finally:
        for p in reversed(procs):
            _stop(p)
    rows = np.load(rows_path)
    report: dict[str, Any] = {"phase_s": phase_s, "turns": turns, "browser": browser,
                              "sched_fifo": bool(rt), "conditions": {}}
    for cond in ("without view", "with view"):
        sel = np.zeros(len(rows), bool)
        for c, t0, t1, _ in windows:
            if c == cond:
                sel |= (rows[:, 0] >= t0) & (rows[:, 0] < t1)
        r = rows[sel]
        ok = np.isfinite(r[:, 1])
        rates = [w[3] for w in windows if w[0] == cond and math.isfinite(w[3])]
        report["conditions"][cond] = {
            "queries": int(len(r)), "lost": int((~ok).sum()), "round_trip": _percentiles_ms(r[ok, 1].tolist()),
            "server_time": _percentiles_ms(r[ok, 2].tolist()),
            **({"view_updates_per_s": [round(x, 1) for x in rates]} if rates else {}),
        }
    # the view's own distance requests per second: what the server answered in its turns, less the probe's
    report["view_requests_per_s"] = [
        round((n - int(((rows[:, 0] >= t0) & (rows[:, 0] < t1) & np.isfinite(rows[:, 1])).sum())) / (t1 - t0), 1)
        for t0, t1, n in view_asked]
    report["view_cpu_percent"] = view_cpu
    report["turns_p99_ms"] = []  # each turn on its own: how much the machine moved the figure
    for c, t0, t1, _ in windows:
        r = rows[(rows[:, 0] >= t0) & (rows[:, 0] < t1)]
        r = r[np.isfinite(r[:, 1])]
        if len(r):
            report["turns_p99_ms"].append({"condition": c, "round_trip": round(float(np.percentile(r[:, 1], 99)) * 1e3, 3),
                                           "server_time": round(float(np.percentile(r[:, 2], 99)) * 1e3, 4)})
    c0, c1 = report["conditions"]["without view"], report["conditions"]["with view"]
    for what in ("round_trip", "server_time"):
        if c0[what].get("n") and c1[what].get("n"):
            report[f"{what}_p99_ratio"] = round(c1[what]["p99_ms"] / c0[what]["p99_ms"], 3)
    return report


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--phase-s", type=float, default=20.0, help="length of each measured turn, seconds")
    parser.add_argument("--turns", type=int, default=3, help="turns without and with a view")
    parser.add_argument("--browser", choices=("ws", "chromium"), default="ws",
                        help="what reads the page: a raw websocket reader, or headless chromium on this machine")
    parser.add_argument("--no-realtime", action="store_true",
                        help="no SCHED_FIFO for server, simulator and probe (default: as the demo, when permitted)")
    parser.add_argument("--out", default=None, help="folder for the processes' logs (default: a temporary one)")
    parser.add_argument("--json", default=None, help="also write the report to this file")
    parser.add_argument("--probe", nargs=4, metavar=("ENDPOINT", "SCENE", "SECONDS", "OUT"), default=None,
                        help=argparse.SUPPRESS)  # the probe process


def run(args: argparse.Namespace) -> int:
    if args.probe is not None:
        endpoint, scene, seconds, out = args.probe
        probe(endpoint, scene, float(seconds), out)
        return 0
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="clearance-view-bench-"))
    report = run_bench(args.phase_s, args.turns, args.browser, out, realtime=not args.no_realtime)
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance view-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
