"""Request handlers: pure functions of (request bytes, format) -> reply bytes, no Zenoh.

The daemon's receive loops only pull queries off Zenoh and call ``Service``;
the tests call it directly. Every failure is a ClearanceError carrying its
wire code; ``Service.handle`` turns any exception into an error reply.
"""
from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from clearance.proto import codec, keys
from clearance.proto.errors import (
    ClearanceError,
    InternalError,
    InvalidInput,
    PayloadTooLarge,
    UnknownObject,
    Unsupported,
)
from clearance.proto.messages import (
    DEFAULT_MAX_PAYLOAD_BYTES,
    CloudInfo,
    CloudReply,
    CloudRequest,
    DistanceBatchReply,
    DistanceBatchRequest,
    DistanceReply,
    DistanceRequest,
    Empty,
    ErrorReply,
    JointInfo,
    JointState,
    MotionCheckReply,
    MotionCheckRequest,
    ObjectsReply,
    Pair,
    PairRange,
    PlanRequest,
    RobotInfo,
    StatsReply,
    ValidityBatchReply,
    echo_of,
)
from clearance.server.engine import DistanceEngine
from clearance.server.model.robots import attached_clouds
from clearance.server.service import crossing, hotpath
from clearance.server.service.speeds import SpeedBounds, pair_speeds
from clearance.server.service.store import CloudStore, StoredCloud, points_sha256
from clearance.server.service.world import WorldState

log = logging.getLogger("clearance.server")

#: Request kinds (the leaf of the key) the service answers.
KINDS = ("distance", "distance_batch", "motion_check", "plan", "cloud", "objects", "stats")
#: Distance latencies kept for the stats percentiles.
STATS_WINDOW = 2000
@dataclass(frozen=True)
class Reply:
    """What to send back: ``ok`` -> ``query.reply``, else ``query.reply_err``; payload in ``fmt``."""

    ok: bool
    payload: bytes
    fmt: str
    code: str = ""


class Stats:
    """Counters and a window of distance latencies (thread-safe)."""

    def __init__(self, window: int = STATS_WINDOW) -> None:
        self.t0 = time.monotonic()
        self.window = window
        self.requests: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.latency_s: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()

    def ok(self, kind: str, dt_s: float) -> None:
        with self._lock:
            self.requests[kind] += 1
            if kind == "distance":
                self.latency_s.append(dt_s)

    def error(self, code: str) -> None:
        with self._lock:
            self.errors[code] += 1

    def snapshot(self, scene_version: int) -> StatsReply:
        with self._lock:
            lat = np.array(self.latency_s)
            req, err = dict(self.requests), dict(self.errors)
        p50, p99, mx = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max())) if lat.size else (math.nan,) * 3
        return StatsReply(time.monotonic() - self.t0, scene_version, req, err, int(lat.size), p50, p99, mx)


class Service:
    """Everything a request can touch: the engine, the scene's robot models, the store.

    engine : the DistanceEngine (its snapshot is read once per request).
    scene : the loaded Scene (robot models for joint queries) or None.
    store : the durable CloudStore or None (then run-time clouds are not kept).
    default_method : the method of a request that names none ("fast").
    hot_path : answer the common distance requests by one compiled call
        (server/service/hotpath.py); False: every request takes the Python path.
    """

    def __init__(
        self,
        engine: DistanceEngine,
        *,
        scene_name: str,
        scene: Any = None,
        store: CloudStore | None = None,
        default_method: str = "fast",
        max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
        hot_path: bool = True,
    ) -> None:
        self.engine = engine
        self.scene = scene
        self.scene_name = keys.check_name(scene_name, "scene name")
        self.store = store
        self.default_method = default_method
        self.max_payload_bytes = max_payload_bytes
        self.stats = Stats()
        #: Where slow requests run (a SlowLane worker process, set by the daemon);
        #: None: in this process.
        self.slow_engine: Any = None
        #: Where plans run (a PlanLane worker process, set by the daemon); None: in this process.
        self.plan_lane: Any = None
        self._write_lock = threading.Lock()
        self._scene_clouds = set(getattr(scene, "clouds", {}) or {}) if scene is not None else set(engine.state.clouds)
        self._sha: "weakref.WeakKeyDictionary[Any, tuple]" = weakref.WeakKeyDictionary()  # cloud -> (sha256, centre, radius)
        #: Each cloud's speed bound (server.service.speeds): the scene file's declared ones; a live layer
        #: declares its own (``speeds.declare``) before it first swaps its cloud in.
        self.speeds = SpeedBounds(self._scene_clouds | set(engine.state.clouds))
        for c in (getattr(scene, "clouds", {}) or {}).values() if scene is not None else ():
            if getattr(c, "speed_bound_m_s", None) is not None:
                self.speeds.declare(c.name, c.speed_bound_m_s)
        #: The compiled path for the common distance requests (None: all go the Python way).
        self._hot = hotpath.HotPath(engine, scene, self.speeds) if hot_path else None
        self._frames: tuple[Any, dict[str, str]] | None = None  # (snapshot, its moving clouds' frames)
        #: Each URDF robot's latest joint state (server.service.world); the cross pairs of a scene with two or
        #: more of them are answered at the other robot's state. None: a scene without URDF robots.
        urdf = [n for n, m in (getattr(scene, "robots", None) or {}).items() if getattr(m, "kind", "") == "urdf"]
        self.world = WorldState(scene) if urdf else None
        self._multi = len(urdf) >= 2
        self._robot_pairs: dict[tuple[int, str], tuple[tuple[str, str], ...]] = {}  # (version, robot) -> its pairs

    # ------------------------------------------------------------ dispatch
    def handle(self, kind: str, key: str, data: bytes | DistanceRequest, fmt: str, t0: float | None = None) -> Reply:
        """Answer one request; never raises. ``kind`` is one of KINDS; a distance
        request may come already decoded (the daemon decodes to pick its lane)."""
        t0 = time.perf_counter() if t0 is None else t0
        try:
            if isinstance(data, (bytes, bytearray)) and len(data) > self.max_payload_bytes:
                raise PayloadTooLarge(f"payload: expected at most {self.max_payload_bytes} bytes, got {len(data)}")
            if kind == "distance":
                out = self.distance(data, fmt, t0)
            elif kind == "distance_batch":
                out = self.distance_batch(data, fmt, t0)
            elif kind == "motion_check":
                out = self.motion_check(data, fmt, t0)
            elif kind == "plan":
                out = self.plan(data, fmt, t0)
            elif kind == "cloud":
                out = self.cloud(key, data, fmt)
            elif kind == "objects":
                Empty.decode(data, fmt)  # one rule for every key: a map (no bytes = {}), or decode_error
                out = self.objects(fmt)
            elif kind == "stats":
                Empty.decode(data, fmt)
                out = self.stats_reply(fmt)
            else:
                raise InvalidInput(f"key: expected one of {KINDS}, got {kind!r}")
        except ClearanceError as exc:
            return self._error(kind, key, exc, fmt)
        except NotImplementedError as exc:
            return self._error(kind, key, Unsupported(f"not implemented in this server: {exc}"), fmt)
        except Exception as exc:  # a bug: report it, keep serving
            log.exception("internal error on %s", key)
            return self._error(kind, key, InternalError(f"{type(exc).__name__}: {exc}"), fmt)
        self.stats.ok(kind, time.perf_counter() - t0)
        return Reply(True, out, fmt)

    def _error(self, kind: str, key: str, exc: ClearanceError, fmt: str) -> Reply:
        msg = str(exc)
        log.warning("%s %s -> error %s: %s", kind, key, exc.code, msg[:300])
        self.stats.error(exc.code)
        return Reply(False, ErrorReply(exc.code, msg).encode(fmt), fmt, exc.code)

    # ------------------------------------------------------------- distance
    def distance_hot(self, data: bytes, fmt: str, t0: float) -> bytes | None:
        """The reply bytes of a distance request of the common shape, in one compiled
        call (server/service/hotpath.py); None: answer it with ``handle`` (any other shape,
        JSON, a non-fast default method, and every bad request).

        Not counted in the stats: the caller calls ``stats.ok("distance", dt)``
        once the reply is sent (it costs ~20 us with cold caches; not on the
        round trip)."""
        if (self._hot is None or fmt != codec.MSGPACK or self.default_method != "fast" or type(data) is not bytes
                or len(data) > self.max_payload_bytes):  # handle() refuses that one with its code
            return None
        try:
            return self._hot.reply(data, t0)
        except Exception:  # a bug: the Python path still answers
            log.exception("distance hot path")
            return None

    def is_slow(self, req: DistanceRequest) -> bool:
        """Requests that may take long go to the slow lane (exact, or a non-default method)."""
        return req.exact or (req.method is not None and req.method != self.default_method)

    def decode_distance(self, data: bytes, fmt: str) -> DistanceRequest:
        return DistanceRequest.decode(data, fmt)

    def distance(self, data: bytes | DistanceRequest, fmt: str, t0: float | None = None) -> bytes:
        t0 = time.perf_counter() if t0 is None else t0
        req = data if isinstance(data, DistanceRequest) else DistanceRequest.decode(data, fmt)
        if req.robot is not None and self._multi:
            return crossing.distance_in_world(self, req, fmt, t0)
        poses: Any = req.pose_matrices()
        if req.robot is not None:
            poses = self._robot_poses(req)
        # rigidity, finiteness and extent of the poses: the engine, in one compiled pass
        method = req.method or self.default_method
        # The numpy methods hold the GIL for long calls: they run in the worker
        # process. The compiled fast method releases it, even when exact.
        engine = self.slow_engine if self.slow_engine is not None and method != "fast" else self.engine
        speeds = self.speeds.table  # read before the query: a put raises a bound before its swap
        res = engine.query(poses, pairs=req.pairs, margin_m=req.margin_m, method=method, exact=req.exact)
        return DistanceReply.from_table(res.specs, res.table, res.scene_version, res.compute_s, res.method,
                                        time.perf_counter() - t0, poses if req.with_poses else None,
                                        speeds=pair_speeds(res.specs, poses, speeds), echo=echo_of(req)).encode(fmt)

    def joint_state(self, key: str, data: bytes, fmt: str) -> None:
        """A JointState put on ``.../joint_state/<robot>``: that robot's latest state (server.service.world).
        Raises ClearanceError (InvalidInput / UnknownObject naming what came); the caller logs and counts it."""
        robot = keys.robot_name_from_key(key)
        msg = JointState.decode(data, fmt)
        if self.world is None:
            raise UnknownObject(f"robot: no URDF robot named {robot!r} in this scene (it has none)")
        self.world.record(robot, msg.q, msg.stamp_s)

    def _robot_poses(self, req: DistanceRequest) -> dict[str, np.ndarray]:
        robots = getattr(self.scene, "robots", None) or {}
        if req.robot not in robots:
            raise UnknownObject(f"robot: no robot model named {req.robot!r}; known: {sorted(robots)}")
        # every cloud of the current snapshot in frame "<robot>.<link>" is posed by the joints (a
        # cloud put at run time too: a tool, a held load); q a list in joint order or a name map, checked by
        # the robot model (a URDF robot's limits, naming the joint).
        got = self.scene.poses_from_joints(req.robot, req.q, self._moving_frames())
        poses = req.pose_matrices()
        clash = set(poses) & set(got)
        if clash:
            raise InvalidInput(f"poses: {sorted(clash)} are posed by robot {req.robot!r}'s joints; give them once")
        poses.update(got)
        return poses

    def _batch_joint_poses(self, req: Any, poses: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """A batch's clouds posed by ``req.robot``'s joint vectors ``req.q``: name -> (k, 4, 4) T_world_cloud.
        UnknownObject for a robot the scene has not; InvalidInput for a cloud ``poses`` poses already."""
        robots = getattr(self.scene, "robots", None) or {}
        if req.robot not in robots:
            raise UnknownObject(f"robot: no robot model named {req.robot!r}; known: {sorted(robots)}")
        per = [self.scene.poses_from_joints(req.robot, q) for q in req.q]
        got = {name: np.stack([p[name] for p in per]) for name in per[0]}
        clash = set(poses) & set(got)
        if clash:
            raise InvalidInput(f"poses: {sorted(clash)} are posed by robot {req.robot!r}'s joints; give them once")
        return got

    def distance_batch(self, data: bytes, fmt: str, t0: float | None = None) -> bytes:
        """k configurations in one compiled call (DistanceEngine.query_batch); the reply's (k, m)
        arrays must fit in the payload limit too."""
        t0 = time.perf_counter() if t0 is None else t0
        req = DistanceBatchRequest.decode(data, fmt)
        if req.validity:
            return self.validity_batch(req, fmt, t0)
        m = len(req.pairs) if req.pairs is not None else len(self.engine.state.pairs)
        reply_bytes = req.k * m * 8 * (11 if req.points else 2) + 8 * req.k
        if reply_bytes > self.max_payload_bytes:
            raise InvalidInput(f"distance batch: a reply of k = {req.k} configurations x m = {m} pairs would take "
                               f"~{reply_bytes} bytes, more than the {self.max_payload_bytes} allowed; split the batch")
        poses: dict[str, Any] = {**req.pose_matrices_shared(), **req.poses_batch}
        if req.robot is not None:
            poses.update(self._batch_joint_poses(req, poses))
        speeds = self.speeds.table
        res = self.engine.query_batch(poses, pairs=req.pairs, margin_m=req.margin_m, exact=req.exact,
                                      points=req.points, range_m=req.range_m)
        return DistanceBatchReply.from_result(res, time.perf_counter() - t0, pair_speeds(res.specs, poses, speeds)
                                              ).encode(fmt)

    def motion_check(self, data: bytes, fmt: str, t0: float | None = None) -> bytes:
        """Is the segment q0 -> q1 of a robot of the server clear, proven (server.engine.motion)?

        The robot's clouds are those of the current snapshot in its frames (run-time clouds
        "<robot>.<link>" too); its sweep radii come from the model (server.model.motion_bounds).
        Default pairs: every monitored pair of a robot cloud whose other side the joints pose
        or the world holds (a pair with a client-posed cloud needs that pose: not a joint motion).
        """
        from clearance.server.engine.motion import check_segment
        from clearance.server.model.motion_bounds import RobotMotion

        t0 = time.perf_counter() if t0 is None else t0
        req = MotionCheckRequest.decode(data, fmt)
        robots = getattr(self.scene, "robots", None) or {}
        if req.robot not in robots:
            raise UnknownObject(f"robot: no robot model named {req.robot!r}; known: {sorted(robots)}")
        model = robots[req.robot]
        qs = {}
        for f in ("q0", "q1"):
            try:
                qs[f] = model.q_vector(getattr(req, f))
            except InvalidInput as exc:
                raise InvalidInput(f"{f}: {exc}") from None
        q0, q1 = qs["q0"], qs["q1"]
        for f, q in qs.items():  # the sweep bounds assume the limits (a prismatic stroke)
            for j, v in zip(model.joint_table(), q.tolist()):
                lo, hi = j.get("lower"), j.get("upper")
                if (lo is not None and v < lo - 1e-9) or (hi is not None and v > hi + 1e-9):
                    raise InvalidInput(f"{f}: joint {j['name']!r} = {v} is outside its limits [{lo}, {hi}]")
        st = self.engine.state
        moving = self._moving_frames()
        links = attached_clouds(model, moving)
        if not links:
            raise InvalidInput(f"robot {req.robot!r}: no cloud of the server is attached to its links")
        motion = RobotMotion(model, {c: (link, st.clouds[c].points_local) for c, link in links.items()})
        pairs = req.pairs
        if pairs is None:
            others = set(moving) - set(links)
            pairs = tuple(p.key for p in st.pairs if (p.a in links or p.b in links)
                          and p.a not in others and p.b not in others)
            if not pairs:
                raise InvalidInput(f"robot {req.robot!r}: its clouds are in no monitored pair")
        speeds = pair_speeds(pairs, links, self.speeds.table)  # the joints pose the robot's clouds, nothing else
        if motion.native_robot(list(links)) is not None:  # the robot poses every cloud: the check in C
            res = self.engine.checker(motion, pairs=pairs, margin_m=req.margin_m).segment(
                q0, q1, resolution=req.resolution, max_steps=req.max_evaluations, first=req.validity)
        else:
            res = check_segment(self.engine, motion, q0, q1, pairs=pairs, margin_m=req.margin_m,
                                resolution=req.resolution, max_steps=req.max_evaluations)
        return MotionCheckReply(res.status, int(st.version), res.queries, tuple(tuple(p) for p in pairs), res.t_unsafe,
                                res.pair, res.distance_m, res.t_undecided, time.perf_counter() - t0,
                                tuple(speeds)).encode(fmt)

    def validity_batch(self, req: DistanceBatchRequest, fmt: str, t0: float) -> bytes:
        """A validity batch (``validity``): one answer per configuration, no distance computed
        (server.engine.validity). Joint vectors alone are posed in C (a robot's checker); with poses too,
        by the scene's kinematics and the pose path."""
        poses: dict[str, Any] = {**req.pose_matrices_shared(), **req.poses_batch}
        if req.robot is not None and not poses:
            from clearance.server.plan.robot import PlanningRobot

            robot = PlanningRobot.of(getattr(self.scene, "robots", None) or {}, req.robot, self.engine.state.clouds)
            Q = np.array([robot.q_vector(q, f"q[{c}]") for c, q in enumerate(req.q)])
            pairs = req.pairs if req.pairs is not None else robot.default_pairs(self.engine.state)
            speeds = self.speeds.table  # read before the check, as a distance batch's
            res = robot.checker(self.engine, pairs=pairs, margin_m=req.margin_m).valid(Q)
            return ValidityBatchReply.from_result(res, time.perf_counter() - t0, pair_speeds(
                res.specs, robot.motion.sweep_radii.keys(), speeds)).encode(fmt)
        if req.robot is not None:
            poses.update(self._batch_joint_poses(req, poses))
        speeds = self.speeds.table
        res = self.engine.validity_batch(poses, pairs=req.pairs, margin_m=req.margin_m)
        return ValidityBatchReply.from_result(res, time.perf_counter() - t0, pair_speeds(res.specs, poses, speeds)
                                              ).encode(fmt)

    def plan(self, data: bytes, fmt: str, t0: float | None = None) -> bytes:
        """A path and its trajectory on the server's own checks (server.plan.solve), on the current snapshot."""
        from clearance.server.plan.solve import solve

        t0 = time.perf_counter() if t0 is None else t0
        req = PlanRequest.decode(data, fmt)  # bad input refused here, before a worker is involved
        if self.plan_lane is not None:  # off this process's GIL (server/service/planlane.py)
            return self.plan_lane.plan(data, fmt, t0)
        return solve(self.engine, getattr(self.scene, "robots", None) or {}, req, t0).encode(fmt)

    def _moving_frames(self) -> dict[str, str]:
        """cloud name -> frame of the current snapshot's moving clouds (cached per snapshot)."""
        st = self.engine.state
        got = self._frames
        if got is None or got[0] is not st:
            got = self._frames = (st, {n: c.frame for n, c in st.clouds.items() if not c.is_static})
        return got[1]

    def _check_frame(self, frame: str) -> None:
        """A frame "<robot>.<link>" of a scene robot must name one of its links (a cloud in it is
        posed by the robot's joints); any other frame is posed by ``poses`` as before."""
        for name, model in (getattr(self.scene, "robots", None) or {}).items():
            if frame.startswith(name + ".") and frame[len(name) + 1:] not in model.link_names:
                raise InvalidInput(f"frame: robot {name!r} has no link {frame[len(name) + 1:]!r} (a cloud in frame "
                                   f"'{name}.<link>' is posed by its joints); its links: {', '.join(model.link_names)}")

    # ---------------------------------------------------------------- cloud
    def cloud(self, key: str, data: bytes, fmt: str) -> bytes:
        name = keys.cloud_name_from_key(key)
        req = CloudRequest.decode(data, fmt)
        if req.op == "get":
            c = self.engine.state.clouds.get(name)
            if c is None:
                raise UnknownObject(f"no cloud named {name!r}; known: {sorted(self.engine.state.clouds)}")
            return CloudReply("get", name, self.engine.state.version, self._info(c), np.asarray(c.points_local)).encode(fmt)
        with self._write_lock:  # one writer: store and engine change in the same order
            if req.op == "put":
                return self._put(name, req, fmt)
            return self._delete(name, fmt)

    def _put(self, name: str, req: CloudRequest, fmt: str) -> bytes:
        st = self.engine.state
        self._check_frame(req.frame)
        new_pairs = self._check_new_pairs(name, req.pairs, st)
        # The pairs naming this cloud after the put: kept ones, replaced by the new ones.
        new_keys = {(p.a, p.b) for p in new_pairs} | {(p.b, p.a) for p in new_pairs}
        kept = [Pair(p.a, p.b, p.margin_m) for p in st.pairs if name in (p.a, p.b) and (p.a, p.b) not in new_keys]
        speed = self.speeds.bound_of_put(name, req.frame, req.speed_bound_m_s)
        if self.store is not None:  # durable before it is visible, and before the reply
            self.store.put(StoredCloud(name, req.frame, req.points, tuple(kept) + new_pairs, speed_bound_m_s=speed))
        # cloud and its new pairs in one snapshot, its index built before the swap; a query meanwhile is told the
        # larger of the old and the new bound
        before = self.speeds.of(name)
        self.speeds.before_put(name, speed)
        try:
            cloud = self.engine.put_cloud(name, req.points, frame=req.frame,
                                          pairs=[(p.a, p.b, p.margin_m) for p in new_pairs])
        except BaseException:
            self.speeds.after_put(name, before)  # not put: the old cloud's bound
            raise
        self.speeds.after_put(name, speed)
        if self.default_method != "fast":
            self.warm_up(name)
        log.info("cloud %r put: %d points in frame %r, version %d, %d new pairs", name, cloud.size, req.frame,
                 cloud.version, len(new_pairs))
        return CloudReply("put", name, self.engine.state.version, self._info(cloud)).encode(fmt)

    def _check_new_pairs(self, name: str, pairs: tuple[Pair, ...], st: Any) -> tuple[Pair, ...]:
        """Check pairs before anything is written, so a refused put changes nothing: each names the
        cloud put, keeps the orientation of a pair it replaces, and passes the engine's pair check."""
        existing = {(p.a, p.b) for p in st.pairs}
        out = []
        for p in pairs:
            if (p.b, p.a) in existing:  # keep the monitored orientation, do not add a mirror pair
                p = Pair(p.b, p.a, p.margin_m)
            if name not in (p.a, p.b):
                raise InvalidInput(f"pairs: a put of cloud {name!r} may only add pairs naming it, got ({p.a!r}, {p.b!r})")
            out.append(p)
        return self.engine.check_pairs(out, set(st.clouds) | {name})

    def warm_up(self, name: str | None) -> None:
        """Build the indexes of cloud ``name`` (None: of every cloud) now, in the
        writer thread or at start-up, not in the next distance query."""
        st = self.engine.state
        specs = [(p.a, p.b) for p in st.pairs if name is None or name in (p.a, p.b)]
        if not specs:
            return
        poses = {n: np.eye(4) for n, c in st.clouds.items() if not c.is_static}
        try:
            self.engine.query(poses, pairs=specs, method=self.default_method)
        except (ClearanceError, NotImplementedError) as exc:
            log.debug("warm-up of %r skipped: %s", name, exc)

    def _delete(self, name: str, fmt: str) -> bytes:
        if name not in self.engine.state.clouds:
            raise UnknownObject(f"no cloud named {name!r}; known: {sorted(self.engine.state.clouds)}")
        if self.store is not None:
            self.store.delete(name, tombstone=name in self._scene_clouds)
        self.engine.delete_cloud(name)
        self.speeds.forget(name)
        log.info("cloud %r deleted", name)
        return CloudReply("delete", name, self.engine.state.version, None).encode(fmt)

    # --------------------------------------------------------------- listing
    def _info(self, c: Any) -> CloudInfo:
        got = self._sha.get(c)
        if got is None:
            p = c.points_local
            centre = (p.min(axis=0) + p.max(axis=0)) / 2.0 if len(p) else np.zeros(3)
            radius = float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())) if len(p) else 0.0
            solid = getattr(c, "solid", None)
            if solid is not None and len(solid.parts):  # the sphere holds the solid too: a penetrating pair's
                # closest point on the true surface may lie between the samples (each part's bounding sphere)
                parts = solid.parts
                radius = max(radius, float((np.linalg.norm(parts[:, 16:19] - centre, axis=1) + parts[:, 19]).max()))
            got = self._sha[c] = (points_sha256(p), tuple(float(x) for x in centre), radius)
        sha, centre, radius = got
        return CloudInfo(c.name, c.frame, c.size, c.version, sha, centre, radius, self.speeds.of(c.name))

    def objects_reply(self) -> ObjectsReply:
        st = self.engine.state
        robots = []
        frames = {n: c.frame for n, c in st.clouds.items()}
        generated = getattr(self.scene, "generated_pairs", None) or {}
        for name, model in (getattr(self.scene, "robots", None) or {}).items():
            # the joints (order of q, types, limits), the links clouds may attach to, the clouds its
            # joints pose now, and a URDF robot's generated pairs with the reason each disabled one was
            robots.append(RobotInfo(
                name, model.dof, tuple(attached_clouds(model, frames)), model.kind,
                tuple(JointInfo(**j) for j in model.joint_table()), tuple(model.link_names),
                tuple(generated.get(name, ())), getattr(model, "source", ""),
            ))
        return ObjectsReply(
            self.scene_name, st.version, self.engine.range_m, self.default_method,
            tuple(self._info(c) for c in st.clouds.values()),
            tuple(Pair(p.a, p.b, p.margin_m) for p in st.pairs),
            tuple(robots), keys.PROTOCOL_VERSION,
            tuple(PairRange(p.a, p.b, max(p.margin_m, st.ranges[p.key])) for p in st.pairs if p.key in st.ranges),
        )

    def objects(self, fmt: str) -> bytes:
        return self.objects_reply().encode(fmt)

    def stats_reply(self, fmt: str) -> bytes:
        return self.stats.snapshot(self.engine.state.version).encode(fmt)

    # --------------------------------------------------------------- restore
    def restore(self) -> tuple[int, int]:
        """Replay the store into the engine (at start-up): returns (clouds restored, damaged files)."""
        if self.store is None:
            return 0, 0
        recs, bad = self.store.load_all()
        for r in recs:
            if r.deleted:
                if r.name in self.engine.state.clouds:
                    self.engine.delete_cloud(r.name)
                    self.speeds.forget(r.name)
            else:
                speed = r.speed_bound_m_s  # older files: the rule for a put without a declared bound
                speed = self.speeds.bound_of_put(r.name, r.frame, None) if speed is None else speed
                self.speeds.before_put(r.name, speed)
                self.engine.put_cloud(r.name, r.points_local, frame=r.frame)
                self.speeds.after_put(r.name, speed)
        pairs: dict[frozenset, Pair] = {}
        for r in recs:
            for p in r.pairs:
                if p.a in self.engine.state.clouds and p.b in self.engine.state.clouds:
                    pairs[frozenset((p.a, p.b))] = p
                else:
                    log.warning("store: pair (%r, %r) of cloud %r skipped: a cloud is missing", p.a, p.b, r.name)
        if pairs:
            self.engine.add_pairs([(p.a, p.b, p.margin_m) for p in pairs.values()])
        n = sum(1 for r in recs if not r.deleted)
        if recs or bad:
            log.info("store %s: restored %d clouds (%d deletions), skipped %d damaged files", self.store.dir, n,
                     len(recs) - n, len(bad))
        return n, len(bad)
