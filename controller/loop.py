"""`clearance control`: the 10 ms controller process (read state, query the server, the law, command).

One cycle, at absolute deadlines tick_k = t0 + k period (time.perf_counter):

1. take the latest joint state (subscriber, 100 Hz from `clearance sim`);
2. ask the collision server for every monitored pair's distance at those
   joints (``Client.distance(robot=..., q=...)``, a declared querier whose
   timeout ends inside the period);
3. the law (controller.law) -> joint velocity command -> publish;
4. record the cycle: server round trip, compute, work, lateness (work end
   minus tick_k + period; > 0 is a deadline miss).

Fail-safe: a cycle without a fresh distance answer (server gone, erroring,
or answering after the query timeout), with an answer that cannot be trusted
(controller.trust: a NaN or negative distance, a bad direction, closest
points that disagree with it, a bad margin, a monitored pair missing, a clear
pair not proven beyond the law's influence distance), without a fresh joint
state (older than ``state_timeout_s``), or for which the law has no safe
command (a contact first seen without a direction; the safety filter
infeasible) commands zero velocity with the ``stop`` flag at once and reports
PROTECTIVE_STOP; motion resumes only after ``resume_after`` consecutive fresh,
trusted answers, from rest. The controller never moves on stale or untrusted
distances.

Keys (clearance.proto.control): subscribes ``state`` and ``goal``; publishes
``command``, ``status``, ``telemetry``.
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
    add_transport_arguments,
    command_main,
    env,
)
from clearance.proto.lifecycle import Lifecycle, SlackGC, configure_logging

log = logging.getLogger("clearance.control")


@dataclass(frozen=True)
class ControlConfig:
    """What `clearance control` is told.

    period_s : control period. query_timeout_s : distance query timeout (inside
    the period). state_timeout_s : a joint state older than this is stale.
    resume_after : consecutive fresh answers needed to leave a protective stop.
    goal : an initial TCP goal (3,), world frame, metres (None: wait for one on Zenoh).
    record_path : write every cycle's record there (.npz) at exit.
    law_overrides : Gains fields to override (name -> value).
    """

    scene_path: str | None = None
    scene_name: str = "paper"
    robot: str = "crane"
    period_s: float = 0.01
    query_timeout_s: float = 0.005
    state_timeout_s: float = 0.05
    resume_after: int = 2
    goal: tuple[float, float, float] | None = None
    mode: str = "avoid"
    record_path: str | None = None
    law_overrides: tuple[tuple[str, float], ...] = ()
    transport: TransportConfig = field(default_factory=TransportConfig)


class CycleLog:
    """Per-cycle records in preallocated growing arrays (cheap appends in the loop)."""

    def __init__(self, fields: tuple[str, ...], dof: int, capacity: int = 8192) -> None:
        import numpy as np

        self._np = np
        self.fields = fields
        self.dof = dof
        self.rows = np.zeros((capacity, len(fields)))
        self.q = np.zeros((capacity, dof))
        self.qdot = np.zeros((capacity, dof))
        self.n = 0

    def add(self, row: Any, q: Any, qdot: Any) -> None:
        if self.n == len(self.rows):
            np = self._np
            self.rows = np.concatenate([self.rows, np.zeros_like(self.rows)])
            self.q = np.concatenate([self.q, np.zeros_like(self.q)])
            self.qdot = np.concatenate([self.qdot, np.zeros_like(self.qdot)])
        self.rows[self.n] = row
        self.q[self.n] = q
        self.qdot[self.n] = qdot
        self.n += 1

    def save(self, path: str) -> None:
        self._np.savez(path, fields=self._np.array(self.fields), rows=self.rows[: self.n], q=self.q[: self.n],
                       qdot=self.qdot[: self.n])


class Controller(Lifecycle):
    """The controller daemon: startup, the fixed-period loop, shutdown."""

    process_name = "clearance control"
    _log = log

    def __init__(self, config: ControlConfig) -> None:
        self.config = config
        self.should_exit = threading.Event()
        self.session: Any = None
        self.client: Any = None
        self._declared: list[Any] = []
        self._state: Any = None
        self._goal_pending: Any = None
        self.cycles = 0
        self.misses = 0
        self.protective_stops = 0

    # -------------------------------------------------------------- startup
    def startup(self) -> None:
        import numpy as np
        import zenoh

        from clearance.client.client import Client
        from clearance.controller.law import ControlLaw, Gains
        from clearance.proto import control
        from clearance.proto.config import zenoh_config
        from clearance.server.scene import robot_from_scene, scene_table

        cfg = self.config
        self._np, self._c = np, control
        table = scene_table(cfg.scene_path)
        self.model = robot_from_scene(table, cfg.robot)
        self.law = ControlLaw(self.model, Gains(**dict(cfg.law_overrides)))
        links = set(self.model.link_names)
        #: the scene's monitored pairs of this robot: each must be in every answer
        self.expected_pairs = tuple((p["a"], p["b"]) for p in table.get("pairs", [])
                                    if p.get("a") in links or p.get("b") in links)
        self.session = zenoh.open(zenoh_config(cfg.transport, role="client"))
        self.client = Client(self.session, scene=cfg.scene_name, timeout_s=cfg.query_timeout_s, use_querier=True)
        key = lambda leaf: control.crane_key(cfg.scene_name, cfg.robot, leaf)  # noqa: E731
        self.pub_cmd = self.session.declare_publisher(key(control.COMMAND))
        self.pub_status = self.session.declare_publisher(key(control.STATUS))
        self.pub_tel = self.session.declare_publisher(key(control.TELEMETRY))
        self._declared += [self.pub_cmd, self.pub_status, self.pub_tel]
        self._declared.append(self.session.declare_subscriber(key(control.STATE), self._on_state))
        self._declared.append(self.session.declare_subscriber(key(control.GOAL), self._on_goal))
        if cfg.goal is not None:
            self._goal_pending = control.Goal(tuple(cfg.goal), cfg.mode, "cli")
        self.log = CycleLog(control.TELEMETRY_FIELDS, self.model.dof)
        sys.setswitchinterval(0.0005)  # a Zenoh callback thread yields the GIL to the loop quickly
        log.info("clearance control: robot %r of scene %r, period %.1f ms, query timeout %.1f ms, keys %s, pid %d",
                 cfg.robot, cfg.scene_name, cfg.period_s * 1e3, cfg.query_timeout_s * 1e3, key("*"), os.getpid())

    def _on_state(self, sample: Any) -> None:
        try:
            self._state = self._c.JointState.decode(sample.payload.to_bytes())
        except Exception as exc:
            log.warning("clearance control: bad joint state dropped: %s", exc)

    def _on_goal(self, sample: Any) -> None:
        try:
            self._goal_pending = self._c.Goal.decode(sample.payload.to_bytes())
        except Exception as exc:
            log.warning("clearance control: bad goal dropped: %s", exc)

    # -------------------------------------------------------------- the loop
    def serve_forever(self) -> None:
        from clearance.client.errors import ClientError
        from clearance.controller.trust import ProtectiveStop, check_pairs

        np, c, cfg = self._np, self._c, self.config
        law, client = self.law, self.client
        period = cfg.period_s
        dof = self.model.dof
        zeros = (0.0,) * dof
        robot = cfg.robot
        codes = c.STATE_CODES
        leg, mode = "", c.MODE_AVOID
        fresh_run = 0
        stopped = False
        reason = ""
        last_state = c.IDLE
        last_status_t = 0.0
        seq = 0
        pc = time.perf_counter
        slack_gc = SlackGC()
        tick = pc() + period
        while not self.should_exit.is_set():
            delay = tick - pc()
            if delay > 0.0:
                time.sleep(delay)
            t0 = pc()
            seq += 1
            goal = self._goal_pending
            if goal is not None:
                self._goal_pending = None
                leg, mode = goal.leg, goal.mode
                law.set_goal(goal.p_world if len(goal.p_world) == 3 else None, goal.mode)
                log.info("clearance control: goal %s (%s, leg %r)", list(goal.p_world), goal.mode, leg)
            st = self._state
            now_mono = time.monotonic()
            state_age = math.inf if st is None else now_mono - st.stamp_s
            rtt = math.nan
            reply = None
            if st is None or state_age > cfg.state_timeout_s:
                reason = "no fresh joint state"
            else:
                tq = pc()
                try:
                    reply = client.distance(robot=robot, q=st.q)
                    rtt = pc() - tq
                    if rtt > cfg.query_timeout_s:  # arrived, but too late to act on within this period
                        reply = None
                        reason = f"distance answer late ({rtt * 1e3:.1f} ms > {cfg.query_timeout_s * 1e3:.1f} ms)"
                except ClientError as exc:
                    rtt = pc() - tq
                    reason = f"no fresh distance answer ({type(exc).__name__}: {exc})"
            tc = pc()
            out = None
            if reply is not None:
                try:  # an answer that cannot be trusted is no answer (controller.trust)
                    views = check_pairs(reply.pairs, seen_range_m=law.g.rho_0_m, expected=self.expected_pairs)
                    out = law.step(np.asarray(st.q), views, period)  # stepped while stopped too: its checks count
                except ProtectiveStop as exc:
                    reply = None
                    reason = f"{type(exc).__name__}: {exc}"
            fresh = reply is not None
            fresh_run = fresh_run + 1 if fresh else 0
            if out is not None and stopped and fresh_run < cfg.resume_after:
                out = None  # hold the stop until resume_after fresh, trusted answers in a row
            if out is None:
                if not stopped:
                    self.protective_stops += 1
                    log.warning("clearance control: protective stop: %s", reason)
                    law.reset()
                law.hold()  # at rest: the command after the stop ramps up from zero
                stopped = True
                qdot = zeros
                self.pub_cmd.put(c.JointCommand(seq, time.monotonic(), qdot, True).encode())
                state_name = c.PROTECTIVE_STOP
                p = (math.nan,) * 3
                pdot = (0.0,) * 3
                err = math.nan
                d_min = math.nan
                dists: tuple = ()
                compute = pc() - tc
            else:
                if stopped:
                    log.info("clearance control: resuming after %d fresh answers", fresh_run)
                    stopped = False
                    reason = ""
                qdot = tuple(out.qdot.tolist())
                compute = pc() - tc
                self.pub_cmd.put(c.JointCommand(seq, time.monotonic(), qdot, False).encode())
                state_name = out.state
                p = tuple(out.p_tcp.tolist())
                pdot = tuple(out.pdot.tolist())
                err = out.error_m
                d_min = out.d_min_m
                dists = tuple(pr.distance_m for pr in reply.pairs)
            t_work = pc()
            lateness = t_work - (tick + period)
            if lateness > 0.0:
                self.misses += 1
            self.cycles = seq
            row = (now_mono, tick, state_age, rtt, compute, t_work - t0, lateness, 1.0 if fresh else 0.0,
                   float(codes.get(state_name, -1)), *p, *pdot, err, d_min)
            q_rec = st.q if st is not None else zeros
            self.log.add(row, q_rec, qdot)
            self.pub_tel.put(c.Telemetry(seq, leg, mode, row, tuple(q_rec), qdot, dists).encode())
            if state_name != last_state or now_mono - last_status_t > 0.1:
                self.pub_status.put(c.Status(now_mono, state_name, leg, mode, err, reason if stopped else "",
                                             seq, self.misses, self.protective_stops).encode())
                if state_name != last_state:
                    log.info("clearance control: %s -> %s (leg %r, error %.3f m)", last_state, state_name, leg, err)
                last_state, last_status_t = state_name, now_mono
            tick += period
            if tick < pc():  # overran a whole period: count the skipped ticks as misses, do not catch up
                skipped = int((pc() - tick) // period) + 1
                self.misses += skipped
                tick += skipped * period
            slack_gc.idle(tick - pc())
        slack_gc.close()

    # -------------------------------------------------------------- shutdown
    def shutdown(self) -> None:
        c = getattr(self, "_c", None)
        if c is not None and self.session is not None:
            try:  # leave the crane at rest
                self.pub_cmd.put(c.JointCommand(self.cycles + 1, time.monotonic(), (0.0,) * self.model.dof, True).encode())
            except Exception:
                pass
        if self.config.record_path and getattr(self, "log", None) is not None:
            self.log.save(self.config.record_path)
        if self.client is not None:
            self.client.close()
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
        log.info("clearance control: stopped after %d cycles, %d deadline misses, %d protective stops",
                 self.cycles, self.misses, self.protective_stops)


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", metavar="SCENE_FILE", default=env("scene"),
                        help="scene TOML the server runs (for the robot model; default the paper scene)")
    parser.add_argument("--robot", default="crane", help="robot to control (default crane)")
    parser.add_argument("--period-s", type=float, default=0.01, help="control period (default 0.01 s)")
    parser.add_argument("--query-timeout-s", type=float, default=0.005,
                        help="distance query timeout, inside the period (default 0.005 s)")
    parser.add_argument("--resume-after", type=int, default=2, help="fresh answers needed to resume (default 2)")
    parser.add_argument("--goal", help="initial TCP goal x,y,z (metres, world frame); else wait for one on Zenoh")
    parser.add_argument("--law", choices=("avoid", "cbf", "paper", "conventional"), default="avoid",
                        help="law of the --goal: avoid (the full APF law), cbf (the safety filter), paper (the "
                             "paper's equations as written) or conventional (no avoidance); default avoid")
    parser.add_argument("--record", metavar="FILE.npz", help="write every cycle's record here at exit")
    parser.add_argument("--gain", action="append", default=[], metavar="NAME=VALUE",
                        help="override a law gain (controller.law.Gains field), repeatable")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_transport_arguments(parser)


def config_from_args(args: argparse.Namespace) -> ControlConfig:
    goal = None if args.goal is None else tuple(float(x) for x in args.goal.split(","))
    if goal is not None and len(goal) != 3:
        raise SystemExit(f"--goal: expected x,y,z, got {args.goal!r}")
    overrides = []
    for g in args.gain:
        name, sep, value = g.partition("=")
        if not sep:
            raise SystemExit(f"--gain: expected NAME=VALUE, got {g!r}")
        overrides.append((name.strip(), float(value)))
    return ControlConfig(scene_path=args.scene, scene_name=args.scene_name or "paper", robot=args.robot,
                         period_s=args.period_s, query_timeout_s=args.query_timeout_s, resume_after=args.resume_after,
                         goal=goal, mode=args.law, record_path=args.record, law_overrides=tuple(overrides),
                         transport=TransportConfig.from_args(args))


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    return Controller(config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance control", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
