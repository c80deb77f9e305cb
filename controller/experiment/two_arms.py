"""Two arms in one cell, in lockstep: both laws, both arms' drives, the engine's distances, the true geometry.

One process steps both arms (controller.sim.arm_joints) 10 ms at a time. Each step, for each arm: the request
poses both arms' link clouds at their measured joints (the server's world state in lockstep: the other arm's
state is this step's, age 0), ``query`` answers the arm's monitored pairs (any callable (poses, pairs) -> pair
results: the tests pass the project's DistanceEngine of the scene, as the server computes), each cross pair gets
the other arm's link speed bound at its joints (server.model.motion_bounds, as the server reports it) and its
state age, the controller's rules for a cross pair reduce it (controller.late_answer.cross_views over the
command's delay), the law steps and its command reaches the drives ``act_delay_s`` later. A protective stop
commands the stop ramp, as the loop does. ``law`` "conventional" is the law without avoidance (no pairs).

Ground truth: per arm, python-fcl on its URDF's collision shapes against the other arm's (posed at its joints)
for every cross pair (controller.sim.arm_truth). ``summary`` gives the smallest true clearance over the cross
pairs' safety distance, each arm's distance to its goal at the end, the stops.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from msgspec.structs import replace as struct_replace

from clearance.controller.cell import CellArm

PERIOD_S = 0.01


@dataclass
class TwoArmRecord:
    """Per step: t (s); per robot its TCP (3,), q, the law's state; the true clearance of every cross pair
    (the first robot's view: (k,) in ``cross_names`` order); stops: (t, robot, reason)."""

    robots: tuple[str, ...]
    cross_names: tuple[str, ...]
    t: list = field(default_factory=list)
    tcp: dict = field(default_factory=dict)
    q: dict = field(default_factory=dict)
    state: dict = field(default_factory=dict)
    truth: list = field(default_factory=list)
    stops: list = field(default_factory=list)


def cross_truth(arm: CellArm, other: CellArm) -> tuple[Any, Callable[[np.ndarray], None]]:
    """(ArmTruth of ``arm``'s cross pairs with ``other``'s links as moving world solids, place(q_other): poses
    the other arm's shapes at its joints). Pairs in ``arm``'s law names (link, other's cloud)."""
    from clearance.controller.sim.arm_truth import ArmTruth, geometry_shapes
    from clearance.server.model.urdf import load_urdf

    def shapes(setup: Any) -> dict[str, list]:
        model = load_urdf(setup.urdf_path, package_paths=setup.package_paths)
        return {lk.name: [s for g in (lk.collisions or lk.visuals) for s in geometry_shapes(g, model.path)]
                for lk in model.links if lk.collisions or lk.visuals}

    mine, theirs = shapes(arm.setup), shapes(other.setup)
    world = {other.cloud_name(n): parts for n, parts in theirs.items()}
    pairs = [(a, b) for a, b in arm.expected if b in world and a in mine]
    truth = ArmTruth(arm.setup.kin.link_poses, mine, world, pairs)

    def place(q_other: np.ndarray) -> None:
        P = other.setup.kin.link_poses(q_other)
        for n, parts in theirs.items():
            truth.move_world(other.cloud_name(n), [P[n] @ T for _, T in parts])

    return truth, place


def _cross_fields(results: Sequence[Any], arm: CellArm, speeds: Mapping[str, float]) -> list[Any]:
    """The engine's results of ``arm``'s pairs in the law's names, each cross pair with the other arm's link speed
    bound (``speeds``: its cloud -> m/s) and its state's age (0: this step's)."""
    out = []
    for p in arm.views(results):
        v = max(speeds.get(p.a, -1.0), speeds.get(p.b, -1.0))
        out.append(struct_replace(p, obstacle_speed_m_s=p.obstacle_speed_m_s + v, obstacle_state_age_s=0.0)
                   if v >= 0.0 else p)
    return out


def run_two_arms(arms: Mapping[str, CellArm], laws: Mapping[str, Any], plants: Mapping[str, Any],
                 goals: Mapping[str, Sequence[float]], mode: str, query: Callable[[dict, Sequence], Sequence[Any]],
                 cloud_poses: Callable[[str, np.ndarray], dict], speed_bounds: Callable[[str, np.ndarray], dict],
                 *, duration_s: float, act_delay_s: float = 0.003) -> TwoArmRecord:
    """Both arms for duration_s towards their TCP goals (module docstring). cloud_poses(robot, q) -> cloud ->
    T_world (the server's poses of its clouds); speed_bounds(robot, q) -> cloud -> m/s. mode: the law's ("avoid",
    "cbf") or "conventional" (no pairs given to the law)."""
    from clearance.controller.stopping import StopRamp

    names = tuple(arms)
    a0, b0 = names
    truth, place = cross_truth(arms[a0], arms[b0])
    rec = TwoArmRecord(names, truth.pair_names)
    ramps = {}
    for r in names:
        laws[r].reset()
        laws[r].set_goal(goals[r], "avoid" if mode == "conventional" else mode)
        ramps[r] = StopRamp(arms[r].setup.kin.a_max)
        rec.tcp[r], rec.q[r], rec.state[r] = [], [], []
    t = 0.0
    for _ in range(int(round(duration_s / PERIOD_S))):
        for r in names:
            plants[r].advance(t)
        qs = {r: plants[r].measured_q() for r in names}
        P = {n: T for r in names for n, T in cloud_poses(r, qs[r]).items()}
        cmds = {r: _step_arm(arms[r], laws[r], ramps[r], qs[r], mode, P, speed_bounds(o, qs[o]), query, act_delay_s,
                             lambda why, r=r: rec.stops.append((t, r, why)))
                for r, o in ((a0, b0), (b0, a0))}
        for r in names:
            qdot, stop, _ = cmds[r]
            plants[r].advance(t + act_delay_s)
            plants[r].command(qdot, t + act_delay_s, stop=stop)
            plants[r].advance(t + PERIOD_S)
        t += PERIOD_S
        rec.t.append(t)
        for r in names:
            rec.q[r].append(plants[r].q.copy())
            rec.tcp[r].append(np.asarray(arms[r].setup.kin.frames(plants[r].q).p_tcp, dtype=float).copy())
            rec.state[r].append(cmds[r][2])
        place(plants[b0].q)
        rec.truth.append(np.asarray(truth.clearances(plants[a0].q), dtype=float))
    return rec


def _step_arm(arm: CellArm, law: Any, ramp: Any, q: np.ndarray, mode: str, P: dict, speeds: Mapping[str, float],
              query: Callable, act_delay_s: float, stopped: Callable[[str], None]) -> tuple[np.ndarray, bool, str]:
    """One arm's law on this step's answer: (qdot, stop, state); a protective stop commands the stop ramp."""
    from clearance.controller.late_answer import cross_views
    from clearance.controller.trust import ProtectiveStop, check_pairs

    try:
        views = []
        if mode != "conventional":
            got = _cross_fields(query(P, arm.server_pairs), arm, speeds)
            views = check_pairs(got, seen_range_m=law.influence_m, expected=arm.expected)
            views, _ = cross_views(views, age_s=act_delay_s, seen_range_m=law.influence_m, what="lockstep")
        out = law.step(q, views, PERIOD_S)
        ramp.sent(out.qdot)
        return out.qdot, False, out.state
    except ProtectiveStop as exc:
        law.reset()
        qdot = ramp.next(PERIOD_S)
        law.hold(qdot)
        stopped(str(exc))
        return qdot, True, "protective_stop"


def summary(rec: TwoArmRecord, goals: Mapping[str, Sequence[float]], margins_m: Mapping[str, float]) -> dict:
    """min_cross_clearance_m, worst_over_margin (min over steps and cross pairs of true clearance / its safety
    distance), worst_pair; per robot goal_error_m (the TCP's distance to its goal at the end) and reached_s (the
    first time within 0.01 m, NaN if never); stops."""
    T = np.asarray(rec.truth)
    mins = T.min(axis=0)
    ratios = {n: float(m) / margins_m[n] for n, m in zip(rec.cross_names, mins)}
    worst = min(ratios, key=ratios.get)
    out: dict[str, Any] = {"min_cross_clearance_m": float(mins.min()), "worst_over_margin": ratios[worst],
                           "worst_pair": worst, "stops": len(rec.stops)}
    for r in rec.robots:
        err = np.linalg.norm(np.asarray(rec.tcp[r]) - np.asarray(goals[r]), axis=1)
        hit = np.flatnonzero(err < 0.01)
        out[f"{r}_goal_error_m"] = float(err[-1])
        out[f"{r}_reached_s"] = float(rec.t[hit[0]]) if hit.size else math.nan
    return out
