"""One control cycle as a decision: what the cycle saw and what carries over -> a command or a protective stop.

controller.loop is the shell around this module (subscribe, ask the server, decide, publish, record,
log, keep the period); this module decides and does no I/O: no Zenoh, no logging (it returns what to
log), no sleeping. ``decide(inputs, memory, config) -> Decision``:

- ``CycleInputs``: the cycle's data: the joint state as received (or None) and the monotonic time it
  was taken at, the goal if one came, the distance reply or the error its request raised instead,
  the round trip;
- ``Memory``: what carries over between cycles: stopped or not and why, the run of fresh answers (for
  resuming), the goal's leg, mode and refusal, the counters;
- ``CycleConfig``: what stays: the law, the budget's bounds, the monitored pairs and their margins,
  the links' extents by scene version, the clock;
- ``Decision``: the command (qdot, the law's output) or a protective stop (zero, the stop flag) with its
  reason; the telemetry and status fields; what to log; the next Memory.

The rules, in order. Each is a named step, a function ``step(work, config)`` that reads what the cycle
saw and what the steps before it found (``Work``), writes what it finds, and raises ``Stop(reason)``
when the cycle must not command (a ProtectiveStop or a ValueError from the checks and the law becomes
``Stop("<type>: <message>")``):

1. ``check_joint_state``: a joint state came, dated on this machine's monotonic clock and at most
   ``state_limit_s`` old (a NaN stamp, or one ahead of the clock, is no fresher than an old one),
   with one value per joint;
2. ``check_answered``: the request got a reply, not an error (ClientError: no fresh answer;
   ValueError: no request possible);
3. ``check_tied``: the reply echoes this cycle's question: its request id, the joint state's stamp and
   the digest of the inputs the server used (controller.echo.check_echo): a replayed, crossed or
   untied reply is no answer;
4. ``check_trust``: every pair checked, every monitored pair there once, in the scene's order, at the
   controller's margin, no pair outside the request (controller.trust.check_pairs);
5. ``check_consistent``: each pair's closest point on a robot link lies within that link's extent
   sphere (controller.trust.check_sides), and each pair changed since the last answer by no more than
   the robot and the obstacle can have moved (controller.continuity); the links' extents are the
   answer's scene version's, else the newest known (they change only with a link cloud); none known
   yet: a stop;
6. ``check_answer_age``: the answer's poses, by the command (the law's allowance included), no older
   than the budget's bound (controller.budget.answer_age_bound_s);
7. ``check_obstacle_states``: a cross pair (another robot's link, posed at its latest state) only on a
   state at most as old as the robot's own may be (``state_limit_s``, within the budget's answer-age
   bound); its distance reduced by how far the other robot can have moved since (its speed bound times
   the state's age and the answer's: controller.late_answer.cross_views);
8. ``late_answer_rule``: an answer that came after ``on_time_s``, or for poses older than
   ``on_time_age_s``, is used only when it proves every pair safe less what the links can have moved
   since (controller.late_answer; a cross pair's other robot since its state too); the law then sees the
   reduced distances;
9. ``run_law``: ControlLaw.step (it raises ProtectiveStop when it has no safe command);
10. ``check_command_age``: the command's own age, the law's time included, within the bound; a late
   answer proven again for that age when the law overran its allowance.

Then ``resume_rule``: out of a stop only after ``resume_after`` consecutive fresh, trusted answers (a
fresh answer is one that passed every step). A stop commands the path-preserving ramp to rest from the
last command sent (controller.stopping.stop_ramp, ISO 10218 stop category 2: every joint slowed by one
factor at the slowest joint's braking rate, as the budget assumes), with the stop flag; the law is held
at the ramp's command, so the first command after a stop starts from where the ramp is (the law's
acceleration limits hold across it).

Time comes in as numbers (when the joint state was taken, the round trip), except at the two checks
that must see the time after work the core itself does (the answer's age by the command after the
trust check, the command's age after the law): they read ``config.clock`` (time.monotonic in the
loop; a scripted clock in the tests), exactly once each per cycle that reaches them.

The law (ControlLaw) is stateful: its filters, directions and previous command are its own memory;
the core steps it, resets it when a stop begins and holds it at rest while stopped. Everything else
the cycle remembers is in ``Memory``, which ``decide`` returns anew.

Adding a rule: write ``def check_<what>(work, config) -> None`` with a docstring saying what it
refuses, raising Stop (or UntrustedDistance) with a reason that names the value and its bound; put
it in ``STEPS`` at its place (a check on the reply before ``run_law``; on the command after it). What
the step needs from the cycle is a field of ``CycleInputs`` (with a default: the shell fills it); what
it needs from the last cycle a field of ``Memory`` with a default (the step reads ``work.memory``;
what it wants remembered it puts in ``work.carry``, field name -> value, which the next Memory takes
whether the cycle commands or stops); what it finds and a later step or the telemetry needs, a field
of ``Work``. What a stop commands is ``_stop``'s (zero velocity with the stop flag).
tests/controller/test_cycle.py generates cycle inputs with their defects labelled: give the new
defect a label there, and the fail-safe properties cover it.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping

import numpy as np

from clearance.client.errors import ClientError
from clearance.controller.continuity import Allowance, check_continuity, link_spheres_world, sample_of
from clearance.controller.echo import check_echo
from clearance.controller.late_answer import cross_views, late_views
from clearance.controller.stopping import stop_ramp
from clearance.controller.trust import PairView, ProtectiveStop, UntrustedDistance, check_pairs, check_sides
from clearance.proto.control import MODE_AVOID, PROTECTIVE_STOP

#: The baseline's joint-state age limit (``late_answers`` off: the fixed rule, no answer-age bound), s.
BASELINE_STATE_LIMIT_S = 0.05


class Stop(Exception):
    """A step's verdict: no command this cycle. ``reason`` says why (the status and the log carry it)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class CycleConfig:
    """What stays from cycle to cycle.

    law : the ControlLaw (stateful: stepped, reset at a stop, held at rest). dof : the robot's joints.
    period_s : the control period (the law's dt). on_time_s, on_time_age_s : an answer within on_time_s
    for poses at most on_time_age_s old by the command is on time (else the late-answer rule).
    late_answers : False: the baseline, every late answer a stop. state_limit_s : the oldest joint
    state used. max_answer_age_s : the budget's answer-age bound (inf: none, the baseline).
    law_allowance_s : the time the law may take after the answer's age check. resume_after : fresh
    answers in a row that end a stop. expected_pairs : the monitored pairs -> their margins (m), each
    in every answer at that margin. motion_for : scene version -> the links' MotionBound, or None
    while unknown (loop.LinkExtents.motion_for: it fetches an unknown version off the loop).
    motion_latest : the newest MotionBound known, of any version, or None (the consistency checks:
    the links' extents change only when a link cloud is replaced, a world cloud's update changes the
    scene version). allowance : what the continuity check allows beyond the robot's motion
    (controller.continuity.Allowance); None: no consistency checks (a test of other rules).
    clock : monotonic seconds, read by the two age checks that must count the core's own time.
    default_mode : the law of a teleoperation command that names none (the controller's ``--law``).
    """

    law: Any
    dof: int
    period_s: float
    on_time_s: float
    on_time_age_s: float
    late_answers: bool
    state_limit_s: float
    max_answer_age_s: float
    law_allowance_s: float
    resume_after: int
    expected_pairs: Mapping[tuple[str, str], float]
    motion_for: Callable[[int], Any]
    motion_latest: Callable[[], Any] = lambda: None
    allowance: Allowance | None = None
    clock: Callable[[], float] = time.monotonic
    default_mode: str = MODE_AVOID


def age_limits(answer_age_bound_s: float, state_timeout_s: float | None, late_answers: bool) -> tuple[float, float]:
    """(max_answer_age_s, state_limit_s) of a CycleConfig: the budget's answer-age bound, and a joint state
    no older than it (or ``state_timeout_s``); the baseline (``late_answers`` off) as it was, states up to
    50 ms old and no answer-age bound."""
    if not late_answers:
        return math.inf, BASELINE_STATE_LIMIT_S if state_timeout_s is None else state_timeout_s
    return answer_age_bound_s, answer_age_bound_s if state_timeout_s is None else state_timeout_s


@dataclass(frozen=True)
class CycleInputs:
    """What one cycle saw.

    state : the latest control.JointState as received (q, qdot (dof,); stamp_s on its sender's monotonic
    clock), None before the first. now_mono_s : time.monotonic() when it was taken. goal : the
    control.Goal that came since the last cycle, or None. reply : the DistanceReply (pairs,
    scene_version), or None: not asked (a joint state the core refuses) or ``error`` instead (the
    ClientError the request raised; a ValueError: no request could be made). rtt_s : the request's
    round trip, s (NaN: not asked). question : the request's controller.echo.Question (its id, the joint
    state's stamp, the inputs' digest) that the reply must echo; None: not checked (a test of other rules).
    teleop : the operator's latest control.Twist or control.Jog since the last cycle (it ends goal mode), or
    the InvalidInput a bad one raised when decoded (dropped, the robot held), or None.
    """

    state: Any
    now_mono_s: float
    goal: Any = None
    reply: Any = None
    error: BaseException | None = None
    rtt_s: float = math.nan
    question: Any = None
    teleop: Any = None


@dataclass(frozen=True)
class Memory:
    """What carries over between cycles.

    stopped : in a protective stop. reason : why (the last stop reason; "" while commanding).
    fresh_run : consecutive cycles with a fresh, trusted answer (resume_rule). leg, mode : the last
    goal's (echoed in status and telemetry). refused : why the last goal was refused ("" if it was not).
    protective_stops : stops begun (a cycle that stops after one that commanded, or the first).
    late_used : commands issued on a late answer. last_sample : the last trusted answer
    (controller.continuity.AnswerSample), the next one's baseline, or None. last_qdot : (dof,) the
    last command sent (the stop ramp starts from it), () before the first. teleop_said : the kinds of bad
    teleoperation input already logged (each is logged once).
    """

    stopped: bool = False
    reason: str = ""
    fresh_run: int = 0
    leg: str = ""
    mode: str = MODE_AVOID
    refused: str = ""
    protective_stops: int = 0
    late_used: int = 0
    last_sample: Any = None
    last_qdot: tuple[float, ...] = ()
    teleop_said: frozenset[str] = frozenset()


@dataclass
class Work:
    """What the steps of one cycle find, filled in as they pass (module docstring).

    inputs : the cycle's. memory : the last cycle's Memory (after this cycle's goal). views : the pairs
    the law gets (late: reduced by the motion since). trusted : the pairs as the trust check passed
    them. answer_age_s : the poses' age by the command (NaN: not reached). late : the answer went through
    the late-answer rule. motion : its MotionBound. reserve_m : the largest distance taken off a pair (a late
    answer's links' motion, a cross pair's other robot's; 0: neither; NaN: not reached). what : the late
    answer, named for messages. out : the law's LawOutput. carry : Memory field -> value, what the steps want
    the next Memory to hold.
    """

    inputs: CycleInputs
    memory: Memory
    views: list[PairView] = field(default_factory=list)
    trusted: list[PairView] = field(default_factory=list)
    answer_age_s: float = math.nan
    late: bool = False
    motion: Any = None
    reserve_m: float = math.nan
    what: str = ""
    out: Any = None
    carry: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Decision:
    """What the cycle does, and what the shell publishes, records and logs.

    qdot : (dof,) the joint velocity command, rad/s / m/s (on a stop the ramp's). stop : a protective stop
    (the command's stop flag). state : the controller state (the law's, or PROTECTIVE_STOP). reason : the
    stop's reason ("" while commanding). status_reason : what the status says (the stop's reason, else
    a goal's refusal). fresh : the answer passed every step. late : the command acts on a late answer.
    state_age_s, answer_age_s, reserve_m : the joint state's age, the answer's by the command, the
    late-answer reserve (NaN where the steps did not get that far). q : (dof,) the joints recorded (zeros
    without a usable state). p_tcp, pdot : (3,) the TCP position and commanded velocity (world, m, m/s;
    NaN and zero on a stop). error_m, d_min_m : goal error and smallest distance (NaN on a stop).
    distances_m : per pair of the reply, its distance (() on a stop). out : the LawOutput (None on a
    stop). logs : (logging level, message) to log, in order. memory : the next cycle's Memory.
    """

    qdot: tuple[float, ...]
    stop: bool
    state: str
    reason: str
    status_reason: str
    fresh: bool
    late: bool
    state_age_s: float
    answer_age_s: float
    reserve_m: float
    q: tuple[float, ...]
    p_tcp: tuple[float, ...]
    pdot: tuple[float, ...]
    error_m: float
    d_min_m: float
    distances_m: tuple[float, ...]
    out: Any
    logs: tuple[tuple[int, str], ...]
    memory: Memory


# ---------------------------------------------------------------------- the steps
def take_goal(goal: Any, memory: Memory, law: Any) -> tuple[Memory, tuple[tuple[int, str], ...]]:
    """A goal that came goes to the law (an empty p_world: hold still); one the robot cannot reach
    (law.set_goal's ValueError) is refused, said in the status, and the law holds still. Its leg and
    mode are echoed either way."""
    if goal is None:
        return memory, ()
    try:
        law.set_goal(goal.p_world if len(goal.p_world) == 3 else None, goal.mode)
    except ValueError as exc:
        refused = f"goal refused: {exc}"
        return replace(memory, leg=goal.leg, mode=goal.mode, refused=refused), ((logging.WARNING, refused),)
    said = f"goal {list(goal.p_world)} ({goal.mode}, leg {goal.leg!r})"
    return replace(memory, leg=goal.leg, mode=goal.mode, refused=""), ((logging.INFO, said),)


#: How far ahead of the controller's clock a teleoperation command's stamp may be (the same clock; rounding), s.
TELEOP_AHEAD_S = 1e-3


def take_teleop(cmd: Any, now_mono_s: float, memory: Memory, config: CycleConfig
                ) -> tuple[Memory, tuple[tuple[int, str], ...]]:
    """An operator's command that came goes to the law (ControlLaw.set_twist / set_jog, aged from its stamp);
    it ends goal mode. A bad one (an InvalidInput from decoding: NaN, a bad version or frame; a joint the robot
    has not; a stamp ahead of the clock) is dropped, the robot held (the law without a command: the stop ramp
    to rest), and logged once per kind."""
    if cmd is None:
        return memory, ()
    law, mode = config.law, config.default_mode
    try:
        if isinstance(cmd, BaseException):
            raise cmd
        mode = cmd.mode or config.default_mode
        age = now_mono_s - cmd.stamp_s
        if age < -TELEOP_AHEAD_S:
            raise ValueError(f"stamp_s: expected no later than the controller's clock, got {-age * 1e3:.1f} ms ahead")
        if hasattr(cmd, "joint"):
            names = tuple(getattr(law.kin, "joint_names", ()))
            if cmd.joint not in names:
                raise ValueError(f"joint: expected one of {names}, got {cmd.joint!r}")
            law.set_jog(names.index(cmd.joint), cmd.velocity, mode, max(0.0, age))
        else:
            law.set_twist(cmd.linear_m_s, cmd.angular_rad_s or None, mode, max(0.0, age))
    except ValueError as exc:  # InvalidInput is a ValueError
        law.set_goal(None, mode)
        kind = f"{type(cmd).__name__}:{str(exc).partition(':')[0]}"
        said = () if kind in memory.teleop_said else ((logging.WARNING, f"teleoperation command dropped, robot "
                                                                         f"held: {exc}"),)
        return replace(memory, mode=mode, refused=f"teleoperation command dropped: {exc}",
                       teleop_said=memory.teleop_said | {kind}), said
    return replace(memory, leg=cmd.leg, mode=mode, refused=""), ()


def joint_state_problem(state: Any, now_mono_s: float, config: CycleConfig) -> str | None:
    """Why the joint state cannot be used (None: it can): none yet, older than state_limit_s by
    now_mono_s, a stamp not on this machine's monotonic clock (NaN, or ahead of it: every age test
    would pass it), or not one value per joint. The shell asks the server only when None."""
    if state is None:
        return "no fresh joint state"
    age, limit = now_mono_s - state.stamp_s, config.state_limit_s
    if not 0.0 <= age <= limit:
        if age > limit:
            return f"joint state too old ({age * 1e3:.1f} ms > {limit * 1e3:.1f} ms)"
        return f"joint state stamp unusable (age {age * 1e3:.1f} ms: not on this machine's monotonic clock)"
    if len(state.q) != config.dof:
        return f"joint state of {len(state.q)} joints, the robot has {config.dof}"
    return None


def check_joint_state(work: Work, config: CycleConfig) -> None:
    """Step 1: no command on a joint state that is missing, stale, undatable or of the wrong length."""
    problem = joint_state_problem(work.inputs.state, work.inputs.now_mono_s, config)
    if problem is not None:
        raise Stop(problem)


def check_answered(work: Work, config: CycleConfig) -> None:
    """Step 2: no command without a distance reply (the server gone, erroring, or later than the wait)."""
    inp = work.inputs
    if inp.reply is not None:
        return
    exc = inp.error
    if exc is None:
        raise Stop("no fresh distance answer (none came)")
    what = "no fresh distance answer" if isinstance(exc, ClientError) else "no distance request possible"
    raise Stop(f"{what} ({type(exc).__name__}: {exc})")


def check_tied(work: Work, config: CycleConfig) -> None:
    """Step 3: the reply is the answer to this cycle's question (controller.echo.check_echo: the echoed
    request id, joint-state stamp and inputs' digest); a replay of an earlier cycle's, a crossed one, or
    one from a server that does not tie its replies, is no answer."""
    if work.inputs.question is not None:
        check_echo(work.inputs.reply, work.inputs.question)


def check_trust(work: Work, config: CycleConfig) -> None:
    """Step 4: every pair of the reply trusted (controller.trust.check_pairs: numbers, directions, closest
    points, a clear pair proven beyond the law's influence distance), every monitored pair there once, in
    the scene's order, at the controller's margin, and no pair naming none of the robot's links."""
    law = config.law
    work.views = work.trusted = check_pairs(work.inputs.reply.pairs, seen_range_m=law.influence_m,
                                            expected=config.expected_pairs, links=law.kin.links)


def check_consistent(work: Work, config: CycleConfig) -> None:
    """Step 5: the pairs' closest points on the robot's links within those links' extent spheres
    (controller.trust.check_sides: a pair whose names and geometry disagree), and no pair changed since
    the last trusted answer by more than the robot's links and the obstacle's speed bound can have moved
    it (controller.continuity.check_continuity: a pair at 0.15 m that reads clear a period later). This
    answer becomes the next one's baseline, passed or refused (a genuine jump stops once). The links'
    extents: the answer's scene version's, else the newest known; none known yet: a stop."""
    if config.allowance is None:
        return
    st, reply, law = work.inputs.state, work.inputs.reply, config.law
    sample = sample_of(reply.pairs, stamp_s=st.stamp_s, q=st.q, qdot=st.qdot, scene_version=reply.scene_version)
    work.carry["last_sample"] = sample
    motion = config.motion_for(reply.scene_version) or config.motion_latest()
    if motion is None:
        raise UntrustedDistance("the links' extents are not known yet: the answer cannot be checked against what "
                                "the robot can have moved")
    check_sides(work.trusted, link_spheres_world(motion, st.q))
    prev = work.memory.last_sample
    if prev is not None:
        check_continuity(prev, sample, motion=motion, links=law.kin.links, seen_range_m=law.influence_m,
                         allowance=config.allowance)


def check_answer_age(work: Work, config: CycleConfig) -> None:
    """Step 6: the answer's poses, by the time the command goes out (now, plus the law's allowance), at
    most max_answer_age_s old: the budget's latency covers no older answer. Reads the clock."""
    st = work.inputs.state
    work.answer_age_s = age = config.clock() - st.stamp_s + config.law_allowance_s
    if age > config.max_answer_age_s:
        raise UntrustedDistance(f"distance answer too old for the budget (poses {age * 1e3:.1f} ms old by the "
                                f"command, at most {config.max_answer_age_s * 1e3:.1f} ms; round trip "
                                f"{work.inputs.rtt_s * 1e3:.1f} ms)")
    work.reserve_m = 0.0


def check_obstacle_states(work: Work, config: CycleConfig) -> None:
    """Step 7: every cross pair's other-robot state at most ``state_limit_s`` old (and within the budget's
    answer-age bound: the budget's latency covers no older obstacle either; trust refused an unknown one, inf),
    and its distance reduced by how far that robot can have moved since: obstacle_speed_m_s x (the state's age +
    the answer's, by the command) (controller.late_answer.cross_views). A late answer's rule takes the same
    reduction (late_answer.reserve_m)."""
    limit = min(config.max_answer_age_s, config.state_limit_s)
    for v in work.trusted:
        age = v.obstacle_state_age_s
        if age is not None and not age <= limit:
            raise UntrustedDistance(f"cross pair ({v.a}, {v.b}): the other robot's joint state is "
                                    f"{age * 1e3:.1f} ms old, older than {limit * 1e3:.1f} ms")
    what = f"answer (poses {work.answer_age_s * 1e3:.1f} ms old)"
    work.views, work.reserve_m = cross_views(work.trusted, age_s=work.answer_age_s,
                                             seen_range_m=config.law.influence_m, what=what)


def late_answer_rule(work: Work, config: CycleConfig) -> None:
    """Step 8: a late answer (after on_time_s, or for poses older than on_time_age_s) only when every pair,
    less what its links can have moved since its joint state (controller.late_answer), stays beyond its
    safety distance; the law then sees the reduced distances. The baseline (late_answers off) stops on
    every answer after on_time_s. Unknown link extents for the reply's scene version: a stop."""
    rtt, age = work.inputs.rtt_s, work.answer_age_s
    work.late = rtt > config.on_time_s or (config.late_answers and age > config.on_time_age_s)
    if not work.late:
        return
    if not config.late_answers:
        raise UntrustedDistance(f"distance answer late ({rtt * 1e3:.1f} ms > {config.on_time_s * 1e3:.1f} ms, "
                                f"poses {age * 1e3:.1f} ms old)")
    work.what = f"late answer ({rtt * 1e3:.1f} ms, poses {age * 1e3:.1f} ms old)"
    version = work.inputs.reply.scene_version
    work.motion = config.motion_for(version)
    if work.motion is None:
        raise UntrustedDistance(f"{work.what}: the links' extents of scene version {version} are not known yet")
    work.views, work.reserve_m = _prove_late(work, config, age, work.what)


def _prove_late(work: Work, config: CycleConfig, age_s: float, what: str) -> tuple[list[PairView], float]:
    """The trusted pairs less what their links can have moved in age_s (controller.late_answer.late_views):
    (the reduced views, the largest reserve taken, m); UntrustedDistance when a pair is no longer proven safe."""
    st, law = work.inputs.state, config.law
    moved = work.motion.per_link(st.q, st.qdot, age_s)
    return late_views(work.trusted, moved, links=law.kin.links, seen_range_m=law.influence_m, what=what, age_s=age_s)


def run_law(work: Work, config: CycleConfig) -> None:
    """Step 9: the law (controller.law.ControlLaw.step, eqs 3-11) on the joints and the checked pairs. It
    runs while stopped too (its checks count); it raises ProtectiveStop when it has no safe command (a
    contact first seen without a direction, the safety filter infeasible), ValueError on pairs it cannot
    read (a pair naming no link of the model)."""
    work.out = config.law.step(np.asarray(work.inputs.state.q), work.views, config.period_s)


def check_command_age(work: Work, config: CycleConfig) -> None:
    """Step 10: the command acts on poses at most max_answer_age_s old when it goes out (now: the law's time
    counts); a late answer is proven again for that age when the law took longer than its allowance.
    Reads the clock."""
    age_cmd = config.clock() - work.inputs.state.stamp_s
    if age_cmd > config.max_answer_age_s:
        raise UntrustedDistance(f"the command would act on poses {age_cmd * 1e3:.1f} ms old, older than the "
                                f"budget covers ({config.max_answer_age_s * 1e3:.1f} ms)")
    if work.late and age_cmd > work.answer_age_s:  # (the law ran on the views of the answer's age)
        _, work.reserve_m = _prove_late(work, config, age_cmd, f"{work.what}, by the command {age_cmd * 1e3:.1f} ms")


#: The checks of one cycle, in order (module docstring). A new rule is one more entry.
STEPS: tuple[Callable[[Work, CycleConfig], None], ...] = (
    check_joint_state, check_answered, check_tied, check_trust, check_consistent, check_answer_age,
    check_obstacle_states, late_answer_rule, run_law, check_command_age)


def run_steps(work: Work, config: CycleConfig) -> str | None:
    """Every step in order; None when all pass, else the first one's reason (a ProtectiveStop or a
    ValueError as "<type>: <message>")."""
    for step in STEPS:
        try:
            step(work, config)
        except Stop as stop:
            return stop.reason
        except (ProtectiveStop, ValueError) as exc:
            return f"{type(exc).__name__}: {exc}"
    return None


def resume_rule(fresh: bool, memory: Memory, config: CycleConfig) -> tuple[int, bool]:
    """(the run of fresh answers, whether a stop holds this cycle although every step passed): a stop holds
    until resume_after fresh, trusted answers in a row."""
    run = memory.fresh_run + 1 if fresh else 0
    return run, fresh and memory.stopped and run < config.resume_after


# ---------------------------------------------------------------------- the decision
def decide(inputs: CycleInputs, memory: Memory, config: CycleConfig) -> Decision:
    """One cycle (module docstring): the goal, the steps, the resume rule -> a command or a protective stop."""
    memory, logs = take_goal(inputs.goal, memory, config.law)
    memory, said = take_teleop(inputs.teleop, inputs.now_mono_s, memory, config)
    logs += said
    work = Work(inputs, memory)
    why = run_steps(work, config)
    fresh = why is None
    fresh_run, held = resume_rule(fresh, memory, config)
    if fresh and not held:
        return _command(work, fresh_run, memory, config, logs)
    return _stop(work, why if why is not None else memory.reason, fresh, fresh_run, memory, config, logs)


def _common(work: Work, config: CycleConfig) -> dict[str, Any]:
    """The Decision's fields a command and a stop share: the ages, the reserve, the joints recorded."""
    st, inp = work.inputs.state, work.inputs
    q = tuple(st.q) if st is not None and len(st.q) == config.dof else (0.0,) * config.dof
    return {"state_age_s": math.inf if st is None else inp.now_mono_s - st.stamp_s, "answer_age_s": work.answer_age_s,
            "reserve_m": work.reserve_m, "q": q}


def _stop(work: Work, reason: str, fresh: bool, fresh_run: int, memory: Memory, config: CycleConfig,
          logs: tuple[tuple[int, str], ...]) -> Decision:
    """A protective stop: the next step of the path-preserving ramp to rest from the last command sent
    (controller.stopping.stop_ramp: zero once at rest), with the stop flag. A stop that begins is counted and
    logged and resets the law; every stop cycle holds the law at the ramp's command."""
    stops = memory.protective_stops
    if not memory.stopped:
        stops += 1
        logs += ((logging.WARNING, f"protective stop: {reason}"),)
        config.law.reset()
    last = np.asarray(memory.last_qdot, dtype=float) if len(memory.last_qdot) == config.dof else np.zeros(config.dof)
    ramp = stop_ramp(last, config.law.a_max, config.period_s)
    config.law.hold(ramp)
    qdot = tuple(ramp.tolist())
    memory = replace(memory, **work.carry, stopped=True, reason=reason, fresh_run=fresh_run, protective_stops=stops,
                     last_qdot=qdot)
    nan = math.nan
    return Decision(qdot, True, PROTECTIVE_STOP, reason, reason, fresh, False, p_tcp=(nan,) * 3,
                    pdot=(0.0,) * 3, error_m=nan, d_min_m=nan, distances_m=(), out=None, logs=logs, memory=memory,
                    **_common(work, config))


def _command(work: Work, fresh_run: int, memory: Memory, config: CycleConfig,
             logs: tuple[tuple[int, str], ...]) -> Decision:
    """The law's command; the first after a stop says so."""
    if memory.stopped:
        logs += ((logging.INFO, f"resuming after {fresh_run} fresh answers"),)
    out = work.out
    qdot = tuple(out.qdot.tolist())
    memory = replace(memory, **work.carry, stopped=False, reason="", fresh_run=fresh_run,
                     late_used=memory.late_used + (1 if work.late else 0), last_qdot=qdot)
    return Decision(qdot, False, out.state, "", memory.refused, True, work.late,
                    p_tcp=tuple(out.p_tcp.tolist()), pdot=tuple(out.pdot.tolist()), error_m=out.error_m,
                    d_min_m=out.d_min_m, distances_m=tuple(pr.distance_m for pr in work.inputs.reply.pairs), out=out,
                    logs=logs, memory=memory, **_common(work, config))
