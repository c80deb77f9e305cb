"""The avoidance laws: the paper's (eqs. 3-11) as written, the full APF law, and the certified filter.

One control step (``ControlLaw.step``), all vectors in the world frame, metres;
the robot is anything with point Jacobians (controller.robot): the crane, and any URDF arm
(controller.arm: a TCP link's position, or its pose, with the redundant joints in the null space).
Every pair of the server's answer is checked first (controller.trust): NaN, a
bad direction, points that disagree, a margin that is not a distance, a missing
pair: ``UntrustedDistance``, a protective stop in the loop.

Modes (``set_goal(p, mode)``):

``paper`` -- the paper's equations as written: pdot_G = k_v (p_d - p) (3);
    Khatib's pdot_Oi per pair (4-5); end-effector pairs added to the TCP
    velocity (6); the bound (7); qdot = J~+_G pdot + sum_i (I - J~+_G J_G) J~+_Oi
    pdot_Oi (11) with the damped J~+ in the projector too. Nothing else: no
    filter, no sliding, no posture, no joint scaling, no acceleration limit.
``avoid`` -- the full law: the paper's plus each addition (``Features``):
    cap      the attraction capped at pdot_max (far from the goal it cannot
             overpower the repulsion);
    sliding  the attraction's component into an obstacle turned sideways
             (tangential sliding, a vortex sense locked per approach), and a
             via-point above on a stall (local minima);
    filter   a first-order filter on each pdot_Oi (tau ~ 40 ms);
    centring a weak joint-centring term in the null space (repeatable return);
    limits   joint speeds scaled by one factor, the task before the posture
             term; a guard and a push at the position limits;
    exact  the projector N = I - J+ J from the truncated (undamped)
             pseudo-inverse, and the body term as a damped least-squares
             solution of the pairs' distance rates *inside* the null space:
             z = (A)~+ r, A_i = g_i^T N (see ``body_term``). The paper's
             sum_i N J~+_Oi pdot_Oi is not that: N J~+_O is not positive
             semi-definite through J_O, so the projected motion can move the
             point towards the obstacle (1,346 of 9,000 random cases);
    budget   a stop started on the final command ends beyond every pair's safety
             distance, the pair's obstacle coming on at its speed bound all along
             (controller.budget, controller.stopping): the command scaled by one
             factor within the acceleration limits, else blended with the hardest
             braking they allow; when neither keeps it (a moving obstacle to
             recede from), the retreat (controller.evade) and the state EVADING;
    pair_margins  each pair's safety distance is its scene margin (the server
             echoes it): eta is sized there, the budget and the filter use it;
    receding a pair's repulsion only tops up what the rest of the command does
             not already give: a receding pair adds nothing and slows nothing.
``cbf`` -- the nominal command of ``avoid`` without the repulsion terms
    (attraction, sliding, posture, limits) through the safety filter
    (controller.safety_filter): a QP keeps every pair's distance shrinking at
    most exponentially towards its safety distance whatever its obstacle does
    within its speed bound (the robust barrier g.qdot >= -gamma h + v_obs) and
    within the budget, inside the speed and acceleration limits; the TCP task
    gives way, never the constraint. No command meets every row: the retreat
    within the same limits and the state EVADING (never a stop, never a freeze).
``conventional`` -- attraction, bound, task, limits: no avoidance at all
    (the demo's baseline).

In every mode but ``paper`` (the baseline, as written) the command that goes out
is within the joint speed limits (one factor) and the joint and TCP acceleration
limits (``_accel_limit``; in cbf the QP's rows); the budget works inside them. In avoid
and cbf no null-space term (the body term, the posture / centring / limit push)
closes a pair inside its influence distance (controller.nullspace), and a moving
obstacle (a pair's ``obstacle_speed_m_s``) counts nearer by its lead, v tau +
v^2 / (2 a), in the repulsion and the barrier (``_lead_m``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.controller.budget import budget_scale, required_rate_m_s
from clearance.controller.evade import retreat
from clearance.controller.fields import (  # noqa: F401  (re-exported: the paper's pieces)
    activation,
    attraction,
    bound_velocity,
    eta_for,
    khatib_magnitude,
    potential,
    repulsion,
)
from clearance.controller.linalg import (  # noqa: F401  (re-exported)
    BALL_COS,
    common_scale,
    damped_from_svd,
    damped_lstsq,
    damped_pinv,
    null_projector,
    rotation_log,
    saturate_priority,
    scale_to_limits,
    truncated_pinv,
)
from clearance.controller.nullspace import keep_pairs_open, rates_within_cone
from clearance.controller.robot import (  # noqa: F401
    Frames,
    RobotKinematics,
    as_kinematics,
    distance_gradient,
    relative_jacobian,
    relative_jacobians,
)
from clearance.controller.stopping import brake_time_bounds_s, closing_while_stopping_m, stop_ramp
from clearance.controller.teleop import TeleopCommand, jog_in_null_space, servo_halt_scale
from clearance.controller.trust import NoSafeCommand, PairView, ProtectiveStop, UntrustedDistance, check_pairs  # noqa: F401
from clearance.proto.errors import InvalidInput

MODE_AVOID = "avoid"
MODE_CONVENTIONAL = "conventional"
MODE_PAPER = "paper"
MODE_CBF = "cbf"
#: The braking search of the budget (ControlLaw._budgeted): the blend of the hardest braking and the command is
#: tried at this many points at once, this many times refined (the kept blend within 1e-3 of the boundary).
BRAKE_SEARCH_POINTS, BRAKE_SEARCH_ROUNDS = 10, 3
#: MoveIt Servo's collision behaviour (controller.teleop.servo_halt_scale): the conventional law's command scaled
#: down by the nearest distance to a halt at the safety distance, no steering (the teleoperation baseline).
MODE_SERVO_HALT = "servo-halt"
#: Every mode a goal may ask for (the same strings as clearance.proto.control.MODES).
MODES = (MODE_AVOID, MODE_CONVENTIONAL, MODE_PAPER, MODE_CBF, MODE_SERVO_HALT)

#: States a step reports (the same strings as clearance.proto.control).
IDLE, MOVING, REACHED, STALLED, ESCAPING, EVADING = "idle", "moving", "reached", "stalled", "escaping", "evading"


@dataclass(frozen=True)
class Features:
    """The additions to the paper's law (module docstring); all True is the full law."""

    cap: bool = True
    sliding: bool = True
    filter: bool = True
    centring: bool = True
    limits: bool = True
    exact: bool = True
    budget: bool = True
    pair_margins: bool = True
    receding: bool = True

    @classmethod
    def paper(cls) -> "Features":
        """None of them: the paper's equations as written."""
        return cls(**{f.name: False for f in fields(cls)})

    @classmethod
    def conventional(cls) -> "Features":
        """The baseline without avoidance: capped attraction, exact task inverse, limits."""
        return cls.paper().with_(cap=True, limits=True, exact=True)

    def with_(self, **kw: bool) -> "Features":
        return replace(self, **kw)

    def names_on(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self) if getattr(self, f.name))


def features_for(mode: str) -> Features:
    """The features a mode runs with (cbf: the full nominal; its repulsion is the filter)."""
    if mode == MODE_PAPER:
        return Features.paper()
    if mode == MODE_CONVENTIONAL:
        return Features.conventional()
    if mode == MODE_SERVO_HALT:  # its hard stop at each pair's own safety distance (an arm's are 3-5 cm)
        return Features.conventional().with_(pair_margins=True)
    if mode in (MODE_AVOID, MODE_CBF):
        return Features()
    raise ValueError(f"law mode: expected one of {MODES}, got {mode!r}")


@dataclass(frozen=True)
class Gains:
    """Tunables of the law, SI units in the names (1/s, m, m/s, s).

    k_v : attraction gain (3), 1/s. pdot_max_m_s : TCP speed bound (7); the
        attraction alone is capped at it too (feature cap).
    rho_0_m : influence distance of (4-5); must be <= the server's range (a clear
        pair proven only beyond less than rho_0 is untrusted).
    rho_0_self_m : the influence distance of the self pairs (both sides links of the
        controlled robot), None = rho_0_m. An arm's links are always near each other
        across its joints: repelling them from rho_0 away holds the null space for
        little, and the server need compute such a pair only out to its own
        influence distance (a scene's self_range_m; a query's cost grows with the
        range). It must
        be 0 < rho_0_self_m <= rho_0_m: the server's range covers rho_0_m, so it covers
        every pair's influence distance, and a self pair never reaches farther than a
        world pair. The trust check wants a clear self pair proven beyond it, every other
        pair beyond rho_0_m; the budget and the filter still act on every distance the
        server reports.
    safety_m : the safety distance of every pair when the scene's per-pair margins
        are not used (paper mode); eta of a pair is sized so that
        |pdot_O| = eta_gain * pdot_max at its safety distance (control.md).
    rho_min_m : (5) is evaluated at max(rho, rho_min): finite at contact.
    filter_tau_s : first-order filter of every pdot_Oi.
    lambda_max_m, eps_m : Chiaverini damping of J~+ (lambda^2 = (1 - (s_min/eps)^2) lambda_max^2).
    svd_rel_tol : singular values below this times the largest are dropped in
        the projector's pseudo-inverse.
    k_posture : joint-centring gain in the null space, 1/s; posture_weights per
        joint (None: the robot's, ``kin.posture_weights`` -- the crane's slew has 0:
        the task fixes it -- else ones); q_centre None = the robot's
        ``kin.q_centre``, else mid-range.
    k_w : the orientation gain of the pose task, 1/s (omega = k_w rotvec(R_d R^T),
        capped at w_max_rad_s); orientation_tol_rad : REACHED also needs this.
    command_timeout_s : teleoperation (controller.teleop): a twist or jog older than this is stale (the operator
        let go): the stop ramp to rest.
    jog_hold_min : a jog holds the TCP only where the task's null space moves the joint at least this much
        (the projector's diagonal N_jj); else the joint moves alone and the TCP with it.
    servo_threshold_m : the servo-halt baseline's proximity threshold: its command is scaled from 1 there to 0 at
        a pair's safety distance.
    tcp_acc_max_m_s2 : acceleration limit of the commanded TCP velocity (grabber sway).
    slide_full_m, slide_start_m : the sliding / vortex activation h(d) is 1
        below slide_full_m and fades to 0 at slide_start_m (cosine).
    goal_tol_m : REACHED below this goal error (and slow).
    stall_* : a stall is a commanded TCP speed < stall_speed while |e| > stall_error
        for stall_time.
    via_rise_m : on a stall the TCP is first sent this far up (a via-point;
        vertical is nearly always free for a crane); a second stall is reported.
    limit_margin : joints slow down within this fraction of their range of a limit.
    limit_zone, k_limit : within limit_zone (fraction of the range) of a limit a
        null-space term pushes the joint back, up to k_limit * v_max.
    latency_s : the safety budget's latency tau = answer age + period + actuator lag
        (controller.budget): answers up to 30 ms old (the joint state they were
        computed for to the command: a state <= 10 ms old, the query, the law,
        and room for a late answer), the period (10 ms), the valve lag (10 ms).
        The loop refuses older answers (controller.budget.answer_age_bound_s).
    actuator_lag_s : the part of latency_s the valves take to follow a command.
    brake_m_s2 : the TCP's deceleration bound in a stop the budget counts on (the stop time
        T = max(max_j |qdot_j| / a_max_j, |J_G qdot| / a_tcp), a_tcp = min(brake_m_s2, 0.886
        tcp_acc_max_m_s2), controller.stopping: within what the acceleration limit's rows always allow).
    cbf_gamma : the filter's rate, 1/s: d' >= -gamma (d - d_safe).
    cbf_slide_reserve_s : the filter's barrier and the budget (both modes) take this many seconds of
        the closest points' sliding speed off the distance (closest-point switching of discrete clouds).
    cbf_w_task, cbf_w_reg : weights of the TCP task and of the nominal joint
        velocity in the filter's objective.
    """

    k_v: float = 0.8
    pdot_max_m_s: float = 0.3
    rho_0_m: float = 0.6
    rho_0_self_m: float | None = None
    safety_m: float = 0.10
    eta_gain: float = 1.0
    eta_body_gain: float = 1.0
    rho_min_m: float = 0.01
    filter_tau_s: float = 0.04
    lambda_max_m: float = 0.05
    eps_m: float = 0.08
    svd_rel_tol: float = 1e-6
    k_posture: float = 0.3
    posture_weights: tuple[float, ...] | None = None
    q_centre: tuple[float, ...] | None = None
    tcp_acc_max_m_s2: float = 0.4
    slide_full_m: float = 0.12
    slide_start_m: float = 0.4
    vortex: bool = True
    goal_tol_m: float = 0.01
    reached_speed_m_s: float = 0.01
    stall_speed_m_s: float = 0.02
    stall_error_m: float = 0.1
    stall_time_s: float = 1.0
    via_rise_m: float = 0.6
    limit_margin: float = 0.03
    limit_zone: float = 0.15
    k_limit: float = 1.0
    latency_s: float = 0.05
    actuator_lag_s: float = 0.01
    brake_m_s2: float = 0.4
    cbf_gamma: float = 2.0
    cbf_slide_reserve_s: float = 0.25
    cbf_w_task: float = 1.0
    cbf_w_reg: float = 1e-3
    k_w: float = 0.8
    w_max_rad_s: float = 0.5
    orientation_tol_rad: float = 0.02
    command_timeout_s: float = 0.1
    jog_hold_min: float = 0.2
    servo_threshold_m: float = 0.3

    def __post_init__(self) -> None:
        r = self.rho_0_self_m
        if r is not None and not (isinstance(r, (int, float)) and not isinstance(r, bool)
                                  and 0.0 < r <= self.rho_0_m):
            raise ValueError(f"rho_0_self_m: expected 0 < rho_0_self_m <= rho_0_m = {self.rho_0_m} m (the server's "
                             f"range covers rho_0_m, hence every pair's influence distance), or None, got {r!r}")

    @property
    def eta(self) -> float:
        """eta of the end-effector repulsion at the common safety distance, m^4/s."""
        return self.eta_at(self.safety_m)

    @property
    def eta_body(self) -> float:
        """eta of the body repulsion at the common safety distance, m^4/s."""
        return self.eta_body_gain * eta_for(self.pdot_max_m_s, self.safety_m, self.rho_0_m)

    def eta_at(self, safe_m: float, body: bool = False, rho_0_m: float | None = None) -> float:
        """eta sized so that |pdot_O| = gain * pdot_max at ``safe_m`` (kept below the pair's influence
        distance ``rho_0_m``, default the common rho_0_m)."""
        rho_0 = self.rho_0_m if rho_0_m is None else rho_0_m
        s = min(max(safe_m, 1e-3), 0.9 * rho_0)
        return (self.eta_body_gain if body else self.eta_gain) * eta_for(self.pdot_max_m_s, s, rho_0)


@dataclass
class LawOutput:
    """One step's result.

    qdot : (dof,) joint velocity command, rad/s / m/s: what is sent. pdot : (3,)
    the TCP velocity it commands (J_G qdot). p_tcp : (3,) world. error_m :
    |p_d - p| to the final goal. state : IDLE | MOVING | ESCAPING | REACHED |
    STALLED | EVADING. d_min_m : smallest pair distance seen (inf: all clear). scale : the
    command's overall reduction by the joint speed limits and the budget.
    evading_pair : (a, b) of the pair whose row the retreat meets worst (EVADING only);
    time_to_contact_s : that pair's distance over its closing speed at the obstacle's bound under
    this command (v_obs - g.qdot; inf when it does not close).
    terms : named intermediate values (for tests and plots).
    """

    qdot: np.ndarray
    pdot: np.ndarray
    p_tcp: np.ndarray
    error_m: float
    state: str
    d_min_m: float = math.inf
    scale: float = 1.0
    terms: dict = field(default_factory=dict)
    evading_pair: tuple[str, str] | None = None
    time_to_contact_s: float = math.inf


@dataclass
class _Pair:
    """A checked pair within reach of the law: its view, direction, the relative point
    Jacobian J_rel (3, dof), the distance gradient g = n^T J_rel, the safety distance,
    the influence distance (ControlLaw.influence_m); closing_m_s and sliding_m_s: the speed
    the closest points close along n and slide across it under the command in force."""

    view: PairView
    n: np.ndarray
    J_rel: np.ndarray
    grad: np.ndarray
    safe_m: float
    rho_0_m: float
    closing_m_s: float = 0.0
    sliding_m_s: float = 0.0


class _NearStack:
    """The near pairs of one step as arrays (K pairs): J_rel (K, 3, dof), n (K, 3), grads (K, dof), v_obs (K,),
    H (K,) the room above the safety distance (m, >= 1e-12), inside (K,) True within the safety distance."""

    __slots__ = ("J_rel", "n", "grads", "v_obs", "H", "inside")

    def __init__(self, near: Sequence[_Pair]) -> None:
        self.J_rel = np.array([c.J_rel for c in near])
        self.n = np.array([c.n for c in near])
        self.grads = np.array([c.grad for c in near])
        self.v_obs = np.array([c.view.obstacle_speed_m_s for c in near])
        d = np.array([c.view.distance_m for c in near])
        safe = np.array([c.safe_m for c in near])
        self.H = np.maximum(d - safe, 0.0) + 1e-12
        self.inside = ~(d > safe)

    def sliding(self, qdot: np.ndarray) -> np.ndarray:
        """(K,) ControlLaw._sliding of every pair under qdot (dof,)."""
        v = self.J_rel @ qdot
        v_n = np.einsum("ki,ki->k", self.n, v)
        w = v - v_n[:, None] * self.n
        slide = np.sqrt(np.einsum("ki,ki->k", w, w))
        return np.where(self.inside, np.maximum(0.0, slide - np.maximum(0.0, v_n)), slide)

    def sliding_many(self, X: np.ndarray) -> np.ndarray:
        """(m, K) ``sliding`` of every pair under each of m commands X (m, dof)."""
        v = np.einsum("kid,md->mki", self.J_rel, X)
        v_n = np.einsum("ki,mki->mk", self.n, v)
        w = v - v_n[:, :, None] * self.n[None]
        slide = np.sqrt(np.einsum("mki,mki->mk", w, w))
        return np.where(self.inside[None], np.maximum(0.0, slide - np.maximum(0.0, v_n)), slide)


class ControlLaw:
    """The stateful law: per-pair filters and directions, vortex senses, the previous
    command (acceleration limits), stall detection.

    model : a CraneModel or any RobotKinematics (controller.robot). gains : Gains.
    features : the additions the ``avoid`` mode (and the ``cbf`` nominal) runs with
    (None: all; the ablation varies them). grabber : the end-effector link (default: the model's
    ``ee_links``, the links rigidly attached to the TCP, or its ``ee_link``); pairs whose
    ``a`` is one of them are end-effector pairs (6), the rest body pairs (11).
    solver : the safety filter's QP backend (qpsolvers name).
    """

    def __init__(self, model: Any, gains: Gains = Gains(), *, features: Features | None = None,
                 grabber: str | None = None, solver: str = "daqp") -> None:
        self.kin: RobotKinematics = as_kinematics(model)
        self.model = model
        self.g = gains
        self.grabber = grabber or self.kin.ee_link
        self.ee_links = frozenset((grabber,)) if grabber else frozenset(getattr(self.kin, "ee_links", None) or
                                                                         (self.kin.ee_link,))
        self.v_max = np.asarray(self.kin.v_max, dtype=float)
        self.a_max = np.asarray(self.kin.a_max, dtype=float)
        self.lower, self.upper = np.asarray(self.kin.lower, dtype=float), np.asarray(self.kin.upper, dtype=float)
        #: the TCP's deceleration in the stop the budget counts on (controller.stopping): within what the
        #: acceleration limit's rows (linalg.ball_rows, inside the ball of tcp_acc_max) always allow
        self._a_tcp = min(gains.brake_m_s2, BALL_COS * gains.tcp_acc_max_m_s2)
        dof = self.kin.dof
        qc = gains.q_centre if gains.q_centre is not None else getattr(self.kin, "q_centre", None)
        self.q_centre = np.asarray((self.lower + self.upper) / 2.0 if qc is None else qc, dtype=float)
        w = gains.posture_weights if gains.posture_weights is not None else getattr(self.kin, "posture_weights", None)
        self.W = np.ones(dof) if w is None else np.asarray(w, dtype=float)
        if self.W.shape != (dof,) or self.q_centre.shape != (dof,):
            raise ValueError(f"posture_weights and q_centre: expected {dof} values each, got "
                             f"{self.W.shape[0] if self.W.ndim else 1} and {self.q_centre.shape[0] if self.q_centre.ndim else 1}")
        #: where the robot stands (the vortex's "inward" sense points at its vertical axis)
        self.base_world = np.asarray(getattr(self.kin, "base_world", np.zeros(3)), dtype=float)
        #: the task: the TCP's position (3 rows) or its pose (6 rows; the orientation held, see set_goal)
        self.task_rows = 6 if getattr(self.kin, "task", "position") == "pose" else 3
        self._features_avoid = features
        self._solver = solver
        self._filter: Any = None
        self._stack_of: tuple[Any, _NearStack] | None = None
        self._swap_of: dict[tuple[str, str], bool] = {}  # _canonical's decision per pair
        self.goal: np.ndarray | None = None
        self.R_goal: np.ndarray | None = None
        #: an operator's twist or jog in place of the goal (controller.teleop), or None; a jog's held TCP point
        self.teleop: TeleopCommand | None = None
        self._hold_p: np.ndarray | None = None
        self.set_goal(None)
        self.reset()

    # ------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget filters and the previous command (after a stop: restart from rest)."""
        self._filt: dict[tuple[str, str], np.ndarray] = {}
        self._last_n: dict[tuple[str, str], np.ndarray] = {}
        self._sense: dict[tuple[str, str], float] = {}
        self._qdot_prev = np.zeros(self.kin.dof)
        self._slow_s = 0.0
        self._rot_err = 0.0

    def hold(self, qdot_now: np.ndarray | None = None) -> None:
        """The robot is being stopped (a protective stop): the next command starts from ``qdot_now`` (dof,), the
        stop ramp's command of this period (controller.stopping.StopRamp; None: at rest, zero)."""
        self._qdot_prev = np.zeros(self.kin.dof) if qdot_now is None else np.asarray(qdot_now, dtype=float).copy()

    def set_goal(self, p_goal_world: Sequence[float] | None, mode: str = MODE_AVOID,
                 R_goal_world: Any = None) -> None:
        """A new TCP goal (3,) world frame, metres (None: hold still), and the law's mode; resets the stall logic
        and the vortex senses (each pair's is chosen again on the way to the new goal).

        A goal the robot cannot reach (``kin.check_goal``: farther than its reach) raises
        a ValueError saying so, and the law holds still. Pose task: R_goal_world (3, 3) the
        TCP's goal orientation; None keeps the orientation it has at the next step.
        """
        if p_goal_world is not None and callable(getattr(self.kin, "check_goal", None)):
            try:
                self.kin.check_goal(p_goal_world)
            except ValueError:
                self.set_goal(None, mode)
                raise
        self.R_goal = None if R_goal_world is None else np.asarray(R_goal_world, dtype=float).reshape(3, 3).copy()
        self.features = features_for(mode)
        if mode in (MODE_AVOID, MODE_CBF) and self._features_avoid is not None:
            self.features = self._features_avoid
        self.goal = None if p_goal_world is None else np.asarray(p_goal_world, dtype=float).copy()
        self.teleop = None  # a goal (or a hold) ends teleoperation
        self.mode = mode
        self._via: np.ndarray | None = None
        # A new goal is a new approach: each pair's vortex sense is picked again for the new attraction (one kept
        # from the last leg, the pair still within its activation range at rest, turns the robot the wrong way
        # round the obstacle: the crane's return leg went outward round the box front into a trap).
        if hasattr(self, "_sense"):
            self._sense.clear()
        self._stalls = 0
        self._slow_s = 0.0
        self._stalled = False
        if mode == MODE_CBF and self._filter is None:
            from clearance.controller.safety_filter import SafetyFilter

            self._filter = SafetyFilter(self._solver)

    def set_twist(self, linear_m_s: Sequence[float], angular_rad_s: Sequence[float] | None = None,
                  mode: str = MODE_AVOID, age_s: float = 0.0) -> None:
        """Teleoperation: the operator's TCP velocity (3,) m/s, world frame, in place of the goal's attraction
        (3), and for a pose task the angular velocity (3,) rad/s, world frame (None: the orientation held where
        it is). Ends goal mode. ``age_s``: the command's age now; it lives Gains.command_timeout_s. ValueError
        on a bad vector (controller.teleop.TeleopCommand.twist); the law then holds still."""
        self._start_teleop(lambda: TeleopCommand.twist(linear_m_s, angular_rad_s, age_s), mode)

    def set_jog(self, joint: int, velocity: float, mode: str = MODE_AVOID, age_s: float = 0.0) -> None:
        """Teleoperation: joint ``joint`` (an index) at ``velocity`` rad/s (m/s), the TCP held where the robot is
        redundant (controller.teleop). Ends goal mode. ValueError on a bad joint or velocity (held still)."""
        self._start_teleop(lambda: TeleopCommand.jog(joint, velocity, self.kin.dof, age_s), mode)

    def _start_teleop(self, make: Any, mode: str) -> None:
        """The command from ``make()``; one that continues the last (same kind, joint, mode) keeps the vortex
        senses and the jog's held TCP point, any other starts afresh."""
        keep = self.teleop
        try:
            cmd = make()
        except ValueError:
            self.set_goal(None, mode)
            raise
        if keep is None or keep.is_jog != cmd.is_jog or keep.joint != cmd.joint or self.mode != mode:
            self.set_goal(None, mode)
            self._hold_p = None
        self.teleop = cmd

    @property
    def stalled(self) -> bool:
        return self._stalled

    # ------------------------------------------------------------ one step
    def step(self, q: np.ndarray, pairs: Sequence[Any], dt: float) -> LawOutput:
        """One control period: q (dof,) measured joints; pairs: the server's answer (objects
        with a, b, distance_m, lower_bound_m, point_a_world, point_b_world, direction_world,
        margin_m, optionally obstacle_speed_m_s); dt: the period, s. Raises ProtectiveStop
        (UntrustedDistance, NoSafeCommand) when no command can be trusted."""
        views = [self._canonical(v) for v in check_pairs(pairs, seen_range_m=self.influence_m)]
        q = np.asarray(q, dtype=float)
        fr = self.kin.frames(q)
        p = fr.p_tcp
        J_G = fr.tcp_jacobian()
        J_T = J_G if self.task_rows == 3 else np.vstack([J_G, fr.angular_jacobian()])  # the task's rows
        d_min = min((v.distance_m for v in views), default=math.inf)
        tele = self.teleop
        if tele is not None:
            live = not tele.stale(self.g.command_timeout_s)
            tele.age_s += dt
            if not live:  # the operator let go: the same stop ramp as without a goal
                tele, self._hold_p = None, None
        if self.goal is None and tele is None:  # hold still: brought to rest along the path, within the limits
            self._qdot_prev = stop_ramp(self._qdot_prev, self.a_max, dt, J_G, self._a_tcp)
            return LawOutput(self._qdot_prev.copy(), J_G @ self._qdot_prev, p, math.nan, IDLE, d_min)
        near = self._near_pairs(views, fr, self.mode not in (MODE_CONVENTIONAL, MODE_SERVO_HALT))
        error = math.nan if tele is not None else _norm(self.goal - p)
        qdot, terms = self._nominal(q, fr, J_G, J_T, near, dt)
        scale = terms.get("joint_scale", 1.0)
        worst = None
        if self.mode == MODE_SERVO_HALT:  # Servo's halt: the command slowed by the nearest pair, no steering
            s_h = servo_halt_scale([c.view.distance_m for c in near], [c.safe_m for c in near],
                                   self.g.servo_threshold_m)
            qdot, scale = s_h * qdot, scale * s_h
            terms["servo_scale"] = s_h
        if self.mode == MODE_CBF:
            qdot, worst = self._filtered(qdot, terms["v_task"], J_T, J_G, q, near, dt, terms)
        else:
            if self.features.limits:  # the limits on what goes out (every mode but the paper's as written)
                qdot = self._accel_limit(qdot, J_G, dt, terms)
            if self.mode not in (MODE_CONVENTIONAL, MODE_SERVO_HALT) and self.features.budget and near:
                qdot, s_b, worst = self._budgeted(qdot, J_G, q, near, dt, terms)
                scale *= s_b
        if not np.all(np.isfinite(qdot)):
            raise NoSafeCommand(f"the law produced a non-finite command {qdot.tolist()}")
        self._qdot_prev = qdot.copy()
        pdot_cmd = J_G @ qdot
        terms["pairs"] = near
        state = MOVING if tele is not None else self._state(pdot_cmd, error, dt, p)  # no stall without a goal
        out = LawOutput(qdot, pdot_cmd, p, error, state, d_min, scale, terms)
        if worst is not None:  # no command kept every row: the retreat
            c = near[worst]
            closing = c.view.obstacle_speed_m_s - float(c.grad @ qdot)
            out.state, out.evading_pair = EVADING, c.view.key
            out.time_to_contact_s = c.view.distance_m / closing if closing > 0.0 else math.inf
        return out

    def _nominal(self, q: np.ndarray, fr: Any, J_G: np.ndarray, J_T: np.ndarray, near: Sequence[_Pair],
                 dt: float) -> tuple[np.ndarray, dict]:
        """The command before the output stage, eqs. (3)-(11) with the additions: the TCP task with the
        damped inverse, the end-effector repulsion in the task (6), the body term and the posture terms in
        the null space (11), none of which closes a near pair (controller.nullspace); the joint speed
        limits. Returns (qdot (dof,), terms)."""
        g, F = self.g, self.features
        avoid = self.mode not in (MODE_CONVENTIONAL, MODE_SERVO_HALT)
        dof, p = self.kin.dof, fr.p_tcp
        U, s, Vt = np.linalg.svd(J_T, full_matrices=True)
        m = J_T.shape[0]
        Jd = damped_from_svd(U[:, :m], s, Vt[:m], g.lambda_max_m, g.eps_m)
        r = int(np.sum(s > g.svd_rel_tol * s[0]))
        # the exact projector from the truncated inverse, or the paper's (leaks into the task when damped)
        N = np.eye(dof) - Vt[:r].T @ Vt[:r] if F.exact else np.eye(dof) - Jd @ J_T
        tele = self.teleop if self.goal is None else None
        z_jog, released = np.zeros(dof), False
        if tele is not None:  # the operator's command in place of (3) (controller.teleop)
            pdot_G, z_jog, released = self._teleop_pdot(tele, fr, J_G, np.eye(dof) - Vt[:r].T @ Vt[:r])
        else:
            target = self._via if self._via is not None else self.goal
            pdot_G = attraction(p, target, g.k_v, g.pdot_max_m_s if F.cap else math.inf)  # (3)
        ee_sum, body = np.zeros(3), []
        if avoid:
            pdot_G, ee, body = self._repulsion(near, pdot_G, p, dt, filter_only=self.mode == MODE_CBF)
            ee_sum = self._ee_term(ee, Jd[:, :3], pdot_G)
        pdot = bound_velocity(pdot_G + ee_sum, g.pdot_max_m_s)  # (6), (7)
        v_task = pdot
        if m == 6:  # the pose task: the orientation held by omega = k_w rotvec(R_d R^T), capped
            if self.R_goal is None:
                self.R_goal = fr.R_tcp.copy()
            w_op = None if tele is None else tele.angular_rad_s
            if w_op is not None and float(w_op @ w_op) > 0.0:  # turned by the operator, held where it is let go
                self.R_goal = fr.R_tcp.copy()
                e_R = w_op / g.k_w
            else:
                e_R = rotation_log(self.R_goal @ fr.R_tcp.T)
            self._rot_err = _norm(e_R)
            v_task = np.r_[pdot, bound_velocity(g.k_w * e_R, g.w_max_rad_s)]
        qdot_task = Jd @ v_task
        if released:  # the joint alone: what the (damped) task inverse leaves of e_j v besides its TCP motion
            e_jv = np.zeros(dof)
            e_jv[tele.joint] = tele.jog_rad_s
            z_jog = e_jv - Jd @ (J_T @ e_jv)
        z_body = self._body_term(body, fr, N, qdot_task)
        z_post = np.zeros(dof)
        if avoid and F.centring and (tele is None or not tele.is_jog):  # (centring would undo the jog)
            z_post += g.k_posture * self.W * (self.q_centre - q)
        if avoid and F.limits:
            z_post += self._limit_push(q)
        z_post = N @ z_post
        if avoid and F.exact:  # no null-space term closes a pair inside its influence distance (any number)
            held = [c.grad for c in near if c.view.distance_m < c.rho_0_m]
            basis = Vt[r:].T
            z_post = keep_pairs_open(z_post, basis, held)
            if tele is not None and tele.is_jog and not released:
                z_jog = keep_pairs_open(z_jog, basis, held)
            if held and np.any(np.array(held) @ z_body < -1e-12):
                z_body = self._body_in_cone(body, N, qdot_task, basis, held)
        terms: dict = {"pdot_G": pdot_G, "ee_sum": ee_sum, "N": N, "z_body": z_body, "z_post": z_post,
                       "qdot_task": qdot_task, "J_G": J_G, "J_task": J_T, "pdot_task": pdot, "v_task": v_task,
                       "qdot_law": qdot_task + z_body + z_jog + z_post, "z_jog": z_jog}
        if F.limits:
            qdot, beta, s_v = saturate_priority(qdot_task + z_body + z_jog, z_post, self.v_max)
            qdot = self._limit_guard(q, qdot)
            terms.update(beta_posture=beta)
        else:
            qdot, s_v = qdot_task + z_body + z_jog + z_post, 1.0
        terms["joint_scale"] = s_v
        return qdot, terms

    def _teleop_pdot(self, tele: TeleopCommand, fr: Any, J_G: np.ndarray,
                     N: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """(pdot_G (3,) m/s in place of (3), z_jog (dof,) the jog's null-space motion, released) of an operator's
        command.

        A twist: its linear part bounded by pdot_max (7). A jog that can hold the TCP (controller.teleop.
        jog_in_null_space on the exact projector N): the hold's attraction back to where the jog began (the
        linearisation's drift) and the jog in the null space; one that cannot (released): the joint's own TCP
        velocity J_G e_j v (the caller adds what the task's inverse leaves of e_j v: the joint alone)."""
        g = self.g
        if not tele.is_jog:
            return bound_velocity(tele.linear_m_s, g.pdot_max_m_s), np.zeros(self.kin.dof), False
        j, v = int(tele.joint), tele.jog_rad_s
        # (hysteresis: a held jog lets go only at half the threshold, not chattering where N_jj crosses it)
        z = jog_in_null_space(N, j, v, g.jog_hold_min * (0.5 if self._hold_p is not None else 1.0))
        tele.angular_rad_s = None  # a held jog holds the orientation too
        if z is not None:
            if self._hold_p is None:
                self._hold_p = fr.p_tcp.copy()
            return attraction(fr.p_tcp, self._hold_p, g.k_v, g.pdot_max_m_s), z, False
        self._hold_p = None
        if self.task_rows == 6:  # released: the orientation follows the joint as well
            tele.angular_rad_s = fr.angular_jacobian()[:, j] * v
        return J_G[:, j] * v, np.zeros(self.kin.dof), True

    # ------------------------------------------------------------ pieces
    def influence_m(self, a: str, b: str) -> float:
        """The influence distance of pair (a, b), metres (pair_influence_m): the distance a clear pair
        must be proven beyond (controller.trust)."""
        return pair_influence_m(self.g, self.kin.links, a, b)

    def _canonical(self, v: PairView) -> PairView:
        """The pair in the order the law reads it (a pair is unordered; side a tells an end-effector
        pair (6) from a body pair (11)): an end-effector link against something the joints cannot
        move (a world cloud, the base) is an end-effector pair, the end-effector link first; against
        a link the joints move, a body pair (its null-space term moves the other link), that link
        first. The generated self pairs name the end-effector link second, so (link_0, tool) would
        otherwise push the tool only through the null space, which cannot move it."""
        swap = self._swap_of.get(v.key)
        if swap is None:  # a property of the names alone: decided once per pair
            a_ee, b_ee = v.a in self.ee_links, v.b in self.ee_links
            swap = a_ee != b_ee and a_ee != (not self._moved_by_joints(v.b if a_ee else v.a))
            self._swap_of[v.key] = swap
        if not swap:
            return v
        return PairView.of(v.b, v.a, v.distance_m, v.point_b, v.point_a, None if v.n is None else -v.n, v.margin_m,
                        v.obstacle_speed_m_s)

    def _moved_by_joints(self, name: str) -> bool:
        """True for a link of the robot that a controlled joint moves; False for a world cloud and a
        link no joint moves (a URDF arm's base). A model without joint chains (the crane's DH
        model): False, so that every pair of its grabber is an end-effector pair, as the paper's
        law reads the grabber's pairs with the column and the boom."""
        if name not in self.kin.links:
            return False
        chain_of = getattr(self.kin, "chain_of", None)
        return False if chain_of is None else len(chain_of(name)[0]) > 0

    def _near_pairs(self, views: Sequence[PairView], fr: Any, avoid: bool) -> list[_Pair]:
        """The pairs with a finite distance, each with its direction, distance gradient and
        safety distance. At contact (distance 0, no direction in the answer) the pair's last
        direction is used; a contact first seen without one is a protective stop."""
        live = set()
        kept: list[tuple[PairView, np.ndarray]] = []
        for v in views:
            live.add(v.key)
            if v.clear:
                continue
            n = v.n if v.n is not None else self._last_n.get(v.key)
            if n is None:
                if not avoid:
                    continue
                raise UntrustedDistance(f"pair ({v.a}, {v.b}): contact (distance 0) first seen with no direction: "
                                        "no known way out")
            self._last_n[v.key] = n
            kept.append((v, n))
        for key in [k for k in self._last_n if k not in live]:
            del self._last_n[key]
        if not kept:
            return []
        # every near pair's relative point Jacobian in one call (controller.robot.relative_jacobians)
        J_rel = relative_jacobians(fr, self.kin.links, [(v.a, v.b, v.point_a, v.point_b) for v, _ in kept])
        ns = np.array([n for _, n in kept])
        grads = np.einsum("ki,kid->kd", ns, J_rel)
        v_rel = J_rel @ self._qdot_prev  # (K, 3)
        v_n = np.einsum("ki,ki->k", ns, v_rel)
        slide = np.sqrt(np.maximum(0.0, np.einsum("ki,ki->k", v_rel, v_rel) - v_n * v_n))
        out = []
        for i, (v, n) in enumerate(kept):
            safe = v.margin_m if self.features.pair_margins else self.g.safety_m
            out.append(_Pair(v, n, J_rel[i], grads[i], safe, self.influence_m(v.a, v.b), max(0.0, -float(v_n[i])),
                             float(slide[i])))
        return out

    def _repulsion(self, near: Sequence[_Pair], pdot_G: np.ndarray, p: np.ndarray, dt: float,
                   *, filter_only: bool) -> tuple[np.ndarray, np.ndarray, list]:
        """(4)-(5) per pair, filtered; sliding of the attraction. Returns (pdot_G after sliding,
        end-effector pairs and body pairs, each [(pair, filtered pdot_Oi)]). filter_only (cbf):
        the sliding only, no repulsion (the QP keeps the distances)."""
        g, F = self.g, self.features
        alpha = dt / (g.filter_tau_s + dt) if F.filter else 1.0
        ee: list = []
        body: list = []
        seen = set()
        for c in near:
            key, rho = c.view.key, c.view.distance_m
            seen.add(key)
            is_ee = c.view.a in self.ee_links
            if is_ee and F.sliding:
                # a pair of a shorter influence distance (a self pair) slides within it only
                start = g.slide_start_m if c.rho_0_m == g.rho_0_m else min(g.slide_start_m, c.rho_0_m)
                pdot_G = self._slide(key, pdot_G, c.n, rho, p, start)
            if filter_only:
                continue
            safe = c.safe_m if F.pair_margins else g.safety_m
            rho = rho - self._lead_m(c)  # a moving obstacle repels from where it will be
            v = repulsion(rho, c.n, g.eta_at(safe, not is_ee, c.rho_0_m), c.rho_0_m, g.rho_min_m)  # (5)
            vf = self._filt.get(key)
            vf = v * alpha if vf is None else vf + alpha * (v - vf)
            self._filt[key] = vf
            if float(vf @ vf) > 0.0:
                (ee if is_ee else body).append((c, vf))
        for key in [k for k in self._filt if k not in seen]:
            del self._filt[key]  # clear or gone: its filter starts from zero next time
        return pdot_G, ee, body

    def _ee_term(self, ee: Sequence[tuple[_Pair, np.ndarray]], Jd: np.ndarray, pdot_G: np.ndarray) -> np.ndarray:
        """(6), the end-effector pairs' repulsion added to the TCP velocity.

        Paper: sum_i pdot_Oi. exact: the pair's point is not the TCP (the grabber
        hangs 0.5 m below it and turns with the slew), so each pair gets the TCP
        velocity u_i = r_i w_i / |w_i|^2 along w_i = Jd^T g_i, the TCP direction that
        grows its distance fastest: its distance rate through the task is exactly
        r_i = |pdot_Oi| (receding: less what the attraction already gives).
        """
        out = np.zeros(3)
        if not self.features.exact:
            for _, vf in ee:
                out += vf
            return out
        for c, vf in ee:
            w = Jd.T @ c.grad
            ww = float(w @ w)
            if ww < 1e-12:
                continue  # the task cannot move this point away (left to the budget and the stall logic)
            r = _norm(vf)
            if self.features.receding:
                r = max(0.0, r - max(0.0, float(w @ pdot_G)))
            out += (r / ww) * w
        return out

    def _body_term(self, body: Sequence[tuple[_Pair, np.ndarray]], fr: Any, N: np.ndarray,
                   qdot_task: np.ndarray) -> np.ndarray:
        """(11), the body points' repulsion in the null space of the TCP task.

        exact: z = A~+ r with rows A_i = g_i^T N (the pair's distance rate
        through null-space motion) and r_i = |pdot_Oi| (receding: less what the task
        motion already gives). z lies in range(N), so J_G z = 0, and r^T A z >= 0:
        the term never shortens the pairs' distances as a whole, nor a lone pair's
        (a damped least-squares solution never opposes its right-hand side).
        Paper: sum_i N J~+_Oi pdot_Oi, which may (N J~+_O is not PSD through J_O).
        """
        dof = self.kin.dof
        if not body:
            return np.zeros(dof)
        g = self.g
        if not self.features.exact:
            z = np.zeros(dof)
            for c, vf in body:  # J_O: point a's Jacobian, relative to point b's for a pair of two links
                z += N @ (damped_pinv(c.J_rel, g.lambda_max_m, g.eps_m) @ vf)  # (11)
            return z
        A = np.array([c.grad @ N for c, _ in body])
        r = np.array([_norm(vf) for _, vf in body])
        if self.features.receding:
            r = np.maximum(0.0, r - np.maximum(0.0, np.array([float(c.grad @ qdot_task) for c, _ in body])))
        return damped_lstsq(A, r, g.lambda_max_m, g.eps_m)

    def _body_in_cone(self, body: Sequence[tuple[_Pair, np.ndarray]], N: np.ndarray, qdot_task: np.ndarray,
                      basis: np.ndarray, held: Sequence[np.ndarray]) -> np.ndarray:
        """The body term (11, exact) solved inside the null-space cone under which no near pair closes
        (controller.nullspace.rates_within_cone)."""
        g = self.g
        A = np.array([c.grad @ N for c, _ in body])
        r = np.array([_norm(vf) for _, vf in body])
        if self.features.receding:
            r = np.maximum(0.0, r - np.maximum(0.0, np.array([float(c.grad @ qdot_task) for c, _ in body])))
        # damped at least at eps_m (the singular value below which the task's inverse is damped): inside the
        # cone the directions left to push along are often the ones that move the rows little, and an
        # undamped term swings the links along them (on the arm's elbow run the TCP's path bent 5.0 mm off the
        # conventional one, 3.2 mm so)
        return rates_within_cone(A, r, basis, np.array(held), g.eps_m ** 2, self._solver)

    def _accel_limit(self, qdot: np.ndarray, J_G: np.ndarray, dt: float, terms: dict) -> np.ndarray:
        """The final command's change within |dq_j| <= a_max_j dt and |J_G dq| <= tcp_acc_max dt.

        The whole change by one factor s (its direction kept); then, where the joints have room left, more of
        its task part (dq - N dq; the null-space part N dq moves no TCP), up to all of it: a null-space term
        that jumps (a pair entering the cone of controller.nullspace) then does not drag the TCP off its
        path, and gets no less than s of its own change. Without the exact projector (paper mode): s alone."""
        dq = qdot - self._qdot_prev
        lim = self.g.tcp_acc_max_m_s2 * dt
        room = self.a_max * dt
        dp = _norm(J_G @ dq)
        s = min(common_scale(dq, room), lim / dp if dp > lim else 1.0)
        N = terms.get("N") if self.features.exact else None
        s_task = s
        if N is not None and s < 1.0:
            dq_null = N @ dq
            dq_task = dq - dq_null
            hi = min(1.0, lim / dp if dp > lim else 1.0)  # J_G dq_task = J_G dq
            base = s * dq_null
            for j in range(len(dq)):  # |s_task dq_task_j + base_j| <= room_j
                t = dq_task[j]
                if abs(t) > 1e-15:
                    hi = min(hi, (room[j] - base[j] * np.sign(t)) / abs(t))
            if hi > s:
                s_task = hi
                terms.update(acc_scale=s, acc_task_scale=s_task)
                return self._qdot_prev + s_task * dq_task + base
        terms.update(acc_scale=s, acc_task_scale=s_task)
        return self._qdot_prev + s * dq

    def _brake_bounds(self, J_G: np.ndarray, dt: float) -> tuple[float, float]:
        """(T_lo, T_hi) s: the stop time of any command within this step's acceleration limits."""
        return brake_time_bounds_s(self._qdot_prev, self.a_max, dt, J_G, self._a_tcp, self.g.tcp_acc_max_m_s2)

    def _lead_m(self, c: _Pair) -> float:
        """How much nearer a moving obstacle counts (m): what it closes during the latency and while the robot
        speeds up to recede as fast, v tau + v^2 / (2 a) (0 for a static one). Taken off the distance the
        repulsion and the barrier see, so the retreat starts while the acceleration limits can still give it."""
        v = c.view.obstacle_speed_m_s
        return v * self.g.latency_s + v * v / (2.0 * self._a_tcp) if v > 0.0 else 0.0

    def _budget_row(self, c: _Pair, T_lo: float, T_hi: float) -> float:
        """r (m/s): the budget's row g . qdot >= r of pair c (controller.budget). Its hold-off distance from a
        moving obstacle (receding at the obstacle's speed v, the stop's T = v / a: v^2 / (2 a)) lies within
        the repulsion's and the barrier's, which count the obstacle nearer by its lead (``_lead_m``)."""
        return required_rate_m_s(c.view.distance_m, c.safe_m, c.view.obstacle_speed_m_s, self.g.latency_s, T_lo, T_hi)

    def _stop_ok(self, qdot: np.ndarray, J_G: np.ndarray, near: Sequence[_Pair]) -> bool:
        """The budget itself at ``qdot``: a stop started now ends beyond every pair's safety distance, for the
        closest points' sliding speed too (``_sliding``). Every pair at once (``_NearStack``)."""
        return bool(self._stops_ok(np.asarray(qdot, dtype=float)[None, :], J_G, near)[0])

    def _stops_ok(self, X: np.ndarray, J_G: np.ndarray, near: Sequence[_Pair]) -> np.ndarray:
        """(m,) bool: ``_stop_ok`` of each of m commands X (m, dof), in one pass (the braking search's candidates).
        T per command as controller.stopping.brake_time_s (the slowest joint's ramp, the TCP's deceleration)."""
        if not near:
            return np.ones(len(X), dtype=bool)
        st = self._stack(near)
        T = np.max(np.abs(X) / self.a_max, axis=1)
        if self._a_tcp is not None:
            T = np.maximum(T, np.linalg.norm(X @ J_G.T, axis=1) / self._a_tcp)
        tau = self.g.latency_s
        closing = closing_while_stopping_m(X @ st.grads.T, st.v_obs, tau, T[:, None]) > st.H  # (m, K)
        sliding = closing_while_stopping_m(-st.sliding_many(X), 0.0, tau, T[:, None]) > st.H
        return ~np.any(closing | sliding, axis=1)

    def _stack(self, near: Sequence[_Pair]) -> "_NearStack":
        """The near pairs' arrays, built once per step (the list ``near`` is the step's own)."""
        cached = self._stack_of
        if cached is not None and cached[0] is near:
            return cached[1]
        st = _NearStack(near)
        self._stack_of = (near, st)
        return st

    @staticmethod
    def _sliding(c: _Pair, qdot: np.ndarray) -> float:
        """The speed (m/s) the pair's closest points slide across its direction under qdot. The budget counts
        it as closing too: at an edge or a corner the closest pair switches, and sliding becomes closing
        (a grabber passing the top edge of a box it slid up). Inside its safety distance, only what it slides
        beyond what it recedes: a pair there may always move out, sliding no faster than it recedes."""
        v = c.J_rel @ qdot
        v_n = float(c.n @ v)
        slide = _norm(v - v_n * c.n)
        return slide if c.view.distance_m > c.safe_m else max(0.0, slide - max(0.0, v_n))

    def _box(self, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(lb, ub) (dof,): joint speeds, slowing to zero within limit_margin of a position limit, and the
        acceleration box around the previous command (which it always holds)."""
        m = self.g.limit_margin * (self.upper - self.lower)
        ub = self.v_max * np.clip((self.upper - q) / m, 0.0, 1.0)
        lb = -self.v_max * np.clip((q - self.lower) / m, 0.0, 1.0)
        reach = self.a_max * dt
        lo, hi = np.maximum(lb, self._qdot_prev - reach), np.minimum(ub, self._qdot_prev + reach)
        # a joint closing on its limit faster than the box allows: at most as fast as before (the limits
        # hold, and the previous command stays a choice: the retreat's programme is always feasible)
        prev = self._qdot_prev
        return np.minimum(lo, prev), np.maximum(hi, prev)

    def _budgeted(self, qdot: np.ndarray, J_G: np.ndarray, q: np.ndarray, near: Sequence[_Pair], dt: float,
                  terms: dict) -> tuple[np.ndarray, float, int | None]:
        """The budget on the final command, within the acceleration limits (controller.budget): the command
        scaled by one factor; when that leaves the limits, the blend of the hardest braking the limits allow
        (controller.stopping's ramp) and the command; when that cannot meet the rows either (a moving obstacle
        to recede from), the command within the limits closest to meeting them (controller.evade). Returns
        (qdot, scale, the index of the pair the retreat meets worst, or None when every row is met)."""
        T_lo, T_hi = self._brake_bounds(J_G, dt)
        grads = np.array([c.grad for c in near])
        req = np.array([self._budget_row(c, T_lo, T_hi) for c in near])
        s_b, which = budget_scale(qdot, grads, req)
        slides = self._stack(near).sliding(qdot)
        for i, (slide, r) in enumerate(zip(slides.tolist(), req.tolist())):  # sliding counts as closing too
            if s_b == s_b and r <= 0.0 and slide * s_b > -r:
                s_b, which = -r / slide, i
        terms.update(budget_scale=s_b, budget_pair=near[which].view.key if which >= 0 else None)
        lim = self.g.tcp_acc_max_m_s2 * dt
        limits = self.features.limits
        if s_b == s_b:  # not NaN
            x = s_b * qdot
            dq = x - self._qdot_prev
            if (s_b == 1.0 or not limits or (np.all(np.abs(dq) <= self.a_max * dt + 1e-12)
                                             and _norm(J_G @ dq) <= lim + 1e-12)) \
                    and self._stop_ok(x, J_G, near):
                return x, s_b, None
        if not limits:  # an ablation without the limits: the retreat within the joint speeds only
            ev = retreat(grads, req, -self.v_max, self.v_max, qdot, solver=self._solver)
            if ev.qdot is None:
                raise NoSafeCommand("the retreat's programme failed")
            return ev.qdot, 1.0, (ev.worst if ev.slack_m_s < -1e-9 else None)
        # the hardest braking the limits allow keeps the budget when the last command did (the rows are
        # conservative in the stop time: the check is the budget itself), and so does part of the way to qdot
        ramp = stop_ramp(self._qdot_prev, self.a_max, dt, J_G, self._a_tcp)
        if self._stop_ok(ramp, J_G, near):
            lam = _segment_max(ramp, qdot, grads, req) or 0.0
            hi, step = 1.0, qdot - ramp
            for _ in range(BRAKE_SEARCH_ROUNDS):  # the budget itself on a grid above what the rows give, refined
                grid = lam + (hi - lam) * np.arange(1, BRAKE_SEARCH_POINTS + 1) / BRAKE_SEARCH_POINTS
                ok = self._stops_ok(ramp + grid[:, None] * step, J_G, near)
                first_bad = int(np.argmin(ok)) if not ok.all() else len(grid)
                if first_bad == len(grid):
                    lam = hi = float(grid[-1])
                    break
                lam, hi = (float(grid[first_bad - 1]) if first_bad else lam), float(grid[first_bad])
            x = ramp + lam * step
            if self._stop_ok(x, J_G, near):
                terms["budget_braking"] = 1.0 - lam
                return x, min(1.0, _norm(x) / max(_norm(qdot), 1e-12)), None
        elif _segment_max(ramp, qdot, grads, req) is not None:  # only the sliding is over: brake as hard as allowed
            terms["budget_braking"] = 1.0
            return ramp, min(1.0, _norm(ramp) / max(_norm(qdot), 1e-12)), None
        lb, ub = self._box(q, dt)
        ev = retreat(grads, req, lb, ub, qdot, J_tcp=J_G, qdot_prev=self._qdot_prev, dp_max=lim, solver=self._solver)
        terms.update(retreat_slack_m_s=ev.slack_m_s, retreat_solve_s=ev.solve_s)
        if ev.qdot is None:
            raise NoSafeCommand("the retreat's programme failed")
        return ev.qdot, 1.0, (ev.worst if ev.slack_m_s < -1e-9 else None)

    def _filtered(self, qdot_nom: np.ndarray, v_task: np.ndarray, J_T: np.ndarray, J_G: np.ndarray, q: np.ndarray,
                  near: Sequence[_Pair], dt: float, terms: dict) -> tuple[np.ndarray, int | None]:
        """The cbf mode: the nominal command through the safety filter's QP; the retreat when it is infeasible.
        Returns (qdot, the index of the pair the retreat meets worst, or None)."""
        g = self.g
        T_lo, T_hi = self._brake_bounds(J_G, dt)
        req = []
        for c in near:
            # Reserves, from the command already in force (the valves and the driver lag it):
            # what the pair still closes during the latency; the closest points sliding along
            # each other: the server's closest pair then switches to another point pair, whose
            # distance may shrink faster than the one the gradient describes (discrete clouds, a
            # grabber turning with the slew); a moving obstacle's lead (_lead_m). All come off the
            # distance the barrier sees; when they exceed it, the pair must recede.
            v_obs = c.view.obstacle_speed_m_s
            h = (c.view.distance_m - self._lead_m(c) - c.safe_m - g.latency_s * c.closing_m_s
                 - g.cbf_slide_reserve_s * c.sliding_m_s)
            # the robust barrier d' = g.qdot - v_obs >= -gamma h, and the budget's row
            req.append(max(-g.cbf_gamma * h + v_obs, self._budget_row(c, T_lo, T_hi)))
        lb, ub = self._box(q, dt)
        grads = np.array([c.grad for c in near]).reshape(-1, self.kin.dof)
        res = self._filter.solve(J_T, v_task, qdot_nom, grads, np.array(req), lb, ub, qdot_prev=self._qdot_prev,
                                 dp_max=g.tcp_acc_max_m_s2 * dt, J_tcp=J_G, w_task=g.cbf_w_task, w_reg=g.cbf_w_reg)
        terms.update(filter_solve_s=res.solve_s, filter_active=res.active, filter_evading=res.evading,
                     filter_residual_m_s=res.residual_m_s, filter_slack_m_s=res.slack_m_s, qdot_nominal=qdot_nom,
                     filter_required_m_s=np.array(req))
        if res.qdot is None:
            raise NoSafeCommand("the safety filter's solver failed")
        return res.qdot, (res.worst if res.evading and res.worst >= 0 else None)

    def _slide(self, key: tuple[str, str], pdot_G: np.ndarray, n: np.ndarray, rho: float, p: np.ndarray,
               start_m: float) -> np.ndarray:
        """Turn the attraction's component into the obstacle sideways (sliding + vortex).

        h(rho) fades the term in from start_m (slide_start_m, or a self pair's shorter influence
        distance); the vortex direction is t = s (z x n), horizontal, with the sense s chosen once per approach (toward the goal side when the
        attraction has a tangential part, else toward the robot's vertical axis
        through its base: the slew axis, the free side for a crane) and kept until
        the pair leaves the activation range.
        """
        g = self.g
        h = activation(rho, min(g.slide_full_m, start_m), start_m)
        if h <= 0.0:
            self._sense.pop(key, None)
            return pdot_G
        into = -float(pdot_G @ n)
        if into <= 0.0:
            return pdot_G
        out = pdot_G + h * into * n  # sliding: drop the component into the obstacle
        if not g.vortex:
            return out
        t = np.array([-n[1], n[0], 0.0])  # z x n
        tn = _norm(t)
        if tn < 0.5:  # a floor or a top face: no sideways sense to pick (and none locked from noise)
            return out
        s = self._sense.get(key)
        if s is None:
            tu = t / tn
            a_t = pdot_G + into * n  # the attraction's tangential part
            r = p - self.base_world
            inward = -(r[0] * tu[0] + r[1] * tu[1]) / max(math.hypot(r[0], r[1]), 1e-9)
            score = float(a_t @ tu) / max(_norm(pdot_G), 1e-9) + 0.3 * inward
            s = 1.0 if score >= 0.0 else -1.0
            self._sense[key] = s
        return out + h * into * s * t  # |t| = horizontal part of n: fades for floors and tops

    def _limit_push(self, q: np.ndarray) -> np.ndarray:
        """Null-space push away from the joint limits: grows linearly to v_max * k_limit
        inside the outer limit_zone fraction of each joint's range."""
        g = self.g
        zone = g.limit_zone * (self.upper - self.lower)
        lo = np.clip((self.lower + zone - q) / zone, 0.0, 1.0)
        hi = np.clip((q - (self.upper - zone)) / zone, 0.0, 1.0)
        return g.k_limit * self.v_max * (lo - hi) * self.W

    def _limit_guard(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """Slow each joint linearly to zero within limit_margin of its range toward a limit."""
        span = self.upper - self.lower
        m = self.g.limit_margin * span
        room_up = np.clip((self.upper - q) / m, 0.0, 1.0)
        room_lo = np.clip((q - self.lower) / m, 0.0, 1.0)
        return np.where(qdot > 0.0, qdot * room_up, qdot * room_lo)

    def _state(self, pdot: np.ndarray, error: float, dt: float, p: np.ndarray) -> str:
        g = self.g
        speed = _norm(pdot)
        if self._via is not None and _norm(self._via - p) < 0.05:
            self._via = None  # via-point passed: on to the goal
            self._slow_s = 0.0
        if error < g.goal_tol_m and speed < g.reached_speed_m_s and (
                self.task_rows == 3 or self._rot_err < g.orientation_tol_rad):
            self._slow_s = 0.0
            return REACHED
        if self._stalled:
            return STALLED
        if speed < g.stall_speed_m_s and error > g.stall_error_m:
            self._slow_s += dt
            if self._slow_s >= g.stall_time_s:
                self._slow_s = 0.0
                self._stalls += 1
                if self._stalls == 1 and self.features.sliding and self.mode != MODE_CONVENTIONAL:
                    self._via = p + np.array([0.0, 0.0, g.via_rise_m])
                else:
                    self._stalled = True
                    return STALLED
        else:
            self._slow_s = 0.0
        return ESCAPING if self._via is not None else MOVING


def _norm(v: np.ndarray) -> float:
    """|v| of a vector, as np.linalg.norm computes it (sqrt of the dot product), without its dispatch."""
    return math.sqrt(float(v @ v))


def warm_solvers(dof: int) -> float:
    """Solve one tiny problem of each of the law's QP / LP solvers (the retreat LP, the body term's cone QP and
    its NNLS projection, the safety filter), so that their imports and first-call set-up (~15-25 ms for DAQP,
    ~240 ms for scipy.optimize's import) happen before the control loop starts, not in the first cycle that
    needs them: a cycle that long makes its command act on poses older than the budget covers (a protective
    stop). Returns the seconds spent."""
    import time

    from clearance.controller.safety_filter import SafetyFilter

    t0 = time.perf_counter()
    eye = np.eye(dof)
    g = eye[:1] + 0.1
    lb, ub = -np.ones(dof), np.ones(dof)
    retreat(g, np.array([0.1]), lb, ub, np.zeros(dof))
    rates_within_cone(eye[:1], np.array([0.1]), eye[:, : max(1, dof - 1)], g, 1e-3)
    keep_pairs_open(-np.ones(dof), eye, g)  # a wanted motion that closes the pair: the NNLS projection
    SafetyFilter().solve(eye[:1], np.array([0.1]), np.zeros(dof), g, np.array([0.0]), lb, ub)
    return time.perf_counter() - t0


def _segment_max(a: np.ndarray, b: np.ndarray, grads: np.ndarray, req: np.ndarray) -> float | None:
    """The largest lam in [0, 1] with g_i . (a + lam (b - a)) >= r_i for every row; None when a itself fails."""
    lam = 1.0
    for gi, ri in zip(grads, req):
        at_a, slope = float(gi @ a) - ri, float(gi @ (b - a))
        if at_a < -1e-12:
            return None
        if at_a + slope < 0.0:
            lam = min(lam, at_a / -slope)
    return max(0.0, lam)


# ------------------------------------------------------------------ helpers for set-up
def arm_gains(setup: Any, overrides: Mapping[str, Any] | None = None) -> Gains:
    """The law's Gains of a URDF arm's scene, checked (controller.arm_scene.ArmSetup: ``gains``, its
    ``[control.<robot>] gains`` table, then ``overrides``). InvalidInput naming the field: a field Gains
    has not, a bad value (rho_0_self_m), or a pair the scene has the server compute less far
    (``setup.pair_ranges``) than the law's influence distance for it (every answer would be a stop)."""
    w = f"control.{setup.robot}.gains"
    try:
        g = Gains(**{**setup.gains, **dict(overrides or {})})
    except TypeError as exc:  # a field Gains has not
        raise InvalidInput(f"{w}: {exc} (expected fields of controller.law.Gains)") from None
    except ValueError as exc:
        raise InvalidInput(f"{w}.{exc}") from None
    for (a, b), (r, where) in setup.pair_ranges.items():
        need = pair_influence_m(g, setup.kin.links, a, b)
        if not r >= need:
            which = "rho_0_m" if need == g.rho_0_m else "rho_0_self_m"
            raise InvalidInput(f"{where}: expected >= the law's influence distance {need} m ({w}.{which}) for pair "
                               f"({a}, {b}), got {r} (the server would not see that pair as far as the law must)")
    return g


def pair_influence_m(gains: Gains, links: Any, a: str, b: str) -> float:
    """The influence distance of pair (a, b), metres: ``gains.rho_0_self_m`` for a self pair (both
    sides in ``links``, the controlled robot's link names) when it is set, else ``gains.rho_0_m``."""
    r = gains.rho_0_self_m
    return gains.rho_0_m if r is None or a not in links or b not in links else r


def solve_tcp_ik(model: Any, p_world: Sequence[float], q_seed: Sequence[float], gains: Gains = Gains(),
                 *, tol_m: float = 1e-6, max_iter: int = 2000) -> np.ndarray:
    """q (dof,) with the TCP at ``p_world`` (3,), the redundancy resolved by the posture term.

    Runs the obstacle-free law as a kinematic loop from ``q_seed``; raises
    ValueError when it does not converge (unreachable target).
    """
    law = ControlLaw(model, gains)
    lo, hi = law.lower, law.upper
    q = np.clip(np.asarray(q_seed, dtype=float), lo, hi)
    target = np.asarray(p_world, dtype=float)
    dq_prev = None
    for _ in range(max_iter):
        fr = law.kin.frames(q)
        J = fr.tcp_jacobian()
        e = target - fr.p_tcp
        free = np.ones(law.kin.dof, dtype=bool)
        for _ in range(law.kin.dof):  # active set: joints at a limit pushed outward are locked
            Jf = J * free
            N = null_projector(Jf) * free[:, None] * free[None, :]
            dq = damped_pinv(Jf, 1e-3, 1e-2) @ (0.5 * e) + N @ (0.5 * law.W * (law.q_centre - q))
            out = ((q + dq > hi) | (q + dq < lo)) & free
            if not out.any():
                break
            free &= ~out
        q = np.clip(q + dq, lo, hi)
        if _norm(e) < tol_m and (dq_prev is not None and _norm(dq) < 1e-7):
            return q
        dq_prev = dq
    fr = law.kin.frames(q)
    err = _norm(target - fr.p_tcp)
    if err < 1e-4:
        return q
    raise ValueError(f"solve_tcp_ik: no configuration puts the TCP at {list(target)} (closest {err:.4f} m away)")
