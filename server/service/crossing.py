"""A distance request for one robot of a scene with several: its pairs, the cross pairs at the others' latest states.

A joint request for robot A (``robot``, ``q``) in a scene with two or more URDF robots is recorded as A's latest
state (server.service.world), and answers the monitored pairs that touch A's clouds (or the request's ``pairs``):
A's self and environment pairs at ``q``, and the cross pairs with robot B's link clouds posed at B's latest state.
Each cross pair carries B's link speed bound at that state in ``obstacle_speed_m_s`` (plus any world cloud's
bound, as every pair) and the state's age in ``obstacle_state_age_s`` (s, server clock). A cross pair whose
other robot has no state yet is not computed: it is reported with distance_m = lower_bound_m = 0, NaN points,
within_margin true and age inf -- never clear (a controller's trust rule refuses a finite distance without
finite points). Such requests take the Python path (the compiled hot path poses one robot).
"""
from __future__ import annotations

import math
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
from msgspec.structs import replace

from clearance.proto.messages import DistanceReply, DistanceRequest, PairResult, echo_of
from clearance.server.service.speeds import pair_speeds

_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False


def robot_pairs(svc: Any, robot: str, st: Any) -> tuple[tuple[str, str], ...]:
    """The monitored pairs of snapshot ``st`` that touch a cloud of ``robot`` (cached per snapshot version)."""
    key = (int(st.version), robot)
    got = svc._robot_pairs.get(key)
    if got is None:
        world = svc.world
        got = tuple((p.a, p.b) for p in st.pairs if robot in (world.robot_of(p.a), world.robot_of(p.b)))
        if len(svc._robot_pairs) > 64:
            svc._robot_pairs.clear()
        svc._robot_pairs[key] = got
    return got


def distance_in_world(svc: Any, req: DistanceRequest, fmt: str, t0: float) -> bytes:
    """The reply bytes of joint request ``req`` for one robot of a multi-robot scene (module docstring)."""
    world = svc.world
    poses = svc._robot_poses(req)  # the robot's clouds at q (checked: joint count, limits) and the given poses
    world.record(req.robot, req.q, req.state_stamp_s, poses)
    st = svc.engine.state
    wanted = req.pairs if req.pairs is not None else robot_pairs(svc, req.robot, st)
    states, kept, waiting = {}, [], []
    for a, b in wanted:
        others = {world.robot_of(a), world.robot_of(b)} - {None, req.robot}
        for other in others:
            if other not in states:
                states[other] = world.latest(other)
                if states[other] is not None:
                    poses.update(states[other].poses)
        (waiting if any(states[o] is None for o in others) else kept).append((a, b))
    method = req.method or svc.default_method
    engine = svc.slow_engine if svc.slow_engine is not None and method != "fast" else svc.engine
    speeds = svc.speeds.table
    if kept:
        res = engine.query(poses, pairs=kept, margin_m=req.margin_m, method=method, exact=req.exact)
    else:  # only cross pairs, none of them with a state: nothing to compute
        res = SimpleNamespace(specs=(), table=np.zeros((0, 11)), scene_version=st.version, compute_s=0.0, method=method)
    base = DistanceReply.from_table(res.specs, res.table, res.scene_version, res.compute_s, res.method, 0.0,
                                    poses if req.with_poses else None, speeds=pair_speeds(res.specs, poses, speeds),
                                    echo=echo_of(req))
    now = time.monotonic()
    out = [_with_state(p, world, req.robot, states, now) for p in base.pairs]
    margins = {(p.a, p.b): p.margin_m for p in st.pairs}
    out += [_no_state(a, b, req.margin_m if req.margin_m is not None else margins.get((a, b), 0.0))
            for a, b in waiting]
    return replace(base, pairs=tuple(out), min_distance_m=min((p.distance_m for p in out), default=math.inf),
                   server_s=time.perf_counter() - t0).encode(fmt)


def _with_state(p: PairResult, world: Any, robot: str, states: dict, now_s: float) -> PairResult:
    """A computed pair; a cross pair gets the other robot's link speed bound and its state's age."""
    add, age = 0.0, None
    for cloud in (p.a, p.b):
        other = world.robot_of(cloud)
        if other is not None and other != robot:
            s = states[other]
            add += s.speeds.get(cloud, 0.0)
            age = max(age or 0.0, s.age_s(now_s))
    if age is None:
        return p
    return replace(p, obstacle_speed_m_s=p.obstacle_speed_m_s + add, obstacle_state_age_s=age)


def _no_state(a: str, b: str, margin_m: float) -> PairResult:
    """A cross pair whose other robot has no state: not computed, never clear (module docstring)."""
    return PairResult(a, b, 0.0, 0.0, _NAN3, _NAN3, np.zeros(3), margin_m, True, 0.0, math.inf)
