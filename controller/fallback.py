"""The fallback when the law stalls: a plan from the server, followed as via points by the reactive law.

The law (controller.law) is local: in a trap (a U-shaped obstacle, a wall with a window, a goal behind
a box) it ends in ``stalled``. Then the shell asks the server for a collision-free joint-space path from
the current joints to the goal (``Client.plan``, ``.../plan``, in a worker thread: never on the 10 ms
loop) and the law follows it: each via point of the plan's TCP path becomes the law's goal in turn (the
next when the TCP is within ``tol_m`` of it), the user's goal last. The law's avoidance stays active
against whatever moved since the plan (the plan is certified against the scene as it was); every answer
still goes through every check of controller.cycle: this module only chooses the goals the cycle is given.

While the plan is being computed the robot holds still (the law's goal is cancelled: the law's hold,
its avoidance still on). A plan whose search ran out of time (no path within its budget, or the request's
timeout: on a loaded machine the same search takes longer) is asked for again at once with twice the budget;
a start within its margin is backed off from again, then asked for again (both while plans are left). Any
other failure (an invalid goal, no joints for the goal, an error of the request), or the last plan's, is
reported (``reason``, a log line) and the robot holds. A stall rests at the safety distance (there a plan's start is within its margin, and the
law's budget lets only receding through), so the TCP is first backed off ``backoff_m`` away from the goal,
then the plan is asked for. With ``plan_first`` every goal is planned for at once (a goal known to be behind an
obstacle), before the law has moved. A goal gets at most ``max_plans`` plans (a stall on a plan's via point asks again from
there); after that a stall is reported as the law's.

``Fallback`` is pure (no I/O, no threads, no clock): the shell gives it each new goal (``new_goal``),
asks it for the goal of the cycle (``goal_for_cycle``) and shows it each decision (``observe``).
Planning goes through a planner object with ``start(q_start, p_goal, time_scale)`` (time_scale: the factor on the
plan's time budget) and ``poll() -> PlanResult | None``:
``ThreadPlanner`` (the shell's: a worker thread over any plan function) or ``InlinePlanner`` (a
lockstep run's: the plan computed at once).
"""
from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

import numpy as np

from clearance.proto.control import FOLLOWING as S_FOLLOWING
from clearance.proto.control import PLANNING as S_PLANNING
from clearance.proto.control import PROTECTIVE_STOP, REACHED, STALLED, Goal

#: Fallback phases: off (the user's goal, the law alone), planning (holding, a plan asked for),
#: following (on the plan's via points; the user's goal is the last one), failed (holding, reported).
#: backing: a stall rests at the safety distance (where a plan's start is within its margin and the law's
#: budget lets nothing but receding through): first back the TCP off, away from the goal, then plan.
OFF, BACKING, PLANNING, FOLLOWING, FAILED = "off", "backing", "planning", "following", "failed"
#: The start of a ThreadPlanner's error when the plan did not come back in time.
TIMED_OUT = "no plan within"


@dataclass(frozen=True)
class PlanResult:
    """What a plan request gave: ``reply`` (proto.messages.PlanReply) or ``error`` (why it did not come:
    the request's exception, a timeout, no joints for the goal), and the wall time it took (s)."""

    reply: Any = None
    error: str = ""
    elapsed_s: float = float("nan")


def via_points(tcp_world: np.ndarray, p_goal: Sequence[float], spacing_m: float) -> list[np.ndarray]:
    """The TCP points the law is sent to, in order: along the plan's sampled TCP path tcp_world (T, 3)
    (world, m), a point each time the path has gone ``spacing_m`` farther (arc length) since the last,
    then the user's goal p_goal (3,) last (the plan ends at joints whose TCP is there)."""
    path = np.asarray(tcp_world, dtype=float).reshape(-1, 3)
    out: list[np.ndarray] = []
    run = 0.0
    for a, b in pairwise(path):
        run += float(np.linalg.norm(b - a))
        if run >= spacing_m:
            out.append(b.copy())
            run = 0.0
    goal = np.asarray(p_goal, dtype=float)
    if out and float(np.linalg.norm(out[-1] - goal)) < 0.5 * spacing_m:
        out.pop()  # too close to the goal to be a step of its own
    return out + [goal]


class Fallback:
    """The fallback's state machine (module docstring).

    planner : ``start(q_start (dof,), p_goal (3,), time_scale)`` and ``poll() -> PlanResult | None``. lookahead_m : the law's
    goal is the first via point at least this far from the TCP (pure pursuit: the law moves at its speed
    bound, not slowing at each via point), m. spacing_m : the via points' spacing along the plan's TCP path (m). max_plans : plans per goal. enabled : False: the law alone (a stall is the law's).
    plan_first : every goal is planned for before the law moves (the goal is known to be behind an obstacle).
    backoff_m : on a stall the TCP is first sent this far back, away from the goal (0: plan at once);
    backoff_s : the longest the back-off takes (then the plan is asked for from wherever the robot is).
    """

    def __init__(self, planner: Any, *, lookahead_m: float = 0.35, spacing_m: float = 0.1, max_plans: int = 3,
                 enabled: bool = True, plan_first: bool = False, backoff_m: float = 0.25,
                 backoff_s: float = 2.0) -> None:
        self.planner, self.lookahead_m, self.spacing_m, self.max_plans = planner, lookahead_m, spacing_m, max_plans
        self.enabled, self.plan_first, self.backoff_m, self.backoff_s = enabled, plan_first, backoff_m, backoff_s
        self._backing: tuple[np.ndarray, float, str] | None = None  # (target (3,), seconds left, why)
        self.phase, self.reason = OFF, ""
        self.user: Goal | None = None
        self.vias: list[np.ndarray] = []
        self.plans = 0
        self.last: PlanResult | None = None
        self._time_scale = 1.0
        self._out: Goal | None = None
        self._logs: list[tuple[int, str]] = []
        self._enabled, self._first = enabled, plan_first  # this goal's (new_goal: the goal's fallback, if it says)

    def new_goal(self, goal: Goal) -> None:
        """A goal from outside: the law alone again, the plan count reset; the goal's ``fallback`` ("stall",
        "first", "off") in place of the controller's (``enabled``, ``plan_first``) for this goal, "" keeps them."""
        self.user = goal if len(goal.p_world) == 3 else None
        policy = getattr(goal, "fallback", "")
        self._enabled = (self.enabled if not policy else policy != "off") and self.planner is not None
        self._first = self.plan_first if not policy else policy == "first"
        self.phase, self.reason, self.vias, self.plans, self._out, self._backing = OFF, "", [], 0, None, None

    def goal_for_cycle(self) -> Goal | None:
        """The goal the fallback sets for this cycle (a via point, the user's goal, or a hold), or None."""
        out, self._out = self._out, None
        return out

    def logs(self) -> list[tuple[int, str]]:
        """(logging level, message) said since the last call."""
        out, self._logs = self._logs, []
        return out

    def status_state(self, state: str) -> str:
        """The state to report for the law's ``state``: ``planning`` while a plan is asked for, ``following``
        on a via point before the goal, ``stalled`` after a failed plan; a protective stop always as such."""
        if state == PROTECTIVE_STOP or self.phase == OFF:
            return state
        if self.phase == FAILED:
            return STALLED
        if self.phase in (PLANNING, BACKING):
            return S_PLANNING
        return S_FOLLOWING if len(self.vias) > 1 else state

    def observe(self, state: str, q: Sequence[float], p_tcp: Sequence[float], dt_s: float = 0.01) -> None:
        """One decision seen: the law's (or the stop's) ``state``, the joints q (dof,) and TCP p_tcp (3,);
        dt_s : the control period (the back-off's clock)."""
        if self.user is None or not self._enabled:
            return
        if self.phase == PLANNING:
            self._poll(q, p_tcp)
        elif state == PROTECTIVE_STOP:
            return
        elif self.phase == BACKING:
            self._back(state, q, p_tcp, dt_s)
        elif self.phase == FOLLOWING:
            self._follow(state, q, p_tcp)
        elif self.phase == OFF and self._first and self.plans == 0:
            self._ask(q, "the goal is behind an obstacle")
        elif self.phase == OFF and state == STALLED:
            self._back_off(q, p_tcp, "the law stalled")

    def _back_off(self, q: Sequence[float], p_tcp: Sequence[float], why: str) -> None:
        """Send the TCP backoff_m away from the goal (the law recedes from what it rests against), then plan."""
        p = np.asarray(p_tcp, dtype=float)
        away = p - np.asarray(self.user.p_world, dtype=float)
        n = float(np.linalg.norm(away))
        if self.backoff_m <= 0.0 or n < 1e-9 or self.plans >= self.max_plans:
            self._ask(q, why)
            return
        target = p + self.backoff_m * away / n
        self.phase, self.reason, self._backing = BACKING, f"fallback: {why}, backing off", (target, self.backoff_s, why)
        self._out = Goal(tuple(float(x) for x in target), self.user.mode, self.user.leg)
        self._logs.append((logging.INFO, (f"fallback: {why} {self._goal_text()}; backing off "
                                          f"{self.backoff_m:.2f} m to {np.round(target, 3).tolist()} first")))

    def _back(self, state: str, q: Sequence[float], p_tcp: Sequence[float], dt_s: float) -> None:
        target, left, why = self._backing
        left -= dt_s
        self._backing = (target, left, why)
        near = float(np.linalg.norm(np.asarray(p_tcp, dtype=float) - target)) < 0.05
        if near or left <= 0.0 or state in (STALLED, REACHED):
            self._ask(q, why)

    def _ask(self, q: Sequence[float], why: str, time_scale: float = 1.0) -> None:
        if self.plans >= self.max_plans:
            self._fail(f"{why}; no plan left for this goal ({self.plans} asked)")
            return
        self.plans += 1
        self.phase, self.reason = PLANNING, f"fallback: {why}, planning"
        self._out = Goal((), self.user.mode, self.user.leg)  # hold while the plan comes
        self._logs.append((logging.INFO, (f"fallback: {why} {self._goal_text()}; asking for plan {self.plans} from "
                                          f"q = {np.round(np.asarray(q, dtype=float), 4).tolist()}")))
        self._time_scale = time_scale
        self.planner.start(np.asarray(q, dtype=float), np.asarray(self.user.p_world, dtype=float), time_scale)

    def _poll(self, q: Sequence[float], p_tcp: Sequence[float]) -> None:
        res = self.planner.poll()
        if res is None:
            return
        self.last = res
        rep = res.reply
        if res.error or rep is None or rep.status != "solved":
            why = res.error or (f"{rep.status}: {rep.message}" if rep is not None else "no reply")
            failed = f"plan {self.plans} failed after {res.elapsed_s:.2f} s ({why})"
            out_of_time = (rep is not None and rep.status == "failed") or res.error.startswith(TIMED_OUT)
            if self.plans < self.max_plans and out_of_time:
                self._logs.append((logging.INFO, f"fallback: {failed}; asking again with twice the time"))
                self._ask(q, "the last plan ran out of time", 2.0 * self._time_scale)
            elif self.plans < self.max_plans and rep is not None and rep.status == "invalid_start":
                self._logs.append((logging.INFO, f"fallback: {failed}; backing off again"))
                self._back_off(q, p_tcp, "the plan's start was within its margin")
            else:
                self._fail(failed.replace(f"plan {self.plans} failed", "plan failed"))
            return
        self.vias = via_points(np.asarray(rep.tcp_world), self.user.p_world, self.spacing_m)
        self.phase, self.reason = FOLLOWING, ""
        self._logs.append((logging.INFO, (f"fallback: plan {self.plans} in {res.elapsed_s:.2f} s ({rep.planner}, "
                                          f"{len(rep.waypoints_q)} via joints, {rep.duration_s:.1f} s): following "
                                          f"{len(self.vias)} TCP via points to {self._goal_text()}")))
        # the plan's TCP via points in full, for whoever follows the log (the demo's report draws them)
        vias = [[round(float(x), 4) for x in v] for v in self.vias]
        said = f"fallback: plan {self.plans} TCP via points of leg {self.user.leg!r} (world, m): {vias}"
        self._logs.append((logging.INFO, said))
        self._send()

    def _follow(self, state: str, q: Sequence[float], p_tcp: Sequence[float]) -> None:
        if state == STALLED:
            self._back_off(q, p_tcp, "the law stalled on the plan" if len(self.vias) > 1 else "the law stalled again")
            return
        if len(self.vias) == 1 and state == REACHED:
            self.phase = OFF  # done: the law alone on the user's goal
            return
        p = np.asarray(p_tcp, dtype=float)
        passed = 0
        while len(self.vias) - passed > 1 and float(np.linalg.norm(p - self.vias[passed])) < self.lookahead_m:
            passed += 1
        if passed:  # a new goal only when it moved on (a pinned robot keeps its goal: the law's stall shows)
            del self.vias[:passed]
            self._send()

    def _send(self) -> None:
        self._out = Goal(tuple(float(x) for x in self.vias[0]), self.user.mode, self.user.leg)

    def _fail(self, why: str) -> None:
        self.phase, self.reason = FAILED, f"fallback: {why}; holding"
        self._out = Goal((), self.user.mode, self.user.leg)
        self._logs.append((logging.WARNING, f"{self.reason} ({self._goal_text()})"))

    def _goal_text(self) -> str:
        return f"goal {[round(float(x), 3) for x in self.user.p_world]} (leg {self.user.leg!r})"


def goal_joints(model: Any, p_goal: Sequence[float], q_seed: Sequence[float]) -> np.ndarray:
    """Joints (dof,) with the TCP at p_goal (3,), from the seed's side (controller.law.solve_tcp_ik: the
    redundancy by the posture term); ValueError when none is found."""
    from clearance.controller.law import solve_tcp_ik

    return solve_tcp_ik(model, p_goal, q_seed)


def plan_function(model: Any, plan_q: Callable[[np.ndarray, np.ndarray, float], Any]) -> Callable[..., Any]:
    """(q_start, p_goal, time_scale) -> PlanReply: the goal's joints (goal_joints, seeded at q_start), then
    plan_q(q_start, q_goal, time_scale) (``Client.plan`` over Zenoh, or the engine's planner in process; time_scale
    multiplies its time budget)."""
    def plan(q_start: np.ndarray, p_goal: np.ndarray, time_scale: float = 1.0) -> Any:
        return plan_q(q_start, goal_joints(model, p_goal, q_start), time_scale)

    return plan


class InlinePlanner:
    """The plan computed at once by ``plan(q_start, p_goal, time_scale)`` (a lockstep run: no wall time passes)."""

    def __init__(self, plan: Callable[[np.ndarray, np.ndarray], Any]) -> None:
        self._plan, self._result = plan, None

    def start(self, q_start: np.ndarray, p_goal: np.ndarray, time_scale: float = 1.0) -> None:
        self._result = _run(self._plan, q_start, p_goal, time_scale)

    def poll(self) -> PlanResult | None:
        out, self._result = self._result, None
        return out


class ThreadPlanner:
    """``plan(q_start, p_goal, time_scale)`` in a worker thread (the loop polls; it never waits). A plan not back
    within ``timeout_s`` (plus ``budget_s`` (time_scale - 1): a plan asked for with more time is waited for that much
    longer; budget_s is the plan's time budget at scale 1) is given up (its thread left to end on its own; its
    answer is dropped)."""

    def __init__(self, plan: Callable[..., Any], timeout_s: float, clock: Callable[[], float],
                 budget_s: float = 0.0) -> None:
        self._plan, self.timeout_s, self._clock, self.budget_s = plan, timeout_s, clock, budget_s
        self._box: list | None = None
        self._t0, self._scale = 0.0, 1.0

    def start(self, q_start: np.ndarray, p_goal: np.ndarray, time_scale: float = 1.0) -> None:
        box: list = []
        self._box, self._t0, self._scale = box, self._clock(), time_scale
        threading.Thread(target=lambda: box.append(_run(self._plan, q_start, p_goal, time_scale)),
                         name="clearance-control-plan", daemon=True).start()

    def poll(self) -> PlanResult | None:
        if self._box is None:
            return None
        if self._box:
            out, self._box = self._box[0], None
            return out
        waited = self._clock() - self._t0
        limit_s = self.timeout_s + self.budget_s * (self._scale - 1.0)
        if waited > limit_s:
            self._box = None
            return PlanResult(error=f"{TIMED_OUT} {limit_s:.1f} s", elapsed_s=waited)
        return None


def _run(plan: Callable[..., Any], q_start: np.ndarray, p_goal: np.ndarray, time_scale: float) -> PlanResult:
    import time

    t0 = time.perf_counter()
    try:
        return PlanResult(reply=plan(q_start, p_goal, time_scale), elapsed_s=time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001  (any: the request's error, no joints for the goal: reported, the robot holds)
        return PlanResult(error=f"{type(exc).__name__}: {exc}", elapsed_s=time.perf_counter() - t0)

