"""Control-side topics: key expressions and messages of the crane simulator and the controller.

Keys live beside the server's, ``clearance/<scene>/v1/crane/<robot>/<leaf>``
(one protocol version for the whole scene, see keys.py). Publications, not
queries: the simulator publishes ``state`` (100 Hz), ``truth`` (100 Hz) and
``events``; the controller subscribes to ``state`` and ``goal``, publishes
``command`` (100 Hz), ``status`` (on change and at 10 Hz) and ``telemetry``
(one record per control cycle).

Times: ``stamp_s`` is ``time.monotonic()`` of the sender (CLOCK_MONOTONIC, the
same clock in every process of one machine); ``t_s`` is simulated time.
Arrays are short and travel as plain lists of floats (msgpack).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from clearance.proto import codec
from clearance.proto.errors import InvalidInput
from clearance.proto.keys import prefix

STATE = "state"
COMMAND = "command"
GOAL = "goal"
STATUS = "status"
TELEMETRY = "telemetry"
TRUTH = "truth"
EVENTS = "events"
LEAVES = (STATE, COMMAND, GOAL, STATUS, TELEMETRY, TRUTH, EVENTS)

#: Controller modes (controller.law): the full avoidance law, the conventional one (attraction
#: only), the paper's equations as written, and the certified safety filter.
MODE_AVOID = "avoid"
MODE_CONVENTIONAL = "conventional"
MODE_PAPER = "paper"
MODE_CBF = "cbf"
MODES = (MODE_AVOID, MODE_CONVENTIONAL, MODE_PAPER, MODE_CBF)

#: Controller states reported in Status.state.
IDLE, MOVING, REACHED, STALLED, PROTECTIVE_STOP, ESCAPING = (
    "idle", "moving", "reached", "stalled", "protective_stop", "escaping")


def crane_key(scene: str, robot: str, leaf: str) -> str:
    """``clearance/<scene>/v1/crane/<robot>/<leaf>``."""
    from clearance.proto.checks import check_name

    if leaf not in LEAVES and leaf != "*":
        raise InvalidInput(f"leaf: expected one of {LEAVES} (or '*'), got {leaf!r}")
    return f"{prefix(scene)}/crane/{check_name(robot, 'robot name')}/{leaf}"


# --------------------------------------------------------------------- helpers
def _floats(v: Any, what: str, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)):
        raise InvalidInput(f"{what}: expected a list of numbers, got {type(v).__name__}")
    out = []
    for x in v:
        if x is None:
            out.append(math.nan)
        elif isinstance(x, bool) or not isinstance(x, (int, float)):
            raise InvalidInput(f"{what}: expected numbers, got {x!r}")
        else:
            out.append(float(x))
    if n is not None and len(out) != n:
        raise InvalidInput(f"{what}: expected {n} numbers, got {len(out)}")
    return tuple(out)


def _get(d: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in d:
        raise InvalidInput(f"{what}: missing field {key!r}")
    return d[key]


class _Msg:
    def encode(self, fmt: str = codec.MSGPACK) -> bytes:
        return codec.dumps(self.to_wire(), fmt)  # type: ignore[attr-defined]

    @classmethod
    def decode(cls, data: bytes, fmt: str = codec.MSGPACK):
        return cls.from_wire(codec.loads(data, fmt))  # type: ignore[attr-defined]


# --------------------------------------------------------------------- messages
@dataclass(frozen=True)
class JointState(_Msg):
    """Simulator -> all: measured joints at simulated time t_s.

    q : (dof,) rad / m (quantised like a sensor); qdot : (dof,) rad/s / m/s.
    cmd_age_s : time since the last command arrived (inf: none yet).
    watchdog : the simulator is holding the joints because commands stopped.
    rest_since_stamp_s : when every joint came to rest (monotonic clock, sub-step
        resolution); NaN while moving.
    """

    seq: int
    t_s: float
    stamp_s: float
    q: tuple[float, ...]
    qdot: tuple[float, ...]
    cmd_age_s: float = math.inf
    watchdog: bool = False
    rest_since_stamp_s: float = math.nan

    def to_wire(self) -> dict:
        return {"seq": self.seq, "t_s": self.t_s, "stamp_s": self.stamp_s, "q": list(self.q),
                "qdot": list(self.qdot), "cmd_age_s": self.cmd_age_s if math.isfinite(self.cmd_age_s) else -1.0,
                "watchdog": self.watchdog,
                "rest_since_stamp_s": None if math.isnan(self.rest_since_stamp_s) else self.rest_since_stamp_s}

    @classmethod
    def from_wire(cls, d: dict) -> "JointState":
        w = "joint state"
        q = _floats(_get(d, "q", w), "q")
        age = float(d.get("cmd_age_s", -1.0))
        rest = d.get("rest_since_stamp_s")
        return cls(int(_get(d, "seq", w)), float(_get(d, "t_s", w)), float(_get(d, "stamp_s", w)), q,
                   _floats(_get(d, "qdot", w), "qdot", len(q)), math.inf if age < 0 else age,
                   bool(d.get("watchdog", False)), math.nan if rest is None else float(rest))


@dataclass(frozen=True)
class JointCommand(_Msg):
    """Controller -> simulator: joint velocity command, rad/s / m/s.

    stop : a protective stop: close the valves at once (no ramp).
    """

    seq: int
    stamp_s: float
    qdot: tuple[float, ...]
    stop: bool = False

    def to_wire(self) -> dict:
        return {"seq": self.seq, "stamp_s": self.stamp_s, "qdot": list(self.qdot), "stop": self.stop}

    @classmethod
    def from_wire(cls, d: dict) -> "JointCommand":
        w = "joint command"
        qdot = _floats(_get(d, "qdot", w), "qdot")
        if not all(math.isfinite(x) for x in qdot):
            raise InvalidInput(f"qdot: expected finite numbers, got {qdot}")
        return cls(int(_get(d, "seq", w)), float(_get(d, "stamp_s", w)), qdot, bool(d.get("stop", False)))


@dataclass(frozen=True)
class Goal(_Msg):
    """Anyone -> controller: move the TCP to ``p_world`` (3,), metres, world frame.

    mode : one of MODES. leg : a free label echoed in status
    and telemetry (the demo's leg name). An empty p_world cancels (hold still).
    """

    p_world: tuple[float, ...]
    mode: str = MODE_AVOID
    leg: str = ""

    def to_wire(self) -> dict:
        return {"p_world": list(self.p_world), "mode": self.mode, "leg": self.leg}

    @classmethod
    def from_wire(cls, d: dict) -> "Goal":
        p = _floats(_get(d, "p_world", "goal"), "p_world")
        if len(p) not in (0, 3) or not all(math.isfinite(x) for x in p):
            raise InvalidInput(f"p_world: expected 3 finite numbers (or none to cancel), got {p}")
        mode = d.get("mode", MODE_AVOID)
        if mode not in MODES:
            raise InvalidInput(f"mode: expected one of {MODES}, got {mode!r}")
        return cls(p, mode, str(d.get("leg", "")))


@dataclass(frozen=True)
class Status(_Msg):
    """Controller -> all: what the controller is doing.

    state : IDLE | MOVING | ESCAPING | REACHED | STALLED | PROTECTIVE_STOP.
    error_m : |p_goal - p_TCP| (NaN without a goal). reason : free text for stops.
    """

    stamp_s: float
    state: str
    leg: str = ""
    mode: str = MODE_AVOID
    error_m: float = math.nan
    reason: str = ""
    cycles: int = 0
    deadline_misses: int = 0
    protective_stops: int = 0

    def to_wire(self) -> dict:
        return {"stamp_s": self.stamp_s, "state": self.state, "leg": self.leg, "mode": self.mode,
                "error_m": None if math.isnan(self.error_m) else self.error_m, "reason": self.reason,
                "cycles": self.cycles, "deadline_misses": self.deadline_misses,
                "protective_stops": self.protective_stops}

    @classmethod
    def from_wire(cls, d: dict) -> "Status":
        e = d.get("error_m")
        return cls(float(_get(d, "stamp_s", "status")), str(_get(d, "state", "status")), str(d.get("leg", "")),
                   str(d.get("mode", MODE_AVOID)), math.nan if e is None else float(e), str(d.get("reason", "")),
                   int(d.get("cycles", 0)), int(d.get("deadline_misses", 0)), int(d.get("protective_stops", 0)))


#: Telemetry row fields, in order (one float each; see Telemetry).
TELEMETRY_FIELDS = (
    "stamp_s", "tick_s", "state_age_s", "rtt_s", "compute_s", "work_s", "lateness_s", "fresh",
    "state_code", "p_x", "p_y", "p_z", "pdot_x", "pdot_y", "pdot_z", "error_m", "d_min_m",
    "answer_age_s", "late_reserve_m",
)
#: Numeric codes of the controller states in telemetry rows.
STATE_CODES = {IDLE: 0, MOVING: 1, ESCAPING: 2, REACHED: 3, STALLED: 4, PROTECTIVE_STOP: 5}


@dataclass(frozen=True)
class Telemetry(_Msg):
    """Controller -> recorder: one control cycle.

    row : floats in TELEMETRY_FIELDS order: the cycle's tick (its absolute
    deadline minus the period), the joint state's age, server round trip,
    law compute, whole work (tick to command sent), lateness (work end minus
    tick + period; > 0 is a deadline miss), fresh (1: a fresh distance answer),
    state code, p_TCP and commanded TCP velocity, goal error and the server's
    smallest distance (inf: all clear), the answer's age by the command (from
    the joint state it answered; NaN: no answer) and the late-answer reserve
    taken off its distances (0: on time; NaN: no answer). q, qdot_cmd : (dof,).
    distances_m : per monitored pair, the server's distance (inf: clear).
    """

    seq: int
    leg: str
    mode: str
    row: tuple[float, ...]
    q: tuple[float, ...]
    qdot_cmd: tuple[float, ...]
    distances_m: tuple[float, ...] = ()

    def to_wire(self) -> dict:
        return {"seq": self.seq, "leg": self.leg, "mode": self.mode, "row": list(self.row), "q": list(self.q),
                "qdot_cmd": list(self.qdot_cmd),
                "distances_m": [x if math.isfinite(x) else -1.0 for x in self.distances_m]}

    @classmethod
    def from_wire(cls, d: dict) -> "Telemetry":
        row = _floats(_get(d, "row", "telemetry"), "row", len(TELEMETRY_FIELDS))
        dist = tuple(math.inf if x < 0 else x for x in _floats(d.get("distances_m", []), "distances_m"))
        return cls(int(_get(d, "seq", "telemetry")), str(d.get("leg", "")), str(d.get("mode", MODE_AVOID)), row,
                   _floats(_get(d, "q", "telemetry"), "q"), _floats(_get(d, "qdot_cmd", "telemetry"), "qdot_cmd"),
                   dist)


@dataclass(frozen=True)
class Truth(_Msg):
    """Simulator -> recorder: ground-truth clearance per monitored pair at t_s.

    pairs : ("a:b", ...) names; clearance_m : signed distance between the true
    geometries (negative: penetration depth), metres, one per pair.
    """

    seq: int
    t_s: float
    stamp_s: float
    pairs: tuple[str, ...]
    clearance_m: tuple[float, ...]

    def to_wire(self) -> dict:
        return {"seq": self.seq, "t_s": self.t_s, "stamp_s": self.stamp_s, "pairs": list(self.pairs),
                "clearance_m": list(self.clearance_m)}

    @classmethod
    def from_wire(cls, d: dict) -> "Truth":
        pairs = tuple(str(p) for p in _get(d, "pairs", "truth"))
        return cls(int(_get(d, "seq", "truth")), float(_get(d, "t_s", "truth")), float(_get(d, "stamp_s", "truth")),
                   pairs, _floats(_get(d, "clearance_m", "truth"), "clearance_m", len(pairs)))


@dataclass(frozen=True)
class Event(_Msg):
    """Simulator -> all: a ground-truth event.

    kind : "contact_start" | "contact_end" | "watchdog_stop" | "watchdog_clear".
    pair : "a:b" for contacts; depth_m : the deepest penetration of a contact
    episode so far (contact_end: of the whole episode), metres.
    """

    stamp_s: float
    t_s: float
    kind: str
    pair: str = ""
    depth_m: float = 0.0
    info: Mapping[str, Any] = field(default_factory=dict)

    def to_wire(self) -> dict:
        return {"stamp_s": self.stamp_s, "t_s": self.t_s, "kind": self.kind, "pair": self.pair,
                "depth_m": self.depth_m, "info": dict(self.info)}

    @classmethod
    def from_wire(cls, d: dict) -> "Event":
        return cls(float(_get(d, "stamp_s", "event")), float(_get(d, "t_s", "event")), str(_get(d, "kind", "event")),
                   str(d.get("pair", "")), float(d.get("depth_m", 0.0)), dict(d.get("info", {})))
