"""The fail-safe at the decision core (controller/cycle.py), without processes: properties over sequences of cycles.

Each cycle is generated with its defect named: a joint state that is missing, stale, stamped ahead of
the clock or NaN, or of the wrong length; a reply that is missing, an error of the request, untrusted
(a NaN or -inf distance, a pair answered twice or in the other order, a monitored pair missing, another
margin, a bad direction, closest points that disagree, a clear pair not proven far enough), naming no
link of the robot, too old for the budget, late and not proving its pairs safe (a pair 0.5 mm beyond
its safety distance, a penetrating pair, link extents unknown for its scene version, a pair proven for
the answer's age but not for the command's), or a command older than the budget by the time the law is
done. 120 seeded sequences cover every defect kind (checked); hypothesis searches combinations of
several in one cycle (derandomized) and shrinks a failing sequence. The crane of the paper scene, its
real law (controller.law) and the real trust, budget and late-answer checks decide; replies are
decoded from msgpack as the client decodes them; a scripted clock gives the two reads of the core's
age checks.

The oracle is the rule as written, over the generator's labels (not the core's own flags): a cycle
with a defect is a stop naming that defect; a stop holds until ``resume_after`` clean cycles in a row;
the first command after a stop starts from rest (within one period's acceleration); the counters
count stops begun and commands on late answers.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clearance.client.errors import NoServer, RequestTimeout, ServerError
from clearance.controller.cycle import (
    STEPS,
    CycleConfig,
    CycleInputs,
    Memory,
    age_limits,
    decide,
    joint_state_problem,
)
from clearance.controller.late_answer import LinkSphere, MotionBound
from clearance.controller.law import ControlLaw, Gains, solve_tcp_ik
from clearance.controller.loop import Pacer
from clearance.controller.robot import CraneKinematics
from clearance.proto import codec, control
from clearance.proto.messages import DistanceReply
from clearance.server.model.kinematics import link_poses, tcp_position
from clearance.server.scene import load_scene, robot_from_scene, scene_table

TABLE = scene_table(None)
M = robot_from_scene(TABLE, "crane")
PAIRS = [(p["a"], p["b"], float(p["margin_m"])) for p in TABLE["pairs"]]
EXPECTED = {(a, b): m for a, b, m in PAIRS}
_a = math.radians(30)
Q0 = solve_tcp_ik(M, (2.5 * math.cos(_a), 2.5 * math.sin(_a), 1.0), (M.lower + M.upper) / 2)
QDOT0 = 0.5 * M.v_max  # what the states report: the late-answer bound grows with it
GOAL = tuple((tcp_position(M, Q0) + [0.0, -0.5, 0.0]).tolist())
FAR_GOAL = (50.0, 0.0, 1.0)  # beyond the crane's reach (the crane's law goes as far as it can)
PERIOD_S = 0.01
T0 = 5000.0  # the scripted monotonic clock at cycle 0
DOF = M.dof


def _spheres() -> dict[str, LinkSphere]:
    out = {}
    for name, c in load_scene(None).clouds.items():
        p = c.points_local
        centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
        out[name] = LinkSphere(centre, float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())))
    return out


MOTION = MotionBound(CraneKinematics(M), _spheres())
POSES = link_poses(M, Q0)

# ---------------------------------------------------------------------- the generator
STATE_DEFECTS = {"none": "no fresh joint state", "stale": "joint state too old",
                 "future": "joint state stamp unusable", "nan_stamp": "joint state stamp unusable",
                 "short": "joint state of 3 joints", "long": "joint state of 5 joints"}
REQUEST_DEFECTS = {"no_reply": "no fresh distance answer (none came)",
                   "timeout": "no fresh distance answer (RequestTimeout", "no_server": "(NoServer",
                   "server_error": "(ServerError: [internal]", "no_request": "no distance request possible (ValueError"}
TRUST_DEFECTS = {"nan_distance": "distance nan", "minus_inf": "distance -inf",
                 "twice": "answered twice", "swapped": "answered as (environment, boom)",
                 "missing_pair": "missing from the answer", "other_margin": "is not the controller's",
                 "bad_direction": "direction of length 0.5", "points_disagree": "disagree with distance",
                 "short_bound": "only proven beyond 0.3"}
#: answers the rules pass on time: every pair clear; the grabber 0.15-0.55 m from the environment; every pair
#: 0.9 m away; the grabber 0.5 mm beyond its safety distance (tight: no late answer proves it); the grabber
#: beyond its safety distance by what it can move in the answer's age and 2 ms more, halfway (marginal: a
#: late answer proves it, but not for a command 2 ms later). Penetrating (the grabber 1 cm inside the
#: environment, the server's signed distance): trusted on time, never proven by a late answer.
GOOD_ANSWERS = ("clear", "near", "far", "tight", "marginal")
ANSWERS = GOOD_ANSWERS * 3 + ("penetrating",) + tuple(REQUEST_DEFECTS) + tuple(TRUST_DEFECTS) + ("unknown_link",)
#: on_time; old_poses: on time, for poses 21-28 ms old (late by age); late: 5.1-7 ms; late_overrun: late, and
#: the law 4 ms (over its 2 ms allowance, within the bound); too_old: late, for poses over 30 ms old by the
#: command; command_too_old: on time, the law done over 30 ms after the state
CLEAN_TIMINGS = ("on_time", "on_time", "old_poses", "late", "late_overrun")
TIMINGS = CLEAN_TIMINGS * 2 + ("too_old", "command_too_old")
GOALS = (None,) * 12 + ("reach", "reach", "far", "cancel")
_U = st.floats(0.0, 1.0)


@dataclass(frozen=True)
class Spec:
    """One cycle as generated: state kind, answer kind, timing, goal, a fraction placing the ages, whether
    a reply is given even for a refused joint state (the shell would not ask), scene version 2 (no known
    link extents)."""

    state: str
    answer: str
    timing: str
    goal: str | None
    u: float
    asked: bool
    version2: bool


#: one defect each, made from a clean cycle: name -> the change
DEFECTS = {
    **{k: {"state": k} for k in STATE_DEFECTS}, **{k: {"answer": k} for k in REQUEST_DEFECTS},
    **{k: {"answer": k} for k in TRUST_DEFECTS}, "unknown_link": {"answer": "unknown_link", "timing": "on_time"},
    "unknown_link_late": {"answer": "unknown_link", "timing": "late"}, "too_old": {"timing": "too_old"},
    "command_too_old": {"timing": "command_too_old"}, "tight_late": {"answer": "tight", "timing": "late"},
    "tight_old_poses": {"answer": "tight", "timing": "old_poses"},
    "penetrating_late": {"answer": "penetrating", "timing": "late"},
    "marginal_overrun": {"answer": "marginal", "timing": "late_overrun"},
    "extents_unknown": {"version2": True, "timing": "late"},
}
STATES = ("fresh",) * 4 + tuple(STATE_DEFECTS)


def _pick(rng: np.random.Generator, options: tuple | list):
    return options[int(rng.integers(len(options)))]


def clean_spec(rng: np.random.Generator) -> Spec:
    """A cycle with no defect by construction: a fresh state, a clean answer, a clean timing."""
    return Spec("fresh", _pick(rng, ("clear", "near", "far")), _pick(rng, CLEAN_TIMINGS), _pick(rng, GOALS),
                float(rng.random()), True, False)


def any_spec(rng: np.random.Generator) -> Spec:
    """Any combination: several defects at once, or none (the oracle, ``defect``, says which comes first)."""
    return Spec(_pick(rng, STATES), _pick(rng, ANSWERS), _pick(rng, TIMINGS), _pick(rng, GOALS), float(rng.random()),
                bool(rng.random() < 0.5), bool(rng.random() < 0.2))


def random_scenario(rng: np.random.Generator) -> tuple[int, bool, list[Spec]]:
    """(resume_after 1-3, late_answers (3 in 4), 8-24 cycles): each cycle has one defect (DEFECTS, uniform) at
    the scenario's rate (5-40 %), a combination now and then, else it is clean; the first sets the goal."""
    resume_after, late_answers = int(rng.integers(1, 4)), bool(rng.random() < 0.75)
    rate = _pick(rng, (0.05, 0.15, 0.3, 0.4))
    cycles = []
    for _ in range(int(rng.integers(8, 25))):
        roll = rng.random()
        if roll < rate * 0.1:
            cycles.append(any_spec(rng))
        elif roll < rate:
            change = DEFECTS[_pick(rng, sorted(DEFECTS))]
            cycles.append(replace(clean_spec(rng), **change, asked=bool(rng.random() < 0.5)))
        else:
            cycles.append(clean_spec(rng))
    return resume_after, late_answers, [replace(cycles[0], goal="reach")] + cycles[1:]


#: for hypothesis (it shrinks a failing sequence): any combination of the generator's kinds
hyp_specs = st.builds(Spec, st.sampled_from(STATES), st.sampled_from(ANSWERS), st.sampled_from(TIMINGS),
                      st.sampled_from(GOALS), st.floats(0.0, 1.0), st.booleans(), st.booleans())
hyp_scenarios = st.tuples(st.sampled_from((1, 2, 3)), st.booleans(), st.lists(hyp_specs, min_size=1, max_size=16)).map(
    lambda t: (t[0], t[1], [replace(t[2][0], goal="reach")] + t[2][1:]))


class ScriptedClock:
    """The core's clock: this cycle's two reads (the answer's age check, the command's), no more."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.reads = 0

    def load(self, *times: float) -> None:
        self.times, self.reads = list(times), 0

    def __call__(self) -> float:
        self.reads += 1
        assert self.times, "the core read the clock more than once per age check"
        return self.times.pop(0)


def _late_rtt(s: Spec) -> bool:
    return s.timing in ("late", "late_overrun", "too_old")


def _times(s: Spec, now: float) -> tuple[float, float, float]:
    """(state age, round trip, law time) of the spec, s."""
    age = {"old_poses": 0.019 + 0.005 * s.u, "too_old": 0.024 + 0.005 * s.u}.get(s.timing, 0.008 * s.u)
    rtt = 0.0051 + 0.0019 * s.u if _late_rtt(s) else 0.0003 + 0.0017 * s.u
    law = {"late_overrun": 0.004, "command_too_old": 0.031 + 0.02 * s.u}.get(s.timing, 0.0005)
    return age, rtt, law


def _stamp(s: Spec, now: float, age: float) -> float:
    return {"stale": now - 0.06 - 10.0 * s.u, "future": now + 0.0005 + 3600.0 * s.u,
            "nan_stamp": math.nan}.get(s.state, now - age)


def _pair(a: str, b: str, margin: float, d: float, lb: float | None = None) -> dict:
    """A pair of the reply as the server sends it: finite d along +z from link a's origin, or clear (d inf)."""
    if math.isinf(d):
        return {"a": a, "b": b, "distance_m": d, "lower_bound_m": 0.7 if lb is None else lb,
                "point_a_world": [math.nan] * 3, "point_b_world": [math.nan] * 3, "direction_world": [0.0] * 3,
                "margin_m": margin, "within_margin": False}
    pa = POSES[a][:3, 3] if a in POSES else np.array([1.0, 0.0, 1.0])
    return {"a": a, "b": b, "distance_m": d, "lower_bound_m": d, "point_a_world": pa.tolist(),
            "point_b_world": (pa - [0.0, 0.0, d]).tolist(), "direction_world": [0.0, 0.0, 1.0], "margin_m": margin,
            "within_margin": d <= margin}


def _reply(s: Spec, answer_age_s: float) -> DistanceReply:
    """The reply of the spec's answer kind, encoded and decoded as on the wire (answer_age_s: the age its poses
    will have by the core's check, for the marginal pair)."""
    g_margin = EXPECTED[("grabber", "environment")]
    near = {"clear": math.inf, "near": 0.15 + 0.4 * s.u, "far": 0.9, "tight": g_margin + 0.0005,
            "penetrating": -0.01}.get(s.answer, 0.3)
    if s.answer == "marginal":
        near = g_margin + (_moved(answer_age_s)["grabber"] + _moved(answer_age_s + 0.002)["grabber"]) / 2
    pairs = [_pair(a, b, m, near if (a, b) == ("grabber", "environment") else (0.9 if s.answer == "far" else math.inf))
             for a, b, m in PAIRS]
    g = pairs[0]
    if s.answer == "nan_distance":
        g["distance_m"] = math.nan
    elif s.answer == "minus_inf":
        g["distance_m"] = -math.inf
    elif s.answer == "twice":
        pairs.append(dict(pairs[1]))
    elif s.answer == "swapped":  # (boom, environment) as (environment, boom), its geometry mirrored
        p1 = pairs[1]
        pairs[1] = {**p1, "a": p1["b"], "b": p1["a"], "point_a_world": p1["point_b_world"],
                    "point_b_world": p1["point_a_world"], "direction_world": [-x + 0.0 for x in p1["direction_world"]]}
    elif s.answer == "missing_pair":
        del pairs[1]
    elif s.answer == "other_margin":
        pairs[2]["margin_m"] = 0.0
    elif s.answer == "bad_direction":
        g["direction_world"] = [0.0, 0.0, 0.5]
    elif s.answer == "points_disagree":
        g["point_b_world"][0] += 0.01
    elif s.answer == "short_bound":
        pairs[3] = _pair(*PAIRS[3][:2], PAIRS[3][2], math.inf, lb=0.3)
    elif s.answer == "unknown_link":
        pairs.append(_pair("payload", "environment", 0.1, 0.3))
    data = codec.dumps({"pairs": pairs, "scene_version": 2 if s.version2 else 1}, codec.MSGPACK)
    return DistanceReply.decode(data)


def _moved(age_s: float) -> dict[str, float]:
    """How far each link of the crane can have moved in age_s from the generated joint state (late_answer)."""
    return MOTION.per_link(Q0, QDOT0, age_s)


@dataclass(frozen=True)
class Ages:
    """The ages the core will find for a cycle: the answer's by its check, the command's after the law, s."""

    answer_s: float
    command_s: float


def inputs_of(s: Spec, k: int, clock: ScriptedClock) -> tuple[CycleInputs, Ages]:
    """Cycle k of a scenario: its inputs and ages, and the clock loaded with the two reads the core may take."""
    now = T0 + PERIOD_S * k
    age, rtt, law_s = _times(s, now)
    stamp = _stamp(s, now, age)
    q = {"short": Q0[:-1], "long": np.r_[Q0, 0.0]}.get(s.state, Q0)
    state = None if s.state == "none" else control.JointState(k, k * PERIOD_S, stamp, tuple(q), tuple(QDOT0[:len(q)])
                                                             if len(q) == DOF else tuple(np.zeros(len(q))))
    t_check = now + rtt + 0.0001
    t_cmd = stamp + law_s if s.timing == "command_too_old" else t_check + law_s
    clock.load(t_check, t_cmd)
    ages = Ages(t_check - stamp + 0.002, t_cmd - stamp)
    goal = {"reach": control.Goal(GOAL), "far": control.Goal(FAR_GOAL), "cancel": control.Goal(())}.get(s.goal)
    if s.state != "fresh" and not s.asked:
        return CycleInputs(state, now, goal), ages  # what the shell sends: it did not ask
    errors = {"timeout": RequestTimeout("no answer within 7 ms"), "no_server": NoServer("no server answered"),
              "server_error": ServerError("internal", "engine failed"), "no_request": ValueError("no poses for q")}
    if s.answer in errors:
        return CycleInputs(state, now, goal, None, errors[s.answer], rtt), ages
    reply = None if s.answer == "no_reply" else _reply(s, ages.answer_s)
    return CycleInputs(state, now, goal, reply, None, rtt), ages


def defect(s: Spec, late_answers: bool, has_goal: bool = True) -> str | None:
    """The rule as written, at the generator's level: what this cycle's stop must name (None: no defect).
    has_goal : the law has a goal this cycle (without one it commands zero and reads no pair: a pair
    naming no link of the robot is then no defect of an on-time answer; the late-answer rule still
    refuses it)."""
    if s.state != "fresh":
        return STATE_DEFECTS[s.state]
    if s.answer in REQUEST_DEFECTS:
        return REQUEST_DEFECTS[s.answer]
    if s.answer in TRUST_DEFECTS:
        return TRUST_DEFECTS[s.answer]
    if s.answer == "unknown_link":  # the trust check holds every pair to the robot's links (and the request)
        return "names none of the robot's links"
    if late_answers and s.timing == "too_old":
        return "too old for the budget"
    if _late_rtt(s) and not late_answers:
        return "distance answer late"
    if late_answers and (_late_rtt(s) or s.timing == "old_poses"):
        if s.version2:
            return "are not known yet"
        if s.answer in ("tight", "penetrating"):
            return "may have closed since, is not beyond its safety distance"
        if s.answer == "marginal" and s.timing == "late_overrun":
            return ", by the command "
    if late_answers and s.timing == "command_too_old":
        return "the command would act on poses"
    return None


def late_command(s: Spec, late_answers: bool) -> bool:
    """A clean cycle whose answer goes through the late-answer rule."""
    return late_answers and (_late_rtt(s) or s.timing == "old_poses")


def config_of(resume_after: int, late_answers: bool, clock: ScriptedClock) -> CycleConfig:
    """The loop's configuration (its defaults: controller.loop.ControlConfig) for a new law of the crane."""
    max_age, state_limit = age_limits(0.03, None, late_answers)
    return CycleConfig(law=ControlLaw(M, Gains()), dof=DOF, period_s=PERIOD_S, on_time_s=0.005, on_time_age_s=0.02,
                       late_answers=late_answers, state_limit_s=state_limit, max_answer_age_s=max_age,
                       law_allowance_s=0.002, resume_after=resume_after, expected_pairs=EXPECTED,
                       motion_for=lambda v: MOTION if v == 1 else None, clock=clock)


def run(resume_after: int, late_answers: bool, cycles: list[Spec]) -> tuple[list, list[Ages], CycleConfig]:
    """The scenario's cycles through decide: (decisions, ages, the config)."""
    clock = ScriptedClock()
    cfg = config_of(resume_after, late_answers, clock)
    memory, out, ages = Memory(), [], []
    for k, s in enumerate(cycles):
        inputs, a = inputs_of(s, k, clock)
        d = decide(inputs, memory, cfg)
        assert clock.reads <= 2
        out.append(d)
        ages.append(a)
        memory = d.memory
    return out, ages, cfg


# ---------------------------------------------------------------------- the properties
def _one_step_from(qdot: tuple[float, ...], prev: np.ndarray, law: ControlLaw) -> None:
    """One period's acceleration from the last command sent at most: joint by joint, and at the TCP."""
    dq = np.asarray(qdot) - prev
    assert np.all(np.abs(dq) <= law.a_max * PERIOD_S * (1 + 1e-9) + 1e-12), (dq, law.a_max * PERIOD_S)
    J = law.kin.frames(Q0).tcp_jacobian()
    assert np.linalg.norm(J @ dq) <= law.g.tcp_acc_max_m_s2 * PERIOD_S * (1 + 1e-9) + 1e-12


def _ramp_from(qdot: tuple[float, ...], prev: np.ndarray, law: ControlLaw) -> None:
    """A stop's command: the next step of the path-preserving ramp from the last command sent (braking only, on
    the line to rest, controller.stopping.stop_ramp)."""
    from clearance.controller.stopping import stop_ramp

    assert np.array_equal(np.asarray(qdot), stop_ramp(prev, law.a_max, PERIOD_S)), (qdot, prev)


def check_scenario(resume_after: int, late_answers: bool, cycles: list[Spec]) -> Counter:
    """Every property over one sequence (module docstring), against the rule as written over the labels;
    returns what it saw (defects by kind, held stops, resumes by resume_after, late commands)."""
    decisions, ages, cfg = run(resume_after, late_answers, cycles)
    seen: Counter = Counter()
    prev = np.zeros(DOF)  # the last command sent
    stopped, run_len, stops_begun, late_commands, last_reason, has_goal = False, 0, 0, 0, "", False
    for k, (s, d) in enumerate(zip(cycles, decisions, strict=True)):
        has_goal = has_goal if s.goal is None else s.goal != "cancel"
        why = defect(s, late_answers, has_goal)
        run_len = run_len + 1 if why is None else 0
        stop = why is not None or (stopped and run_len < resume_after)
        where = (k, s, d.reason, resume_after, late_answers)
        assert d.stop == stop, where
        assert d.fresh == (why is None), where
        if why is not None:
            assert why in d.reason, where  # the stop names its defect
            last_reason = d.reason
            seen[why] += 1
        if stop:
            assert d.reason and d.status_reason == d.reason, where  # every stop carries its reason
            assert d.state == control.PROTECTIVE_STOP and d.distances_m == (), where
            _ramp_from(d.qdot, prev, cfg.law)
            if why is None:
                assert d.reason == last_reason, where  # a held stop keeps the reason it began with
                seen["held"] += 1
            stops_begun += not stopped
        else:
            _check_command(d, s, k, stopped, late_answers, ages[k], cfg, where, prev)
            late_commands += d.late
            seen[f"resumed, resume_after {resume_after}"] += stopped
            seen["late command"] += d.late
        stopped = stop
        prev = np.asarray(d.qdot)
    m = decisions[-1].memory
    assert (m.stopped, m.fresh_run, m.protective_stops, m.late_used) == (stopped, run_len, stops_begun, late_commands)
    return seen


def _check_command(d, s: Spec, k: int, after_stop: bool, late_answers: bool, ages: Ages, cfg: CycleConfig,
                   where: tuple, prev: np.ndarray) -> None:
    """A command: finite, the law's, from where the stop ramp is after a stop, late exactly when the rule says,
    its reserve."""
    assert len(d.qdot) == DOF and all(math.isfinite(v) for v in d.qdot), where
    assert d.state != control.PROTECTIVE_STOP and d.reason == "", where
    if after_stop or k == 0:
        _one_step_from(d.qdot, prev, cfg.law)  # a resumed command starts from the ramp's (rest at k = 0)
    assert d.late == late_command(s, late_answers), where
    if d.late:  # the reserve taken: the pairs' motion by the later of the two ages
        moved = _moved(max(ages.answer_s, ages.command_s))
        assert d.reserve_m == max(moved.get(a, 0.0) + moved.get(b, 0.0) for a, b, _ in PAIRS), where
    else:
        assert d.reserve_m == 0.0, where


def test_no_command_on_what_cannot_be_trusted_and_a_stop_holds_until_fresh_answers():
    """120 seeded sequences, every defect kind in them many times (checked), every property of each."""
    rng = np.random.default_rng(20240611)
    seen: Counter = Counter()
    for _ in range(120):
        seen += check_scenario(*random_scenario(rng))
    rare = {why: seen[why] for why in {defect(replace(Spec("fresh", "clear", "on_time", None, 0.5, True, False),
                                                      **change), True) for change in DEFECTS.values()}
            if seen[why] < 5}
    assert not rare, rare  # the generator covers each defect (its message) at least 5 times
    assert seen["held"] >= 20 and seen["late command"] >= 100, seen
    assert all(seen[f"resumed, resume_after {r}"] >= 10 for r in (1, 2, 3)), seen


@settings(max_examples=30, deadline=None, derandomize=True, database=None)
@given(hyp_scenarios)
def test_any_combination_of_defects_is_a_stop_naming_the_first(scenario):
    """Hypothesis over combinations (several defects in one cycle, in any order of cycles); it shrinks a
    failing sequence to the shortest."""
    check_scenario(*scenario)


@settings(max_examples=10, deadline=None, derandomize=True, database=None)
@given(hyp_scenarios)
def test_the_decision_is_a_function_of_its_inputs(scenario):
    """The same cycles with a new law decide the same, bit for bit: no hidden clock, no state outside
    Memory and the law."""
    a, _, _ = run(*scenario)
    b, _, _ = run(*scenario)
    assert [(d.stop, d.qdot, d.reason, d.state, d.answer_age_s, d.reserve_m) for d in a] == \
           [(d.stop, d.qdot, d.reason, d.state, d.answer_age_s, d.reserve_m) for d in b]


def test_the_generators_late_cases_are_what_they_claim():
    """The tight pair (0.5 mm to spare) cannot survive the motion of the earliest late answer; the far and
    clear ones survive the latest a late answer may be."""
    moved = MOTION.per_link(Q0, QDOT0, 0.0051 + 0.0001 + 0.002)
    assert moved["grabber"] > 0.001
    for age in (0.0072, 0.01, 0.02, 0.028):  # marginal: between its two ages by more than rounding
        assert MOTION.per_link(Q0, QDOT0, age + 0.002)["grabber"] - MOTION.per_link(Q0, QDOT0, age)["grabber"] > 1e-4
    moved = MOTION.per_link(Q0, QDOT0, 0.03)
    assert max(moved.values()) < 0.05  # the nearest "near" pair, 0.15 m, has 0.05 m beyond its safety distance


def test_resume_after_clean_answers_and_the_counters():
    """A fixed sequence: a fault, a held stop, the resume from rest, a late answer used, a second fault."""
    ok, late = Spec("fresh", "clear", "on_time", None, 0.5, True, False), Spec("fresh", "far", "late", None, 0.5,
                                                                              True, False)
    seq = [replace(ok, goal="reach"), ok, ok, Spec("fresh", "timeout", "on_time", None, 0.5, True, False), ok, ok, late,
           ok, Spec("stale", "clear", "on_time", None, 0.5, False, False), late, late, ok]
    decisions, _, cfg = run(2, True, seq)
    assert [d.stop for d in decisions] == [False, False, False, True, True, False, False, False, True, True, False,
                                           False]
    assert decisions[4].reason == decisions[3].reason and "RequestTimeout" in decisions[3].reason
    assert decisions[4].fresh and not decisions[3].fresh
    m = decisions[-1].memory
    assert m.protective_stops == 2 and m.late_used == 2 and m.fresh_run == 3 and not m.stopped
    assert decisions[6].reserve_m > 0.0 and decisions[6].answer_age_s > 0.0
    logs = [msg for d in decisions for _, msg in d.logs]
    assert logs[0].startswith("goal ") and sum("protective stop:" in x for x in logs) == 2
    assert sum(x == "resuming after 2 fresh answers" for x in logs) == 2


def test_after_a_stop_the_law_starts_over():
    """Resumed (resume_after 1: no held cycle steps the law) once the stop's ramp is at rest, the command is a new
    law's first, bit for bit: the stop reset its filters, directions and previous command (near pairs: the
    repulsion's filter counts)."""
    near = Spec("fresh", "near", "on_time", None, 0.3, True, False)
    timeout = Spec("fresh", "timeout", "on_time", None, 0.3, True, False)
    seq = [replace(near, goal="reach"), *[near] * 6, *[timeout] * 40, near]
    resumed, _, _ = run(1, True, seq)
    fresh, _, _ = run(1, True, [replace(near, goal="reach")])
    assert resumed[-2].stop and resumed[-2].qdot == (0.0,) * DOF and not resumed[-1].stop  # the ramp ended at rest
    assert resumed[-1].qdot == fresh[0].qdot and resumed[6].qdot != fresh[0].qdot


def test_a_goal_out_of_the_arms_reach_is_refused_and_it_holds_still_saying_why():
    """The iiwa (its law refuses a goal beyond its reach): idle, braking to rest within the acceleration limits,
    not a stop; the status says why."""
    from clearance.controller.arm_scene import load_arm, resolve_scene

    scene = resolve_scene("iiwa_table")
    setup = load_arm(scene_table(scene), "iiwa", scene)
    q0 = np.radians([0.0, 30.0, 0.0, -80.0, 0.0, 70.0, 0.0])
    cfg = replace(config_of(2, True, ScriptedClock()), law=ControlLaw(setup.kin, Gains(**setup.gains)), dof=7,
                  expected_pairs={(a, b): m for a, b, m in setup.pairs}, clock=lambda: T0 + 0.001)
    reply = DistanceReply.decode(codec.dumps({"pairs": [_pair(a, b, m, math.inf, lb=0.3) for a, b, m in setup.pairs],
                                              "scene_version": 1}, codec.MSGPACK))
    state = control.JointState(1, 0.0, T0, tuple(q0), (0.0,) * 7)
    memory, decisions = Memory(), []
    for goal in (control.Goal((0.5, -0.2, 0.4)), None, control.Goal((3.0, 0.0, 0.5)), *[None] * 60):
        d = decide(CycleInputs(state, T0, goal, reply, None, 0.001), memory, cfg)
        memory = d.memory
        decisions.append(d)
    assert not decisions[1].stop and any(v != 0.0 for v in decisions[1].qdot) and decisions[1].status_reason == ""
    prev = np.asarray(decisions[1].qdot)
    for d in decisions[2:]:
        assert not d.stop and d.state == control.IDLE
        assert d.status_reason.startswith("goal refused:") and d.memory.refused == d.status_reason
        qd = np.asarray(d.qdot)  # slowing down, never faster than before, each step within the limits
        assert np.all(np.abs(qd - prev) <= cfg.law.a_max * PERIOD_S * (1 + 1e-9)) and np.all(np.abs(qd) <= np.abs(prev))
        prev = qd
    assert decisions[-1].qdot == (0.0,) * 7
    assert decisions[2].logs[0][0] == logging.WARNING and "outside the workspace" in decisions[2].logs[0][1]


@pytest.mark.parametrize("stamp_age, problem", [
    (0.0, None), (0.03, None), (0.0301, "joint state too old (30.1 ms > 30.0 ms)"), (math.inf, "too old"),
    (-1e-6, "stamp unusable"), (-math.inf, "stamp unusable"), (math.nan, "stamp unusable"),
])
def test_joint_state_freshness_at_its_bounds(stamp_age, problem):
    """Fresh from 0 to state_limit_s inclusive; past it too old; before 0 (or NaN) not on this clock."""
    cfg = config_of(2, True, ScriptedClock())
    s = control.JointState(1, 0.0, 0.0, tuple(Q0), tuple(QDOT0))
    got = joint_state_problem(s, stamp_age, cfg)  # taken stamp_age after its stamp, exactly
    assert got is None if problem is None else problem in got


def test_age_limits_of_the_rule_and_of_the_baseline():
    assert age_limits(0.03, None, True) == (0.03, 0.03)
    assert age_limits(0.03, 0.02, True) == (0.03, 0.02)
    assert age_limits(0.03, None, False) == (math.inf, 0.05)


def test_every_step_is_named_and_documented():
    """The rules the module docstring lists, in its order, each a function with a docstring."""
    import clearance.controller.cycle as cycle

    names = [f.__name__ for f in STEPS]
    assert names == ["check_joint_state", "check_answered", "check_tied", "check_trust", "check_consistent",
                     "check_answer_age", "check_obstacle_states", "late_answer_rule", "run_law", "check_command_age"]
    positions = [cycle.__doc__.index(f"``{n}``") for n in names]
    assert positions == sorted(positions) and all(f.__doc__ for f in STEPS)


def test_a_new_rule_is_one_more_step(monkeypatch):
    """A rule added to STEPS stops the cycle with its reason; what it leaves in work.carry is in the next
    Memory, whether the cycle commands or stops (here an existing field stands for a new one)."""
    import clearance.controller.cycle as cycle

    def check_even_cycles(work, config):
        """Refuses every joint state with an odd sequence number."""
        work.carry["leg"] = f"seen {work.inputs.state.seq} after {work.memory.leg or 'none'}"
        if work.inputs.state.seq % 2:
            raise cycle.Stop(f"joint state {work.inputs.state.seq} is odd")

    monkeypatch.setattr(cycle, "STEPS", (*cycle.STEPS, check_even_cycles))
    ok = Spec("fresh", "clear", "on_time", None, 0.5, True, False)
    decisions, _, _ = run(1, True, [replace(ok, goal="reach"), ok, ok])
    assert [d.stop for d in decisions] == [False, True, False]
    assert decisions[1].reason == "joint state 1 is odd"
    assert [d.memory.leg for d in decisions] == ["seen 0 after none", "seen 1 after seen 0 after none",
                                                 "seen 2 after seen 1 after seen 0 after none"]


def test_the_pacer_counts_a_late_cycle_and_the_ticks_it_skipped():
    pacer = Pacer(0.01)
    t_first = pacer.wait()
    time.sleep(0.035)  # an overrun of more than two periods
    assert pacer.lateness(time.perf_counter()) > 0.0 and pacer.misses == 1
    slack = pacer.advance()
    skipped = round((pacer.tick - t_first) / 0.01) - 1
    assert skipped >= 2 and pacer.misses == 1 + skipped
    assert 0.0 < slack <= 0.01 and pacer.tick > time.perf_counter()


# ---------------------------------------------------------------------- answers tied to their question
def _tied(s: Spec, k: int, clock: ScriptedClock, **echo) -> CycleInputs:
    """Cycle k's inputs with the question the shell asks and a reply that echoes it (``echo`` overrides a field
    of the echo: request_id, state_stamp_s, inputs_sha256) or, with ``pairs``, a reply with those pairs."""
    import msgspec

    from clearance.controller.echo import Question

    from clearance.controller.continuity import link_spheres_world

    inputs, _ = inputs_of(s, k, clock)
    st = inputs.state
    question = Question.of(k, st.stamp_s, robot="crane", q=st.q)
    fields = {"request_id": k, "state_stamp_s": st.stamp_s, "inputs_sha256": question.inputs_sha256, **echo}
    centres = {a: c for a, (c, _) in link_spheres_world(MOTION, Q0).items()}
    pairs = tuple(p if not math.isfinite(p.distance_m) else  # point a on its link: its extent sphere's centre
                  msgspec.structs.replace(p, point_a_world=centres[p.a],
                                          point_b_world=centres[p.a] - p.distance_m * np.asarray(p.direction_world))
                  for p in inputs.reply.pairs)
    reply = msgspec.structs.replace(inputs.reply, pairs=pairs, **fields)
    return replace(inputs, question=question, reply=reply)


def _checked_config(clock: ScriptedClock, *, motion=MOTION) -> CycleConfig:
    """The loop's configuration with the consistency checks on (its default Allowance)."""
    from clearance.controller.continuity import Allowance

    return replace(config_of(1, True, clock), motion_latest=lambda: motion, allowance=Allowance())


def _decide_all(cfg: CycleConfig, inputs: list) -> list:
    """Each cycle's inputs made just before it is decided (they load the scripted clock): callables."""
    memory, out = Memory(), []
    for make in inputs:
        d = decide(make(), memory, cfg)
        memory = d.memory
        out.append(d)
    return out


def test_a_reply_not_tied_to_this_cycles_question_is_a_stop():
    """A replayed (an earlier cycle's id), untied (no id), re-stamped or re-computed (other inputs) reply is a
    stop naming it; the same reply with the right echo commands."""
    ok = Spec("fresh", "near", "on_time", "reach", 0.5, True, False)
    cases = {None: None, "an earlier cycle's": {"request_id": 1}, "without the request's id": {"request_id": None},
             "for the joint state stamped": {"state_stamp_s": 12.5},
             "for other inputs": {"inputs_sha256": "0" * 64}}
    for why, echo in cases.items():
        clock = ScriptedClock()
        cfg = _checked_config(clock)
        ds = _decide_all(cfg, [lambda: _tied(ok, 2, clock), lambda: _tied(ok, 3, clock, **(echo or {}))])
        assert not ds[0].stop, ds[0].reason
        if why is None:
            assert not ds[1].stop, ds[1].reason
        else:
            assert ds[1].stop and ("not this cycle's" if why == "an earlier cycle's" else why) in ds[1].reason, (why,
                                                                                                          ds[1].reason)


def test_an_answer_that_changed_more_than_anything_can_move_is_a_stop():
    """Continuity at the core: the grabber's pair clear, then 0.15 m one period later (farther than the crane and a
    static world can move it) is a stop; the same two answers far apart in time, at the same joints of one scene
    version, too (the poses decide: nothing moved); with no link extents known at all, no answer is checked and
    none is used."""
    clear = Spec("fresh", "clear", "on_time", "reach", 0.5, True, False)
    near = Spec("fresh", "near", "on_time", None, 0.0, True, False)  # 0.15 m
    clock = ScriptedClock()
    ds = _decide_all(_checked_config(clock), [lambda: _tied(clear, 2, clock), lambda: _tied(near, 3, clock)])
    assert not ds[0].stop and ds[1].stop and "more than the" in ds[1].reason, ds[1].reason
    clock = ScriptedClock()
    ds = _decide_all(_checked_config(clock), [lambda: _tied(clear, 2, clock),
                                               lambda: _tied(near, 300, clock)])  # 2.98 s later
    assert ds[1].stop and "more than the" in ds[1].reason, ds[1].reason
    clock = ScriptedClock()
    cfg = replace(_checked_config(clock, motion=None), motion_for=lambda v: None)
    ds = _decide_all(cfg, [lambda: _tied(clear, 2, clock)])
    assert ds[0].stop and "extents are not known yet" in ds[0].reason


def test_a_closest_point_off_its_link_is_a_stop():
    """A pair whose names and geometry disagree (its point on the grabber 5 m from the grabber) is a stop."""
    import msgspec

    ok = Spec("fresh", "near", "on_time", "reach", 0.5, True, False)
    clock = ScriptedClock()
    x = _tied(ok, 2, clock)
    g = x.reply.pairs[0]
    off = np.array([5.0, 0.0, 0.0])
    moved = msgspec.structs.replace(g, point_a_world=np.asarray(g.point_a_world) + off,
                                    point_b_world=np.asarray(g.point_b_world) + off)
    x = replace(x, reply=msgspec.structs.replace(x.reply, pairs=(moved, *x.reply.pairs[1:])))
    d = decide(x, Memory(), _checked_config(clock))
    assert d.stop and "outside its extent" in d.reason, d.reason
