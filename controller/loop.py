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
(controller.trust: a NaN distance, a bad direction, closest points that
disagree with it, a bad margin, a monitored pair missing or answered twice, a
clear pair not proven beyond the law's influence distance), one not tied to
its question (controller.echo: the request's id, the joint state's stamp and
the inputs' digest echoed), one that disagrees with the last answer by more
than the robot and the obstacles can have moved (controller.continuity), or
whose closest points do not lie on their links, without a fresh joint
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

Teleoperation: a ``twist`` (the TCP's velocity) or a ``jog`` (one joint's) replaces the goal until a goal
comes (controller.teleop); a command lives ``--command-timeout-s`` (0.1 s), then the robot comes to rest.

Keys (clearance.proto.control): subscribes ``state``, ``goal``, ``twist`` and ``jog``; publishes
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
    add_log_level_argument,
    add_transport_arguments,
    command_main,
    env,
)
from clearance.proto.lifecycle import Lifecycle, SlackGC, add_realtime_argument, configure_logging

log = logging.getLogger("clearance.control")


@dataclass(frozen=True)
class ControlConfig:
    """What `clearance control` is told.

    period_s : control period. query_timeout_s : how long a cycle waits for the
    distance answer (inside the period: the law needs ~1 ms after it).
    on_time_s, on_time_age_s : an answer that came within on_time_s and whose
    poses are at most on_time_age_s old by the command is on time; any other
    must pass the late-answer check (module docstring). late_answers : False
    restores the fixed rule, the baseline (a 5 ms wait, every
    answer after on_time_s a stop, joint states up to 50 ms old, no age bound). state_timeout_s : a joint state older
    than this is stale (None: the answer-age bound of the budget).
    law_allowance_s : the time the law may take between the answer's check and
    the command (the answer's age is checked for the command, not the check).
    resume_after : consecutive fresh answers needed to leave a protective stop.
    goal : an initial TCP goal (3,), world frame, metres (None: wait for one on Zenoh).
    record_path : write every cycle's record there (.npz) at exit.
    law_overrides : Gains fields to override (name -> value).
    realtime : ``--realtime`` "auto" | "on" | "off" (proto.lifecycle.Realtime; SCHED_FIFO 40 where permitted).
    cloud_period_s : the longest a moving cloud (a sensor's live layer, a tracked object) goes between
    updates on the server: the continuity check allows its obstacle's speed bound over that much more
    than the time between two answers (controller.continuity.Allowance).
    fallback : "stall": when the law stalls, a plan from the server followed as via points
    (controller.fallback); "first": every goal planned for before the law moves; "off": the law alone.
    plan_time_limit_s : the plan's budget on the server (the request waits 30 s more: the server's plan worker loads the scene with its first plan; the robot holds meanwhile).
    plan_planner : the fallback's planner (proto.messages.PLANNERS: rrt_connect stops at its first path; bitstar,
    rrtstar shorten it for all of the budget).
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
    realtime: str = "auto"
    cloud_period_s: float = 0.1
    fallback: str = "stall"
    plan_time_limit_s: float = 2.0
    plan_planner: str = "rrt_connect"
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

    def latest(self) -> Any:
        """The newest MotionBound read, of whatever scene version (None before the first): the links' extents
        change only when a link cloud is replaced, and a world cloud's update changes the scene version."""
        with self._lock:
            return self._motion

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


class Pacer:
    """The loop's clock: absolute deadlines tick_k = t0 + k period (time.perf_counter), deadline misses counted.

    A cycle whose work ends after tick + period is a miss; a cycle that overran whole periods skips their
    ticks (each counted as a miss) instead of catching up."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.tick = time.perf_counter() + period_s
        self.misses = 0

    def wait(self) -> float:
        """Sleep until the tick; returns it."""
        delay = self.tick - time.perf_counter()
        if delay > 0.0:
            time.sleep(delay)
        return self.tick

    def lateness(self, t_work: float) -> float:
        """The work's end minus its deadline (tick + period), s; > 0 is a miss (counted)."""
        late = t_work - (self.tick + self.period_s)
        if late > 0.0:
            self.misses += 1
        return late

    def advance(self) -> float:
        """On to the next tick (skipping those already past); the slack left before it, s."""
        self.tick += self.period_s
        if self.tick < time.perf_counter():  # overran a whole period: count the skipped ticks, do not catch up
            skipped = int((time.perf_counter() - self.tick) // self.period_s) + 1
            self.misses += skipped
            self.tick += skipped * self.period_s
        return self.tick - time.perf_counter()


class Controller(Lifecycle):
    """The controller daemon: startup, the fixed-period loop (the shell around controller.cycle), shutdown."""

    process_name = "clearance control"
    _log = log

    def __init__(self, config: ControlConfig) -> None:
        from clearance.controller.cycle import Memory

        self.config = config
        self.should_exit = threading.Event()
        self.session: Any = None
        self.client: Any = None
        self._declared: list[Any] = []
        self._state: Any = None
        self._goal_pending: Any = None
        self._teleop_pending: Any = None  # the latest Twist / Jog, or the InvalidInput of a bad one
        self.cycles = 0
        self.memory = Memory()  # what the decision core carries over (controller.cycle)
        self._pacer: Pacer | None = None
        self._last_state, self._last_status_t = "idle", 0.0  # the status last published (its state, time)
        self.extents: Any = None
        from clearance.controller.fallback import Fallback

        self.fallback = Fallback(None, enabled=False)  # the law alone until startup makes the real one

    @property
    def misses(self) -> int:
        """Deadline misses (Pacer)."""
        return 0 if self._pacer is None else self._pacer.misses

    @property
    def protective_stops(self) -> int:
        return self.memory.protective_stops

    @property
    def late_used(self) -> int:
        """Commands issued on a late answer (it proved every pair safe)."""
        return self.memory.late_used

    # -------------------------------------------------------------- startup
    def startup(self) -> None:
        import numpy as np

        from clearance.client.client import Client
        from clearance.controller.arm_scene import resolve_scene
        from clearance.proto import control
        from clearance.proto.session import open_session
        from clearance.server.scene import scene_table

        cfg = self.config
        self._np, self._c = np, control
        scene_path = resolve_scene(cfg.scene_path) if cfg.scene_path else None
        self._load_robot(scene_table(scene_path), scene_path)
        self.session = open_session(cfg.transport, role="client")
        self.max_answer_age_s = self._check_timing()
        wait_s = cfg.query_timeout_s if cfg.late_answers else cfg.on_time_s
        self.client = Client(self.session, scene=cfg.scene_name, timeout_s=wait_s, use_querier=True,
                             client_id=f"control-{cfg.robot}-{os.getpid()}")
        self.extents = LinkExtents(self.client, self.law.kin, self._check_ranges)
        from clearance.controller.law import warm_solvers

        log.debug("clearance control: solvers warmed in %.1f ms", 1e3 * warm_solvers(self.model.dof))
        self._declare()
        self.fallback = self._make_fallback()
        if cfg.goal is not None:
            self._goal_pending = control.Goal(tuple(cfg.goal), cfg.mode, "cli")
        self.log = CycleLog(control.TELEMETRY_FIELDS, self.model.dof)
        sys.setswitchinterval(0.0005)  # a Zenoh callback thread yields the GIL to the loop quickly
        log.info("clearance control: robot %r of scene %r, period %.1f ms, answers on time within %.1f ms, late ones "
                 "waited for up to %.1f ms, none older than %.1f ms (budget latency %.0f ms), keys %s, pid %d",
                 cfg.robot, cfg.scene_name, cfg.period_s * 1e3, cfg.on_time_s * 1e3, cfg.query_timeout_s * 1e3,
                 self.max_answer_age_s * 1e3, self.law.g.latency_s * 1e3, self._key("*"), os.getpid())

    def _make_fallback(self) -> Any:
        """The fallback (controller.fallback): plans by ``Client.plan`` in a worker thread, off the loop."""
        from clearance.controller.fallback import Fallback, ThreadPlanner, plan_function

        cfg = self.config

        def plan_q(q_start: Any, q_goal: Any, time_scale: float) -> Any:
            budget_s = cfg.plan_time_limit_s * time_scale
            return self.client.plan(cfg.robot, q_start, q_goal, planner=cfg.plan_planner, time_limit_s=budget_s,
                                    timeout_s=budget_s + 30.0)

        planner = ThreadPlanner(plan_function(self.model, plan_q), cfg.plan_time_limit_s + 31.0, time.monotonic,
                                budget_s=cfg.plan_time_limit_s)
        return Fallback(planner, enabled=cfg.fallback != "off", plan_first=cfg.fallback == "first")

    def _load_robot(self, table: dict, scene_path: Any) -> None:
        """The robot of the scene and its law: ``model``, ``law``, ``expected_pairs`` (the monitored pairs ->
        their margins: each must be in every answer, at that margin) and ``_ask`` ((joint state, the cycle's
        sequence number) -> (its controller.echo.Question, the distance reply tied to it))."""
        from clearance.controller.arm_scene import is_urdf_robot

        if is_urdf_robot(table, self.config.robot):
            self._load_arm(table, scene_path)
        else:
            self._load_crane(table)

    def _load_arm(self, table: dict, scene_path: Any) -> None:
        """A URDF arm (controller.arm_scene): the poses of its link clouds come from the controller's model."""
        from clearance.controller.arm_scene import cloud_poses, load_arm
        from clearance.controller.echo import Question
        from clearance.controller.law import ControlLaw, arm_gains

        setup = load_arm(table, self.config.robot, scene_path)
        self.model = setup.kin
        # checked: the gains, and the scene's pair ranges against the law's influence distances
        self.law = ControlLaw(self.model, arm_gains(setup, dict(self.config.law_overrides)))
        self.expected_pairs = {(a, b): m for a, b, m in setup.pairs}
        clouds = setup.link_clouds_names

        def ask(st: Any, seq: int) -> tuple[Any, Any]:
            poses = cloud_poses(setup, st.q, clouds)
            question = Question.of(seq, st.stamp_s, poses=poses)
            return question, self.client.distance(poses=poses, request_id=seq, state_stamp_s=st.stamp_s)

        self._ask = ask

    def _load_crane(self, table: dict) -> None:
        """The scene's crane (its DH model; the server poses it from the joints); its pairs' ranges checked
        against the law's influence distances (an arm's: arm_gains checks them)."""
        from clearance.controller.echo import Question
        from clearance.controller.law import ControlLaw, Gains
        from clearance.server.scene import robot_from_scene

        cfg = self.config
        self.model = robot_from_scene(table, cfg.robot)
        self.law = ControlLaw(self.model, Gains(**dict(cfg.law_overrides)))
        links = set(self.model.link_names)
        self.expected_pairs = {(p["a"], p["b"]): float(p["margin_m"]) for p in table.get("pairs", [])
                               if p.get("a") in links or p.get("b") in links}
        for i, p in enumerate(table.get("pairs", [])):
            r, a, b = p.get("range_m"), p.get("a"), p.get("b")
            if (a, b) in self.expected_pairs and r is not None and not r >= self.law.influence_m(a, b):
                raise ValueError(f"pairs[{i}].range_m: expected >= the law's influence distance "
                                 f"{self.law.influence_m(a, b)} m for pair ({a}, {b}), got {r}")

        def ask(st: Any, seq: int) -> tuple[Any, Any]:
            question = Question.of(seq, st.stamp_s, robot=cfg.robot, q=st.q)
            return question, self.client.distance(robot=cfg.robot, q=st.q, request_id=seq, state_stamp_s=st.stamp_s)

        self._ask = ask

    def _check_timing(self) -> float:
        """The budget's answer-age bound (controller.budget), checked against the wait and the period."""
        from clearance.controller.budget import answer_age_bound_s

        cfg, g = self.config, self.law.g
        bound = answer_age_bound_s(g.latency_s, cfg.period_s, g.actuator_lag_s)
        if not cfg.on_time_s <= cfg.query_timeout_s < cfg.period_s:
            raise ValueError(f"expected on-time {cfg.on_time_s} s <= query timeout {cfg.query_timeout_s} s < period "
                             f"{cfg.period_s} s")
        if cfg.query_timeout_s + cfg.law_allowance_s >= bound:
            raise ValueError(f"query timeout {cfg.query_timeout_s} s + law allowance {cfg.law_allowance_s} s leave no "
                             f"room in the answer-age bound {bound:.3f} s of the budget (latency {g.latency_s} s)")
        return bound

    def _key(self, leaf: str) -> str:
        return self._c.crane_key(self.config.scene_name, self.config.robot, leaf)

    def _declare(self) -> None:
        """The publishers (command, status, telemetry) and the subscribers (state, goal)."""
        c = self._c
        self.pub_cmd = self.session.declare_publisher(self._key(c.COMMAND))
        self.pub_status = self.session.declare_publisher(self._key(c.STATUS))
        self.pub_tel = self.session.declare_publisher(self._key(c.TELEMETRY))
        self._declared += [self.pub_cmd, self.pub_status, self.pub_tel]
        self._declared.append(self.session.declare_subscriber(self._key(c.STATE), self._on_state))
        self._declared.append(self.session.declare_subscriber(self._key(c.GOAL), self._on_goal))
        self._declared.append(self.session.declare_subscriber(self._key(c.TWIST), self._on_twist))
        self._declared.append(self.session.declare_subscriber(self._key(c.JOG), self._on_jog))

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

    def _on_twist(self, sample: Any) -> None:
        self._teleop_pending = self._decode_teleop(self._c.Twist, sample)

    def _on_jog(self, sample: Any) -> None:
        self._teleop_pending = self._decode_teleop(self._c.Jog, sample)

    @staticmethod
    def _decode_teleop(cls: Any, sample: Any) -> Any:
        """The message, or the InvalidInput its decoding raised (the core drops it, holds the robot, logs it once)."""
        from clearance.proto.errors import InvalidInput

        try:
            return cls.decode(sample.payload.to_bytes())
        except ValueError as exc:  # InvalidInput is one
            return exc
        except Exception as exc:
            return InvalidInput(f"{cls.__name__}: {exc}")

    # -------------------------------------------------------------- the loop
    def cycle_config(self) -> Any:
        """The decision core's CycleConfig (controller.cycle) from the configuration and what startup set."""
        from clearance.controller.continuity import Allowance
        from clearance.controller.cycle import CycleConfig, age_limits

        cfg = self.config
        max_age, state_limit = age_limits(self.max_answer_age_s, cfg.state_timeout_s, cfg.late_answers)
        return CycleConfig(law=self.law, dof=self.model.dof, period_s=cfg.period_s, on_time_s=cfg.on_time_s,
                           on_time_age_s=cfg.on_time_age_s, late_answers=cfg.late_answers, state_limit_s=state_limit,
                           max_answer_age_s=max_age, law_allowance_s=cfg.law_allowance_s,
                           resume_after=cfg.resume_after, expected_pairs=self.expected_pairs,
                           motion_for=self.extents.motion_for, motion_latest=self.extents.latest,
                           allowance=Allowance(cloud_period_s=cfg.cloud_period_s), clock=time.monotonic,
                           default_mode=cfg.mode)

    def serve_forever(self) -> None:
        core = self.cycle_config()
        self._pacer = pacer = Pacer(self.config.period_s)
        slack_gc = SlackGC()
        while not self.should_exit.is_set():
            tick = pacer.wait()
            self.cycles += 1
            self._cycle(self.cycles, tick, core)
            slack_gc.idle(pacer.advance())
        slack_gc.close()

    def _cycle(self, seq: int, tick: float, core: Any) -> None:
        """One cycle: take the state and the goal, ask the server, decide (controller.cycle), command, record."""
        from clearance.controller.cycle import CycleInputs, decide

        pc = time.perf_counter
        t0 = pc()
        teleop, self._teleop_pending = self._teleop_pending, None
        if teleop is not None:  # teleoperation ends goal mode: the fallback's plan too
            self.fallback.new_goal(self._c.Goal(()))
        goal = self._goal_pending
        if goal is not None:  # (cleared only when one came: a goal arriving meanwhile is kept for the next cycle)
            self._goal_pending = None
            self.fallback.new_goal(goal)
        else:
            goal = self.fallback.goal_for_cycle()  # a plan's via point, or a hold while a plan comes
        st = self._state
        now_mono = time.monotonic()
        question, reply, error, rtt = self._request(st, now_mono, core, seq)
        tc = pc()
        d = decide(CycleInputs(st, now_mono, goal, reply, error, rtt, question, teleop), self.memory, core)
        compute = pc() - tc
        self.pub_cmd.put(self._c.JointCommand(seq, time.monotonic(), d.qdot, d.stop).encode())
        self.memory = d.memory
        self.fallback.observe(d.state, d.q, d.p_tcp, self.config.period_s)
        t_work = pc()
        lateness = self._pacer.lateness(t_work)
        self._record(seq, d, (now_mono, tick, d.state_age_s, rtt, compute, t_work - t0, lateness,
                              1.0 if d.fresh else 0.0, float(self._c.STATE_CODES.get(d.state, -1)), *d.p_tcp, *d.pdot,
                              d.error_m, d.d_min_m, d.answer_age_s, d.reserve_m))
        for level, message in (*d.logs, *self.fallback.logs()):
            log.log(level, "clearance control: %s", message)
        self._publish_status(d, now_mono, seq)

    def _request(self, st: Any, now_mono: float, core: Any,
                 seq: int) -> tuple[Any, Any, BaseException | None, float]:
        """(question, reply, error, round trip s) of the distance request for the joint state, its id the cycle's
        sequence number; not asked (None, None, None, NaN) for a joint state the core refuses
        (controller.cycle.joint_state_problem)."""
        from clearance.client.errors import ClientError
        from clearance.controller.cycle import joint_state_problem

        if joint_state_problem(st, now_mono, core) is not None:
            return None, None, None, math.nan
        tq = time.perf_counter()
        try:
            question, reply = self._ask(st, seq)
        except (ClientError, ValueError) as exc:  # ValueError: e.g. no poses of the arm's clouds for these joints
            return None, None, exc, time.perf_counter() - tq
        return question, reply, None, time.perf_counter() - tq

    def _record(self, seq: int, d: Any, row: tuple[float, ...]) -> None:
        """The cycle's record (CycleLog) and its telemetry (row: control.TELEMETRY_FIELDS)."""
        self.log.add(row, d.q, d.qdot)
        m = d.memory
        self.pub_tel.put(self._c.Telemetry(seq, m.leg, m.mode, row, d.q, d.qdot, d.distances_m).encode())

    def _publish_status(self, d: Any, now_mono: float, seq: int) -> None:
        """The status on a change of state and at least every 0.1 s; a change of state logged."""
        state = self.fallback.status_state(d.state)
        if state == self._last_state and now_mono - self._last_status_t <= 0.1:
            return
        m, out = d.memory, d.out
        reason = d.status_reason or self.fallback.reason
        ev = (out.evading_pair, out.time_to_contact_s) if out is not None and out.evading_pair else None
        self.pub_status.put(self._c.Status(now_mono, state, m.leg, m.mode, d.error_m, reason, seq,
                                           self.misses, m.protective_stops, *self._c.evading_fields(ev)).encode())
        if state != self._last_state:
            log.info("clearance control: %s -> %s (leg %r, error %.3f m)", self._last_state, state, m.leg, d.error_m)
        self._last_state, self._last_status_t = state, now_mono

    # -------------------------------------------------------------- shutdown
    def shutdown(self) -> None:
        c = getattr(self, "_c", None)
        if c is not None and self.session is not None:
            try:  # leave the crane at rest
                rest = (0.0,) * self.model.dof
                self.pub_cmd.put(c.JointCommand(self.cycles + 1, time.monotonic(), rest, True).encode())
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
        return (f" after {self.cycles} cycles, {self.misses} deadline misses, {self.protective_stops} protective "
                f"stops, {self.late_used} late answers used")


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
    parser.add_argument("--cloud-period-s", type=float, default=0.1,
                        help="the longest a moving cloud (a sensor's live layer) goes between updates on the server: "
                             "an answer may differ from the last by the obstacle's speed bound over that much more "
                             "than the time between them (default 0.1 s; serve-live at 1 Hz: 1.0)")
    parser.add_argument("--fallback", choices=("stall", "first", "off"), default="stall",
                        help="stall: when the law stalls, ask the server for a plan and follow it as via points; "
                             "first: plan every goal before moving; off: the law alone (default stall)")
    parser.add_argument("--plan-time-limit-s", type=float, default=2.0,
                        help="the fallback's planning budget on the server (default 2.0 s)")
    parser.add_argument("--plan-planner", choices=("rrt_connect", "bitstar", "rrtstar"), default="rrt_connect",
                        help="the fallback's planner: rrt_connect (its first path, shortcut), bitstar or rrtstar "
                             "(shorter paths, all of the budget); default rrt_connect")
    parser.add_argument("--goal", help="initial TCP goal x,y,z (metres, world frame); else wait for one on Zenoh")
    parser.add_argument("--law", choices=("avoid", "cbf", "paper", "conventional", "servo-halt"), default="avoid",
                        help="law of the --goal and of a twist or jog naming none: avoid (the full APF law), cbf (the "
                             "safety filter), paper (the paper's equations as written), conventional (no avoidance) "
                             "or servo-halt (MoveIt Servo's: slowed to a halt near obstacles); default avoid")
    parser.add_argument("--command-timeout-s", type=float, default=0.1,
                        help="a twist or jog older than this is stale (the operator let go): the robot is brought to "
                             "rest (default 0.1 s)")
    parser.add_argument("--record", metavar="FILE.npz", help="write every cycle's record here at exit")
    parser.add_argument("--gain", action="append", default=[], metavar="NAME=VALUE",
                        help="override a law gain (controller.law.Gains field), repeatable")
    add_log_level_argument(parser)
    add_realtime_argument(parser)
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
    if not (math.isfinite(args.command_timeout_s) and args.command_timeout_s > 0.0):
        raise SystemExit(f"--command-timeout-s: expected a time > 0 s, got {args.command_timeout_s}")
    overrides.append(("command_timeout_s", args.command_timeout_s))
    from clearance.controller.arm_scene import default_scene_name

    return ControlConfig(scene_path=args.scene, scene_name=args.scene_name or default_scene_name(args.scene),
                         robot=args.robot,
                         period_s=args.period_s, query_timeout_s=args.query_timeout_s, on_time_s=args.on_time_s,
                         late_answers=args.late_answers == "on",
                         resume_after=args.resume_after, cloud_period_s=args.cloud_period_s,
                         fallback=args.fallback, plan_time_limit_s=args.plan_time_limit_s,
                         plan_planner=args.plan_planner,
                         goal=goal, mode=args.law, record_path=args.record, law_overrides=tuple(overrides),
                         transport=TransportConfig.from_args(args), realtime=args.realtime)


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    return Controller(config_from_args(args)).run()


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance control", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
