"""What the view hears and asks: the server's clouds, its distances and stats, the crane's topics.

Data, no drawing. One ``Feed`` per view, over one Client (one Zenoh session):

- **Scene.** ``refresh_scene()`` asks ``objects`` and fetches (``cloud/<name>``
  get) only the clouds whose (frame, version, sha256) changed. It is called when
  the scene version the server reports (in every distance reply and in ``stats``)
  differs from the one fetched, when the server's uptime went back (a restart),
  and after the server answered again following a silence -- so the view follows
  puts and deletes within one distance reply without polling ``objects``.
- **Live.** ``query()`` sends one distance request per view update: the joints
  of the robot last heard on ``.../crane/<robot>/state`` (the simulator's or the
  crane's), ``with_poses`` so the reply carries where the server posed each link
  cloud, and only the pairs whose clouds can be posed (world-frame clouds and the
  robot's; a cloud posed by some other client's poses cannot be known here).
  ``stats()`` (about once a second) gives the server's latency.
- **Controller.** ``status``, ``telemetry`` (the TCP trail) and ``goal`` of
  ``.../crane/<robot>/`` are kept as they arrive (Zenoh callbacks).

Any request that gets no answer (no server, a timeout) marks the server as not
answering until one is answered again; the Zenoh session reconnects by itself.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clearance.client.errors import ClientError, NoServer, RequestTimeout, ServerError
from clearance.proto import control, keys
from clearance.proto.messages import WORLD_FRAME, DistanceReply, ObjectsReply, Pair, StatsReply

log = logging.getLogger("clearance.view")

#: A status older than this means no controller is running (it publishes at >= 10 Hz).
STATUS_STALE_S = 1.0
#: The longest an unchanged question (same scene version, same joints) goes without being asked again, s.
REASK_S = 1.0
#: Telemetry rows kept for the TCP trail: 30 s at the controller's 100 Hz.
TRAIL_LEN = 3000
_P_TCP = slice(control.TELEMETRY_FIELDS.index("p_x"), control.TELEMETRY_FIELDS.index("p_z") + 1)


@dataclass(frozen=True)
class SceneState:
    """The server's scene as last fetched.

    objects : its ObjectsReply. points_local : name -> (n, 3) float64, metres, each
    cloud in its own frame. started_s : the server's start (monotonic clock of this
    process, from its uptime): a later start is a restart.
    """

    objects: ObjectsReply
    points_local: dict[str, np.ndarray]
    started_s: float = math.nan

    @property
    def version(self) -> int:
        return self.objects.scene_version

    def frame_of(self, name: str) -> str:
        return next((c.frame for c in self.objects.clouds if c.name == name), WORLD_FRAME)


@dataclass
class Health:
    """Is the server answering? ``since_s``: monotonic time of the change; ``error``: why not."""

    answering: bool = False
    since_s: float = field(default_factory=time.monotonic)
    error: str = "not asked yet"
    ever_answered: bool = False


@dataclass(frozen=True)
class Heard:
    """The newest message of one control topic, with the monotonic time it arrived."""

    msg: Any
    at_s: float


class Feed:
    """The view's requests and subscriptions over ``client`` (a clearance Client).

    robot : the robot whose joint states pose its clouds; None = the first robot of the
        server's scene that a joint state was heard from (else its first robot).
    """

    def __init__(self, client: Any, *, robot: str | None = None, trail_len: int = TRAIL_LEN,
                 query_timeout_s: float = 0.25) -> None:
        self.client = client
        self.scene_name = client.scene
        self.robot_wanted = robot
        self.query_timeout_s = query_timeout_s
        self.health = Health()
        self.scene: SceneState | None = None
        self.scene_stale = threading.Event()  # set: refresh_scene() should run
        self.scene_stale.set()
        self.last_stats: StatsReply | None = None
        self.last_error: str = ""  # a refusal by the server of the view's own query (not a silence)
        self.states: dict[str, Heard] = {}
        self.statuses: dict[str, Heard] = {}
        self.goals: dict[str, Heard] = {}
        self.trails: dict[str, deque] = {}
        self.trail_seq: dict[str, int] = {}
        self._trail_len = trail_len
        self._lock = threading.Lock()
        self._subs: list[Any] = []
        self.dropped: dict[str, int] = {}  # key -> messages that could not be read
        self.queries = 0  # distance requests sent
        self._last_answer: tuple[Any, float, DistanceReply] | None = None  # (what was asked, when, the reply)

    # ------------------------------------------------------------ topics
    def subscribe(self) -> None:
        """Declare the subscribers of every robot's state, status, telemetry and goal."""
        handlers = {control.STATE: self._on_state, control.STATUS: self._on_status,
                    control.TELEMETRY: self._on_telemetry, control.GOAL: self._on_goal}
        for leaf, cb in handlers.items():
            key = f"{keys.prefix(self.scene_name)}/crane/*/{leaf}"
            self._subs.append(self.client.session.declare_subscriber(key, self._guard(cb)))

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs.clear()

    def _guard(self, cb: Any) -> Any:
        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                cb(key.split("/")[-2], sample.payload.to_bytes())
            except Exception as exc:  # a malformed message on a control topic: dropped, said once per key
                self.dropped[key] = self.dropped.get(key, 0) + 1
                if self.dropped[key] == 1:
                    log.warning("clearance view: dropped a message on %s: %s: %s", key, type(exc).__name__, exc)
        return on_sample

    def _on_state(self, robot: str, data: bytes) -> None:
        self.states[robot] = Heard(control.JointState.decode(data), time.monotonic())

    def _on_status(self, robot: str, data: bytes) -> None:
        self.statuses[robot] = Heard(control.Status.decode(data), time.monotonic())

    def _on_goal(self, robot: str, data: bytes) -> None:
        self.goals[robot] = Heard(control.Goal.decode(data), time.monotonic())

    def _on_telemetry(self, robot: str, data: bytes) -> None:
        tel = control.Telemetry.decode(data)
        p = tel.row[_P_TCP]
        if all(math.isfinite(x) for x in p):  # NaN during a protective stop
            with self._lock:
                self.trails.setdefault(robot, deque(maxlen=self._trail_len)).append(p)
                self.trail_seq[robot] = self.trail_seq.get(robot, 0) + 1

    def trail(self, robot: str) -> np.ndarray:
        """(m, 3) the TCP positions of the last telemetry rows of ``robot``, world frame, metres, oldest
        first (``trail_seq[robot]`` counts the rows that came: unchanged, the trail is the same)."""
        with self._lock:
            t = self.trails.get(robot)
            return np.array(t, dtype=np.float64).reshape(-1, 3) if t else np.zeros((0, 3))

    def status(self, robot: str) -> control.Status | None:
        """The controller's newest status, or None when none arrived within STATUS_STALE_S."""
        h = self.statuses.get(robot)
        return h.msg if h is not None and time.monotonic() - h.at_s <= STATUS_STALE_S else None

    def goal(self, robot: str) -> tuple[float, float, float] | None:
        h = self.goals.get(robot)
        return tuple(h.msg.p_world) if h is not None and len(h.msg.p_world) == 3 else None

    # ------------------------------------------------------------ health
    def _answered(self) -> None:
        h = self.health
        if not h.answering:
            if h.ever_answered:
                self.scene_stale.set()  # back after a silence: the scene may be another one
            self.health = Health(True, time.monotonic(), "", True)

    def _silent(self, exc: Exception) -> None:
        if self.health.answering or self.health.error != str(exc):
            since = time.monotonic() if self.health.answering else self.health.since_s
            self.health = Health(False, since, f"{type(exc).__name__}: {exc}", self.health.ever_answered)

    def _call(self, fn: Any, *args: Any, **kw: Any) -> Any:
        """fn(*args, **kw), or None when the server did not answer (health updated either way)."""
        try:
            out = fn(*args, **kw)
        except (NoServer, RequestTimeout) as exc:
            self._silent(exc)
            return None
        except ServerError:
            self._answered()
            raise
        except ClientError as exc:
            self._silent(exc)
            return None
        self._answered()
        return out

    # ------------------------------------------------------------ scene
    def refresh_scene(self) -> SceneState | None:
        """Fetch objects, and the points of every cloud that is new or changed; None if the server is silent."""
        self.scene_stale.clear()
        objs = self._call(self.client.objects, timeout_s=2.0)
        if objs is None:
            self.scene_stale.set()
            return None
        old = self.scene
        old_info = {c.name: c for c in old.objects.clouds} if old is not None else {}
        points: dict[str, np.ndarray] = {}
        for c in objs.clouds:
            o = old_info.get(c.name)
            if o is not None and (o.frame, o.version, o.sha256, o.n_points) == (c.frame, c.version, c.sha256, c.n_points):
                points[c.name] = old.points_local[c.name]
                continue
            try:
                got = self._call(self.client.get_cloud, c.name, timeout_s=30.0)
            except ServerError:  # deleted between objects and get: the next refresh sees it
                self.scene_stale.set()
                continue
            if got is None:
                self.scene_stale.set()
                return None
            points[c.name] = got[1]
        started = time.monotonic() - self.last_stats.uptime_s if self.last_stats is not None else math.nan
        self.scene = SceneState(objs, points, started)
        return self.scene

    def stats(self) -> StatsReply | None:
        """The server's stats (its latency window); a restart or a new scene version marks the scene stale."""
        s = self._call(self.client.stats, timeout_s=1.0)
        if s is None:
            return None
        self.last_stats = s
        sc = self.scene
        if sc is not None:
            started = time.monotonic() - s.uptime_s
            restarted = math.isfinite(sc.started_s) and started > sc.started_s + 1.0
            if restarted or s.scene_version != sc.version:
                self.scene_stale.set()
        return s

    # ------------------------------------------------------------ live
    def robot(self, sc: SceneState) -> str | None:
        """The robot the view poses: the one asked for, else the first one heard, else the first one."""
        names = [r.name for r in sc.objects.robots]
        if self.robot_wanted is not None:
            return self.robot_wanted if self.robot_wanted in names else None
        heard = [n for n in names if n in self.states]
        return (heard or names or [None])[0]

    def posable_pairs(self, sc: SceneState, robot: str | None) -> tuple[list[Pair], list[Pair]]:
        """(pairs the view can ask, pairs it cannot): a pair can be asked when each of its clouds is
        world-frame or a cloud of ``robot`` whose joint state was heard."""
        posed = set()
        if robot is not None and robot in self.states:
            posed = set(next((r.clouds for r in sc.objects.robots if r.name == robot), ()))
        ok = lambda n: sc.frame_of(n) == WORLD_FRAME or n in posed  # noqa: E731
        asked = [p for p in sc.objects.pairs if ok(p.a) and ok(p.b)]
        return asked, [p for p in sc.objects.pairs if not (ok(p.a) and ok(p.b))]

    def query(self, sc: SceneState) -> DistanceReply | None:
        """One distance request at the newest joint state (see the module docstring); None when there is
        nothing to ask or no answer. A reply of another scene version marks the scene stale.

        The answer is a function of the scene version and the joints alone (only world-frame clouds and
        the robot's are asked), so while neither changed the last answer is given again without asking,
        up to REASK_S: a crane at rest costs the server one request a second, not twenty."""
        robot = self.robot(sc)
        asked, _ = self.posable_pairs(sc, robot)
        if not asked:
            return None
        js = self.states.get(robot) if robot is not None else None
        subset = None if len(asked) == len(sc.objects.pairs) else [(p.a, p.b) for p in asked]
        kw: dict[str, Any] = {"robot": robot, "q": js.msg.q} if js is not None else {}
        key = (sc.version, robot, kw.get("q"), tuple(subset or ()))
        last = self._last_answer
        now = time.monotonic()
        if last is not None and last[0] == key and now - last[1] < REASK_S and self.health.answering:
            return last[2]
        try:
            rep = self._call(self.client.distance, {}, pairs=subset, with_poses=True, timeout_s=self.query_timeout_s,
                             **kw)
        except ServerError as exc:  # e.g. a joint vector of the wrong length: the server says why
            if not self.last_error:
                self.scene_stale.set()  # most likely the scene changed under the view: fetch it once
            self.last_error = f"{exc.code}: {exc.message}"
            self._last_answer = None
            return None
        self.last_error = ""
        self.queries += 1
        self._last_answer = None if rep is None else (key, now, rep)
        if rep is not None and rep.scene_version != sc.version:
            self.scene_stale.set()
        return rep
