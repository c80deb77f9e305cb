"""A stop that keeps its budget, on the crane's hydraulic model with the law's own commands.

Each case: a random configuration and goal, the crane moving near full speed along the law's command, a
point obstacle placed ahead of a point of one of its links so that the command is at the edge of the
budget (a stop from it may just end at the safety distance), one joint closing the pair and another opening
it; the law runs on the exact distance for a few periods, then a protective stop: the loop's stop ramp with
the stop flag (controller.stopping.StopRamp), the drives braking along the path. The true distance (the
point to the obstacle) is watched until the crane is at rest. A drive that brakes at half the rate ends
some of the very same cases inside the safety distance (the control: the cases are tight).
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from clearance.controller.law import ControlLaw, Gains
from clearance.controller.robot import Frames
from clearance.controller.sim.hydraulics import HydraulicCrane, driver_command
from clearance.controller.stopping import StopRamp
from clearance.controller.trust import check_pairs
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses

M = DEFAULT_CRANE
SAFE_M = 0.10
CASES = 400


def point_pair(link, c, o):
    d = float(np.linalg.norm(c - o))
    return SimpleNamespace(a=link, b="environment", distance_m=d, lower_bound_m=d, point_a_world=c, point_b_world=o,
                           direction_world=(c - o) / d, margin_m=SAFE_M)


def body_point(q, link, local):
    T = link_poses(M, q)[link]
    return T[:3, :3] @ local + T[:3, 3]


class HalfRateDrive(HydraulicCrane):
    """A drive whose stop brakes at half the rate the budget counts on: the control of the test."""

    def _reference(self, dt, *, stop):
        if not stop:
            return super()._reference(dt, stop=stop)
        a_max = self.a_max
        self.a_max = 0.5 * a_max
        try:
            return super()._reference(dt, stop=stop)
        finally:
            self.a_max = a_max


def a_case(rng):
    """(q, qdot, link, local point, obstacle point, law) at the budget's edge, one joint closing, one opening."""
    g = Gains()
    while True:
        q = M.lower + (0.1 + 0.8 * rng.random(4)) * (M.upper - M.lower)
        link = str(rng.choice(["grabber", "jib", "telescope", "boom"]))
        local = rng.normal(scale=0.15, size=3)
        law = ControlLaw(M, g)
        fr = Frames(M, q)
        law.set_goal(fr.p_tcp + rng.normal(size=3))
        nominal = law.step(q, [], 0.01).qdot
        qd = rng.uniform(0.5, 1.0) * nominal / max(1e-9, float(np.max(np.abs(nominal) / M.v_max)))
        c = body_point(q, link, local)
        J = fr.point_jacobian(link, c)
        u = J @ qd
        if np.linalg.norm(u) < 0.05:
            continue
        direction, lateral = u / np.linalg.norm(u), rng.normal(scale=0.05, size=3)
        J_G = fr.tcp_jacobian()

        def ok(D):
            views = law._near_pairs(check_pairs([point_pair(link, c, c + D * direction + lateral)], seen_range_m=0.6),
                                    fr, True)
            return law._stop_ok(qd, J_G, views)

        lo, hi = SAFE_M, 1.0
        if not ok(hi):
            continue
        for _ in range(16):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if ok(mid) else (mid, hi)
        o = c + (hi + rng.uniform(0.0, 0.01)) * direction + lateral
        grad = (c - o) / np.linalg.norm(c - o) @ J
        rates = grad * qd
        if rates.min() < -0.01 and rates.max() > 0.01 and grad @ qd < 0.0:  # one joint closes, another opens
            law._qdot_prev = qd.copy()  # the law's own command, in force
            return q, qd, link, local, o, law


def brake(case, drive, n_law):
    """The law n_law periods on, then the stop; the smallest true distance until the crane is at rest."""
    q, qd, link, local, o, law = case
    plant = drive.for_model(M, q)
    plant.v_ref, plant._cmd, plant._stop, plant._stopping, plant._last_cmd_t = qd.copy(), qd.copy(), False, False, 0.0
    plant.u_s = driver_command(qd, plant.v_max, plant.p.deadband_comp, 1.0, plant.p.driver_gain_in)
    plant.v = qd.copy()
    ramp = StopRamp(M.a_max)
    ramp.sent(qd)
    t, d_min = 0.0, math.inf
    for k in range(200):
        plant.advance(t)
        d_min = min(d_min, float(np.linalg.norm(body_point(plant.q, link, local) - o)))
        stop = k >= n_law
        if stop and k > n_law + 3 and plant.rest_since_s is not None:
            break
        if stop:
            cmd = ramp.next(0.01)
        else:
            qm = plant.measured_q()
            cmd = law.step(qm, [point_pair(link, body_point(qm, link, local), o)], 0.01).qdot
            ramp.sent(cmd)
        plant.command(cmd, t + 0.002, stop=stop)
        t += 0.01
    return d_min


@pytest.mark.slow
def test_400_braking_cases_from_the_laws_commands_end_outside_the_safety_distance():
    rng = np.random.default_rng(23)
    new, control = [], []
    for i in range(CASES):
        case = a_case(rng)
        n_law = int(rng.integers(0, 20))
        new.append(brake(case, HydraulicCrane, n_law))
        if i < 150:  # the same cases on a drive that brakes at half the rate
            control.append(brake(case, HalfRateDrive, n_law))
    new, control = np.array(new), np.array(control)
    # 1 mm: the sensor's quantisation and the valves' lag within the budget's latency
    assert new.min() >= SAFE_M - 1e-3, (int(np.sum(new < SAFE_M - 1e-3)), new.min())
    assert new.min() < SAFE_M + 0.02  # the cases are at the budget's edge
    assert np.sum(control < SAFE_M - 1e-3) > 0, control.min()  # the test tells a stop the budget does not cover


def test_the_budgets_batched_stop_check_is_the_stop_check_of_each_command():
    """ControlLaw._stops_ok (the braking search's candidates in one pass) against the budget written out per
    command (controller.stopping.brake_time_s, controller.budget.closing_while_stopping_m, the pairs' sliding), on
    the engine's own near pairs of the paper scene at random joints and random commands (seeded)."""
    from clearance.controller.stopping import brake_time_s, closing_while_stopping_m
    from clearance.server.engine import DistanceEngine
    from clearance.server.scene import load_scene

    scene = load_scene(None)
    eng = DistanceEngine.of_scene(scene)
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(60):
        q = M.lower + (0.1 + 0.8 * rng.random(4)) * (M.upper - M.lower)
        law = ControlLaw(M, Gains())
        fr = Frames(M, q)
        views = check_pairs(eng.query(scene.poses_from_joints("crane", q)).pairs, seen_range_m=law.influence_m)
        near = law._near_pairs([law._canonical(v) for v in views], fr, True)
        if not near:
            continue
        J_G = fr.tcp_jacobian()
        X = rng.uniform(-1.0, 1.0, size=(25, 4)) * M.v_max * rng.uniform(0.01, 1.0, size=(25, 1))
        st = law._stack(near)
        want = []
        for x in X:
            T = brake_time_s(x, law.a_max, J_G, law._a_tcp)
            tau = law.g.latency_s
            bad = (np.any(closing_while_stopping_m(st.grads @ x, st.v_obs, tau, T) > st.H)
                   or np.any(closing_while_stopping_m(-st.sliding(x), 0.0, tau, T) > st.H))
            want.append(not bad)
        got = law._stops_ok(X, J_G, near)
        assert got.tolist() == want
        assert [law._stop_ok(x, J_G, near) for x in X] == want
        checked += int(len(want) > 0 and 0 < sum(want) < len(want))
    assert checked >= 5  # cases with commands on both sides of the budget
