"""Benchmark: the control loop's own cost per cycle on the crane, the server's round trip left out.

The loop (controller.loop, Controller.serve_forever) runs in this process for real: its pacing,
the trust checks, the late-answer rule, the law, the command and telemetry encoding, the cycle
record. Only its transport is replaced, as in tests/controller/test_loop_untrusted_inputs.py: a
thread sets the joint state as the subscriber would (the crane integrating the last command, 100 Hz),
the distance answer comes from a function (the paper scene's pairs at the crane's link origins:
the grabber 0.3 m from the environment, inside the law's influence distance, the others clear),
and what it publishes lands in lists.

Two cases: answers on time (the function returns at once) and late (it waits ``--late-ms``, past
the 5 ms of an on-time answer: every answer goes through the late-answer rule, its motion bound
from the scene's link spheres). Per case: the loop's work per cycle less the round trip
(``work_s - rtt_s`` of the cycle record: everything the loop does but wait for the server), and the
record's ``compute_s`` (the checks and the law), p50 / p99 / mean in microseconds.

    clearance cycle-bench [--cycles 1500] [--late-ms 5.3] [--loop-only]

Then the decision core's own overhead, in this thread alone: ``decide`` (controller.cycle) on one on-time
cycle against the same work done inline, as the loop did before the core (the trust check, the two age
checks, the law's step, the command's and the record's tuples), alternately, the fastest of 50 rounds of
200 calls each (``--loop-only`` leaves it out, for a tree without controller.cycle).

Run it under ``chrt -f 20`` on a quiet machine; it prints the load average beside the figures.
"""
from __future__ import annotations

import argparse
import math
import threading
import time
from types import SimpleNamespace
from typing import Any

import numpy as np

NEAR_M = 0.3  # the grabber to the environment: inside the law's influence distance (0.6 m)


class _Publisher:
    """Stands for a Zenoh publisher: keeps the last payload (and counts them)."""

    def __init__(self) -> None:
        self.last: bytes | None = None
        self.n = 0

    def put(self, payload: bytes) -> None:
        self.last = payload
        self.n += 1


class _Extents:
    """LinkExtents without its thread: the MotionBound of the paper scene's link spheres, at version 1."""

    def __init__(self, motion: Any) -> None:
        self._motion = motion

    def motion_for(self, version: int) -> Any:
        return self._motion if version == 1 else None

    def latest(self) -> Any:
        return self._motion


def _motion_bound(kin: Any) -> Any:
    from clearance.controller.late_answer import LinkSphere, MotionBound
    from clearance.server.scene import load_scene

    spheres = {}
    for name, c in load_scene(None).clouds.items():
        p = c.points_local
        centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
        spheres[name] = LinkSphere(centre, float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())))
    return MotionBound(kin, spheres)


def _answer(motion: Any, q: Any, pairs: list[dict]) -> Any:
    """The scene's pairs at joints q: (grabber, environment) NEAR_M away along +z from the centre of the grabber's
    extent sphere (a point of the link, as the server's closest points are), the rest clear."""
    from clearance.controller.continuity import link_spheres_world

    centres = {link: c for link, (c, _) in link_spheres_world(motion, q).items()}
    out = []
    for p in pairs:
        pa = centres.get(p["a"], np.zeros(3))
        if (p["a"], p["b"]) == ("grabber", "environment"):
            out.append(SimpleNamespace(a=p["a"], b=p["b"], distance_m=NEAR_M, lower_bound_m=NEAR_M, point_a_world=pa,
                                       point_b_world=pa - (0.0, 0.0, NEAR_M), direction_world=np.array([0.0, 0.0, 1.0]),
                                       margin_m=float(p["margin_m"]), obstacle_speed_m_s=0.0))
        else:
            nan3 = np.full(3, math.nan)
            out.append(SimpleNamespace(a=p["a"], b=p["b"], distance_m=math.inf, lower_bound_m=0.7, point_a_world=nan3,
                                       point_b_world=nan3, direction_world=np.zeros(3), margin_m=float(p["margin_m"]),
                                       obstacle_speed_m_s=0.0))
    return SimpleNamespace(pairs=out, scene_version=1)


def _controller(late_s: float) -> tuple[Any, Any]:
    """A Controller of the crane with its transport replaced (module docstring); returns (it, its model)."""
    from clearance.controller.law import ControlLaw, Gains
    from clearance.controller.loop import ControlConfig, Controller, CycleLog
    from clearance.proto import control
    from clearance.server.scene import robot_from_scene, scene_table

    table = scene_table(None)
    ctl = Controller(ControlConfig())
    ctl._np, ctl._c = np, control
    ctl.model = robot_from_scene(table, "crane")
    ctl.law = ControlLaw(ctl.model, Gains())
    ctl.expected_pairs = {(p["a"], p["b"]): float(p["margin_m"]) for p in table["pairs"]}
    ctl.max_answer_age_s = 0.03
    ctl.extents = _Extents(_motion_bound(ctl.law.kin))
    ctl.pub_cmd, ctl.pub_status, ctl.pub_tel = _Publisher(), _Publisher(), _Publisher()
    ctl.log = CycleLog(control.TELEMETRY_FIELDS, ctl.model.dof)
    q0 = (ctl.model.lower + ctl.model.upper) / 2
    from clearance.server.model.kinematics import tcp_position

    ctl._goal_pending = control.Goal(tuple((tcp_position(ctl.model, q0) + (0.0, -1.0, 0.0)).tolist()), "avoid", "b")

    def ask(st: Any, seq: int) -> tuple[Any, Any]:  # the loop's (question, reply), the reply tied to it
        from clearance.controller.echo import Question

        question = Question.of(seq, st.stamp_s, robot="crane", q=st.q)
        t_end = time.perf_counter() + late_s
        while time.perf_counter() < t_end:
            pass
        reply = _answer(ctl.extents.latest(), st.q, table["pairs"])
        reply.request_id, reply.state_stamp_s, reply.inputs_sha256 = seq, float(st.stamp_s), question.inputs_sha256
        return question, reply

    ctl._ask = ask
    return ctl, q0


def run_case(cycles: int, late_s: float) -> dict[str, float]:
    """``cycles`` periods of the loop; the cycle record's figures (module docstring), microseconds."""
    from clearance.proto import control

    ctl, q0 = _controller(late_s)
    q = np.array(q0, dtype=float)
    qdot = np.zeros_like(q)
    seq = 0

    def plant() -> None:  # the crane follows the last command (its rate, not its lag: enough for the law)
        nonlocal seq, q, qdot
        t_next = time.monotonic()
        while not ctl.should_exit.is_set():
            last = ctl.pub_cmd.last
            if last is not None:
                qdot = np.asarray(control.JointCommand.decode(last).qdot)
            q = q + qdot * 0.01
            seq += 1
            ctl._state = control.JointState(seq, seq * 0.01, time.monotonic(), tuple(q.tolist()), tuple(qdot.tolist()))
            t_next += 0.01
            time.sleep(max(0.0, t_next - time.monotonic()))

    threading.Thread(target=plant, daemon=True).start()
    time.sleep(0.03)
    threading.Timer(cycles * 0.01, ctl.should_exit.set).start()
    ctl.serve_forever()
    ctl.should_exit.set()
    f = control.TELEMETRY_FIELDS
    rows = ctl.log.rows[: ctl.log.n][50:]  # the first cycles: the goal, the stop before the first state, the resume
    fresh = rows[:, f.index("fresh")] == 1.0
    own = (rows[:, f.index("work_s")] - rows[:, f.index("rtt_s")])[fresh] * 1e6
    compute = rows[:, f.index("compute_s")][fresh] * 1e6
    moving = rows[:, f.index("state_code")] != control.STATE_CODES[control.PROTECTIVE_STOP]
    return {"cycles": float(len(rows)), "fresh": float(fresh.sum()), "moving": float(moving.sum()),
            "own_p50_us": float(np.percentile(own, 50)), "own_p99_us": float(np.percentile(own, 99)),
            "own_mean_us": float(own.mean()), "compute_p50_us": float(np.percentile(compute, 50)),
            "compute_p99_us": float(np.percentile(compute, 99)), "compute_mean_us": float(compute.mean())}


def core_overhead(n: int = 200, rounds: int = 50) -> tuple[float, float]:
    """(decide, the same work inline) per on-time cycle, microseconds: the
    fastest of ``rounds`` rounds of ``n`` calls each, the two alternating (module docstring)."""
    from clearance.controller.cycle import CycleConfig, CycleInputs, Memory, age_limits, decide
    from clearance.controller.law import ControlLaw, Gains
    from clearance.controller.trust import check_pairs
    from clearance.proto import control
    from clearance.server.model.kinematics import tcp_position
    from clearance.server.scene import robot_from_scene, scene_table

    table = scene_table(None)
    model = robot_from_scene(table, "crane")
    expected = {(p["a"], p["b"]): float(p["margin_m"]) for p in table["pairs"]}
    q0 = (model.lower + model.upper) / 2
    goal = tcp_position(model, q0) + (0.0, -1.0, 0.0)
    laws = [ControlLaw(model, Gains()) for _ in range(2)]
    for law in laws:
        law.set_goal(goal)
    max_age, state_limit = age_limits(0.03, None, True)
    cfg = CycleConfig(law=laws[0], dof=model.dof, period_s=0.01, on_time_s=0.005, on_time_age_s=0.02,
                      late_answers=True, state_limit_s=state_limit, max_answer_age_s=max_age, law_allowance_s=0.002,
                      resume_after=2, expected_pairs=expected, motion_for=lambda v: None, clock=lambda: 100.001)
    inputs = CycleInputs(control.JointState(1, 0.0, 100.0, tuple(q0), (0.0,) * model.dof), 100.0, None,
                         _answer(_motion_bound(laws[0].kin), q0, table["pairs"]), None, 0.0005)
    memory = Memory()

    def core() -> None:
        nonlocal memory
        memory = decide(inputs, memory, cfg).memory

    def direct() -> None:  # what the loop did inline before the core: the checks, the law, the record's tuples
        st, reply, clock = inputs.state, inputs.reply, cfg.clock
        views = check_pairs(reply.pairs, seen_range_m=laws[1].influence_m, expected=expected)
        if clock() - st.stamp_s + 0.002 > max_age:
            raise AssertionError
        out = laws[1].step(np.asarray(st.q), views, 0.01)
        if clock() - st.stamp_s > max_age:
            raise AssertionError
        (tuple(out.qdot.tolist()), tuple(out.p_tcp.tolist()), tuple(out.pdot.tolist()),
         tuple(pr.distance_m for pr in reply.pairs))

    best = {core: math.inf, direct: math.inf}
    for _ in range(rounds):
        for f in best:
            t = time.perf_counter()
            for _ in range(n):
                f()
            best[f] = min(best[f], (time.perf_counter() - t) / n * 1e6)
    return best[core], best[direct]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cycles", type=int, default=1500, help="control cycles per case")
    parser.add_argument("--late-ms", type=float, default=5.3, help="the late case's answer delay, milliseconds")
    parser.add_argument("--loop-only", action="store_true", help="leave out the decision core's overhead against "
                        "the same work inline")


def run(args: argparse.Namespace) -> int:
    from clearance.controller import loop

    print(f"loop: {loop.__file__}")
    for name, late_s in (("on time", 0.0), ("late", args.late_ms * 1e-3)):
        with open("/proc/loadavg") as fh:
            load = fh.read().split()[:3]
        r = run_case(args.cycles, late_s)
        print(f"{name:8s} cycles {r['cycles']:.0f} (fresh {r['fresh']:.0f}, moving {r['moving']:.0f})  "
              f"loop less round trip p50 {r['own_p50_us']:.0f} us p99 {r['own_p99_us']:.0f} us mean "
              f"{r['own_mean_us']:.0f} us;  compute p50 {r['compute_p50_us']:.0f} us p99 {r['compute_p99_us']:.0f} us "
              f"mean {r['compute_mean_us']:.0f} us  (load {' '.join(load)})")
    if not args.loop_only:
        core, direct = core_overhead()
        with open("/proc/loadavg") as fh:
            load = fh.read().split()[:3]
        print(f"core     decide {core:.0f} us, the same work inline {direct:.0f} us: overhead {core - direct:.1f} us "
              f"per cycle  (load {' '.join(load)})")
    return 0


def main(argv: list[str] | None = None) -> int:
    from clearance.proto.config import command_main

    return command_main("clearance cycle-bench", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
