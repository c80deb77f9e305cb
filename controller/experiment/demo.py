"""`clearance demo`: the paper's experiment end to end (server, simulator, controller) with a report.

Starts `clearance serve`, `clearance sim` and `clearance control` as
subprocesses on loopback (free ports, explicit endpoints, multicast scouting
off), then drives the legs: from the start left of the obstacle to the goal on
its other side and back with avoidance, then the same with the conventional
controller (no avoidance). It records the simulator's joint states and ground
truth and the controller's per-cycle telemetry over Zenoh, and writes a report
folder: metrics.json, PNG plots, the raw recording and the processes' logs.
With ``--view`` it also starts `clearance view` beside them and prints its URL, so
the legs can be watched live in a browser.

Scenario (documented choice): the TCP starts at r = 2.5 m, slew +30 deg,
z = 1.0 m and the goal is its mirror image at -30 deg. The straight chord runs
at x = 2.165 m; with the grabber's 0.2 m half-length the conventional
controller cuts 0.17 m into the box's front face (x = 2.2 m), while start and
goal stay 0.4 m clear of the box. (control.md's +-40 deg at r = 2.4 m would
give a chord at x = 1.84 m that misses the box.)
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from clearance.proto.config import command_main
from clearance.proto.lifecycle import free_port, realtime_permitted, realtime_preexec

#: The legs: (controller role, leg name, "goal" | "start"); the "avoid" legs run DemoConfig.law.
FULL_LEGS = (("avoid", "forward", "goal"), ("avoid", "return", "start"),
             ("conventional", "forward", "goal"), ("conventional", "return", "start"))
QUICK_LEGS = FULL_LEGS[:3]


@dataclass(frozen=True)
class DemoConfig:
    """What `clearance demo` is told.

    radius_m, slew_deg, height_m : the start TCP (r, +slew, z); the goal is at -slew.
    hold_s : hold at each end. leg_timeout_s : a leg that has not reached its
    goal by then is reported as not reached. realtime : "auto" (SCHED_FIFO for
    the three processes if permitted), "on" (required), "off".
    """

    out_dir: str = "report"
    scene_path: str | None = None
    scene_name: str = "paper"
    radius_m: float = 2.5
    slew_deg: float = 30.0
    height_m: float = 1.0
    hold_s: float = 2.0
    leg_timeout_s: float = 45.0
    quick: bool = False
    realtime: str = "auto"
    plots: bool = True
    progress: bool = True
    extra_control_args: tuple[str, ...] = ()
    #: the law of the avoidance legs (controller.law modes: avoid, cbf, paper)
    law: str = "avoid"
    #: after the real-time legs, the laws side by side in lockstep (experiment.comparison):
    #: "full" (every scenario, the ablation), "quick" (three modes, one leg), "off"
    comparison: str = "full"
    #: "scan": the environment cloud the server uses is a simulated laser scan
    #: (server/scan/scanner.py: real occlusion, density falling with distance),
    #: put to the server before the run; "grid": the scene file's own cloud.
    environment: str = "scan"
    #: the live view in the browser (`clearance view`) during the real-time legs: its port
    #: (0: any free one), or None for no view
    view_port: int | None = None
    #: with the view: seconds to wait after printing its URL before the first leg (time to open the page)
    view_wait_s: float = 0.0


#: A bare 100 Hz sleep loop (same priority as the controller): the scheduler's own
#: wake-up delays during the run, for telling machine stalls from controller faults.
PROBE_CODE = r'''
import json, signal, sys, time
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
p = 0.01; t = time.perf_counter() + p; late = []; stalls = []
while not stop:
    d = t - time.perf_counter()
    if d > 0:
        time.sleep(d)
    x = time.perf_counter() - t
    late.append(x)
    if x > 0.002 and len(stalls) < 5000:  # perf_counter is CLOCK_MONOTONIC: comparable with the controller's ticks
        stalls.append((t, x))
    t += p
    if t < time.perf_counter():
        t = time.perf_counter() + p
late.sort()
n = len(late)
json.dump({"ticks": n, "late_over_1ms": sum(x > 0.001 for x in late), "late_over_5ms": sum(x > 0.005 for x in late),
           "late_over_10ms": sum(x > 0.010 for x in late), "p99_ms": 1e3 * late[int(0.99 * (n - 1))] if n else None,
           "max_ms": 1e3 * late[-1] if n else None, "stalls_over_2ms": stalls}, open(sys.argv[1], "w"))
'''


class Proc:
    """One subprocess with its log file; stopped by its own pid only."""

    def __init__(self, name: str, argv: list[str], log_path: Path, *, realtime_priority: int | None = None,
                 niceness: int = 0) -> None:
        self.name, self.argv, self.log_path = name, argv, log_path
        self.rt = realtime_priority
        self.niceness = niceness
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Proc":
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        pre = realtime_preexec(self.rt) if self.rt else (lambda: os.nice(self.niceness)) if self.niceness else None
        self.proc = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=env, preexec_fn=pre)
        return self

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for_log(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log()[-3000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"{self.name} did not start within {timeout_s} s:\n{self.log()[-3000:]}")

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class Recorder:
    """Everything the demo hears on the control topics, appended from Zenoh callbacks."""

    def __init__(self) -> None:
        self.state: list[tuple] = []  # (stamp_s, t_s, watchdog, *q, *qdot)
        self.truth: list[tuple] = []  # (stamp_s, t_s, *clearance)
        self.truth_pairs: tuple[str, ...] = ()
        self.tel: list[tuple] = []  # (*row, seq, *q, *qdot_cmd)
        self.tel_leg: list[str] = []
        self.tel_pairs: list[tuple] = []
        self.events: list[dict] = []
        self.status: Any = None
        self.status_log: list[tuple] = []  # (stamp_s, state, leg, reason)
        self.lock = threading.Lock()

    def on_state(self, sample: Any) -> None:
        from clearance.proto.control import JointState

        m = JointState.decode(sample.payload.to_bytes())
        self.state.append((m.stamp_s, m.t_s, float(m.watchdog), *m.q, *m.qdot))

    def on_truth(self, sample: Any) -> None:
        from clearance.proto.control import Truth

        m = Truth.decode(sample.payload.to_bytes())
        self.truth_pairs = m.pairs
        self.truth.append((m.stamp_s, m.t_s, *m.clearance_m))

    def on_telemetry(self, sample: Any) -> None:
        from clearance.proto.control import Telemetry

        m = Telemetry.decode(sample.payload.to_bytes())
        self.tel.append((*m.row, float(m.seq), *m.q, *m.qdot_cmd))
        self.tel_leg.append(m.leg)
        self.tel_pairs.append(m.distances_m)

    def on_status(self, sample: Any) -> None:
        from clearance.proto.control import Status

        m = Status.decode(sample.payload.to_bytes())
        if self.status is None or m.state != self.status.state or m.leg != self.status.leg:
            self.status_log.append((m.stamp_s, m.state, m.leg, m.reason))
        self.status = m

    def on_event(self, sample: Any) -> None:
        from clearance.proto.control import Event

        m = Event.decode(sample.payload.to_bytes())
        self.events.append(msgspec.structs.asdict(m) | {"info": dict(m.info)})


@dataclass
class LegRun:
    controller: str
    leg: str
    goal: tuple[float, float, float]
    start: tuple[float, float, float]
    t_start: float
    t_reached: float | None = None
    t_end: float = math.nan
    outcome: str = ""


@dataclass
class Scenario:
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    q_start: tuple[float, ...]
    box_centre_xy_m: tuple[float, float]
    box_size_m: tuple[float, float, float]
    margins: dict = field(default_factory=dict)


def scenario_of(cfg: DemoConfig) -> Scenario:
    import numpy as np

    from clearance.controller.law import solve_tcp_ik
    from clearance.controller.sim.groundtruth import ENVIRONMENT
    from clearance.server.scene import robot_from_scene, scene_table

    table = scene_table(cfg.scene_path)
    model = robot_from_scene(table, "crane")
    a = math.radians(cfg.slew_deg)
    start = (cfg.radius_m * math.cos(a), cfg.radius_m * math.sin(a), cfg.height_m)
    goal = (start[0], -start[1], start[2])
    q0 = solve_tcp_ik(model, start, (model.lower + model.upper) / 2.0)
    env = table.get("clouds", {}).get(ENVIRONMENT, {})
    margins = {f"{p['a']}:{p['b']}": float(p.get("margin_m", 0.1)) for p in table.get("pairs", [])}
    return Scenario(start, goal, tuple(float(x) for x in np.asarray(q0)), tuple(env.get("box_centre_xy_m", (2.4, 0.0))),
                    tuple(env.get("box_size_m", (0.4, 1.2, 1.3))), margins)


def _put_scanned_environment(cfg: DemoConfig, server_ep: str, out: Path) -> None:
    """Scan the scene with the simulated scanner and replace the server's environment cloud.

    The pairs naming "environment" stay; the points are kept in the report
    folder (environment.npy) for the plots.
    """
    import numpy as np

    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig
    from clearance.server.scan.scanner import simulated_environment_cloud
    from clearance.server.scene import load_scene

    t0 = time.monotonic()
    pts = simulated_environment_cloud(load_scene(cfg.scene_path), seed=0)
    np.save(out / "environment.npy", pts)
    with Client.open(TransportConfig.client(server_ep), scene=cfg.scene_name) as c:
        c.put_cloud("environment", pts)
    _say(cfg, f"clearance demo: environment from a simulated scan, {len(pts)} points "
              f"({time.monotonic() - t0:.2f} s), put to the server")


def run_demo(cfg: DemoConfig) -> dict:
    """Run the experiment; returns the metrics (also written to cfg.out_dir/metrics.json)."""
    import zenoh

    from clearance.controller.experiment import report
    from clearance.proto import control
    from clearance.proto.config import TransportConfig, zenoh_config

    out = Path(cfg.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    sc = scenario_of(cfg)
    legs_plan = QUICK_LEGS if cfg.quick else FULL_LEGS
    rt_ok = cfg.realtime != "off" and realtime_permitted()
    if cfg.realtime == "on" and not rt_ok:
        raise RuntimeError("--realtime on: SCHED_FIFO is not permitted here")
    rt = {"server": 20, "sim": 30, "control": 40} if rt_ok else {}
    ports = {k: free_port() for k in ("server", "sim", "control")}
    ep = {k: f"tcp/127.0.0.1:{p}" for k, p in ports.items()}
    py = sys.executable
    scene_args = ["--scene", cfg.scene_path] if cfg.scene_path else []
    name_args = ["--scene-name", cfg.scene_name]
    procs = [
        Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", ep["server"], *name_args, *scene_args],
             out / "logs" / "server.log", realtime_priority=rt.get("server")),
        Proc("sim", [py, "-m", "clearance.controller.sim.simulator", "--listen", ep["sim"], "--connect", ep["server"], *name_args,
                     *scene_args, "--q0", ",".join(repr(x) for x in sc.q_start)],
             out / "logs" / "sim.log", realtime_priority=rt.get("sim")),
        Proc("control", [py, "-m", "clearance.controller.loop", "--listen", ep["control"], "--connect", ep["server"],
                         "--connect", ep["sim"], *name_args, *scene_args, "--record",
                         str(out / "logs" / "control_cycles.npz"), *cfg.extra_control_args],
             out / "logs" / "control.log", realtime_priority=rt.get("control")),
        Proc("probe", [py, "-c", PROBE_CODE, str(out / "logs" / "probe.json")], out / "logs" / "probe.log",
             realtime_priority=rt.get("control")),
    ]
    rec = Recorder()
    session = None
    runs: list[LegRun] = []
    t_run0 = time.monotonic()
    try:
        procs[0].start().wait_for_log("listening on", 60.0)
        if cfg.environment == "scan":
            _put_scanned_environment(cfg, ep["server"], out)
        procs[1].start()
        procs[2].start()
        procs[3].start()
        tc = TransportConfig(listen=(), connect=(ep["server"], ep["sim"], ep["control"]))
        session = zenoh.open(zenoh_config(tc, role="client"))
        key = lambda leaf: control.crane_key(cfg.scene_name, "crane", leaf)  # noqa: E731
        subs = [session.declare_subscriber(key(control.STATE), rec.on_state),
                session.declare_subscriber(key(control.TRUTH), rec.on_truth),
                session.declare_subscriber(key(control.TELEMETRY), rec.on_telemetry),
                session.declare_subscriber(key(control.STATUS), rec.on_status),
                session.declare_subscriber(key(control.EVENTS), rec.on_event)]
        pub_goal = session.declare_publisher(key(control.GOAL))
        deadline = time.monotonic() + 60.0
        while not (rec.state and rec.status is not None and len(rec.tel) > 50 and rec.tel[-1][7] == 1.0):
            for p in procs:
                if not p.alive:
                    raise RuntimeError(f"{p.name} exited with {p.proc.returncode}:\n{p.log()[-3000:]}")
            if time.monotonic() > deadline:
                raise RuntimeError("the simulator and the controller did not come up within 60 s")
            time.sleep(0.05)
        _say(cfg, f"clearance demo: server, simulator and controller up on {', '.join(ep.values())}"
                  f"{' (SCHED_FIFO)' if rt_ok else ''}; report -> {out}")
        if cfg.view_port is not None:
            view = Proc("view", [py, "-m", "clearance.client.view.app", "--connect", ep["server"], "--connect", ep["sim"],
                                 "--connect", ep["control"], *name_args, "--port", str(cfg.view_port)],
                        out / "logs" / "view.log", niceness=10)  # the experiment first: the view takes what is left
            procs.append(view)
            view.start().wait_for_log("clearance view: open", 60.0)
            url = view.log().split("clearance view: open ", 1)[1].split()[0]
            _say(cfg, f"clearance demo: live view on {url}")
            time.sleep(cfg.view_wait_s)
        for mode, leg, target in legs_plan:
            runs.append(_run_leg(cfg, rec, pub_goal, sc, mode, leg, target))
        pub_goal.put(control.Goal((), control.MODE_AVOID, "end").encode())
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
    finally:
        for p in reversed(procs):
            p.stop()
        if session is not None:
            session.close()
    data = report.recording_arrays(rec)
    metrics = report.compute_metrics(data, runs, sc, cfg, rt_ok, time.monotonic() - t_run0)
    try:
        probe = json.loads((out / "logs" / "probe.json").read_text())
    except (OSError, ValueError):
        probe = None
    metrics["run"]["scheduler_probe"] = probe
    metrics["run"]["law"] = cfg.law
    metrics["totals"].update(report.misses_during_stalls(data, runs, (probe or {}).get("stalls_over_2ms")))
    report.save_recording(out / "recording.npz", data)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
    if cfg.plots:
        report.write_plots(out, data, runs, sc, cfg)
    if cfg.comparison != "off":
        from clearance.controller.experiment.comparison import run_comparison
        from clearance.controller.experiment.comparison_report import markdown_tables

        comp = run_comparison(out, quick=cfg.comparison == "quick", plots=cfg.plots,
                              say=(lambda t: _say(cfg, t)))
        metrics["comparison"] = {"file": "comparison.json", "table": "ablation.md", "figure": "modes.png",
                                 "wall_s": comp["wall_s"], "scenarios": comp["scenarios"]}
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
        _say(cfg, markdown_tables(comp))
    _say(cfg, report.summary_table(metrics))
    return metrics


def _json_default(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _say(cfg: DemoConfig, text: str) -> None:
    if cfg.progress:
        print(text, flush=True)


def _run_leg(cfg: DemoConfig, rec: Recorder, pub_goal: Any, sc: Scenario, mode: str, leg: str, target: str, *,
             stall_ends: bool = True, timeout_s: float | None = None) -> LegRun:
    """One leg: the goal sent, then wait for REACHED (and hold), a STALLED state (when stall_ends; a
    leg that may wait for the way to clear goes on) or the timeout."""
    from clearance.proto import control

    goal = sc.goal if target == "goal" else sc.start
    start = sc.start if target == "goal" else sc.goal
    timeout_s = cfg.leg_timeout_s if timeout_s is None else timeout_s
    name = f"{mode}-{leg}"
    run = LegRun(mode, leg, goal, start, time.monotonic())
    pub_goal.put(control.Goal(goal, cfg.law if mode == "avoid" else mode, name).encode())
    last_print = 0.0
    hold_until = None
    tty = sys.stdout.isatty()
    cr = "\r" if tty else ""
    while True:
        now = time.monotonic()
        st = rec.status
        if st is not None and st.leg == name:
            if st.state == control.REACHED and run.t_reached is None:
                run.t_reached = now
                hold_until = now + cfg.hold_s
            elif st.state == control.STALLED and not run.outcome and stall_ends:
                run.outcome = "stalled"
                hold_until = now + cfg.hold_s
        if hold_until is not None and now >= hold_until:
            break
        if now - run.t_start > timeout_s and hold_until is None:
            run.outcome = "timeout"
            break
        if cfg.progress and now - last_print > (0.5 if tty else 5.0):
            last_print = now
            clear = rec.truth[-1][2:] if rec.truth else ()
            dmin = min(clear) if clear else math.nan
            err = st.error_m if st is not None and st.leg == name else math.nan
            misses = st.deadline_misses if st is not None else 0
            stops = st.protective_stops if st is not None else 0
            state = st.state if st is not None else "-"
            sys.stdout.write(f"{cr}  {name:22s} t {now - run.t_start:5.1f} s  {state:15s} "
                             f"goal error {err:6.3f} m  true min clearance {dmin:6.3f} m  deadline misses {misses}  "
                             f"stops {stops}   {'' if tty else chr(10)}")
            sys.stdout.flush()
        time.sleep(0.02)
    run.t_end = time.monotonic()
    run.outcome = run.outcome or ("reached" if run.t_reached is not None else "timeout")
    if cfg.progress:
        dur = (run.t_reached - run.t_start) if run.t_reached else math.nan
        sys.stdout.write(f"{cr}  {name:22s} {run.outcome} in {dur:.1f} s" + " " * (80 if tty else 0) + "\n")
        sys.stdout.flush()
    return run


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="report", help="report folder (default ./report)")
    parser.add_argument("--scene", metavar="SCENE_FILE", default=None,
                        help="scene TOML, or a shipped scene's name (default the paper scene: the crane; iiwa_table: "
                             "the 7-DOF arm at a table, controller/experiment/arm_demo.py)")
    parser.add_argument("--environment", choices=("scan", "grid"), default="scan",
                        help="the server's environment cloud: a simulated laser scan (default) or the scene file's own")
    parser.add_argument("--quick", action="store_true",
                        help="short run for CI: 0.5 s holds, no conventional return leg")
    parser.add_argument("--radius-m", type=float, default=2.5, help="start/goal TCP radius (default 2.5 m)")
    parser.add_argument("--slew-deg", type=float, default=30.0, help="start slew +deg, goal -deg (default 30)")
    parser.add_argument("--height-m", type=float, default=1.0, help="start/goal TCP height (default 1.0 m)")
    parser.add_argument("--hold-s", type=float, default=None, help="hold at each end (default 2 s, quick 0.5 s)")
    parser.add_argument("--leg-timeout-s", type=float, default=45.0, help="give a leg up after this (default 45 s)")
    parser.add_argument("--realtime", choices=("auto", "on", "off"), default="auto",
                        help="SCHED_FIFO priorities for server, simulator and controller (default auto: if permitted)")
    parser.add_argument("--no-plots", action="store_true", help="metrics only")
    parser.add_argument("--strict", action="store_true",
                        help="exit with code 3 when an acceptance criterion fails (default: 0 once the report is written)")
    parser.add_argument("--law", choices=("avoid", "cbf", "paper"), default="avoid",
                        help="law of the avoidance legs (default avoid: the full APF law; see README)")
    parser.add_argument("--comparison", choices=("full", "quick", "off"), default=None,
                        help="the laws side by side in lockstep after the real-time legs: every scenario and the "
                             "ablation (full, the default), three modes on one leg (quick, the default with --quick), off")
    parser.add_argument("--view", action="store_true",
                        help="open the live 3D view in the browser during the legs (`clearance view`; prints the URL)")
    parser.add_argument("--view-port", type=int, default=8080, help="port of the view's page (0: any free one)")
    parser.add_argument("--view-wait-s", type=float, default=0.0,
                        help="with --view: wait this long after printing the URL before the first leg")
    parser.add_argument("--control-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `clearance control` (e.g. --control-arg=--gain=k_v=1.0)")


def run(args: argparse.Namespace) -> int:
    hold = args.hold_s if args.hold_s is not None else (0.5 if args.quick else 2.0)
    cfg = DemoConfig(out_dir=args.out, scene_path=args.scene, environment=args.environment, radius_m=args.radius_m, slew_deg=args.slew_deg,
                     height_m=args.height_m, hold_s=hold, leg_timeout_s=args.leg_timeout_s, quick=args.quick,
                     realtime=args.realtime, plots=not args.no_plots, extra_control_args=tuple(args.control_arg),
                     law=args.law, comparison=args.comparison or ("quick" if args.quick else "full"),
                     view_port=args.view_port if args.view else None, view_wait_s=args.view_wait_s)
    try:
        from clearance.controller.experiment.arm_demo import is_arm_scene, run_arm_demo

        metrics = run_arm_demo(cfg) if is_arm_scene(cfg.scene_path) else run_demo(cfg)
    except RuntimeError as exc:
        print(f"clearance demo: {exc}", file=sys.stderr)
        return 1
    return 3 if args.strict and not metrics["acceptance"]["pass"] else 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance demo", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
