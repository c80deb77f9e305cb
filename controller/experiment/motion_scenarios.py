"""Obstacles that move, in lockstep: the law, a plant model, the engine's distances, the true geometry.

One process steps the robot's plant (the crane's hydraulics, controller.sim.hydraulics; an
arm's drives, controller.sim.arm_joints) 10 ms at a time. Each step places every moving box
(``Mover``: a tracked object, posed at its true position in every request, as the server is
told a tracked object's pose) in the distance request and in the ground truth, asks ``query``
(any callable poses -> pair results: the tests pass the project's own DistanceEngine in
process, as the server computes), gives each pair that names a mover the mover's declared
speed bound (``obstacle_speed_m_s``, as the server reports it), runs the law and applies its
command ``act_delay_s`` later. A protective stop commands the stop ramp, as the loop does
(controller.stopping.StopRamp). Ground truth: any object with ``clearances(q)`` and a way to
move a solid (``move``: name, T_world -> None): controller.sim.groundtruth for the crane,
controller.sim.arm_truth for an arm.

``summary`` gives what the scenario tests and the docs' table read: the smallest true clearance
over each pair's safety distance, the steps reported ``evading``, the stops, the clearance's
decay rate while evading.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

PERIOD_S = 0.01


@dataclass(frozen=True)
class Mover:
    """A box (size_m (3,), m) whose centre starts at start_m (3,), world frame, and moves at velocity_m_s (3,)
    from delay_s for travel_s seconds, then stays. speed_bound_m_s : the bound the server reports for its
    pairs (None: its speed |velocity|)."""

    name: str
    size_m: tuple[float, float, float]
    start_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_s: float = 0.0
    travel_s: float = math.inf
    speed_bound_m_s: float | None = None

    @property
    def bound_m_s(self) -> float:
        v = float(np.linalg.norm(self.velocity_m_s))
        return v if self.speed_bound_m_s is None else float(self.speed_bound_m_s)

    def centre_at(self, t_s: float) -> np.ndarray:
        """(3,) the centre t_s seconds after the start."""
        moving = min(max(t_s - self.delay_s, 0.0), self.travel_s)
        return np.asarray(self.start_m, dtype=float) + moving * np.asarray(self.velocity_m_s, dtype=float)

    def T_world(self, t_s: float) -> np.ndarray:
        """(4, 4) T_world_<name> at t_s (the box's axes are the world's)."""
        T = np.eye(4)
        T[:3, 3] = self.centre_at(t_s)
        return T

    def points_local(self, spacing_m: float = 0.02) -> np.ndarray:
        """(n, 3) its surface on a grid, in its own frame (centre at the origin)."""
        from clearance.server.model.solids import BOX, Solid

        return Solid(BOX, (0.0, 0.0, 0.0), size_m=tuple(self.size_m), name=self.name).surface_points(spacing_m)


@dataclass(frozen=True)
class SpeedPair:
    """A pair result with the speed bound of its moving side (duck-typed like proto.messages.PairResult)."""

    a: str
    b: str
    distance_m: float
    lower_bound_m: float
    point_a_world: Any
    point_b_world: Any
    direction_world: Any
    margin_m: float
    obstacle_speed_m_s: float


def with_obstacle_speeds(pairs: Sequence[Any], speeds_m_s: Mapping[str, float]) -> list[Any]:
    """Each pair naming a cloud of ``speeds_m_s`` (name -> m/s) with that bound (the larger of its two sides')."""
    out = []
    for p in pairs:
        v = max(speeds_m_s.get(p.a, 0.0), speeds_m_s.get(p.b, 0.0))
        out.append(SpeedPair(p.a, p.b, p.distance_m, p.lower_bound_m, p.point_a_world, p.point_b_world,
                             p.direction_world, p.margin_m, v) if v > 0.0 else p)
    return out


@dataclass
class MotionRecord:
    """Per step: t (s), q (dof,), the TCP (3,), the law's state, the true clearance per truth pair, the evading
    pair and time to contact (or None, inf), the command; stops: protective stops with their reasons."""

    t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    tcp: list = field(default_factory=list)
    state: list = field(default_factory=list)
    truth: list = field(default_factory=list)
    evading: list = field(default_factory=list)
    ttc_s: list = field(default_factory=list)
    qdot: list = field(default_factory=list)
    law_s: list = field(default_factory=list)
    stops: list = field(default_factory=list)


def run_motion(plant: Any, kin: Any, law: Any, goal: Sequence[float] | None, mode: str,
               query: Callable[[dict], Sequence[Any]], poses: Callable[[np.ndarray], dict], movers: Sequence[Mover],
               truth: Any, move: Callable[[str, np.ndarray], None], *, duration_s: float, act_delay_s: float = 0.002,
               settle_s: float = 0.0, fallback: Any = None, twist_m_s: Sequence[float] | None = None) -> MotionRecord:
    """Run the scenario for duration_s from the plant's state: the law towards ``goal`` in ``mode``; every step
    the movers placed (request and truth), the query, the law, the command. settle_s: steps before t = 0 (the
    movers at their start) for the robot to reach and hold its goal. fallback : a controller.fallback.Fallback
    (told the goal, asked for each step's goal, shown each step's state, as the loop does), or None.
    twist_m_s : (3,) an operator's TCP velocity, world frame, re-sent every step from t = 0 in place of the goal
    (teleoperation, ControlLaw.set_twist; ``goal`` then holds the robot during settle_s), or None."""
    from clearance.controller.stopping import StopRamp
    from clearance.controller.trust import ProtectiveStop

    law.reset()
    law.set_goal(goal, mode)
    _fallback_goal(fallback, law, goal, mode)
    ramp = StopRamp(kin.a_max)
    speeds = {m.name: m.bound_m_s for m in movers}
    rec = MotionRecord()
    t = -settle_s
    for _ in range(int(round((duration_s + settle_s) / PERIOD_S))):
        plant.advance(t + settle_s)
        P = dict(poses(plant.measured_q()))
        for m in movers:
            T = m.T_world(max(t, 0.0))
            P[m.name] = T
            move(m.name, T)
        q = plant.measured_q()
        pairs = with_obstacle_speeds(query(P), speeds)
        t0 = time.perf_counter()
        _fallback_goal(fallback, law)
        if twist_m_s is not None and t > -1e-9:
            law.set_twist(twist_m_s, mode=mode)
        try:
            out = law.step(q, pairs, PERIOD_S)
            qdot, stop, state = out.qdot, False, out.state
            ev, ttc = out.evading_pair, out.time_to_contact_s
            ramp.sent(qdot)
        except ProtectiveStop as exc:
            law.reset()
            qdot, stop, state, ev, ttc = ramp.next(PERIOD_S), True, "protective_stop", None, math.inf
            law.hold(qdot)
            rec.stops.append((t, str(exc)))
        rec.law_s.append(time.perf_counter() - t0)
        if fallback is not None:
            fallback.observe(state, q, kin.frames(q).p_tcp)
            state = fallback.status_state(state)
        plant.advance(t + settle_s + act_delay_s)
        plant.command(qdot, t + settle_s + act_delay_s, stop=stop)
        plant.advance(t + settle_s + PERIOD_S)
        t += PERIOD_S
        if t > 1e-9:
            for m in movers:
                move(m.name, m.T_world(t))
            rec.t.append(t)
            rec.q.append(plant.q.copy())
            rec.tcp.append(np.asarray(kin.frames(plant.q).p_tcp, dtype=float).copy())
            rec.state.append(state)
            rec.truth.append(np.asarray(truth.clearances(plant.q), dtype=float))
            rec.evading.append(ev)
            rec.ttc_s.append(ttc)
            rec.qdot.append(np.asarray(qdot, dtype=float).copy())
    return rec


def _fallback_goal(fallback: Any, law: Any, goal: Sequence[float] | None = None, mode: str = "") -> None:
    """With ``goal``: the run's goal told to the fallback (None: none). Else the fallback's goal of the step to
    the law (a via point, the user's goal, or a hold), as the cycle's take_goal gives it."""
    if fallback is None:
        return
    if goal is not None:
        from clearance.proto.control import Goal

        fallback.new_goal(Goal(tuple(float(x) for x in goal), mode, "lockstep"))
        return
    g = fallback.goal_for_cycle()
    if g is not None:
        law.set_goal(g.p_world if len(g.p_world) == 3 else None, g.mode)


def summary(rec: MotionRecord, pair_names: Sequence[str], margins_m: Mapping[str, float]) -> dict:
    """worst_over_margin: min over steps and pairs of true clearance / the pair's safety distance; worst_pair;
    min_clearance_m; evading_steps; first_evading_s; decay_m_s: the fastest the smallest clearance over the
    mover pairs fell while evading, averaged over 0.2 s windows (m/s; 0 if never evading); stops;
    law_ms_p50 / p99."""
    T = np.asarray(rec.truth)
    ratios = {p: float(T[:, i].min()) / margins_m[p] for i, p in enumerate(pair_names) if margins_m.get(p)}
    worst = min(ratios, key=ratios.get) if ratios else None
    ev = np.array([e is not None for e in rec.evading])
    d_min = T.min(axis=1)
    decay = 0.0
    k = int(round(0.2 / PERIOD_S))
    for i in np.flatnonzero(ev):
        if i + k < len(d_min) and ev[i:i + k].all():
            decay = max(decay, float(d_min[i] - d_min[i + k]) / (k * PERIOD_S))
    return {"worst_over_margin": ratios[worst] if worst else math.nan, "worst_pair": worst,
            "min_clearance_m": float(T.min()), "evading_steps": int(ev.sum()),
            "first_evading_s": float(rec.t[int(np.argmax(ev))]) if ev.any() else None,
            "evading_pairs": sorted({"%s:%s" % e for e in rec.evading if e is not None}),
            "decay_m_s": decay, "stops": len(rec.stops), "stop_reasons": sorted({r for _, r in rec.stops})[:3],
            "final_state": rec.state[-1] if rec.state else None,
            "law_ms_p50": float(np.percentile(rec.law_s, 50) * 1e3),
            "law_ms_p99": float(np.percentile(rec.law_s, 99) * 1e3)}
