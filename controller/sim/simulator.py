"""`clearance sim`: the simulator process of a crane or an arm (joints, 100 Hz state, ground truth, watchdog).

Every ``period_s`` (10 ms, absolute deadlines) it integrates the joints up to
now in 1 ms sub-steps, each command acting from the moment it arrived:
the crane's hydraulics (controller.sim.hydraulics), or for a URDF arm
(``--robot <name>`` of a scene whose robot has ``urdf``) velocity drives with a
first-order lag and the URDF's limits (controller.sim.arm_joints); publishes the
joint state; computes the ground-truth clearance of every monitored pair
against the true geometry (controller.sim.groundtruth: the crane's meshes, box
and floor; controller.sim.arm_truth: the URDF's collision shapes and the
scene's solids, link–environment and link–link) and publishes it, with contact
events. Commands older than 100 ms trip the watchdog: the joints are stopped.

Keys (clearance.proto.control): subscribes ``.../crane/<robot>/command``;
publishes ``state``, ``truth``, ``events``.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from clearance.proto.config import (
    TransportConfig,
    add_log_level_argument,
    add_transport_arguments,
    command_main,
    env,
    floats_arg,
)
from clearance.proto.lifecycle import Lifecycle, add_realtime_argument, configure_logging

log = logging.getLogger("clearance.sim")


@dataclass(frozen=True)
class SimConfig:
    """What `clearance sim` is told.

    scene_path : scene TOML (robot model, pairs, the true box); None = the paper scene.
    q0 : initial joints (rad / m); None = all zero clipped into the limits.
    tcp0 : instead of q0, an initial TCP position (3,), world frame (posture by the law's IK).
    truth : compute and publish the ground truth (off: state only).
    realtime : ``--realtime`` "auto" | "on" | "off" (proto.lifecycle.Realtime).
    """

    scene_path: str | None = None
    scene_name: str | None = "paper"  # None: the name in the scene file (resolved at start-up)
    robot: str = "crane"
    q0: tuple[float, ...] | None = None
    tcp0: tuple[float, float, float] | None = None
    period_s: float = 0.01
    tau_valve_s: float = 0.010
    deadband: float = 0.15
    deadband_comp: float | None = None
    watchdog_s: float = 0.1
    truth: bool = True
    transport: TransportConfig = field(default_factory=TransportConfig)
    realtime: str = "auto"


class Simulator(Lifecycle):
    """The simulator daemon: startup, a fixed-period loop, shutdown (signal handlers set a flag)."""

    process_name = "clearance sim"
    _log = log

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.should_exit = threading.Event()
        self.session: Any = None
        self._declared: list[Any] = []
        self.ticks = 0
        self.late_ticks = 0

    def startup(self) -> None:
        from clearance.proto.session import build_config

        # the flags first: a bad endpoint fails before the scene (and numpy) loads
        build_config(self.config.transport, role="client")
        import dataclasses

        import numpy as np

        from clearance.controller.arm_scene import default_scene_name, is_urdf_robot, resolve_scene
        from clearance.proto import control
        from clearance.server.scene import scene_table

        if self.config.scene_name is None:
            self.config = dataclasses.replace(self.config, scene_name=default_scene_name(self.config.scene_path))
        cfg = self.config
        scene_path = resolve_scene(cfg.scene_path) if cfg.scene_path else None
        table = scene_table(scene_path)
        if is_urdf_robot(table, cfg.robot):
            self._startup_arm(table, scene_path)
        else:
            self._startup_crane(table)
        self._np = np
        self._control = control
        self._open_session()

    def _startup_arm(self, table: dict, scene_path: str) -> None:
        import numpy as np

        from clearance.controller.arm_scene import load_arm
        from clearance.controller.law import solve_tcp_ik
        from clearance.controller.sim.arm_joints import ArmJointParams, KinematicArm
        from clearance.controller.sim.arm_truth import arm_truth
        from clearance.controller.sim.groundtruth import ContactTracker

        cfg = self.config
        setup = load_arm(table, cfg.robot, scene_path)
        self.model = kin = setup.kin
        centre = kin.q_centre if kin.q_centre is not None else (kin.lower + kin.upper) / 2.0
        if cfg.q0 is not None:
            q0 = np.asarray(cfg.q0, dtype=float)
        elif cfg.tcp0 is not None:
            q0 = solve_tcp_ik(kin, cfg.tcp0, centre)
        else:
            q0 = np.clip(centre, kin.lower, kin.upper)
        if q0.shape != (kin.dof,):
            raise ValueError(f"q0: expected {kin.dof} joint values ({', '.join(kin.joint_names)}), got {q0.shape[0]}")
        self.t_origin = time.monotonic()
        self.crane = KinematicArm.for_model(kin, q0, ArmJointParams(watchdog_s=cfg.watchdog_s), t0_s=0.0)
        self.truth = arm_truth(setup) if cfg.truth else None
        self.contacts = ContactTracker(self.truth.pair_names) if self.truth else None
        self._q0 = q0

    def _startup_crane(self, table: dict) -> None:
        import numpy as np

        from clearance.controller.law import solve_tcp_ik
        from clearance.controller.sim.groundtruth import (
            ContactTracker,
            truth_from_scene,
        )
        from clearance.controller.sim.hydraulics import HydraulicCrane, HydraulicParams
        from clearance.server.scene import robot_from_scene

        cfg = self.config
        self.model = model = robot_from_scene(table, cfg.robot)
        if cfg.q0 is not None:
            q0 = np.asarray(cfg.q0, dtype=float)
        elif cfg.tcp0 is not None:
            q0 = solve_tcp_ik(model, cfg.tcp0, (model.lower + model.upper) / 2.0)
        else:
            q0 = np.clip(np.zeros(model.dof), model.lower, model.upper)
        if q0.shape != (model.dof,):
            raise ValueError(f"q0: expected {model.dof} joint values, got {q0.shape[0]}")
        params = HydraulicParams(tau_valve_s=cfg.tau_valve_s, deadband=cfg.deadband,
                                 deadband_comp=cfg.deadband if cfg.deadband_comp is None else cfg.deadband_comp,
                                 watchdog_s=cfg.watchdog_s)
        self.t_origin = time.monotonic()
        self.crane = HydraulicCrane.for_model(model, q0, params, t0_s=0.0)
        self.truth = truth_from_scene(table, cfg.robot) if cfg.truth else None
        self.contacts = ContactTracker(self.truth.pair_names) if self.truth else None
        self._q0 = q0

    def _open_session(self) -> None:
        from clearance.proto import control
        from clearance.proto.session import open_session

        cfg = self.config
        self.session = open_session(cfg.transport, role="client")
        key = lambda leaf: control.crane_key(cfg.scene_name, cfg.robot, leaf)  # noqa: E731
        self.pub_state = self.session.declare_publisher(key(control.STATE))
        self.pub_truth = self.session.declare_publisher(key(control.TRUTH))
        self.pub_events = self.session.declare_publisher(key(control.EVENTS))
        self._declared += [self.pub_state, self.pub_truth, self.pub_events]
        self._declared.append(self.session.declare_subscriber(key(control.COMMAND), self._on_command))
        self._bad_commands = 0
        log.info("clearance sim: robot %r of scene %r, q0 %s, keys %s, period %.1f ms, %s, pid %d", cfg.robot,
                 cfg.scene_name, [round(float(x), 4) for x in self._q0], key("*"), cfg.period_s * 1e3,
                 self.realtime_words(), os.getpid())

    def _on_command(self, sample: Any) -> None:
        t = time.monotonic() - self.t_origin  # arrival time on the simulator's clock
        try:
            cmd = self._control.JointCommand.decode(sample.payload.to_bytes())
            if len(cmd.qdot) != self.crane.dof:
                raise ValueError(f"qdot: expected {self.crane.dof} values, got {len(cmd.qdot)}")
        except Exception as exc:  # a bad command is dropped (the watchdog covers a silent controller)
            self._bad_commands += 1
            if self._bad_commands <= 5:
                log.warning("clearance sim: dropped a bad command: %s", exc)
            return
        self.crane.command(cmd.qdot, t, stop=cmd.stop)

    def _event(self, kind: str, pair: str = "", depth: float = 0.0, **info: Any) -> None:
        c = self._control
        ev = c.Event(time.monotonic(), self.crane.t, kind, pair, depth, info)
        self.pub_events.put(ev.encode())
        log.info("clearance sim: %s %s depth %.3f m at t = %.2f s", kind, pair, depth, self.crane.t)

    def serve_forever(self) -> None:
        c = self._control
        crane = self.crane
        period = self.config.period_s
        t_next = time.monotonic()
        watchdog = crane.watchdog
        seq = 0
        from clearance.proto.lifecycle import SlackGC

        slack_gc = SlackGC()
        while not self.should_exit.is_set():
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.late_ticks += 1
                if delay < -period:  # fell behind: skip, do not try to catch up
                    t_next = time.monotonic()
            now = time.monotonic()
            crane.advance(now - self.t_origin)
            seq += 1
            q = crane.measured_q()
            rest = math.nan if crane.rest_since_s is None else self.t_origin + crane.rest_since_s
            st = c.JointState(seq, crane.t, now, tuple(q.tolist()), tuple(crane.v.tolist()), crane.cmd_age(crane.t),
                              crane.watchdog, rest)
            self.pub_state.put(st.encode())
            if crane.watchdog != watchdog:
                watchdog = crane.watchdog
                self._event("watchdog_stop" if watchdog else "watchdog_clear")
            if self.truth is not None:
                clear = self.truth.clearances(crane.q)
                self.pub_truth.put(c.Truth(seq, crane.t, now, self.truth.pair_names, tuple(clear.tolist())).encode())
                for kind, pair, depth in self.contacts.update(crane.t, clear):
                    self._event(kind, pair, depth)
            self.ticks = seq
            slack_gc.idle(t_next + period - time.monotonic())
        slack_gc.close()

    def shutdown(self) -> None:
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def stop_summary(self) -> str:
        return f" after {self.ticks} ticks ({self.late_ticks} late)"


# ------------------------------------------------------------------------ CLI
def _floats(text: str | None, flag: str) -> tuple[float, ...] | None:
    return None if text is None else floats_arg(text, None, flag)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", metavar="SCENE_FILE", default=env("scene"),
                        help="scene TOML, or the name of a shipped one (robot model, pairs, true geometry; default "
                             "the paper scene)")
    parser.add_argument("--robot", default="crane",
                        help="robot of the scene to simulate: the crane, or a URDF arm of the scene (default crane)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--q0", help="initial joints, comma-separated (rad / m)")
    g.add_argument("--tcp0", help="initial TCP position x,y,z (metres, world frame)")
    parser.add_argument("--period-s", type=float, default=0.01, help="state publication period (default 0.01)")
    parser.add_argument("--tau-valve-s", type=float, default=0.010, help="valve time constant (default 0.010 s)")
    parser.add_argument("--deadband", type=float, default=0.15, help="valve deadband u0 (default 0.15)")
    parser.add_argument("--deadband-comp", type=float, default=None,
                        help="the driver's deadband compensation (default: = --deadband; 0 = none)")
    parser.add_argument("--watchdog-s", type=float, default=0.1, help="stop when commands are older (default 0.1 s)")
    parser.add_argument("--no-truth", action="store_true", help="do not compute the ground truth")
    add_log_level_argument(parser)
    add_realtime_argument(parser)
    add_transport_arguments(parser)


def config_from_args(args: argparse.Namespace) -> SimConfig:
    tcp0 = _floats(args.tcp0, "--tcp0")
    return SimConfig(
        scene_path=args.scene, scene_name=args.scene_name, robot=args.robot,
        q0=_floats(args.q0, "--q0"),
        tcp0=tcp0 if tcp0 is None else tuple(tcp0),  # type: ignore[arg-type]
        period_s=args.period_s, tau_valve_s=args.tau_valve_s, deadband=args.deadband,
        deadband_comp=args.deadband_comp, watchdog_s=args.watchdog_s, truth=not args.no_truth,
        transport=TransportConfig.from_args(args), realtime=args.realtime,
    )


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    return Simulator(config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance sim", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
