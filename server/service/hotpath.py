"""The distance hot path: a msgpack request answered in one compiled call.

At 100 Hz every request meets cold caches, and the Python decode, glue and
encode around the kernel then cost ~3x the kernel itself (README "Figures").
``reply`` hands the request bytes to a ``_native.WirePlan`` (server/native/wire.c)
built once per scene version: it parses the common request shapes (poses only,
4x4 float64 array maps, exactly the posed clouds; or the joints of the scene's
robot as a list -- the crane's DH chain or a URDF tree within its limits -- posed
by forward kinematics in C), checks the poses, runs the
monitored pairs with the fast method and writes the reply bytes that the
Python path would write: each pair's obstacle_speed_m_s (server.service.speeds:
the bounds of its world-frame clouds, which these requests never pose) and,
for a request with a ``request_id``, the echo and the inputs' sha256
(proto.digest). Every other request -- and every bad one -- makes it
return None, and the Python path answers (with its error messages), so the
two can never disagree on what is valid: tests/server/test_hotpath.py holds
them byte-equal.
"""
from __future__ import annotations

from typing import Any, Mapping

from clearance.proto.checks import MAX_COORD_M, ORTHONORMAL_TOL
from clearance.server.engine import DistanceEngine, methods
from clearance.server.model.robots import LIMIT_TOL, attached_clouds
from clearance.server.native import _native
from clearance.server.service.speeds import pair_speeds

#: Key of the WirePlan in the engine plan's per-method cache.
_PREPARED_KEY = "wire"
#: The DistanceRequest fields the compiled path leaves to the Python path: a request
#: that sets one goes there. With _native.WIRE_REQUEST_KEYS (the ones it reads) they
#: are every field of the schema (tests/server/service/test_hotpath.py).
FALLS_BACK = ("pairs", "margin_m", "exact", "method", "with_poses")
#: The DistanceReply fields only the Python path writes: they answer a FALLS_BACK field
#: (``poses`` answers ``with_poses``), and are absent from the wire otherwise.
PYTHON_PATH_REPLY_FIELDS = ("poses",)
#: The pair fields only the Python path writes (a cross pair's: the other robot's state age; a multi-robot scene's
#: joint requests take the Python path), last in PairResult and unset (off the wire) otherwise.
PYTHON_PATH_PAIR_FIELDS = ("obstacle_state_age_s",)
#: Joint requests of robots with more joints than this take the Python path (the C parser's stack scratch).
MAX_WIRE_DOF = 32


def wire_plan(engine: DistanceEngine, scene: Any = None, st: Any = None,
              speeds: Mapping[str, float] | None = None) -> _native.WirePlan:
    """The WirePlan of a snapshot (default: the engine's current one), built on first
    use and cached on its plan.

    scene : the Scene whose robot models joint requests name (None: joint
        requests take the Python path). One Service passes the same scene always.
    speeds : cloud name -> speed bound, m/s (SpeedBounds.table; None: every cloud 0), read
        for the pairs' world-frame clouds: the plan answers with it (a new table, a new plan).
    """
    st = engine.state if st is None else st
    plan = st.plan(st.pairs)
    got = plan.prepared.get(_PREPARED_KEY)
    if got is not None and got[0] is scene and got[1] is speeds:
        return got[2]
    trees = plan.prepared.get("fast")
    if trees is None:
        trees = plan.prepared["fast"] = methods.fast.prepare(plan.clouds_a, plan.clouds_b)
    # moving clouds no pair uses: a request may pose them; the Python path ignores those poses
    unused = [n for n, c in st.clouds.items() if not c.is_static and n not in plan.posed]
    wp = _native.WirePlan(
        plan.posed, unused, trees[0], trees[1], plan.idx_a.tolist(), plan.idx_b.tolist(), engine.cutoffs(st, plan.specs).tolist(),
        plan.hints, plan.margins.tolist(), [p.a for p in plan.specs], [p.b for p in plan.specs],
        int(st.version), "fast", ORTHONORMAL_TOL, MAX_COORD_M,
    )
    robot = _robot_for(st, plan.posed, scene)
    if robot is not None:
        setter, args = robot
        getattr(wp, setter)(*args)
    if speeds:  # a request of the hot path poses every moving cloud: only the world-frame ones count
        wp.set_obstacle_speeds(pair_speeds(plan.specs, plan.posed, speeds))
    # plans are immutable per snapshot; two threads racing here build equal WirePlans
    plan.prepared[_PREPARED_KEY] = (scene, speeds, wp)
    return wp


def _robot_for(st: Any, posed: tuple[str, ...], scene: Any) -> tuple | None:
    """(WirePlan setter name, its arguments) for the scene robot whose links pose every posed cloud, or None.

    Only when the Python path would give the same answer: a cloud is posed by a robot's joints when its frame
    is "<robot>.<link>" of one of its links (clouds put at run time too), so every posed cloud of the
    pairs must be one of those of one robot. A URDF robot's tree (set_tree_robot) or the crane's DH chain and
    grabber (set_robot).
    """
    frames = {n: c.frame for n, c in st.clouds.items() if not c.is_static}
    for name, model in (getattr(scene, "robots", None) or {}).items():
        links = attached_clouds(model, frames)  # cloud -> link
        if not links or not set(posed) <= links.keys():
            continue
        if model.kind == "urdf":
            tree = model.tree
            if tree.dof > MAX_WIRE_DOF:
                return None
            return "set_tree_robot", (name, tree.native, [tree.link_index(links[c]) for c in posed], LIMIT_TOL)
        frame_of = dict(model.links)  # link -> DH frame
        grabber = model.grabber.name if model.grabber is not None else None
        sources = [-1 if links[c] == grabber else int(frame_of[links[c]]) for c in posed]
        consts = [[1.0 if rev else 0.0, th, d, a, ca, sa] for rev, th, d, a, ca, sa in model._c.joint_consts]
        yaw_joint = model.grabber.yaw_joint if model.grabber is not None else 0
        return "set_robot", (name, model._c.T_world_base.reshape(-1).tolist(), consts, sources, yaw_joint,
                             model.base_yaw_rad)
    return None


class HotPath:
    """The hot path of one engine and scene: ``reply(data, t0)``.

    Remembers the last snapshot's WirePlan by identity: the plan lookup by pair
    specs hashes every spec, ~28 us with cold caches, a third of the whole call.
    """

    def __init__(self, engine: DistanceEngine, scene: Any = None, speeds: Any = None) -> None:
        self.engine, self.scene = engine, scene
        self.speeds = speeds  # a SpeedBounds (its table is read per request), or None: every cloud 0
        self._last: tuple[Any, Any, _native.WirePlan] | None = None

    def reply(self, data: bytes, t0: float) -> bytes | None:
        """The msgpack reply to ``data`` (a msgpack distance request), or None when the
        request is not of a common shape (the caller then takes the Python path).

        t0 : time.perf_counter() when the request arrived (the reply's server_s).
        """
        table = None if self.speeds is None else self.speeds.table  # before the snapshot, as the Python path
        st = self.engine.state  # one snapshot for the whole request
        last = self._last
        if last is None or last[0] is not st or last[1] is not table:
            last = self._last = (st, table, wire_plan(self.engine, self.scene, st, table))
        return last[2].reply(data, t0)


def reply(engine: DistanceEngine, data: bytes, t0: float, scene: Any = None) -> bytes | None:
    """``HotPath(engine, scene).reply(data, t0)`` without the cache (tests, one-off calls)."""
    return wire_plan(engine, scene).reply(data, t0)
