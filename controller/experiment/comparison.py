"""The laws side by side, in lockstep: the paper's law, each addition, the full law and the safety filter.

Why lockstep: every variant must meet exactly the same situation, and the real
100 Hz processes on a shared machine do not repeat (scheduler stalls, protective
stops). Here one process steps the hydraulic joint model (controller.sim.hydraulics:
valve lag, deadband, acceleration limits, sensor quantisation) 10 ms at a time;
each step queries a real ``clearance serve`` process over Zenoh for the pair
distances at the sensed joints (its environment a simulated laser scan of the
scenario, occlusions included), runs the law, and applies its command 2 ms later.
Ground truth is the true geometry (controller.sim.groundtruth, python-fcl). Runs
are deterministic up to the server's answers (which are exact).

Scenarios:

- ``demo``: the paper's experiment (the box front across the chord), forward and back;
- ``body``: a pillar under the jib while the TCP sweeps past well clear of it:
  the body, not the TCP, comes close;
- ``headon``: straight at the box's front face, the goal behind the box.

Run alone: ``python -m clearance.controller.experiment.comparison --out report``
(``clearance demo`` runs it after its real-time legs; ``--quick`` runs the three
modes on the demo scenario's forward leg only).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

PERIOD_S = 0.01
ACT_DELAY_S = 0.002  # the command acts this long after the state it was computed from
HOLD_STEPS = 50  # a leg ends 0.5 s after REACHED


@dataclass(frozen=True)
class Scenario:
    """A box on the floor, a start and a goal (TCP, world frame), the legs to run.

    area_r_min_m : the scan's working-area crop starts there (the pillar sits closer to
    the slew axis than the paper's box).
    """

    name: str
    description: str
    box_centre_xy_m: tuple[float, float]
    box_size_m: tuple[float, float, float]
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    legs: tuple[str, ...] = ("forward",)
    area_r_min_m: float = 1.8
    timeout_s: float = 40.0


def _polar(r: float, deg: float, z: float) -> tuple[float, float, float]:
    a = math.radians(deg)
    return (r * math.cos(a), r * math.sin(a), z)


SCENARIOS = {
    "demo": Scenario("demo", "the paper's experiment: the box front cuts the chord; forward and back",
                     (2.4, 0.0), (0.4, 1.2, 1.3), _polar(2.5, 30.0, 1.0), _polar(2.5, -30.0, 1.0), ("forward", "return")),
    "body": Scenario("body", "a pillar under the jib, the TCP sweeping past 0.45 m clear of it: the body comes close",
                     (1.7, 0.0), (0.3, 0.3, 1.25), _polar(2.5, 30.0, 1.0), _polar(2.5, -30.0, 1.0), area_r_min_m=1.0),
    "headon": Scenario("headon", "straight at the box's front face, the goal behind the box",
                       (2.4, 0.0), (0.4, 1.2, 1.3), (1.6, 0.0, 0.8), (3.0, 0.0, 0.8)),
}


@dataclass(frozen=True)
class Variant:
    """A law to run: its label, mode and (for avoid / cbf) the additions it runs with."""

    label: str
    mode: str
    features: Any = None


def variants(quick: bool = False) -> list[Variant]:
    """The ablation: the paper's law, the paper's law plus each addition alone, the full law, the filter."""
    from clearance.controller.law import Features

    paper = Features.paper()
    if quick:
        return [Variant("paper", "paper", paper), Variant("full APF (avoid)", "avoid", Features()),
                Variant("safety filter (cbf)", "cbf", Features())]
    out = [Variant("paper", "paper", paper)]
    for name in ("cap", "sliding", "filter", "centring", "limits", "exact", "budget", "pair_margins", "receding"):
        out.append(Variant(f"paper + {name}", "avoid", paper.with_(**{name: True})))
    out += [Variant("full APF (avoid)", "avoid", Features()), Variant("safety filter (cbf)", "cbf", Features())]
    return out


# ------------------------------------------------------------------ the scenario's world
def scene_file(sc: Scenario, folder: Path) -> Path:
    """The paper scene with this scenario's box (server and ground truth read it)."""
    from importlib.resources import files

    text = files("clearance.server").joinpath("scenes", "paper.toml").read_text()
    for old, new in (("box_centre_xy_m = [2.4, 0.0]", f"box_centre_xy_m = {list(sc.box_centre_xy_m)}"),
                     ("box_size_m = [0.4, 1.2, 1.3]", f"box_size_m = {list(sc.box_size_m)}"),
                     ("area_r_min_m = 1.8", f"area_r_min_m = {sc.area_r_min_m}")):
        if old not in text:
            raise RuntimeError(f"scene template changed: {old!r} not found in paper.toml")
        text = text.replace(old, new)
    path = folder / f"scene_{sc.name}.toml"
    path.write_text(text)
    return path


def scanned_environment(sc: Scenario, model: Any) -> np.ndarray:
    """The scenario's box and floor as the simulated laser scanner sees them (occlusions included)."""
    from clearance.server.model.scenario import BoxObstacle, WorkingArea
    from clearance.server.scan.cloudproc import Crop
    from clearance.server.scan.scanner import SimulationParams, SimWorld, simulated_environment_cloud

    world = SimWorld(boxes=(BoxObstacle(sc.box_centre_xy_m, sc.box_size_m),), crane=model)
    crop = Crop(area=WorkingArea(r_min_m=sc.area_r_min_m))
    return simulated_environment_cloud(SimulationParams(world=world, crop=crop), seed=0)


# ------------------------------------------------------------------ one leg in lockstep
@dataclass
class LegRecord:
    """Per step: t (s), q (dof,), TCP (3,), true clearance per pair, server distance per pair,
    state, filter solve time (s, NaN when unused), law compute time (s)."""

    pairs: tuple[str, ...]
    t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    tcp: list = field(default_factory=list)
    truth: list = field(default_factory=list)
    server: list = field(default_factory=list)
    state: list = field(default_factory=list)
    solve_s: list = field(default_factory=list)
    law_s: list = field(default_factory=list)
    stops: list = field(default_factory=list)


def run_leg(client: Any, model: Any, truth: Any, variant: Variant, q0: np.ndarray, goal: Sequence[float],
            timeout_s: float) -> LegRecord:
    """One leg from rest at q0 to the goal with a fresh law; ends 0.5 s after REACHED, at
    STALLED, or at the timeout."""
    from clearance.controller.law import ControlLaw, Gains
    from clearance.controller.sim.hydraulics import HydraulicCrane
    from clearance.controller.stopping import StopRamp
    from clearance.controller.trust import ProtectiveStop
    from clearance.server.model.kinematics import tcp_position

    law = ControlLaw(model, Gains(), features=variant.features)
    law.set_goal(goal, variant.mode)
    crane = HydraulicCrane.for_model(model, q0)
    rec = LegRecord(truth.pair_names)
    ramp = StopRamp(model.a_max)  # a protective stop's commands, as the loop's
    t, reached = 0.0, 0
    for _ in range(int(timeout_s / PERIOD_S)):
        crane.advance(t)
        q = crane.measured_q()
        reply = client.distance(robot="crane", q=q.tolist(), timeout_s=2.0)
        t0 = time.perf_counter()
        try:
            out = law.step(q, reply.pairs, PERIOD_S)
            cmd, stop, state = out.qdot, False, out.state
            solve = out.terms.get("filter_solve_s", math.nan)
            ramp.sent(cmd)
        except ProtectiveStop as exc:
            law.reset()
            cmd, stop, state, solve = ramp.next(PERIOD_S), True, "protective_stop", math.nan
            law.hold(cmd)
            rec.stops.append((t, str(exc)))
        rec.law_s.append(time.perf_counter() - t0)
        crane.command(cmd, t + ACT_DELAY_S, stop=stop)
        rec.t.append(t)
        rec.q.append(q)
        rec.tcp.append(tcp_position(model, q))
        rec.truth.append(truth.clearances(crane.q))
        by = {f"{p.a}:{p.b}": p.distance_m for p in reply.pairs}
        rec.server.append([by.get(name, math.inf) for name in rec.pairs])
        rec.state.append(state)
        rec.solve_s.append(solve)
        reached = reached + 1 if state == "reached" else 0
        if reached >= HOLD_STEPS or state == "stalled":
            break
        t += PERIOD_S
    return rec


def leg_summary(rec: LegRecord, goal: Sequence[float], margins: dict) -> dict:
    """Minimum clearance (true, and as the server saw it, per pair over its margin), path, goal error."""
    P = np.array(rec.tcp)
    T = np.array(rec.truth)
    S = np.array(rec.server)
    names = list(rec.pairs)
    path = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) if len(P) > 1 else 0.0
    over = {n: float(S[:, i].min() / margins[n]) for i, n in enumerate(names) if margins.get(n)}
    worst_pair = min(over, key=over.get) if over else None
    reached = bool(rec.state and rec.state[-1] == "reached")
    solve = np.array([x for x in rec.solve_s if math.isfinite(x)])
    env = [i for i, n in enumerate(names) if n.endswith(":environment")]
    return {
        "outcome": rec.state[-1] if rec.state else "none",
        "reached": reached,
        "goal_error_m": float(np.linalg.norm(P[-1] - np.asarray(goal))),
        "time_s": rec.t[-1] if rec.t else 0.0,
        "tcp_path_m": path,
        "min_true_clearance_m": {n: float(T[:, i].min()) for i, n in enumerate(names)},
        "min_true_clearance_environment_m": float(T[:, env].min()) if env else None,
        "min_true_clearance_body_environment_m": float(T[:, [i for i in env if not names[i].startswith("grabber")]].min())
        if env else None,
        "contact_steps": int(np.sum(np.any(T <= 0.0, axis=1))),
        "min_server_distance_over_margin": over,
        "worst_pair": worst_pair,
        "worst_server_distance_over_margin": over[worst_pair] if worst_pair else None,
        "below_safety_distance_steps": int(sum(np.sum(S[:, i] < margins[n] - 1e-9) for i, n in enumerate(names)
                                               if margins.get(n))),
        "protective_stops": len(rec.stops),
        "stop_reasons": sorted({r for _, r in rec.stops})[:5],
        "law_ms": {"p50": float(np.percentile(rec.law_s, 50) * 1e3), "p99": float(np.percentile(rec.law_s, 99) * 1e3)},
        "filter_solve_ms": {"p50": float(np.percentile(solve, 50) * 1e3), "p99": float(np.percentile(solve, 99) * 1e3),
                            "max": float(solve.max() * 1e3)} if len(solve) else None,
    }


# ------------------------------------------------------------------ all of it
def run_scenario(sc: Scenario, vs: Sequence[Variant], out: Path, *, say: Any = print) -> dict:
    """Start a server for the scenario, put its scanned environment, run every variant's legs."""
    from clearance.client.client import Client
    from clearance.controller.experiment.base.processes import Proc
    from clearance.controller.law import solve_tcp_ik
    from clearance.controller.sim.groundtruth import truth_from_scene
    from clearance.proto.config import TransportConfig
    from clearance.proto.lifecycle import free_port
    from clearance.server.scene import robot_from_scene, scene_table

    path = scene_file(sc, out)
    table = scene_table(path)
    model = robot_from_scene(table, "crane")
    truth = truth_from_scene(table, "crane")
    margins = {f"{p['a']}:{p['b']}": float(p["margin_m"]) for p in table["pairs"]}
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = Proc(f"server-{sc.name}", [sys.executable, "-m", "clearance.server.service.daemon", "--listen", ep,
                                        "--scene", str(path), "--scene-name", "paper"], out / f"server_{sc.name}.log")
    result: dict = {"scenario": {"name": sc.name, "description": sc.description, "box_centre_xy_m": sc.box_centre_xy_m,
                                 "box_size_m": sc.box_size_m, "start": sc.start, "goal": sc.goal},
                    "runs": []}
    records: dict = {}
    try:
        server.start().wait_for_log("listening on", 60.0)
        env = scanned_environment(sc, model)
        np.save(out / f"environment_{sc.name}.npy", env)
        with Client.open(TransportConfig.client(ep), scene="paper") as client:
            client.put_cloud("environment", env, speed_bound_m_s=0.0)  # a static site's survey
            q_start = solve_tcp_ik(model, sc.start, (model.lower + model.upper) / 2.0)
            for v in vs:
                q0 = q_start
                for leg in sc.legs:
                    goal = sc.goal if leg == "forward" else sc.start
                    t0 = time.monotonic()
                    rec = run_leg(client, model, truth, v, q0, goal, sc.timeout_s)
                    s = leg_summary(rec, goal, margins)
                    s.update(variant=v.label, mode=v.mode, leg=leg, wall_s=time.monotonic() - t0,
                             features=list(v.features.names_on()) if v.features is not None else [])
                    result["runs"].append(s)
                    records[(v.label, leg)] = rec
                    say(f"  {sc.name:7s} {v.label:22s} {leg:8s} {s['outcome']:16s} goal error {s['goal_error_m']:.3f} m"
                        f"  min clearance (true) {s['min_true_clearance_environment_m']:.3f} m  worst server/margin "
                        f"{s['worst_server_distance_over_margin']:.2f}  path {s['tcp_path_m']:.2f} m  "
                        f"({s['wall_s']:.1f} s)")
                    q0 = np.asarray(rec.q[-1])
    finally:
        server.stop()
    result["_records"] = records
    return result


def run_comparison(out_dir: str | Path, *, quick: bool = False, scenario_names: Sequence[str] | None = None,
                   plots: bool = True, say: Any = print) -> dict:
    """Every scenario x variant; writes comparison.json, ablation.md and (plots) modes.png to out_dir."""
    from clearance.controller.experiment import comparison_report as rep

    out = Path(out_dir)
    (out / "comparison").mkdir(parents=True, exist_ok=True)
    names = scenario_names or (("demo",) if quick else tuple(SCENARIOS))
    results = []
    t0 = time.monotonic()
    for name in names:
        sc = SCENARIOS[name]
        if quick:
            sc = Scenario(**{**sc.__dict__, "legs": ("forward",)})
        vs = variants(quick) if name == "demo" else variants(True)  # the ablation on the paper's scenario
        say(f"clearance demo: comparison, scenario {name!r}: {sc.description}")
        results.append(run_scenario(sc, vs, out / "comparison", say=say))
    summary = {"quick": quick, "wall_s": time.monotonic() - t0,
               "scenarios": [{k: v for k, v in r.items() if k != "_records"} for r in results]}
    (out / "comparison.json").write_text(json.dumps(summary, indent=2, default=_json))
    (out / "ablation.md").write_text(rep.markdown_tables(summary))
    if plots:
        rep.plot_modes(out / "modes.png", results)
    return summary


def _json(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(type(x).__name__)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m clearance.controller.experiment.comparison",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="report", help="report folder (default ./report)")
    ap.add_argument("--quick", action="store_true", help="the three modes on the demo scenario's forward leg only")
    ap.add_argument("--scenario", action="append", choices=tuple(SCENARIOS), help="scenario(s) to run (default all)")
    ap.add_argument("--no-plots", action="store_true")
    a = ap.parse_args(argv)
    s = run_comparison(a.out, quick=a.quick, scenario_names=a.scenario, plots=not a.no_plots)
    from clearance.controller.experiment import comparison_report as rep

    print(rep.markdown_tables(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
