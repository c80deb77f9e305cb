"""A geometric path through a robot's joint space, planned by OMPL on the server's certified checks.

OMPL (the ``ompl`` wheel, 2.x nanobind bindings; the ``[plan]`` extra) samples and connects; every state
it asks about is answered by the engine's RobotChecker (``valid``: every pair beyond its margin, penetration
included) and every motion by the certified segment check in C (``segment(..., first=True)``: conservative
advancement, a violation found ends it). A segment left "undecided" (a clearance too thin to prove at the
resolution) counts as invalid: a path is only made of proven segments. The path is then shortcut by a greedy
pass that joins each via point to the farthest later one it reaches by a certified segment; the result's
segments are certified once more, with the full check.

A straight start -> goal segment that certifies is the answer at once (no sampling).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from clearance.proto.errors import InvalidInput
from clearance.proto.messages import PLANNERS

#: The motion check's resolution (engine/motion.py): a clearance too thin to advance by this much of a segment
#: leaves it undecided, i.e. invalid for the planner.
RESOLUTION = 1e-3


@dataclass(frozen=True)
class GeometricPlan:
    """status : "solved", "failed", "invalid_start", "invalid_goal". waypoints : (n, dof) q_start .. q_goal
    (solved), every segment certified safe. pair : the pair within its margin at an invalid start / goal."""

    status: str
    waypoints: np.ndarray | None
    message: str = ""
    pair: tuple[str, str] | None = None
    planning_s: float = 0.0
    simplify_s: float = 0.0
    states_checked: int = 0
    motions_checked: int = 0
    certified: bool = False


class _Counts:
    states = 0
    motions = 0


def _ompl():
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError:
        raise InvalidInput("planning needs OMPL: pip install 'clearance[plan]'") from None
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    return ob, og


def _space(ob: Any, lower: np.ndarray, upper: np.ndarray) -> Any:
    space = ob.RealVectorStateSpace(len(lower))
    bounds = ob.RealVectorBounds(len(lower))
    for j, (lo, hi) in enumerate(zip(lower, upper)):
        bounds.setLow(j, float(lo))
        bounds.setHigh(j, float(hi))
    space.setBounds(bounds)
    return space


def _state(si: Any, q: np.ndarray) -> Any:
    s = si.allocState()
    for j, v in enumerate(q.tolist()):
        s[j] = v
    return s


def _planner(og: Any, ob: Any, si: Any, name: str) -> tuple[Any, Any]:
    """The OMPL planner and its optimisation objective (None for RRT-Connect)."""
    if name == "rrt_connect":
        return og.RRTConnect(si), None
    objective = ob.PathLengthOptimizationObjective(si)
    return (og.BITstar(si) if name == "bitstar" else og.RRTstar(si)), objective


def plan_path(checker: Any, lower: np.ndarray, upper: np.ndarray, q_start: np.ndarray, q_goal: np.ndarray, *,
              planner: str = "rrt_connect", time_limit_s: float = 1.0, simplify: bool = True) -> GeometricPlan:
    """A certified path q_start -> q_goal (see the module docstring).

    checker : engine.validity.RobotChecker. lower, upper : (dof,) the planning bounds (rad / m).
    q_start, q_goal : (dof,) within them. planner : one of proto.messages.PLANNERS.
    """
    if planner not in PLANNERS:
        raise InvalidInput(f"planner: expected one of {PLANNERS}, got {planner!r}")
    t0 = time.perf_counter()
    ends = checker.valid(np.stack([q_start, q_goal]))
    for c, (status, what) in enumerate((("invalid_start", "q_start"), ("invalid_goal", "q_goal"))):
        if not ends.valid[c]:
            pair = ends.pair(c)
            return GeometricPlan(status, None, f"{what}: pair {pair} is within its margin there", pair,
                                 time.perf_counter() - t0, states_checked=2)
    counts = _Counts()
    if _certified(checker, q_start, q_goal, counts, first=True):
        return GeometricPlan("solved", np.stack([q_start, q_goal]), planning_s=time.perf_counter() - t0,
                             states_checked=2, motions_checked=counts.motions, certified=True)
    path = _search(checker, lower, upper, q_start, q_goal, planner, time_limit_s, counts)
    planning_s = time.perf_counter() - t0
    if path is None:
        return GeometricPlan("failed", None, f"{planner}: no path within {time_limit_s} s", None, planning_s,
                             states_checked=counts.states + 2, motions_checked=counts.motions)
    t1 = time.perf_counter()
    if simplify:
        path = shortcut(checker, path, counts)
    ok = all(_certified(checker, a, b, counts, first=False) for a, b in zip(path[:-1], path[1:]))
    return GeometricPlan("solved" if ok else "failed", path if ok else None,
                         "" if ok else "a segment of the path did not certify", None, planning_s,
                         time.perf_counter() - t1, counts.states + 2, counts.motions, ok)


def _certified(checker: Any, a: np.ndarray, b: np.ndarray, counts: _Counts, *, first: bool) -> bool:
    counts.motions += 1
    return checker.segment(a, b, resolution=RESOLUTION, first=first).status == "safe"


def _search(checker: Any, lower: np.ndarray, upper: np.ndarray, q_start: np.ndarray, q_goal: np.ndarray,
            planner: str, time_limit_s: float, counts: _Counts) -> np.ndarray | None:
    """OMPL's planner over the checker; (n, dof) its path, or None when it found none in time."""
    ob, og = _ompl()
    dof = len(lower)
    space = _space(ob, lower, upper)
    si = ob.SpaceInformation(space)

    def is_valid(s: Any) -> bool:
        counts.states += 1
        return checker.is_valid(np.array(s[0:dof]))

    class Motion(ob.MotionValidator):
        def checkMotion(self, s1: Any, s2: Any) -> bool:  # noqa: N802 (OMPL's name)
            return _certified(checker, np.array(s1[0:dof]), np.array(s2[0:dof]), counts, first=True)

    si.setStateValidityChecker(is_valid)
    validator = Motion(si)
    si.setMotionValidator(validator)
    si.setup()
    ss = og.SimpleSetup(si)
    ss.setStartAndGoalStates(_state(si, q_start), _state(si, q_goal))
    algo, objective = _planner(og, ob, si, planner)
    if objective is not None:
        ss.setOptimizationObjective(objective)
    ss.setPlanner(algo)
    solved = ss.solve(float(time_limit_s))
    out = None
    if solved and ss.haveExactSolutionPath():
        path = ss.getSolutionPath()
        out = np.array([s[0:dof] for s in path.getStates()], dtype=np.float64)
    ss.clear()
    return out


def shortcut(checker: Any, path: np.ndarray, counts: _Counts | None = None) -> np.ndarray:
    """A path with fewer via points: each kept point joined to the farthest later one that a certified segment
    reaches (the first and last points stay). (n, dof) -> (n', dof), n' <= n."""
    counts = _Counts() if counts is None else counts
    out, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not _certified(checker, path[i], path[j], counts, first=True):
            j -= 1
        out.append(path[j])
        i = j
    return np.array(out)
