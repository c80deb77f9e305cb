"""The crane's demo: the paper's experiment end to end (server, simulator, controller) with a report.

Starts `clearance serve`, `clearance sim` and `clearance control` as
subprocesses on loopback (free ports, explicit endpoints, multicast scouting
off), with the two scheduler probes beside them, then drives the legs: from
the start left of the obstacle to the goal on its other side and back with
avoidance, then the same with the conventional controller (no avoidance). It
records the simulator's joint states and ground truth and the controller's
per-cycle telemetry over Zenoh, and writes a report folder: report.md (the
legs, the acceptance, the pictures), metrics.json, PNG plots, the raw
recording and the processes' logs. With ``--view`` it also starts `clearance
view` beside them and prints its URL, so the legs can be watched live in a
browser.

Scenario (documented choice): the TCP starts at r = 2.5 m, slew +30 deg,
z = 1.0 m and the goal is its mirror image at -30 deg. The straight chord runs
at x = 2.165 m; with the grabber's 0.2 m half-length the conventional
controller cuts 0.17 m into the box's front face (x = 2.2 m), while start and
goal stay 0.4 m clear of the box. (control.md's +-40 deg at r = 2.4 m would
give a chord at x = 1.84 m that misses the box.)
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clearance.controller.experiment import report
from clearance.controller.experiment.base.config import DemoConfig, say
from clearance.controller.experiment.base.legs import LegRun, run_leg
from clearance.controller.experiment.base.processes import (
    Proc,
    free_port,
    read_probes,
    realtime_priorities,
    start_probes,
)
from clearance.controller.experiment.base.recording import Recorder, recording_arrays, save_recording, subscribe
from clearance.controller.experiment.base.summary import write_metrics
from clearance.controller.experiment.base.trap import TRAP_PLAN_ARGS

#: The legs: (controller role, leg name, "goal" | "start"); the "avoid" legs run DemoConfig.law.
FULL_LEGS = (("avoid", "forward", "goal"), ("avoid", "return", "start"),
             ("conventional", "forward", "goal"), ("conventional", "return", "start"))
QUICK_LEGS = FULL_LEGS[:3]


@dataclass
class Scenario:
    """The crane's legs' ends (TCP, world frame, m), the joints at the start, the box, the pairs' margins."""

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
        c.put_cloud("environment", pts, speed_bound_m_s=0.0)  # a survey of a static site: nothing in it moves
    say(cfg, f"clearance demo: environment from a simulated scan, {len(pts)} points "
             f"({time.monotonic() - t0:.2f} s), put to the server")


class _Rig:
    """The crane demo's processes: server, simulator, controller and the probes (and the view with --view)."""

    def __init__(self, cfg: DemoConfig, sc: Scenario, out: Path, rt: dict) -> None:
        self.cfg, self.out, self.rt = cfg, out, rt
        self.ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "sim", "control")}
        py, logs = sys.executable, out / "logs"
        scene = ["--scene-name", cfg.scene_name, *(["--scene", cfg.scene_path] if cfg.scene_path else [])]
        self.server = Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", self.ep["server"],
                                      *scene],
                           logs / "server.log", realtime_priority=rt.get("server"))
        self.sim = Proc("sim", [py, "-m", "clearance.controller.sim.simulator", "--listen", self.ep["sim"],
                                "--connect", self.ep["server"], *scene, "--q0", ",".join(repr(x) for x in sc.q_start)],
                        logs / "sim.log", realtime_priority=rt.get("sim"))
        self.control = Proc("control", [py, "-m", "clearance.controller.loop", "--listen", self.ep["control"],
                                        "--connect", self.ep["server"], "--connect", self.ep["sim"], *scene,
                                        "--record", str(logs / "control_cycles.npz"), *TRAP_PLAN_ARGS,
                                        *cfg.extra_control_args],
                            logs / "control.log", realtime_priority=rt.get("control"))
        self.procs: list[Proc] = [self.server]

    def start(self) -> None:
        """The server, its environment (a simulated scan with --environment scan), the simulator, the controller,
        the probes."""
        self.server.start().wait_for_log("listening on", 60.0)
        if self.cfg.environment == "scan":
            _put_scanned_environment(self.cfg, self.ep["server"], self.out)
        self.procs += [self.sim.start(), self.control.start()]
        self.procs += start_probes(self.out / "logs", sys.executable, self.rt)

    def wait_until_up(self, rec: Recorder, timeout_s: float = 60.0) -> None:
        """Until the simulator's states and the controller's fresh answers come (RuntimeError naming a process
        that exited, or the timeout)."""
        deadline = time.monotonic() + timeout_s
        while not (rec.state and rec.status is not None and len(rec.tel) > 50 and rec.tel[-1][7] == 1.0):
            for p in self.procs:
                p.check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError(f"the simulator and the controller did not come up within {timeout_s:.0f} s")
            time.sleep(0.05)

    def start_view(self) -> str:
        """`clearance view` beside the experiment, at a lower priority; returns its URL."""
        connect = [a for e in self.ep.values() for a in ("--connect", e)]
        view = Proc("view", [sys.executable, "-m", "clearance.client.view.app", *connect,
                             "--scene-name", self.cfg.scene_name, "--port", str(self.cfg.view_port)],
                    self.out / "logs" / "view.log", niceness=10)  # the experiment first: the view takes what is left
        self.procs.append(view)
        view.start().wait_for_log("clearance view: open", 60.0)
        return view.log().split("clearance view: open ", 1)[1].split()[0]

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            p.stop()


def run_demo(cfg: DemoConfig) -> dict:
    """Run the experiment; returns the metrics (also written to cfg.out_dir/metrics.json, with report.md,
    recording.npz and the pictures)."""
    out = Path(cfg.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    t_run0, load0 = time.monotonic(), os.getloadavg()
    sc = scenario_of(cfg)
    rt = realtime_priorities(cfg.realtime)
    rig = _Rig(cfg, sc, out, rt)
    rec = Recorder()
    runs: list[LegRun] = []
    try:
        _run_legs(cfg, rig, rec, sc, runs)
    finally:
        rig.stop_all()
    metrics = _finish(cfg, out, rec, runs, sc, bool(rt), t_run0, load0)
    if cfg.comparison != "off":
        _comparison(cfg, out, metrics)
    say(cfg, report.summary_table(metrics))
    return metrics


def _run_legs(cfg: DemoConfig, rig: _Rig, rec: Recorder, sc: Scenario, runs: list[LegRun]) -> None:
    """The processes up, the recorder subscribed, the view (with --view), then the legs, each appended to runs."""
    import zenoh

    from clearance.proto import control
    from clearance.proto.config import TransportConfig, zenoh_config

    rig.start()
    session = zenoh.open(zenoh_config(TransportConfig(listen=(), connect=tuple(rig.ep.values())), role="client"))
    try:
        subs, pub_goal = subscribe(session, lambda leaf: control.crane_key(cfg.scene_name, "crane", leaf), rec)
        rig.wait_until_up(rec)
        say(cfg, f"clearance demo: server, simulator and controller up on {', '.join(rig.ep.values())}"
                 f"{' (SCHED_FIFO)' if rig.rt else ''}; report -> {rig.out}")
        if cfg.view_port is not None:
            say(cfg, f"clearance demo: live view on {rig.start_view()}")
            time.sleep(cfg.view_wait_s)
        for mode, leg, target in (QUICK_LEGS if cfg.quick else FULL_LEGS):
            runs.append(run_leg(cfg, rec, pub_goal, sc, mode, leg, target))
        # the trap last, from where the last leg ended to the other side of the wall
        runs.append(_trap_leg(cfg, rig.ep["server"], rec, pub_goal, sc, "start" if runs[-1].goal == sc.goal else "goal"))
        pub_goal.put(control.Goal((), control.MODE_AVOID, "end").encode())
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
    finally:
        session.close()


def _trap_leg(cfg: DemoConfig, ep: str, rec: Recorder, pub_goal: Any, sc: Scenario, target: str) -> LegRun:
    """The trap leg: the wall and the ground put as clouds (paired with the crane's links), the server's plan
    worker started, the goal planned for before the law moves (cbf on the plan's via points), the clouds deleted
    after. The run's warm_up_s: the plan worker's start-up."""
    from clearance.client.client import Client
    from clearance.controller.experiment.base.trap import TRAP, TRAP_FALLBACK, TRAP_LAW, warm_plan_lane
    from clearance.controller.experiment.motion_scenarios import Mover
    from clearance.controller.experiment.report import TRAP_LINKS, TRAP_OBSTACLES, TRAP_SPACING_M
    from clearance.proto.config import TransportConfig

    margin_m = sc.margins.get("grabber:environment", 0.1)
    with Client.open(TransportConfig.client(ep), scene=cfg.scene_name) as c:
        for name, centre, size in TRAP_OBSTACLES:
            m = Mover(name, size, centre)
            c.put_cloud(name, m.points_local(TRAP_SPACING_M[name]) + m.centre_at(0.0), speed_bound_m_s=0.0,
                        pairs=[(link, name, margin_m) for link in TRAP_LINKS])
        warm_s = warm_plan_lane(c, "crane", sc.q_start)
    say(cfg, f"clearance demo: trap wall and ground put; the server's plan worker started in {warm_s:.1f} s")
    try:
        run = run_leg(cfg, rec, pub_goal, sc, TRAP, "forward" if target == "goal" else "return", target,
                      law=TRAP_LAW, fallback=TRAP_FALLBACK, timeout_s=cfg.leg_timeout_s + 30.0)
        run.warm_up_s = warm_s
        return run
    finally:
        with Client.open(TransportConfig.client(ep), scene=cfg.scene_name) as c:
            for name, _, _ in TRAP_OBSTACLES:
                c.delete_cloud(name)


def _finish(cfg: DemoConfig, out: Path, rec: Recorder, runs: list[LegRun], sc: Scenario, realtime: bool,
            t_run0: float, load0: tuple[float, ...]) -> dict:
    """The metrics from the recording; metrics.json, recording.npz, the pictures and report.md written."""
    data = recording_arrays(rec)
    metrics = report.compute_metrics(data, runs, sc, cfg, realtime, time.monotonic() - t_run0,
                                     probes=read_probes(out / "logs"), load_at_start=load0)
    save_recording(out / "recording.npz", data)
    write_metrics(out, metrics)
    if cfg.plots:
        report.write_plots(out, data, runs, sc, cfg, metrics)
    report.write_page(out, metrics)
    return metrics


def _comparison(cfg: DemoConfig, out: Path, metrics: dict) -> None:
    """The laws side by side in lockstep (experiment.comparison) after the real-time legs; its files linked from
    metrics.json and report.md."""
    from clearance.controller.experiment.comparison import run_comparison
    from clearance.controller.experiment.comparison_report import markdown_tables

    comp = run_comparison(out, quick=cfg.comparison == "quick", plots=cfg.plots, say=(lambda t: say(cfg, t)))
    metrics["comparison"] = {"file": "comparison.json", "table": "ablation.md", "figure": "modes.png",
                             "wall_s": comp["wall_s"], "scenarios": comp["scenarios"]}
    write_metrics(out, metrics)
    report.write_page(out, metrics)
    say(cfg, markdown_tables(comp))
