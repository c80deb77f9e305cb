"""`clearance demo --scene <arm scene>`: the paper's experiment on a redundant URDF arm, end to end, with a report.

The scene (``server/scenes/iiwa_table.toml``: a 7-DOF arm at a table, a box on
it, a post) names the robot and the runs in its ``[demo]`` table. Every run is
real processes on loopback: `clearance serve`, `clearance sim --robot <arm>`
(velocity drives with a lag, the URDF's true collision shapes as ground truth),
`clearance control --robot <arm>` (the same law and loop as the crane's) and the
demo, which records everything over Zenoh:

1. **main**: the TCP from the start, left of the box, to the goal on its other
   side and back, with avoidance; then the same conventionally (no avoidance:
   it hits the box);
2. **elbow**: a pole is put beside the path the elbow takes while the TCP moves
   along a clear line (``[demo.elbow]``): conventionally the elbow hits it; with
   avoidance the null-space term moves the elbow away and the TCP path stays
   the conventional one (within 5 mm). Both runs start from the same joints (a
   fresh simulator and controller each);
3. **moving**: while the arm goes from the start to the goal, a second process
   (controller.experiment.intruder) puts a box's cloud at 10 Hz that slides into
   the arm's way, stays, and leaves: the arm keeps clear, waits or goes round,
   and reaches the goal once the way is clear;
4. **trap** (a scene with ``[demo.trap]``): a wall put across the way between the start and the goal, where
   the law alone stalls; the goal is planned for before the law moves (the server's plan, followed as TCP via
   points by the cbf law): the arm reaches the goal over or round the wall.

The pole, the moving box and the trap's wall are clouds put at run time, so the simulator does
not know them: their ground truth is computed afterwards from the recorded
joints and their true geometry (the intruder's position is a function of time).

The server reads the arm's scene file itself (its URDF robot: link clouds of
frames ``<robot>.<link>``, the generated pairs, the world solids); before the
runs the demo checks that it holds the very clouds (sha256) and pairs of the
controller's model. The controller sends the link poses of its own model.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from clearance.controller.experiment.arm_plan import (
    ELBOW_TCP_DEVIATION_M,
    INTRUDER,
    POLE,
    TRAP_WALL,
    ArmPlan,
    plan_of,
)
from clearance.controller.experiment.base.config import DemoConfig, say
from clearance.controller.experiment.base.legs import Ends, LegRun, run_leg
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

__all__ = ["ELBOW_TCP_DEVIATION_M", "INTRUDER", "POLE", "ArmPlan", "check_server_model", "is_arm_scene", "plan_of",
           "run_arm_demo"]


def check_server_model(setup: Any, ep: str, link_clouds: dict) -> None:
    """Check that the server holds the controller's model: every link cloud (frame <robot>.<link>)
    and world cloud with the very points the controller samples (sha256), every monitored pair at the
    controller's margin, computed at least out to the law's influence distance for it. Raises
    RuntimeError naming what differs (a controller whose model disagrees with the server's must not start)."""
    import hashlib

    from clearance.client.client import Client
    from clearance.controller.arm_scene import world_clouds
    from clearance.controller.law import arm_gains, pair_influence_m
    from clearance.controller.trust import short_ranges
    from clearance.proto.config import TransportConfig

    def digest(pts: np.ndarray) -> str:
        return hashlib.sha256(np.ascontiguousarray(pts, dtype="<f8").tobytes()).hexdigest()

    with Client.open(TransportConfig.client(ep), scene=setup.scene_name) as c:
        c.wait_for_server(30.0)
        objects = c.objects()
    held = {o.name: o for o in objects.clouds}
    want = {n: (cl.frame, digest(cl.points_link)) for n, cl in link_clouds.items()}
    want.update({n: ("world", digest(p)) for n, p in world_clouds(setup).items()})
    wrong = [n for n, (frame, sha) in want.items() if n not in held or (held[n].frame, held[n].sha256) != (frame, sha)]
    have = {frozenset((p.a, p.b)): p.margin_m for p in objects.pairs}
    missing = [(a, b) for a, b, m in setup.pairs if abs(have.get(frozenset((a, b)), -1.0) - m) > 1e-12]
    if wrong or missing:
        raise RuntimeError(f"the server's model of the scene differs from the controller's: clouds {wrong}, "
                           f"pairs missing or at another margin {missing}")
    # every pair computed at least out to the law's influence distance for it (else every answer is a stop)
    g = arm_gains(setup)
    short = short_ranges(objects, [(a, b) for a, b, _ in setup.pairs],
                         lambda a, b: pair_influence_m(g, setup.kin.links, a, b))
    if short:
        raise RuntimeError(f"the server computes {len(short)} pair(s) less far than the law's influence distance "
                           f"(the controller would stop at every answer): {'; '.join(short)}")


class _Rig:
    """The processes of the demo: the server and the probes for the whole demo, a simulator and a
    controller per run (each run starts from the joints it asks for)."""

    def __init__(self, cfg: DemoConfig, setup: Any, plan: ArmPlan, out: Path, rt: dict) -> None:
        self.cfg, self.setup, self.plan, self.out, self.rt = cfg, setup, plan, out, rt
        self.ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "demo")}
        self.procs: list[Proc] = []
        self.run_procs: list[Proc] = []
        self.k = 0

    def start_server(self, scene: Path) -> None:
        py = sys.executable
        p = Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", self.ep["server"], "--scene",
                            str(scene), "--scene-name", self.setup.scene_name], self.out / "logs" / "server.log",
                 realtime_priority=self.rt.get("server"))
        self.procs.append(p.start())
        p.wait_for_log("listening on", 60.0)
        # the scheduler probes at the controller's and the server's priority: a late cycle waiting on a server
        # held off the CPU is told from one the controller's own work made late (base.late_cycles)
        self.procs += start_probes(self.out / "logs", py, self.rt)

    def start_run(self, name: str, q0: tuple[float, ...], rec: Recorder) -> None:
        """A fresh simulator at q0 and a controller, up and answering."""
        py, s = sys.executable, self.setup
        self.k += 1
        eps = {r: f"tcp/127.0.0.1:{free_port()}" for r in ("sim", "control")}
        common = ["--scene", s.scene_path, "--scene-name", s.scene_name, "--robot", s.robot]
        sim = Proc(f"sim-{name}", [py, "-m", "clearance.controller.sim.simulator", "--listen", eps["sim"], "--connect",
                                   self.ep["server"], "--connect", self.ep["demo"], *common,
                                   "--q0", ",".join(repr(x) for x in q0)],
                   self.out / "logs" / f"sim_{self.k}_{name}.log", realtime_priority=self.rt.get("sim"))
        ctl = Proc(f"control-{name}", [py, "-m", "clearance.controller.loop", "--listen", eps["control"],
                                       "--connect", self.ep["server"], "--connect", eps["sim"],
                                       "--connect", self.ep["demo"], *common,
                                       "--record", str(self.out / "logs" / f"control_cycles_{self.k}_{name}.npz"),
                                       *TRAP_PLAN_ARGS, *self.cfg.extra_control_args],
                   self.out / "logs" / f"control_{self.k}_{name}.log", realtime_priority=self.rt.get("control"))
        self.run_procs = [sim.start(), ctl.start()]
        n0 = len(rec.tel)
        deadline = time.monotonic() + 90.0
        while not (len(rec.tel) > n0 + 50 and rec.tel[-1][7] == 1.0 and rec.state):
            for p in self.run_procs + self.procs:
                p.check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError(f"run {name}: the simulator and the controller did not come up within 90 s")
            time.sleep(0.05)

    def stop_run(self) -> None:
        for p in reversed(self.run_procs):  # the controller first: it leaves the arm with a stop command
            p.stop()
        self.run_procs = []

    def stop_all(self) -> None:
        self.stop_run()
        for p in reversed(self.procs):
            p.stop()


def run_arm_demo(cfg: DemoConfig) -> dict:
    """Run the arm scene's experiment; returns the metrics (also written to cfg.out_dir/metrics.json, with
    report.md, recording.npz and the pictures)."""
    import os

    from clearance.controller.arm_scene import load_arm, resolve_scene
    from clearance.server.scene import scene_table

    t_run0, load0 = time.monotonic(), os.getloadavg()
    if cfg.view_port is not None:
        say(cfg, "clearance demo: --view shows the crane's demo; the arm's runs go without it (not yet supported)")
    scene_path = resolve_scene(cfg.scene_path)
    table = scene_table(scene_path)
    setup = load_arm(table, table.get("demo", {}).get("robot"), scene_path)
    plan = plan_of(setup, table)
    out = Path(cfg.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    rt = realtime_priorities(cfg.realtime)
    rig = _Rig(cfg, setup, plan, out, rt)
    rec = Recorder()
    runs: list[LegRun] = []
    try:
        intruder_log = _run_all(cfg, rig, rec, runs)
    finally:
        rig.stop_all()
    return _finish(cfg, out, rec, runs, setup, plan, bool(rt), t_run0, load0, intruder_log)


def _run_all(cfg: DemoConfig, rig: _Rig, rec: Recorder, runs: list[LegRun]) -> dict:
    """The server up and checked, then the three runs (main, elbow, moving), each leg appended to runs as it
    ends; returns the intruder's log."""
    import zenoh

    from clearance.controller.arm_scene import link_clouds, world_clouds
    from clearance.proto import control
    from clearance.proto.config import TransportConfig, zenoh_config

    setup, out = rig.setup, rig.out
    rig.start_server(Path(setup.scene_path))
    clouds = link_clouds(setup)
    check_server_model(setup, rig.ep["server"], clouds)
    for name, pts in world_clouds(setup).items():  # for the pictures (the server holds the same, sha256-checked)
        np.save(out / f"world_{name}.npy", pts)
    say(cfg, f"clearance demo: server up on {rig.ep['server']} with {len(clouds)} link clouds of {setup.robot!r} and "
             f"{len(setup.pairs)} pairs{' (SCHED_FIFO)' if rig.rt else ''}; report -> {out}")
    tc = TransportConfig(listen=(rig.ep["demo"],), connect=(rig.ep["server"],))
    session = zenoh.open(zenoh_config(tc, role="client"))
    try:
        subs, pub_goal = subscribe(session, lambda leaf: control.crane_key(setup.scene_name, setup.robot, leaf), rec)
        _main_run(cfg, rig, rec, pub_goal, runs)
        _elbow_run(cfg, rig, rec, pub_goal, runs)
        intruder_log = _moving_run(cfg, rig, rec, pub_goal, runs)
        if rig.plan.trap_wall is not None:
            _trap_run(cfg, rig, rec, pub_goal, runs)
        pub_goal.put(control.Goal((), control.MODE_AVOID, "end").encode())
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    return intruder_log


def _main_run(cfg: DemoConfig, rig: _Rig, rec: Recorder, pub_goal: Any, runs: list[LegRun]) -> None:
    """1. main: forward and back with avoidance, then conventionally (no conventional return with --quick)."""
    plan = rig.plan
    main = Ends(plan.start, plan.goal)
    rig.start_run("main", plan.q_start, rec)
    legs = [("avoid", "forward", "goal"), ("avoid", "return", "start"), ("conventional", "forward", "goal")]
    if not cfg.quick:
        legs.append(("conventional", "return", "start"))
    for mode, leg, target in legs:
        runs.append(run_leg(cfg, rec, pub_goal, main, mode, leg, target))
    rig.stop_run()


def _elbow_run(cfg: DemoConfig, rig: _Rig, rec: Recorder, pub_goal: Any, runs: list[LegRun]) -> None:
    """2. elbow: the pole beside the elbow's path; conventional and avoidance from the same joints."""
    setup, plan = rig.setup, rig.plan
    _put_extra(setup, rig.ep["server"], POLE, plan.pole, list(setup.moving_links), plan.margin_m)
    elbow = Ends(plan.elbow_start, plan.elbow_goal)
    for mode in ("conventional", "avoid"):
        rig.start_run(f"elbow-{mode}", plan.q_elbow, rec)
        runs.append(run_leg(cfg, rec, pub_goal, elbow, mode, "elbow", "goal"))
        rig.stop_run()
    _delete(setup, rig.ep["server"], POLE)


def _moving_run(cfg: DemoConfig, rig: _Rig, rec: Recorder, pub_goal: Any, runs: list[LegRun]) -> dict:
    """3. moving: the intruder slides into the way while the arm moves; returns the intruder's log."""
    setup, plan = rig.setup, rig.plan
    rig.start_run("moving", plan.q_start, rec)
    intruder = _intruder_proc(setup, plan, rig, list(setup.moving_links))
    rig.run_procs.append(intruder.start())  # stopped with the run, also when the leg fails
    intruder.wait_for_log("intruder: start", 30.0)
    runs.append(run_leg(cfg, rec, pub_goal, Ends(plan.start, plan.goal), "avoid", "moving", "goal", stall_ends=False,
                        timeout_s=plan.moving.duration_s + cfg.leg_timeout_s))
    intruder.stop()
    log = json.loads((rig.out / "logs" / "intruder.json").read_text())
    rig.stop_run()
    return log


def _trap_run(cfg: DemoConfig, rig: _Rig, rec: Recorder, pub_goal: Any, runs: list[LegRun]) -> None:
    """4. trap: the wall put between start and goal, the server's plan worker started, the goal planned for
    before the law moves (cbf on the plan's via points), the wall deleted after."""
    from clearance.client.client import Client
    from clearance.controller.experiment.base.trap import TRAP, TRAP_FALLBACK, TRAP_LAW, warm_plan_lane
    from clearance.proto.config import TransportConfig

    setup, plan = rig.setup, rig.plan
    _put_extra(setup, rig.ep["server"], TRAP_WALL, plan.trap_wall, list(setup.moving_links), plan.margin_m)
    with Client.open(TransportConfig.client(rig.ep["server"]), scene=setup.scene_name) as c:
        warm_s = warm_plan_lane(c, setup.robot, plan.q_start)
    say(cfg, f"clearance demo: trap wall put; the server's plan worker started in {warm_s:.1f} s")
    try:
        rig.start_run(TRAP, plan.q_start, rec)
        run = run_leg(cfg, rec, pub_goal, Ends(plan.start, plan.goal), TRAP, "forward", "goal", law=TRAP_LAW,
                      fallback=TRAP_FALLBACK)
        run.warm_up_s = warm_s
        runs.append(run)
        rig.stop_run()
    finally:
        _delete(setup, rig.ep["server"], TRAP_WALL)


def _finish(cfg: DemoConfig, out: Path, rec: Recorder, runs: list[LegRun], setup: Any, plan: ArmPlan,
            realtime: bool, t_run0: float, load0: tuple[float, ...], intruder_log: dict | None) -> dict:
    """The metrics from the recording; metrics.json, recording.npz, the pictures and report.md written."""
    from clearance.controller.experiment import arm_report

    data = recording_arrays(rec)
    probes = read_probes(out / "logs")
    metrics = arm_report.compute_arm_metrics(data, runs, setup, plan, cfg, realtime, time.monotonic() - t_run0,
                                             intruder_log=intruder_log, probe=probes["probe"],
                                             probe_server=probes["probe_server"], load_at_start=load0)
    save_recording(out / "recording.npz", data)
    write_metrics(out, metrics)
    if cfg.plots:
        arm_report.write_arm_plots(out, data, runs, setup, plan, metrics)
    arm_report.write_page(out, metrics)
    say(cfg, arm_report.summary_table(metrics))
    return metrics


def _put_extra(setup: Any, ep: str, name: str, solid: Any, links: list[str], margin_m: float) -> None:
    """A run-time world cloud (the pole) with every link paired with it."""
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig
    from clearance.server.model.solids import solids_cloud

    with Client.open(TransportConfig.client(ep), scene=setup.scene_name) as c:
        c.put_cloud(name, solids_cloud([solid], 0.015), pairs=[(link, name, margin_m) for link in links])


def _delete(setup: Any, ep: str, name: str) -> None:
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig

    with Client.open(TransportConfig.client(ep), scene=setup.scene_name) as c:
        c.delete_cloud(name)


def _intruder_proc(setup: Any, plan: ArmPlan, rig: _Rig, links: list[str]) -> Proc:
    from dataclasses import asdict

    spec = json.dumps(asdict(plan.moving))
    return Proc("intruder", [sys.executable, "-m", "clearance.controller.experiment.intruder",
                             "--connect", rig.ep["server"],
                             "--scene-name", setup.scene_name, "--name", INTRUDER, "--spec", spec,
                             "--pairs", ",".join(links), "--margin-m", repr(plan.margin_m),
                             "--log", str(rig.out / "logs" / "intruder.json")],
                rig.out / "logs" / "intruder.log")


def is_arm_scene(scene: str | None) -> bool:
    """True when ``scene`` (a path or a shipped scene's name) has a [demo] table naming a URDF robot."""
    if not scene:
        return False
    from clearance.controller.arm_scene import is_urdf_robot, resolve_scene
    from clearance.server.scene import scene_table

    table = scene_table(resolve_scene(scene))
    robot = table.get("demo", {}).get("robot")
    return isinstance(robot, str) and is_urdf_robot(table, robot)

