"""`clearance control`: the 10 ms controller process (read state, query the server, the law, command).

One cycle, at absolute deadlines tick_k = t0 + k period (time.perf_counter):

1. take the latest joint state (subscriber, 100 Hz from `clearance sim`);
2. ask the collision server for every monitored pair's distance at those
   joints (``Client.distance(robot=..., q=...)``, a declared querier that
   waits up to ``query_timeout_s``, inside the period; for a URDF arm the poses
   of its link clouds from the controller's own model,
   ``Client.distance(poses=...)``, until the server poses URDF robots from
   joints itself);
3. the law (controller.law) -> joint velocity command -> publish;
4. record the cycle: server round trip, compute, work, lateness (work end
   minus tick_k + period; > 0 is a deadline miss), the answer's age.

An answer that came within ``on_time_s`` (5 ms) for a joint state at most
``on_time_age_s`` (20 ms: a state up to a period old and some delivery, a
query <= 5 ms, the law) old by the command is used as it is. A later one (up to the wait), or one for an older
state, is used only when it still proves every pair safe: its distances less
how far each link can have moved since the joint state it answered
(controller.late_answer: joint speeds and acceleration limits x lever arms x
age) stay beyond the safety distances; the law then sees those reduced
distances. No command ever acts on an answer whose poses are older than the
safety budget's latency allows (controller.budget.answer_age_bound_s: 30 ms
of tau = 50 ms, the rest being the period and the valve lag).

Fail-safe: a cycle without a fresh distance answer (server gone, erroring, no
answer within the wait, a late one that does not prove the pairs safe, one
too old for the budget), with an answer that cannot be trusted
(controller.trust: a NaN or negative distance, a bad direction, closest
points that disagree with it, a bad margin, a monitored pair missing, a clear
pair not proven beyond the law's influence distance), without a fresh joint
state, or for which the law has no safe command (a contact first seen without
a direction; the safety filter infeasible) commands zero velocity with the
``stop`` flag at once and reports PROTECTIVE_STOP; motion resumes only after
``resume_after`` consecutive fresh, trusted answers, from rest. The
controller never moves on stale or untrusted distances.

A goal the robot cannot reach (farther than its reach: controller.arm) is
refused: the controller says so in its log and status, and holds still.

The robot: the scene's crane (its DH model), or a URDF arm of the scene
(controller.arm_scene: the chain to its TCP link, the limits, the law's settings
from ``[control.<robot>]``); one law and one loop for both.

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

    period_s : control period. query_timeout_s : how long a cycle waits for the
    distance answer (inside the period: the law needs ~1 ms after it).
    on_time_s, on_time_age_s : an answer that came within on_time_s and whose
    poses are at most on_time_age_s old by the command is on time; any other
    must pass the late-answer check (module docstring). late_answers : False
    restores the fixed rule before issue 17, the baseline (a 5 ms wait, every
    answer after on_time_s a stop, joint states up to 50 ms old, no age bound). state_timeout_s : a joint state older
    than this is stale (None: the answer-age bound of the budget).
    law_allowance_s : the time the law may take between the answer's check and
    the command (the answer's age is checked for the command, not the check).
    resume_after : consecutive fresh answers needed to leave a protective stop.
    goal : an initial TCP goal (3,), world frame, metres (None: wait for one on Zenoh).
    record_path : write every cycle's record there (.npz) at exit.
    law_overrides : Gains fields to override (name -> value).
    """

    scene_path: str | None = None
    scene_name: str = "paper"
    robot: str = "crane"
    period_s: float = 0.01
    query_timeout_s: float = 0.007
    on_time_s: float = 0.005
    on_time_age_s: float = 0.02
    late_answers: bool = True
    state_timeout_s: float | None = None
    law_allowance_s: float = 0.002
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


class LinkExtents:
    """The robot's link spheres as the server holds the clouds (``objects``: CloudInfo.centre_local_m,
    radius_m), fetched off the loop by a thread: at start (until the server answers) and again
    whenever an answer's scene version differs from the one they were read at. The loop reads
    ``motion_for(version)``: the MotionBound of that version, or None (then a late answer is a stop).
    on_objects : called with each objects reply it reads (the controller checks the server's pair ranges)."""

    def __init__(self, client: Any, kin: Any, on_objects: Any = None) -> None:
        self._client, self._kin, self._on_objects = client, kin, on_objects
        self._lock = threading.Lock()
        self._want = threading.Event()
        self._stop = threading.Event()
        self._version: int | None = None
        self._motion: Any = None
        self._wanted_version: int | None = None
        self._want.set()
        self._thread = threading.Thread(target=self._run, name="clearance-control-extents", daemon=True)
        self._thread.start()

    def motion_for(self, scene_version: int) -> Any:
        with self._lock:
            if self._version == scene_version:
                return self._motion
            if self._wanted_version != scene_version:
                self._wanted_version = scene_version
                self._want.set()
            return None

    def _run(self) -> None:
        import numpy as np

        from clearance.client.errors import ClientError
        from clearance.controller.late_answer import LinkSphere, MotionBound

        while not self._stop.is_set():
            if not self._want.wait(0.5):
                continue
            self._want.clear()
            try:
                rep = self._client.objects(timeout_s=1.0)
            except ClientError:
                self._stop.wait(0.2)
                self._want.set()  # no server yet: try again
                continue
            spheres = {c.name: LinkSphere(np.asarray(c.centre_local_m, dtype=float), float(c.radius_m))
                       for c in rep.clouds if c.centre_local_m is not None and c.radius_m is not None}
            motion = MotionBound(self._kin, spheres)
            if self._on_objects is not None:
                self._on_objects(rep)
            with self._lock:
                self._version, self._motion = rep.scene_version, motion
                again = self._wanted_version is not None and self._wanted_version != rep.scene_version
            if again:  # it moved on meanwhile
                self._want.set()

    def close(self) -> None:
        self._stop.set()
        self._want.set()
        self._thread.join(2.0)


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
        self.late_used = 0  # late answers acted on (they proved every pair safe)
        self.extents: Any = None

    # -------------------------------------------------------------- startup
    def startup(self) -> None:
        import numpy as np

        from clearance.client.client import Client
        from clearance.controller.arm_scene import is_urdf_robot, resolve_scene
        from clearance.controller.budget import answer_age_bound_s
        from clearance.controller.law import ControlLaw, Gains, arm_gains
        from clearance.proto import control
        from clearance.proto.session import open_session
        from clearance.server.scene import robot_from_scene, scene_table

        cfg = self.config
        self._np, self._c = np, control
        scene_path = resolve_scene(cfg.scene_path) if cfg.scene_path else None
        table = scene_table(scene_path)
        if is_urdf_robot(table, cfg.robot):
            from clearance.controller.arm_scene import cloud_poses, load_arm

            setup = load_arm(table, cfg.robot, scene_path)
            self.model = setup.kin
            # checked: the gains, and the scene's pair ranges against the law's influence distances
            self.law = ControlLaw(self.model, arm_gains(setup, dict(cfg.law_overrides)))
            #: the arm's monitored pairs (the scene's rules: controller.arm_scene) -> their margins: each
            #: must be in every answer, at that margin
            self.expected_pairs = {(a, b): m for a, b, m in setup.pairs}
            clouds = setup.link_clouds_names
            self._ask = lambda q: self.client.distance(poses=cloud_poses(setup, q, clouds))  # noqa: E731
        else:
            self.model = robot_from_scene(table, cfg.robot)
            self.law = ControlLaw(self.model, Gains(**dict(cfg.law_overrides)))
            links = set(self.model.link_names)
            #: the scene's monitored pairs of this robot -> their margins: each must be in every answer,
            #: at that margin
            self.expected_pairs = {(p["a"], p["b"]): float(p["margin_m"]) for p in table.get("pairs", [])
                                   if p.get("a") in links or p.get("b") in links}
            for i, p in enumerate(table.get("pairs", [])):  # (an arm's: arm_gains checks them)
                r, a, b = p.get("range_m"), p.get("a"), p.get("b")
                if (a, b) in self.expected_pairs and r is not None and not r >= self.law.influence_m(a, b):
                    raise ValueError(f"pairs[{i}].range_m: expected >= the law's influence distance "
                                     f"{self.law.influence_m(a, b)} m for pair ({a}, {b}), got {r}")
            self._ask = lambda q: self.client.distance(robot=cfg.robot, q=q)  # noqa: E731
        self.session = open_session(cfg.transport, role="client")
        # the budget's latency bounds the answers the loop may act on (controller.budget)
        self.max_answer_age_s = answer_age_bound_s(self.law.g.latency_s, cfg.period_s, self.law.g.actuator_lag_s)
        if not cfg.on_time_s <= cfg.query_timeout_s < cfg.period_s:
            raise ValueError(f"expected on-time {cfg.on_time_s} s <= query timeout {cfg.query_timeout_s} s < period "
                             f"{cfg.period_s} s")
        if cfg.query_timeout_s + cfg.law_allowance_s >= self.max_answer_age_s:
            raise ValueError(f"query timeout {cfg.query_timeout_s} s + law allowance {cfg.law_allowance_s} s leave no "
                             f"room in the answer-age bound {self.max_answer_age_s:.3f} s of the budget (latency "
                             f"{self.law.g.latency_s} s)")
        wait_s = cfg.query_timeout_s if cfg.late_answers else cfg.on_time_s
        self.client = Client(self.session, scene=cfg.scene_name, timeout_s=wait_s, use_querier=True,
                             client_id=f"control-{cfg.robot}-{os.getpid()}")
        self.extents = LinkExtents(self.client, self.law.kin, self._check_ranges)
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
        log.info("clearance control: robot %r of scene %r, period %.1f ms, answers on time within %.1f ms, late ones "
                 "waited for up to %.1f ms, none older than %.1f ms (budget latency %.0f ms), keys %s, pid %d",
                 cfg.robot, cfg.scene_name, cfg.period_s * 1e3, cfg.on_time_s * 1e3, cfg.query_timeout_s * 1e3,
                 self.max_answer_age_s * 1e3, self.law.g.latency_s * 1e3, key("*"), os.getpid())

    def _check_ranges(self, objects: Any) -> None:
        """Say at once when the server computes a monitored pair less far than the law's influence distance
        for it (the scene it was started with differs): every answer is then a protective stop."""
        from clearance.controller.trust import short_ranges

        short = short_ranges(objects, list(self.expected_pairs), self.law.influence_m)
        if short and objects.scene_version != getattr(self, "_ranges_logged", None):
            self._ranges_logged = objects.scene_version
            log.error("clearance control: the server computes %d monitored pair(s) less far than the law's influence "
                      "distance; every answer will be a protective stop: %s", len(short), "; ".join(short))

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
        from clearance.controller.late_answer import late_views
        from clearance.controller.trust import ProtectiveStop, UntrustedDistance, check_pairs

        np, c, cfg = self._np, self._c, self.config
        law, ask = self.law, self._ask
        from clearance.controller.stopping import StopRamp

        stop_ramp = StopRamp(law.a_max)  # a protective stop's commands: to rest along the path
        period = cfg.period_s
        max_age = self.max_answer_age_s
        state_limit = max_age if cfg.state_timeout_s is None else cfg.state_timeout_s
        if not cfg.late_answers:  # the baseline, as it was: states up to 50 ms, no age bound
            max_age, state_limit = math.inf, 0.05 if cfg.state_timeout_s is None else cfg.state_timeout_s
        dof = self.model.dof
        zeros = (0.0,) * dof
        codes = c.STATE_CODES
        leg, mode = "", c.MODE_AVOID
        fresh_run = 0
        stopped = False
        reason = ""
        last_state = c.IDLE
        last_status_t = 0.0
        refused = ""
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
                try:
                    law.set_goal(goal.p_world if len(goal.p_world) == 3 else None, goal.mode)
                    log.info("clearance control: goal %s (%s, leg %r)", list(goal.p_world), goal.mode, leg)
                    refused = ""
                except ValueError as exc:  # out of reach: say so and hold still (the law has no goal now)
                    refused = f"goal refused: {exc}"
                    log.warning("clearance control: %s", refused)
            st = self._state
            now_mono = time.monotonic()
            state_age = math.inf if st is None else now_mono - st.stamp_s
            rtt = math.nan
            reply = None
            answer_age = reserve = math.nan
            # not (0 <= age <= limit): a NaN stamp, or one ahead of this clock (another machine's, a
            # wall clock), is no fresher than an old one: every age test below would pass it
            if st is None or not 0.0 <= state_age <= state_limit:
                reason = "no fresh joint state" if st is None else \
                    f"joint state too old ({state_age * 1e3:.1f} ms > {state_limit * 1e3:.1f} ms)" \
                    if state_age > state_limit else \
                    f"joint state stamp unusable (age {state_age * 1e3:.1f} ms: not on this machine's monotonic clock)"
            elif len(st.q) != len(zeros):
                reason = f"joint state of {len(st.q)} joints, the robot has {len(zeros)}"
            else:
                tq = pc()
                try:
                    reply = ask(st.q)
                    rtt = pc() - tq
                except ClientError as exc:
                    rtt = pc() - tq
                    reason = f"no fresh distance answer ({type(exc).__name__}: {exc})"
                except ValueError as exc:  # e.g. a joint state of the wrong length for the arm's own poses
                    rtt = pc() - tq
                    reason = f"no distance request possible ({type(exc).__name__}: {exc})"
            tc = pc()
            out = None
            if reply is not None:
                try:  # an answer that cannot be trusted is no answer (controller.trust)
                    views = check_pairs(reply.pairs, seen_range_m=law.influence_m, expected=self.expected_pairs)
                    # the age of the poses when the command goes out (the law's allowance included)
                    answer_age = time.monotonic() - st.stamp_s + cfg.law_allowance_s
                    if answer_age > max_age:
                        raise UntrustedDistance(f"distance answer too old for the budget (poses {answer_age * 1e3:.1f} ms "
                                                f"old by the command, at most {max_age * 1e3:.1f} ms; round trip "
                                                f"{rtt * 1e3:.1f} ms)")
                    reserve = 0.0
                    checked = views
                    late = rtt > cfg.on_time_s or (answer_age > cfg.on_time_age_s and cfg.late_answers)
                    if late and not cfg.late_answers:  # the baseline: the fixed rule
                        raise UntrustedDistance(f"distance answer late ({rtt * 1e3:.1f} ms > {cfg.on_time_s * 1e3:.1f} ms"
                                                f", poses {answer_age * 1e3:.1f} ms old)")
                    if late:  # only if it still proves every pair safe
                        what = f"late answer ({rtt * 1e3:.1f} ms, poses {answer_age * 1e3:.1f} ms old)"
                        motion = self.extents.motion_for(reply.scene_version)
                        if motion is None:
                            raise UntrustedDistance(f"{what}: the links' extents of scene version "
                                                    f"{reply.scene_version} are not known yet")
                        moved = motion.per_link(st.q, st.qdot, answer_age)
                        views, reserve = late_views(views, moved, links=law.kin.links, seen_range_m=law.influence_m,
                                                    what=what, age_s=answer_age)
                    out = law.step(np.asarray(st.q), views, period)  # stepped while stopped too: its checks count
                    age_cmd = time.monotonic() - st.stamp_s  # by the command, which goes out now
                    if age_cmd > max_age:
                        raise UntrustedDistance(f"the command would act on poses {age_cmd * 1e3:.1f} ms old, older than "
                                                f"the budget covers ({max_age * 1e3:.1f} ms)")
                    if late and age_cmd > answer_age:  # the law overran its allowance: check again, for now
                        moved = motion.per_link(st.q, st.qdot, age_cmd)
                        _, reserve = late_views(checked, moved, links=law.kin.links, seen_range_m=law.influence_m,
                                                what=f"{what}, by the command {age_cmd * 1e3:.1f} ms", age_s=age_cmd)
                    if reserve > 0.0 and not stopped:
                        self.late_used += 1
                except (ProtectiveStop, ValueError) as exc:  # ValueError: an answer the law cannot read (a
                    reply = None                                # pair naming no link of the model, bad shapes)
                    out = None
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
                qdot = tuple(stop_ramp.next(period).tolist())  # to rest along the path (controller.stopping)
                law.hold(qdot)  # the command after the stop starts from where the ramp is
                stopped = True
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
                stop_ramp.sent(out.qdot)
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
                   float(codes.get(state_name, -1)), *p, *pdot, err, d_min, answer_age, reserve)
            q_rec = st.q if st is not None and len(st.q) == len(zeros) else zeros
            self.log.add(row, q_rec, qdot)
            self.pub_tel.put(c.Telemetry(seq, leg, mode, row, tuple(q_rec), qdot, dists).encode())
            if state_name != last_state or now_mono - last_status_t > 0.1:
                ev = (out.evading_pair, out.time_to_contact_s) if out is not None and out.evading_pair else None
                self.pub_status.put(c.Status(now_mono, state_name, leg, mode, err, reason if stopped else refused,
                                             seq, self.misses, self.protective_stops, *c.evading_fields(ev)).encode())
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
        if self.extents is not None:
            self.extents.close()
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

    def stop_summary(self) -> str:
        return (f" after {self.cycles} cycles, {self.misses} deadline misses, {self.protective_stops} protective stops, "
                f"{self.late_used} late answers used")


# ------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", metavar="SCENE_FILE", default=env("scene"),
                        help="scene TOML the server runs, or the name of a shipped one (for the robot model; default "
                             "the paper scene)")
    parser.add_argument("--robot", default="crane", help="robot to control: the crane, or a URDF arm of the scene "
                                                         "(default crane)")
    parser.add_argument("--period-s", type=float, default=0.01, help="control period (default 0.01 s)")
    parser.add_argument("--query-timeout-s", type=float, default=0.007,
                        help="how long a cycle waits for the distance answer, inside the period (default 0.007 s)")
    parser.add_argument("--on-time-s", type=float, default=0.005,
                        help="an answer within this is used as it is; a later one only if it still proves every "
                             "pair safe, less what the links can have moved since (default 0.005 s)")
    parser.add_argument("--late-answers", choices=("on", "off"), default="on",
                        help="on: a late answer is used when it still proves every pair safe; off: the fixed rule "
                             "before (a 5 ms wait, every later answer a protective stop), the baseline (default on)")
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
    from clearance.controller.arm_scene import default_scene_name

    return ControlConfig(scene_path=args.scene, scene_name=args.scene_name or default_scene_name(args.scene),
                         robot=args.robot,
                         period_s=args.period_s, query_timeout_s=args.query_timeout_s, on_time_s=args.on_time_s,
                         late_answers=args.late_answers == "on",
                         resume_after=args.resume_after,
                         goal=goal, mode=args.law, record_path=args.record, law_overrides=tuple(overrides),
                         transport=TransportConfig.from_args(args))


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    return Controller(config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance control", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
