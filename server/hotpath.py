"""The distance hot path: a msgpack request answered in one compiled call.

At 100 Hz every request meets cold caches, and the Python decode, glue and
encode around the kernel then cost ~3x the kernel itself (README "Figures").
``reply`` hands the request bytes to a ``_native.WirePlan`` (server/_wire.h)
built once per scene version: it parses the common request shape (poses only,
4x4 float64 array maps, exactly the posed clouds), checks the poses, runs the
monitored pairs with the fast method and writes the reply bytes that the
Python path would write. Every other request -- and every bad one -- makes it
return None, and the Python path answers (with its error messages), so the
two can never disagree on what is valid: tests/server/test_hotpath.py holds
them byte-equal.
"""
from __future__ import annotations

from clearance.proto.checks import MAX_COORD_M, ORTHONORMAL_TOL

from . import _native, methods
from .engine import DistanceEngine

#: Key of the WirePlan in the engine plan's per-method cache.
_PREPARED_KEY = "wire"


def wire_plan(engine: DistanceEngine) -> _native.WirePlan:
    """The WirePlan of the engine's current snapshot (built on first use, cached on its plan)."""
    st = engine.state
    plan = st.plan(st.pairs)
    wp = plan.prepared.get(_PREPARED_KEY)
    if wp is None:
        trees = plan.prepared.get("fast")
        if trees is None:
            trees = plan.prepared["fast"] = methods.fast.prepare(plan.clouds_a, plan.clouds_b)
        m = len(plan.specs)
        # moving clouds no pair uses: a request may pose them; the Python path ignores those poses
        unused = [n for n, c in st.clouds.items() if not c.is_static and n not in plan.posed]
        wp = _native.WirePlan(
            plan.posed, unused, trees[0], trees[1], plan.idx_a.tolist(), plan.idx_b.tolist(), [engine.range_m] * m,
            plan.hints, plan.margins.tolist(), [p.a for p in plan.specs], [p.b for p in plan.specs],
            int(st.version), "fast", ORTHONORMAL_TOL, MAX_COORD_M,
        )
        # plans are immutable per snapshot; two threads racing here build equal WirePlans
        plan.prepared[_PREPARED_KEY] = wp
    return wp


def reply(engine: DistanceEngine, data: bytes, t0: float) -> bytes | None:
    """The msgpack reply to ``data`` (a msgpack distance request), or None when the
    request is not of the common shape (the caller then takes the Python path).

    t0 : time.perf_counter() when the request arrived (the reply's server_s).
    """
    return wire_plan(engine).reply(data, t0)
