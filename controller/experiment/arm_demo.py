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
   and reaches the goal once the way is clear.

The pole and the moving box are clouds put at run time, so the simulator does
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clearance.controller.experiment.demo import (
    PROBE_CODE,
    DemoConfig,
    LegRun,
    Proc,
    Recorder,
    _json_default,
    _run_leg,
    _say,
)
from clearance.controller.experiment.intruder import Intrusion
from clearance.proto.lifecycle import free_port, realtime_permitted

#: The elbow run's acceptance: the TCP path with avoidance stays within this of the conventional one.
ELBOW_TCP_DEVIATION_M = 0.005
POLE = "pole"
INTRUDER = "intruder"


@dataclass(frozen=True)
class ArmPlan:
    """The runs of an arm scene's ``[demo]`` table (world frame, metres).

    start, goal : the main legs' TCP ends; q_start : the joints at the start.
    elbow_start, elbow_goal, pole : the elbow run (pole: a server.model.solids.Solid).
    moving : the Intrusion of the moving-obstacle run. margin_m : the safety distance of
    the run-time clouds' pairs (the scene's environment margin).
    """

    robot: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    q_start: tuple[float, ...]
    elbow_start: tuple[float, float, float]
    elbow_goal: tuple[float, float, float]
    q_elbow: tuple[float, ...]
    pole: Any
    moving: Intrusion
    margin_m: float
    margins: dict = field(default_factory=dict)


def plan_of(setup: Any, table: dict) -> ArmPlan:
    """The ArmPlan of a scene (its [demo] table); InvalidInput naming the field."""
    from clearance.controller.law import arm_gains, solve_tcp_ik
    from clearance.server.model import tables
    from clearance.server.model.solids import parse_solids

    d = table.get("demo", {})
    w = "demo"
    kin = setup.kin
    start = tables.vector(d, "start_m", w, 3)
    goal = tables.vector(d, "goal_m", w, 3)
    for p, what in ((start, "start_m"), (goal, "goal_m")):
        kin.check_goal(p)
    e = d.get("elbow", {})
    e_start = tables.vector(e, "start_m", f"{w}.elbow", 3)
    e_goal = tables.vector(e, "goal_m", f"{w}.elbow", 3)
    pole = parse_solids([e.get("pole")], f"{w}.elbow.pole")[0]
    moving = Intrusion.from_table(d.get("moving", {}))
    g = arm_gains(setup)  # checked: refused here when the scene's ranges fall short of the law's
    centre = kin.q_centre if kin.q_centre is not None else (kin.lower + kin.upper) / 2.0
    q0 = solve_tcp_ik(kin, start, centre, g)
    qe = solve_tcp_ik(kin, e_start, centre, g)
    env_m = setup.env_margin_m
    margins = {f"{a}:{b}": m for a, b, m in setup.pairs}
    return ArmPlan(setup.robot, start, goal, tuple(q0.tolist()), e_start, e_goal, tuple(qe.tolist()), pole, moving,  # type: ignore[arg-type]
                   env_m, margins)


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
    """The processes of the demo: the server and the probe for the whole demo, a simulator and a
    controller per run (each run starts from the joints it asks for)."""

    def __init__(self, cfg: DemoConfig, setup: Any, plan: ArmPlan, out: Path, rt: dict) -> None:
        self.cfg, self.setup, self.plan, self.out, self.rt = cfg, setup, plan, out, rt
        self.ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "demo")}
        self.procs: list[Proc] = []
        self.run_procs: list[Proc] = []
        self.k = 0

    def start_server(self, scene: Path) -> None:
        py = sys.executable
        p = Proc("server", [py, "-m", "clearance.server.service.daemon", "--listen", self.ep["server"], "--scene", str(scene),
                            "--scene-name", self.setup.scene_name], self.out / "logs" / "server.log",
                 realtime_priority=self.rt.get("server"))
        self.procs.append(p.start())
        p.wait_for_log("listening on", 60.0)
        # two scheduler probes: at the controller's priority (as the crane's demo) and at the server's, so that a
        # late cycle waiting on a server held off the CPU is told from one the controller's own work made late
        for name, prio in (("probe", self.rt.get("control")), ("probe_server", self.rt.get("server"))):
            probe = Proc(name, [py, "-c", PROBE_CODE, str(self.out / "logs" / f"{name}.json")], self.out / "logs" / f"{name}.log",
                         realtime_priority=prio)
            self.procs.append(probe.start())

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
        ctl = Proc(f"control-{name}", [py, "-m", "clearance.controller.loop", "--listen", eps["control"], "--connect",
                                       self.ep["server"], "--connect", eps["sim"], "--connect", self.ep["demo"], *common,
                                       "--record", str(self.out / "logs" / f"control_cycles_{self.k}_{name}.npz"),
                                       *self.cfg.extra_control_args],
                   self.out / "logs" / f"control_{self.k}_{name}.log", realtime_priority=self.rt.get("control"))
        self.run_procs = [sim.start(), ctl.start()]
        n0 = len(rec.tel)
        deadline = time.monotonic() + 90.0
        while not (len(rec.tel) > n0 + 50 and rec.tel[-1][7] == 1.0 and rec.state):
            for p in self.run_procs + self.procs:
                if not p.alive:
                    raise RuntimeError(f"{p.name} exited with {p.proc.returncode}:\n{p.log()[-3000:]}")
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
    """Run the arm scene's experiment; returns the metrics (also written to cfg.out_dir/metrics.json)."""
    import zenoh

    from clearance.controller.arm_scene import link_clouds, load_arm, resolve_scene
    from clearance.controller.experiment import arm_report
    from clearance.proto import control
    from clearance.proto.config import TransportConfig, zenoh_config
    from clearance.server.scene import scene_table

    t_run0 = time.monotonic()
    if cfg.view_port is not None:
        _say(cfg, "clearance demo: --view shows the crane's demo; the arm's runs go without it (not yet supported)")
    scene_path = resolve_scene(cfg.scene_path)
    table = scene_table(scene_path)
    robot = table.get("demo", {}).get("robot")
    setup = load_arm(table, robot, scene_path)
    plan = plan_of(setup, table)
    out = Path(cfg.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    rt_ok = cfg.realtime != "off" and realtime_permitted()
    if cfg.realtime == "on" and not rt_ok:
        raise RuntimeError("--realtime on: SCHED_FIFO is not permitted here")
    rt = {"server": 20, "sim": 30, "control": 40} if rt_ok else {}
    rig = _Rig(cfg, setup, plan, out, rt)
    rec = Recorder()
    session = None
    runs: list[LegRun] = []
    intruder_log: dict | None = None
    links = list(setup.moving_links)
    try:
        rig.start_server(Path(setup.scene_path))
        clouds = link_clouds(setup)
        check_server_model(setup, rig.ep["server"], clouds)
        _say(cfg, f"clearance demo: server up on {rig.ep['server']} with {len(clouds)} link clouds of {robot!r} and "
                  f"{len(setup.pairs)} pairs{' (SCHED_FIFO)' if rt_ok else ''}; report -> {out}")
        tc = TransportConfig(listen=(rig.ep["demo"],), connect=(rig.ep["server"],))
        session = zenoh.open(zenoh_config(tc, role="client"))
        key = lambda leaf: control.crane_key(setup.scene_name, robot, leaf)  # noqa: E731
        subs = [session.declare_subscriber(key(control.STATE), rec.on_state),
                session.declare_subscriber(key(control.TRUTH), rec.on_truth),
                session.declare_subscriber(key(control.TELEMETRY), rec.on_telemetry),
                session.declare_subscriber(key(control.STATUS), rec.on_status),
                session.declare_subscriber(key(control.EVENTS), rec.on_event)]
        pub_goal = session.declare_publisher(key(control.GOAL))
        main = _Ends(plan.start, plan.goal)
        # 1. main: forward and back with avoidance, then conventionally
        rig.start_run("main", plan.q_start, rec)
        legs = [("avoid", "forward", "goal"), ("avoid", "return", "start"), ("conventional", "forward", "goal")]
        if not cfg.quick:
            legs.append(("conventional", "return", "start"))
        for mode, leg, target in legs:
            runs.append(_run_leg(cfg, rec, pub_goal, main, mode, leg, target))
        rig.stop_run()
        # 2. elbow: the pole beside the elbow's path; conventional and avoidance from the same joints
        _put_extra(setup, rig.ep["server"], POLE, plan.pole, links, plan.margin_m)
        elbow = _Ends(plan.elbow_start, plan.elbow_goal)
        for mode in ("conventional", "avoid"):
            rig.start_run(f"elbow-{mode}", plan.q_elbow, rec)
            runs.append(_run_leg(cfg, rec, pub_goal, elbow, mode, "elbow", "goal"))
            rig.stop_run()
        _delete(setup, rig.ep["server"], POLE)
        # 3. moving: the intruder slides into the way while the arm moves
        rig.start_run("moving", plan.q_start, rec)
        intruder = _intruder_proc(setup, plan, rig, links)
        intruder.start()
        intruder.wait_for_log("intruder: start", 30.0)
        runs.append(_run_leg(cfg, rec, pub_goal, main, "avoid", "moving", "goal", stall_ends=False,
                             timeout_s=plan.moving.duration_s + cfg.leg_timeout_s))
        intruder.stop()
        intruder_log = json.loads((out / "logs" / "intruder.json").read_text())
        rig.stop_run()
        pub_goal.put(control.Goal((), control.MODE_AVOID, "end").encode())
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
    finally:
        rig.stop_all()
        if session is not None:
            session.close()
    from clearance.controller.experiment.report import recording_arrays, save_recording

    data = recording_arrays(rec)
    probes = {}
    for name in ("probe", "probe_server"):
        try:
            probes[name] = json.loads((out / "logs" / f"{name}.json").read_text())
        except (OSError, ValueError):
            probes[name] = None
    metrics = arm_report.compute_arm_metrics(data, runs, setup, plan, cfg, rt_ok, time.monotonic() - t_run0,
                                             intruder_log=intruder_log, probe=probes["probe"],
                                             probe_server=probes["probe_server"])
    save_recording(out / "recording.npz", data)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
    if cfg.plots:
        arm_report.write_arm_plots(out, data, runs, setup, plan, metrics)
    _say(cfg, arm_report.summary_table(metrics))
    return metrics


@dataclass
class _Ends:
    """A leg's two ends, as _run_leg reads them (start -> goal, then back)."""

    start: tuple[float, float, float]
    goal: tuple[float, float, float]


def _put_extra(setup: Any, ep: str, name: str, solid: Any, links: list[str], margin_m: float) -> None:
    """A run-time world cloud (the pole) with every link paired with it."""
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig
    from clearance.server.model.solids import solids_cloud

    with Client.open(TransportConfig.client(ep), scene=setup.scene_name) as c:
        c.put_cloud(name, solids_cloud([solid], 0.015), pairs=[(l, name, margin_m) for l in links])


def _delete(setup: Any, ep: str, name: str) -> None:
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig

    with Client.open(TransportConfig.client(ep), scene=setup.scene_name) as c:
        c.delete_cloud(name)


def _intruder_proc(setup: Any, plan: ArmPlan, rig: _Rig, links: list[str]) -> Proc:
    from dataclasses import asdict

    spec = json.dumps(asdict(plan.moving))
    return Proc("intruder", [sys.executable, "-m", "clearance.controller.experiment.intruder", "--connect", rig.ep["server"],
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

