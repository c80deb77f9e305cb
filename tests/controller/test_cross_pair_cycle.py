"""Another robot as a moving obstacle at the decision core (controller/cycle.py), without processes.

A cross pair (a link of another robot, posed by the server at that robot's latest state) carries the state's age
(``obstacle_state_age_s``) and the other robot's link speed bound (``obstacle_speed_m_s``). The rule: its
distance is reduced by how far the other robot can have moved since, obstacle_speed_m_s x (state age + the
answer's own age by the command); a state older than the robot's own may be (the budget's answer-age bound) is
a protective stop naming it; inf (no state yet), NaN, negative or a non-number is a stop. The crane of the paper
scene with its real law decides; its (grabber, environment) pair stands in for a cross pair (the rule reads the
pair's fields, not its names); replies are decoded from msgpack as the client decodes them.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from clearance.controller.continuity import Allowance, link_spheres_world
from clearance.controller.cycle import CycleConfig, CycleInputs, Memory, age_limits, decide
from clearance.controller.late_answer import LinkSphere, MotionBound
from clearance.controller.law import ControlLaw, Gains, solve_tcp_ik
from clearance.controller.robot import CraneKinematics
from clearance.controller.trust import seen_range_of
from clearance.proto import codec, control
from clearance.proto.messages import DistanceReply
from clearance.server.model.kinematics import tcp_position
from clearance.server.scene import load_scene, robot_from_scene, scene_table

TABLE = scene_table(None)
M = robot_from_scene(TABLE, "crane")
PAIRS = [(p["a"], p["b"], float(p["margin_m"])) for p in TABLE["pairs"]]
EXPECTED = {(a, b): m for a, b, m in PAIRS}
CROSS = ("grabber", "environment")
_a = math.radians(30)
Q0 = solve_tcp_ik(M, (2.5 * math.cos(_a), 2.5 * math.sin(_a), 1.0), (M.lower + M.upper) / 2)
QDOT0 = 0.2 * M.v_max
GOAL = tuple((tcp_position(M, Q0) + [0.0, -0.5, 0.0]).tolist())
PERIOD_S = 0.01
T0 = 7000.0
V_OBS = 2.0  # the other robot's link speed bound, m/s
BOUND_S = 0.03  # the budget's answer-age bound (the loop's default)


def _spheres() -> dict[str, LinkSphere]:
    out = {}
    for name, c in load_scene(None).clouds.items():
        p = c.points_local
        centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
        out[name] = LinkSphere(centre, float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())))
    return out


MOTION = MotionBound(CraneKinematics(M), _spheres())
CENTRES = link_spheres_world(MOTION, Q0)


def _pair(a: str, b: str, margin: float, d: float, age=None, speed: float = 0.0) -> dict:
    """A pair as the server sends it: finite d along +z from link a's origin, or clear; a cross pair with its
    state age (the key left out for any other pair, as the server does)."""
    if math.isinf(d):
        out = {"a": a, "b": b, "distance_m": d, "lower_bound_m": 0.7, "point_a_world": [math.nan] * 3,
               "point_b_world": [math.nan] * 3, "direction_world": [0.0] * 3, "margin_m": margin,
               "within_margin": False}
    else:
        pa = CENTRES[a][0]  # on link a (within its extent sphere: the sides' check)
        out = {"a": a, "b": b, "distance_m": d, "lower_bound_m": d, "point_a_world": pa.tolist(),
               "point_b_world": (pa - [0.0, 0.0, d]).tolist(), "direction_world": [0.0, 0.0, 1.0],
               "margin_m": margin, "within_margin": d <= margin}
    out["obstacle_speed_m_s"] = speed
    if age is not None:
        out["obstacle_state_age_s"] = age
    return out


def _reply(cross_d: float, age, speed: float = V_OBS) -> DistanceReply:
    pairs = [_pair(a, b, m, cross_d, age, speed) if (a, b) == CROSS else _pair(a, b, m, math.inf) for a, b, m in PAIRS]
    return DistanceReply.decode(codec.dumps({"pairs": pairs, "scene_version": 1}, codec.MSGPACK))


def _config(times: list[float], late_answers: bool = True, allowance: Allowance | None = None) -> CycleConfig:
    max_age, state_limit = age_limits(BOUND_S, None, late_answers)
    law = ControlLaw(M, Gains())
    law.set_goal(GOAL)
    return CycleConfig(law=law, dof=M.dof, period_s=PERIOD_S, on_time_s=0.005, on_time_age_s=0.02,
                       late_answers=late_answers, state_limit_s=state_limit, max_answer_age_s=max_age,
                       law_allowance_s=0.002, resume_after=1, expected_pairs=EXPECTED,
                       motion_for=lambda v: MOTION, allowance=allowance, clock=lambda: times.pop(0))


def _cycle(reply: DistanceReply, *, state_age_s: float = 0.004, rtt_s: float = 0.001, late_answers: bool = True,
           k: int = 0, memory: Memory | None = None, allowance: Allowance | None = None, q=Q0):
    """One cycle at T0 + k periods: the joint state state_age_s old, the reply after rtt_s; returns (decision,
    the answer's age the core will find: the check's clock read less the stamp, plus the law's allowance)."""
    now = T0 + k * PERIOD_S
    stamp = now - state_age_s
    t_check = now + rtt_s
    cfg = _config([t_check, t_check + 0.0005], late_answers, allowance)
    state = control.JointState(k, k * PERIOD_S, stamp, tuple(q), tuple(QDOT0))
    d = decide(CycleInputs(state, now, None, reply, None, rtt_s), memory or Memory(), cfg)
    return d, t_check - stamp + cfg.law_allowance_s


@pytest.mark.parametrize("age, why", [
    (math.inf, "no joint state yet"), (None, "no joint state yet"),  # None: JSON null / msgpack nil = inf
    (math.nan, "obstacle_state_age_s nan"), (-0.001, "obstacle_state_age_s -0.001"),
    (BOUND_S + 1e-4, "the other robot's joint state is 30.1 ms old, older than 30.0 ms"),
    (5.0, "5000.0 ms old"),
])
def test_every_unknown_or_old_state_of_the_other_robot_is_a_stop_naming_it(age, why):
    pairs = [_pair(a, b, m, 0.6, 0.0 if age is None else age, V_OBS) if (a, b) == CROSS else _pair(a, b, m, math.inf)
             for a, b, m in PAIRS]
    if age is None:
        pairs[0]["obstacle_state_age_s"] = None
    reply = DistanceReply.decode(codec.dumps({"pairs": pairs, "scene_version": 1}, codec.MSGPACK))
    for late_answers in (True, False):  # the baseline (no answer-age bound) holds the state to its 50 ms limit
        d, _ = _cycle(reply, late_answers=late_answers)
        if not late_answers and isinstance(age, float) and math.isfinite(age) and 0.0 <= age <= 0.05:
            assert not d.stop, d.reason
            continue
        assert d.stop and why.split(" older")[0] in d.reason, (late_answers, d.reason)
        assert d.state == control.PROTECTIVE_STOP


def test_a_fresh_state_passes_reduced_by_how_far_the_other_robot_can_have_come():
    state_age = 0.012
    d, answer_age = _cycle(_reply(0.6, state_age))
    assert not d.stop and not d.late, d.reason
    reduction = V_OBS * (state_age + answer_age)
    assert d.reserve_m == pytest.approx(reduction, abs=1e-12)
    assert d.out.d_min_m == pytest.approx(0.6 - reduction, abs=1e-12)  # the law saw the reduced distance
    assert d.distances_m[0] == 0.6  # the reply as it came (telemetry)
    # the same pair without a state age (a static or live cloud) is not reduced on time
    d0, _ = _cycle(_reply(0.6, None))
    assert not d0.stop and d0.reserve_m == 0.0 and d0.out.d_min_m == 0.6


def test_a_fresh_state_over_random_ages_and_speeds():
    """Seeded: ages in [0, 2 x bound], speeds in [0, 4] m/s, distances 0.3-1.0 m: a stop exactly when the state is
    older than the bound; otherwise the law sees d - v (age + answer age)."""
    rng = np.random.default_rng(2812)
    stops = commands = 0
    for _ in range(40):
        age, v, dist = rng.uniform(0.0, 2 * BOUND_S), rng.uniform(0.0, 4.0), rng.uniform(0.3, 1.0)
        d, answer_age = _cycle(_reply(dist, age, v), state_age_s=rng.uniform(0.0, 0.01))
        if age > BOUND_S:
            assert d.stop and "the other robot's joint state is" in d.reason
            stops += 1
        else:
            assert not d.stop, d.reason
            assert d.out.d_min_m == pytest.approx(dist - v * (age + answer_age), abs=1e-12)
            commands += 1
    assert stops >= 10 and commands >= 10


def test_a_clear_cross_pair_stays_clear_unless_the_other_robot_can_have_come_within_its_margin():
    d, _ = _cycle(_reply(math.inf, 0.01, 2.0))
    assert not d.stop and d.out.d_min_m == math.inf
    margin = EXPECTED[CROSS]
    influence = seen_range_of(ControlLaw(M, Gains()).influence_m, *CROSS)
    v_fast = (influence - margin) / 0.02  # it can have come from beyond the influence distance to the margin
    d, _ = _cycle(_reply(math.inf, 0.014, v_fast))
    assert d.stop and "clear, less" in d.reason and "the other robot" in d.reason


def test_a_late_answer_takes_the_other_robots_motion_since_its_state_too():
    """Late by its round trip: the reserve is the link's own motion by the answer's age plus the other robot's
    since its state."""
    state_age = 0.008
    d, answer_age = _cycle(_reply(0.9, state_age), rtt_s=0.006)
    assert not d.stop and d.late, d.reason
    moved = MOTION.per_link(Q0, QDOT0, answer_age)
    assert d.reserve_m == pytest.approx(moved[CROSS[0]] + V_OBS * (state_age + answer_age), abs=1e-12)
    # a pair that a late answer proves without the other robot's motion, but not with it
    tight = EXPECTED[CROSS] + moved[CROSS[0]] + 0.5 * V_OBS * (state_age + answer_age)
    d, _ = _cycle(_reply(tight, state_age), rtt_s=0.006)
    assert d.stop and "may have closed since" in d.reason


def test_continuity_allows_the_other_robots_motion_between_answers_and_no_more():
    """Two answers a period apart, the robot still: a cross pair may change by v (dt + answer_s + the older age),
    not by more; without a state age (a static cloud, one scene version) not at all."""
    allowance = Allowance()
    first, _ = _cycle(_reply(0.6, 0.005), allowance=allowance)
    assert not first.stop, first.reason
    room = V_OBS * (PERIOD_S + allowance.answer_s + 0.006)
    ok, _ = _cycle(_reply(0.6 - 0.9 * room, 0.006), k=1, memory=first.memory, allowance=allowance)
    assert not ok.stop, ok.reason
    jump, _ = _cycle(_reply(0.6 - 1.1 * room, 0.006), k=1, memory=first.memory, allowance=allowance)
    assert jump.stop and "than the" in jump.reason and "can have moved" in jump.reason
    static, _ = _cycle(_reply(0.6, None), allowance=allowance)
    moved, _ = _cycle(_reply(0.6 - 0.01, None), k=1, memory=static.memory, allowance=allowance)
    assert moved.stop and "can have moved" in moved.reason
