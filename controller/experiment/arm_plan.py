"""The arm demo's runs, as an arm scene's ``[demo]`` table names them (world frame, metres).

Below both the arm's demo (which drives the runs) and its report (which
measures them): the names of the run-time clouds, the tolerance of the elbow
run, the plan.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from clearance.controller.experiment.intruder import Intrusion

#: The elbow run's acceptance: the TCP path with avoidance stays within this of the conventional one.
ELBOW_TCP_DEVIATION_M = 0.005
#: The run-time clouds: the elbow run's pole, the moving-obstacle run's box.
POLE = "pole"
INTRUDER = "intruder"
#: The trap run's wall (a cloud put at run time: the [demo.trap] table's solid).
TRAP_WALL = "trap_wall"


@dataclass(frozen=True)
class ArmPlan:
    """The runs of an arm scene's ``[demo]`` table (world frame, metres).

    start, goal : the main legs' TCP ends; q_start : the joints at the start.
    elbow_start, elbow_goal, pole : the elbow run (pole: a server.model.solids.Solid).
    moving : the Intrusion of the moving-obstacle run. margin_m : the safety distance of
    the run-time clouds' pairs (the scene's environment margin). trap_wall : the trap run's obstacle between
    start and goal (a Solid; None: the scene has no [demo.trap], no trap run).
    """

    robot: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    q_start: tuple[float, ...]
    elbow_start: tuple[float, float, float]
    elbow_goal: tuple[float, float, float]
    q_elbow: tuple[float, ...]
    pole: Any
    moving: Intrusion
    margin_m: float
    margins: dict = field(default_factory=dict)
    trap_wall: Any = None


def plan_of(setup: Any, table: dict) -> ArmPlan:
    """The ArmPlan of a scene (its [demo] table); InvalidInput naming the field."""
    from clearance.controller.law import arm_gains, solve_tcp_ik
    from clearance.server.model import tables
    from clearance.server.model.solids import parse_solids

    d = table.get("demo", {})
    w = "demo"
    kin = setup.kin
    start = tables.vector(d, "start_m", w, 3)
    goal = tables.vector(d, "goal_m", w, 3)
    for p in (start, goal):
        kin.check_goal(p)
    e = d.get("elbow", {})
    e_start = tables.vector(e, "start_m", f"{w}.elbow", 3)
    e_goal = tables.vector(e, "goal_m", f"{w}.elbow", 3)
    pole = parse_solids([e.get("pole")], f"{w}.elbow.pole")[0]
    moving = Intrusion.from_table(d.get("moving", {}))
    trap = d.get("trap")
    trap_wall = parse_solids([trap.get("wall")], f"{w}.trap.wall")[0] if isinstance(trap, dict) else None
    g = arm_gains(setup)  # checked: refused here when the scene's ranges fall short of the law's
    centre = kin.q_centre if kin.q_centre is not None else (kin.lower + kin.upper) / 2.0
    q0 = solve_tcp_ik(kin, start, centre, g)
    qe = solve_tcp_ik(kin, e_start, centre, g)
    env_m = setup.env_margin_m
    margins = {f"{a}:{b}": m for a, b, m in setup.pairs}
    return ArmPlan(setup.robot, start, goal, tuple(q0.tolist()), e_start, e_goal, tuple(qe.tolist()), pole,  # type: ignore[arg-type]
                   moving, env_m, margins, trap_wall)
