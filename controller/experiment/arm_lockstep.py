"""An arm's law in lockstep with its joint model: every mode on exactly the same situation, repeatable.

One process steps the arm's drives (controller.sim.arm_joints: 1 ms sub-steps,
the velocity lag, the limits) 10 ms at a time. Each step takes the joints as
the sensors give them, asks for the pair distances at those joints (``query``:
any callable poses -> pair results; the tests and the demo's comparison use a
real `clearance serve` over Zenoh), runs the law and applies its command
``act_delay_s`` later (the query's and the law's time). Ground truth, when
given, is the true geometry (controller.sim.arm_truth). A hook may change the
world between steps (a moving obstacle put at 10 Hz).

``python -m clearance.controller.experiment.arm_lockstep --scene iiwa_table``
runs the three laws (avoid, paper, cbf) and the conventional one on the
scene's forward leg and elbow run and prints a table.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

PERIOD_S = 0.01
ACT_DELAY_S = 0.003


@dataclass
class LockstepRecord:
    """Per step: t (s), q (dof,), TCP (3,), the law's state, the server's smallest distance,
    true clearance per truth pair (when a truth was given), the law's compute time (s)."""

    t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    tcp: list = field(default_factory=list)
    state: list = field(default_factory=list)
    d_min: list = field(default_factory=list)
    truth: list = field(default_factory=list)
    compute_s: list = field(default_factory=list)
    stops: int = 0
    outcome: str = ""

    def arrays(self) -> dict:
        return {k: np.asarray(getattr(self, k)) for k in ("t", "q", "tcp", "d_min", "compute_s")} | {
            "truth": np.asarray(self.truth) if self.truth else np.zeros((len(self.t), 0)), "state": list(self.state)}


def run_leg(kin: Any, law: Any, q0: Sequence[float], goal: Sequence[float], mode: str, query: Callable[[dict], Any],
            poses: Callable[[np.ndarray], dict], *, truth: Any = None, before_step: Callable[[float], None] | None = None,
            timeout_s: float = 30.0, hold_steps: int = 50, stall_ends: bool = True, params: Any = None) -> LockstepRecord:
    """One leg from q0 to the TCP goal. query(poses) -> the pairs of a distance answer; poses(q) -> the request's
    poses. A ProtectiveStop of the law (an untrusted answer, no safe command) stops the drives for that step
    (as the loop does). Ends hold_steps after REACHED, at STALLED (when stall_ends), or at timeout_s."""
    from clearance.controller.sim.arm_joints import ArmJointParams, KinematicArm
    from clearance.controller.stopping import StopRamp
    from clearance.controller.trust import ProtectiveStop

    plant = KinematicArm.for_model(kin, q0, params or ArmJointParams())
    law.reset()
    law.set_goal(goal, mode)
    rec = LockstepRecord()
    ramp = StopRamp(kin.a_max)  # a protective stop's commands, as the loop's
    t, after = 0.0, None
    n_max = int(round(timeout_s / PERIOD_S))
    for _ in range(n_max):
        if before_step is not None:
            before_step(t)
        q = plant.measured_q()
        pairs = query(poses(q)).pairs
        t0 = time.perf_counter()
        try:
            out = law.step(q, pairs, PERIOD_S)
            qdot, stop, state = out.qdot, False, out.state
            ramp.sent(qdot)
        except ProtectiveStop:
            law.reset()
            qdot, stop, state = ramp.next(PERIOD_S), True, "protective_stop"
            law.hold(qdot)
            rec.stops += 1
        rec.compute_s.append(time.perf_counter() - t0)
        plant.advance(t + ACT_DELAY_S)
        plant.command(qdot, t + ACT_DELAY_S, stop=stop)
        plant.advance(t + PERIOD_S)
        t += PERIOD_S
        rec.t.append(t)
        rec.q.append(plant.q.copy())
        rec.tcp.append(kin.tcp_position(plant.q))
        rec.state.append(state)
        rec.d_min.append(min((p.distance_m for p in pairs), default=math.inf))
        if truth is not None:
            rec.truth.append(truth.clearances(plant.q))
        if state == "reached" and after is None:
            after = hold_steps
        if state == "stalled" and stall_ends:
            rec.outcome = "stalled"
            break
        if after is not None:
            after -= 1
            if after <= 0:
                rec.outcome = "reached"
                break
    rec.outcome = rec.outcome or "timeout"
    return rec


# ------------------------------------------------------------------ the scene's legs, every law, a real server
def compare(scene: str, *, laws: Sequence[str] = ("avoid", "paper", "cbf", "conventional"), out_dir: str | None = None,
            say: Callable[[str], None] = print) -> dict:
    """The scene's forward leg and elbow run under every law, against a real server; returns the results."""
    from pathlib import Path

    from clearance.client.client import Client
    from clearance.controller.arm_scene import cloud_poses, link_clouds, load_arm, resolve_scene
    from clearance.controller.experiment.arm_demo import _put_extra, check_server_model
    from clearance.controller.experiment.arm_plan import POLE, plan_of
    from clearance.controller.experiment.arm_report import path_deviation_m
    from clearance.controller.experiment.base.processes import Proc
    from clearance.controller.law import ControlLaw, Gains
    from clearance.controller.sim.arm_truth import arm_truth
    from clearance.proto.config import TransportConfig
    from clearance.proto.lifecycle import free_port
    from clearance.server.scene import scene_table

    path = resolve_scene(scene)
    table = scene_table(path)
    setup = load_arm(table, table["demo"]["robot"], path)
    plan = plan_of(setup, table)
    out = Path(out_dir or ".")
    out.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = Proc("server", [sys.executable, "-m", "clearance.server.service.daemon", "--listen", ep, "--scene",
                             setup.scene_path, "--scene-name", setup.scene_name], out / "lockstep_server.log")
    server.start().wait_for_log("listening on", 60.0)
    results: dict = {"scene": path, "legs": []}
    try:
        check_server_model(setup, ep, link_clouds(setup))
        links = list(setup.moving_links)
        with Client.open(TransportConfig.client(ep), scene=setup.scene_name, timeout_s=1.0) as c:
            names = setup.link_clouds_names
            query = lambda P: c.distance(poses=P)  # noqa: E731
            pose_fn = lambda q: cloud_poses(setup, q, names)  # noqa: E731
            truth = arm_truth(setup)
            for law_name in laws:
                law = ControlLaw(setup.kin, Gains(**setup.gains))
                rec = run_leg(setup.kin, law, plan.q_start, plan.goal, law_name, query, pose_fn, truth=truth)
                results["legs"].append(_summary("forward", law_name, rec, plan.goal, truth.pair_names, plan.margins))
                say(_row(results["legs"][-1]))
            _put_extra(setup, ep, POLE, plan.pole, links, plan.margin_m)
            pole_truth = arm_truth(setup, extra_world={POLE: [plan.pole]},
                                   pairs=[(a, b) for a, b, _ in setup.pairs] + [(l, POLE) for l in links])
            margins = dict(plan.margins) | {f"{l}:{POLE}": plan.margin_m for l in links}
            paths = {}
            for law_name in laws:
                law = ControlLaw(setup.kin, Gains(**setup.gains))
                rec = run_leg(setup.kin, law, plan.q_elbow, plan.elbow_goal, law_name, query, pose_fn, truth=pole_truth)
                paths[law_name] = np.asarray(rec.tcp)
                results["legs"].append(_summary("elbow", law_name, rec, plan.elbow_goal, pole_truth.pair_names, margins))
                say(_row(results["legs"][-1]))
            for leg in results["legs"]:
                if leg["leg"] == "elbow" and "conventional" in paths:
                    leg["tcp_deviation_from_conventional_m"] = path_deviation_m(paths[leg["law"]], paths["conventional"])
    finally:
        server.stop()
    return results


def _summary(leg: str, law: str, rec: LockstepRecord, goal: Sequence[float], pairs: Sequence[str], margins: dict) -> dict:
    a = rec.arrays()
    T = a["truth"]
    worst = {p: float(T[:, i].min()) for i, p in enumerate(pairs)} if T.size else {}
    ratio = min((worst[p] / margins[p] for p in worst if margins.get(p)), default=math.nan)
    P = a["tcp"]
    return {"leg": leg, "law": law, "outcome": rec.outcome, "steps": len(rec.t),
            "goal_error_m": float(np.linalg.norm(P[-1] - np.asarray(goal))) if len(P) else math.nan,
            "tcp_path_m": float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if len(P) > 1 else 0.0,
            "true_min_clearance_m": min(worst.values(), default=math.nan), "worst_over_margin": ratio,
            "contact_steps": int(np.sum(np.any(T <= 0.0, axis=1))) if T.size else 0, "protective_stops": rec.stops,
            "law_ms_p50": float(np.median(a["compute_s"]) * 1e3), "law_ms_p99": float(np.percentile(a["compute_s"], 99) * 1e3),
            "worst_pair": min(worst, key=worst.get) if worst else None}


def _row(x: dict) -> str:
    dev = x.get("tcp_deviation_from_conventional_m")
    return (f"  {x['leg']:8s} {x['law']:13s} {x['outcome']:8s} goal error {x['goal_error_m']:.4f} m  path "
            f"{x['tcp_path_m']:.3f} m  true min clearance {x['true_min_clearance_m']:+.3f} m ({x['worst_pair']})  "
            f"worst/margin {x['worst_over_margin']:.2f}  stops {x['protective_stops']}  law {x['law_ms_p50']:.2f}/"
            f"{x['law_ms_p99']:.2f} ms" + ("" if dev is None else f"  TCP path vs conventional {1e3 * dev:.1f} mm"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="arm_lockstep", description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="iiwa_table")
    p.add_argument("--laws", default="avoid,paper,cbf,conventional")
    p.add_argument("--out", default="report")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    res = compare(args.scene, laws=tuple(args.laws.split(",")), out_dir=args.out)
    if args.json:
        import json

        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
