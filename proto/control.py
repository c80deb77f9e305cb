"""Control-side topics: key expressions and messages of the crane simulator and the controller.

Keys live beside the server's, ``clearance/<scene>/v1/crane/<robot>/<leaf>``
(one protocol version for the whole scene, see keys.py). Publications, not
queries: the simulator publishes ``state`` (100 Hz), ``truth`` (100 Hz) and
``events``; the controller subscribes to ``state`` and ``goal``, publishes
``command`` (100 Hz), ``status`` (on change and at 10 Hz) and ``telemetry``
(one record per control cycle). An operator publishes ``twist`` or ``jog`` to the
controller (teleoperation, controller.teleop), at the rate of its joystick
(a command lives ``--command-timeout-s``, 0.1 s).

Times: ``stamp_s`` is ``time.monotonic()`` of the sender (CLOCK_MONOTONIC, the
same clock in every process of one machine); ``t_s`` is simulated time.
Arrays are short and travel as plain lists of floats (msgpack). The messages are
msgspec Structs like those of proto.messages: one declaration each, the codec's
encode / decode; inf and NaN travel as such in msgpack (null in JSON).
"""
from __future__ import annotations

import math
from typing import Any, Optional

from msgspec.structs import force_setattr

from clearance.proto.errors import InvalidInput
from clearance.proto.keys import prefix
from clearance.proto.messages import Message

STATE = "state"
COMMAND = "command"
GOAL = "goal"
STATUS = "status"
TELEMETRY = "telemetry"
TRUTH = "truth"
EVENTS = "events"
TWIST = "twist"
JOG = "jog"
LEAVES = (STATE, COMMAND, GOAL, STATUS, TELEMETRY, TRUTH, EVENTS, TWIST, JOG)
#: The version of the teleoperation messages (Twist, Jog); a message of another version is refused.
TELEOP_VERSION = 1
#: The frames a Twist may be given in.
TWIST_FRAMES = ("world",)

#: Controller modes (controller.law): the full avoidance law, the conventional one (attraction
#: only), the paper's equations as written, and the certified safety filter.
MODE_AVOID = "avoid"
MODE_CONVENTIONAL = "conventional"
MODE_PAPER = "paper"
MODE_CBF = "cbf"
#: MoveIt Servo's collision behaviour, the teleoperation baseline: slowed to a halt near obstacles, no steering.
MODE_SERVO_HALT = "servo-halt"
#: A goal's fallback (Goal.fallback): "" the controller's --fallback, else as --fallback says.
FALLBACKS = ("", "stall", "first", "off")
MODES = (MODE_AVOID, MODE_CONVENTIONAL, MODE_PAPER, MODE_CBF, MODE_SERVO_HALT)

#: Controller states reported in Status.state.
IDLE, MOVING, REACHED, STALLED, PROTECTIVE_STOP, ESCAPING, EVADING = (
    "idle", "moving", "reached", "stalled", "protective_stop", "escaping", "evading")
#: The controller's fallback (controller.fallback): holding while a plan is asked for; on a plan's via points.
PLANNING, FOLLOWING = "planning", "following"


def crane_key(scene: str, robot: str, leaf: str) -> str:
    """``clearance/<scene>/v1/crane/<robot>/<leaf>``."""
    from clearance.proto.checks import check_name

    if leaf not in LEAVES and leaf != "*":
        raise InvalidInput(f"leaf: expected one of {LEAVES} (or '*'), got {leaf!r}")
    return f"{prefix(scene)}/crane/{check_name(robot, 'robot name')}/{leaf}"


# --------------------------------------------------------------------- helpers
def _or(v: float | None, missing: float) -> float:
    """JSON's null as the float it stands for."""
    return missing if v is None else v


def _finite_all(v: tuple[float, ...], what: str) -> None:
    if not all(math.isfinite(x) for x in v):
        raise InvalidInput(f"{what}: expected finite numbers, got {list(v)}")


# --------------------------------------------------------------------- messages
class JointState(Message, frozen=True):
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
    cmd_age_s: Optional[float] = math.inf
    watchdog: bool = False
    rest_since_stamp_s: Optional[float] = math.nan

    def __post_init__(self) -> None:
        if len(self.qdot) != len(self.q):
            raise InvalidInput(f"qdot: expected {len(self.q)} numbers (as q), got {len(self.qdot)}")
        force_setattr(self, "cmd_age_s", _or(self.cmd_age_s, math.inf))
        force_setattr(self, "rest_since_stamp_s", _or(self.rest_since_stamp_s, math.nan))


class JointCommand(Message, frozen=True):
    """Controller -> simulator: joint velocity command, rad/s / m/s.

    stop : a protective stop: close the valves at once (no ramp).
    """

    seq: int
    stamp_s: float
    qdot: tuple[float, ...]
    stop: bool = False

    def __post_init__(self) -> None:
        _finite_all(self.qdot, "qdot")


class Goal(Message, frozen=True):
    """Anyone -> controller: move the TCP to ``p_world`` (3,), metres, world frame.

    mode : one of MODES. leg : a free label echoed in status
    and telemetry (the demo's leg name). An empty p_world cancels (hold still).
    fallback : one of FALLBACKS, for this goal: "" the controller's ``--fallback``; "stall" a plan when the
    law stalls; "first" a plan before the law moves (a goal known to be behind an obstacle); "off" the law alone.
    """

    p_world: tuple[float, ...]
    mode: str = MODE_AVOID
    leg: str = ""
    fallback: str = ""

    def __post_init__(self) -> None:
        if len(self.p_world) not in (0, 3) or not all(math.isfinite(x) for x in self.p_world):
            raise InvalidInput(f"p_world: expected 3 finite numbers (or none to cancel), got {list(self.p_world)}")
        if self.mode not in MODES:
            raise InvalidInput(f"mode: expected one of {MODES}, got {self.mode!r}")
        if self.fallback not in FALLBACKS:
            raise InvalidInput(f"fallback: expected one of {FALLBACKS}, got {self.fallback!r}")


def _teleop_common(version: int, stamp_s: float, mode: str) -> None:
    if version != TELEOP_VERSION:
        raise InvalidInput(f"version: expected {TELEOP_VERSION}, got {version!r}")
    if not math.isfinite(stamp_s):
        raise InvalidInput(f"stamp_s: expected a finite time (the sender's time.monotonic()), got {stamp_s!r}")
    if mode and mode not in MODES:
        raise InvalidInput(f"mode: expected one of {MODES} (or empty: the controller's --law), got {mode!r}")


class Twist(Message, frozen=True):
    """Operator -> controller: move the TCP at this velocity (teleoperation; it replaces the goal).

    stamp_s : when it was sent (time.monotonic(), the controller's clock); it lives the controller's
    ``--command-timeout-s`` from then. linear_m_s : (3,) m/s, world frame. angular_rad_s : (3,) rad/s, world
    frame, for a pose task (an arm's TCP pose); empty: the orientation held (a position task ignores it).
    frame : "world" (TWIST_FRAMES). mode : the law (MODES; empty: the controller's ``--law``). leg : a free
    label echoed in status and telemetry. version : TELEOP_VERSION. Speeds are bounded by the law's
    pdot_max_m_s / w_max_rad_s, not refused.
    """

    stamp_s: float
    linear_m_s: tuple[float, ...]
    angular_rad_s: tuple[float, ...] = ()
    frame: str = "world"
    mode: str = ""
    leg: str = ""
    version: int = TELEOP_VERSION

    def __post_init__(self) -> None:
        _teleop_common(self.version, self.stamp_s, self.mode)
        if len(self.linear_m_s) != 3 or not all(math.isfinite(x) for x in self.linear_m_s):
            raise InvalidInput(f"linear_m_s: expected 3 finite numbers (m/s, world frame), got {list(self.linear_m_s)}")
        if len(self.angular_rad_s) not in (0, 3) or not all(math.isfinite(x) for x in self.angular_rad_s):
            raise InvalidInput(f"angular_rad_s: expected 3 finite numbers (rad/s, world frame) or none, got "
                               f"{list(self.angular_rad_s)}")
        if self.frame not in TWIST_FRAMES:
            raise InvalidInput(f"frame: expected one of {TWIST_FRAMES}, got {self.frame!r}")


class Jog(Message, frozen=True):
    """Operator -> controller: move one joint at this velocity, the TCP held where the robot is redundant
    (teleoperation; it replaces the goal; controller.teleop says what happens where the TCP cannot be held).

    stamp_s : as Twist's. joint : the joint's name (the robot's: the crane's DH joints, the URDF's joints; an
    unknown name is refused by the controller). velocity : rad/s (m/s for a prismatic joint), bounded by the
    joint's limit. mode, leg, version : as Twist's.
    """

    stamp_s: float
    joint: str
    velocity: float
    mode: str = ""
    leg: str = ""
    version: int = TELEOP_VERSION

    def __post_init__(self) -> None:
        _teleop_common(self.version, self.stamp_s, self.mode)
        if not math.isfinite(self.velocity):
            raise InvalidInput(f"velocity: expected a finite number (rad/s or m/s), got {self.velocity!r}")
        if not self.joint:
            raise InvalidInput("joint: expected a joint's name, got ''")


class Status(Message, frozen=True):
    """Controller -> all: what the controller is doing.

    state : IDLE | MOVING | ESCAPING | REACHED | STALLED | PROTECTIVE_STOP | EVADING | PLANNING | FOLLOWING.
    error_m : |p_goal - p_TCP| (NaN without a goal). reason : free text for stops.
    evading_pair : "a:b", the pair the retreat could not keep at its barrier (EVADING: no command kept every
    pair's barrier, the robot takes the one that makes them recede fastest); "" otherwise.
    time_to_contact_s : that pair's distance over its closing speed at the obstacle's speed bound under the
    command sent (inf: it does not close, or not evading).
    """

    stamp_s: float
    state: str
    leg: str = ""
    mode: str = MODE_AVOID
    error_m: Optional[float] = math.nan
    reason: str = ""
    cycles: int = 0
    deadline_misses: int = 0
    protective_stops: int = 0
    evading_pair: str = ""
    time_to_contact_s: Optional[float] = math.inf

    def __post_init__(self) -> None:
        force_setattr(self, "error_m", _or(self.error_m, math.nan))
        force_setattr(self, "time_to_contact_s", _or(self.time_to_contact_s, math.inf))


def evading_fields(ev: Optional[tuple]) -> tuple[str, float]:
    """Status's (evading_pair, time_to_contact_s) from the law's ((a, b), seconds), or None when not evading."""
    if ev is None:
        return "", math.inf
    (a, b), ttc = ev
    return f"{a}:{b}", float(ttc)


#: Telemetry row fields, in order (one float each; see Telemetry).
TELEMETRY_FIELDS = (
    "stamp_s", "tick_s", "state_age_s", "rtt_s", "compute_s", "work_s", "lateness_s", "fresh",
    "state_code", "p_x", "p_y", "p_z", "pdot_x", "pdot_y", "pdot_z", "error_m", "d_min_m",
    "answer_age_s", "late_reserve_m",
)
#: Numeric codes of the controller states in telemetry rows.
STATE_CODES = {IDLE: 0, MOVING: 1, ESCAPING: 2, REACHED: 3, STALLED: 4, PROTECTIVE_STOP: 5, EVADING: 6, PLANNING: 7,
               FOLLOWING: 8}


class Telemetry(Message, frozen=True):
    """Controller -> recorder: one control cycle.

    row : floats in TELEMETRY_FIELDS order: the cycle's tick (its absolute
    deadline minus the period), the joint state's age, server round trip,
    law compute, whole work (tick to command sent), lateness (work end minus
    tick + period; > 0 is a deadline miss), fresh (1: a fresh distance answer),
    state code, p_TCP and commanded TCP velocity, goal error and the server's
    smallest distance (inf: all clear; NaN: null in JSON), the answer's age by the command (from
    the joint state it answered; NaN: no answer) and the late-answer reserve
    taken off its distances (0: on time; NaN: no answer). q, qdot_cmd : (dof,).
    distances_m : per monitored pair, the server's distance (inf: clear).
    """

    seq: int
    leg: str
    mode: str
    row: tuple[Optional[float], ...]
    q: tuple[float, ...]
    qdot_cmd: tuple[float, ...]
    distances_m: tuple[Optional[float], ...] = ()

    def __post_init__(self) -> None:
        if len(self.row) != len(TELEMETRY_FIELDS):
            raise InvalidInput(f"row: expected {len(TELEMETRY_FIELDS)} numbers, got {len(self.row)}")
        if None in self.row:
            force_setattr(self, "row", tuple(_or(x, math.nan) for x in self.row))
        if None in self.distances_m:
            force_setattr(self, "distances_m", tuple(_or(x, math.inf) for x in self.distances_m))


class Truth(Message, frozen=True):
    """Simulator -> recorder: ground-truth clearance per monitored pair at t_s.

    pairs : ("a:b", ...) names; clearance_m : signed distance between the true
    geometries (negative: penetration depth), metres, one per pair.
    """

    seq: int
    t_s: float
    stamp_s: float
    pairs: tuple[str, ...]
    clearance_m: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.clearance_m) != len(self.pairs):
            raise InvalidInput(f"clearance_m: expected {len(self.pairs)} numbers (one per pair), got {len(self.clearance_m)}")


class Event(Message, frozen=True):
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
    info: dict[str, Any] = {}
