"""The paper's avoidance law (eqs. 3-11) with control.md's pitfalls handled; pure numpy, no Zenoh.

One control step (``ControlLaw.step``), all vectors in the world frame, metres:

1. attraction pdot_G = k_v (p_d - p), its magnitude capped at pdot_max       (3)
2. per end-effector (grabber) pair, Khatib's repulsion pdot_Oi from the pair's
   closest points, filtered per pair (tau ~ 40 ms)                          (4-5)
3. tangential sliding and a vortex term: the attraction's component into an
   obstacle is turned sideways (smooth activation h(d)), so a wall across the
   line to the goal is gone around instead of stalling in front of it
4. pdot = pdot_G + sum pdot_Oi (6), bounded by pdot_max (7), and rate limited
   (TCP acceleration, grabber sway)
5. qdot = J~+_G pdot + N sum_i J~+_Oi pdot_Oi + N W k_p (q_c - q)            (8-11)
   with J~+ Chiaverini-damped and N = I - J+_G J_G from the SVD-truncated
   (undamped) pseudo-inverse, so body avoidance and the posture term do not
   move the TCP
6. uniform scaling to the joint velocity limits; a guard at the position limits.

Pairs whose ``a`` is the grabber are end-effector points (6); pairs whose ``a``
is a crane link are body points (11) with the point Jacobian of point_a on that
link. The conventional controller (MODE_CONVENTIONAL) is steps 1, 4, 5 without
the repulsion and null-space terms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from clearance.server.model.kinematics import CraneModel, frame_poses

MODE_AVOID = "avoid"
MODE_CONVENTIONAL = "conventional"

#: States a step reports (the same strings as clearance.proto.control).
IDLE, MOVING, REACHED, STALLED, ESCAPING = "idle", "moving", "reached", "stalled", "escaping"


@dataclass(frozen=True)
class Gains:
    """Tunables of the law, SI units in the names (1/s, m, m/s, s).

    k_v : attraction gain (3), 1/s. pdot_max_m_s : TCP speed bound (7); the
        attraction alone is capped at it too, so far from the goal it cannot
        overpower the repulsion.
    rho_0_m : influence distance of (4-5); must be <= the server's range.
    safety_m : eta is sized so that |pdot_O| = eta_gain * pdot_max at this
        distance (control.md: "size eta so that |pdot_O| equals pdot_max at
        the safety distance").
    rho_min_m : (5) is evaluated at max(rho, rho_min): finite at contact.
    filter_tau_s : first-order filter of every pdot_Oi.
    lambda_max_m, eps_m : Chiaverini damping of J~+ (lambda^2 = (1 - (s_min/eps)^2) lambda_max^2).
    svd_rel_tol : singular values below this times the largest are dropped in
        the projector's pseudo-inverse.
    k_posture : joint-centring gain in the null space, 1/s; posture_weights per
        joint (the slew has 0: the task fixes it); q_centre None = mid-range.
    tcp_acc_max_m_s2 : rate limit of the commanded TCP velocity.
    slide_full_m, slide_start_m : the sliding / vortex activation h(d) is 1
        below slide_full_m and fades to 0 at slide_start_m (cosine).
    goal_tol_m : REACHED below this goal error (and slow).
    stall_* : a stall is |pdot| < stall_speed while |e| > stall_error for stall_time.
    via_rise_m : on a stall the TCP is first sent this far up (a via-point;
        vertical is nearly always free for a crane); a second stall is reported.
    limit_margin : joints slow down within this fraction of their range of a limit.
    limit_zone, k_limit : within limit_zone (fraction of the range) of a limit a
        null-space term pushes the joint back, up to k_limit * v_max.
    """

    k_v: float = 0.8
    pdot_max_m_s: float = 0.3
    rho_0_m: float = 0.6
    safety_m: float = 0.10
    eta_gain: float = 1.0
    eta_body_gain: float = 1.0
    rho_min_m: float = 0.01
    filter_tau_s: float = 0.04
    lambda_max_m: float = 0.05
    eps_m: float = 0.08
    svd_rel_tol: float = 1e-6
    k_posture: float = 0.3
    posture_weights: tuple[float, ...] = (0.0, 1.0, 1.0, 1.0)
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

    @property
    def eta(self) -> float:
        """eta of the end-effector repulsion, m^4/s."""
        return self.eta_gain * eta_for(self.pdot_max_m_s, self.safety_m, self.rho_0_m)

    @property
    def eta_body(self) -> float:
        """eta of the body repulsion, m^4/s."""
        return self.eta_body_gain * eta_for(self.pdot_max_m_s, self.safety_m, self.rho_0_m)


# ------------------------------------------------------------------ the paper's pieces
def attraction(p_world: np.ndarray, p_goal_world: np.ndarray, k_v: float, cap_m_s: float = math.inf) -> np.ndarray:
    """(3): pdot_G = k_v (p_d - p), (3,) m/s; its magnitude capped at ``cap_m_s``."""
    v = k_v * (np.asarray(p_goal_world, dtype=float) - np.asarray(p_world, dtype=float))
    n = float(np.linalg.norm(v))
    return v * (cap_m_s / n) if n > cap_m_s else v


def khatib_magnitude(rho_m: float, eta: float, rho_0_m: float, rho_min_m: float = 0.0) -> float:
    """|pdot_O| of (5): eta (1/rho - 1/rho_0) / rho^2 for rho <= rho_0, else 0 (m/s).

    rho is clamped to ``rho_min_m`` from below (contact gives a finite value).
    """
    if not rho_m <= rho_0_m:  # also inf / NaN: clear
        return 0.0
    r = max(rho_m, rho_min_m)
    return eta * (1.0 / r - 1.0 / rho_0_m) / (r * r)


def repulsion(rho_m: float, n_world: np.ndarray, eta: float, rho_0_m: float, rho_min_m: float = 0.0) -> np.ndarray:
    """(5): pdot_Oi = eta (1/rho - 1/rho_0) (1/rho^2) n, (3,) m/s; n from obstacle to robot."""
    return khatib_magnitude(rho_m, eta, rho_0_m, rho_min_m) * np.asarray(n_world, dtype=float)


def potential(rho_m: float, eta: float, rho_0_m: float) -> float:
    """(4): U = 1/2 eta (1/rho - 1/rho_0)^2 for rho <= rho_0, else 0."""
    if not rho_m <= rho_0_m:
        return 0.0
    return 0.5 * eta * (1.0 / rho_m - 1.0 / rho_0_m) ** 2


def eta_for(pdot_m_s: float, rho_m: float, rho_0_m: float) -> float:
    """The eta (m^4/s) for which (5) has magnitude ``pdot_m_s`` at distance ``rho_m``."""
    return pdot_m_s * rho_m * rho_m / (1.0 / rho_m - 1.0 / rho_0_m)


def bound_velocity(pdot: np.ndarray, pdot_max: float) -> np.ndarray:
    """(7): scale ``pdot`` (3,) uniformly so that |pdot| <= pdot_max (direction kept)."""
    n = float(np.linalg.norm(pdot))
    return pdot * (pdot_max / n) if n > pdot_max else pdot


def activation(d_m: float, d_full_m: float, d_start_m: float) -> float:
    """Smooth gain h(d): 1 below d_full, 0.5 (1 + cos(pi (d - d_full)/(d_start - d_full))) up to d_start, 0 beyond."""
    if not d_m < d_start_m:
        return 0.0
    if d_m <= d_full_m:
        return 1.0
    return 0.5 * (1.0 + math.cos(math.pi * (d_m - d_full_m) / (d_start_m - d_full_m)))


def damped_pinv(J: np.ndarray, lambda_max: float, eps: float) -> np.ndarray:
    """J~+ : (n, m) Chiaverini's singular-value-damped right pseudo-inverse of J (m, n).

    lambda^2 = (1 - (s_min/eps)^2) lambda_max^2 when s_min < eps, else 0 (then J~+ = J+).
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    return _damped_from_svd(U, s, Vt, lambda_max, eps)


def _damped_from_svd(U: np.ndarray, s: np.ndarray, Vt: np.ndarray, lambda_max: float, eps: float) -> np.ndarray:
    s_min = s[-1]
    lam2 = (1.0 - (s_min / eps) ** 2) * lambda_max ** 2 if s_min < eps else 0.0
    return (Vt.T * (s / (s * s + lam2))) @ U.T


def truncated_pinv(J: np.ndarray, rel_tol: float = 1e-6) -> np.ndarray:
    """J+ : (n, m), the SVD pseudo-inverse with singular values below rel_tol * s_max dropped."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > rel_tol * (s[0] if len(s) else 0.0)
    return (Vt[keep].T / s[keep]) @ U[:, keep].T


def null_projector(J: np.ndarray, rel_tol: float = 1e-6) -> np.ndarray:
    """N = I - J+ J : (n, n), built from the truncated (undamped) pseudo-inverse.

    A projector (N N = N, J N = 0), unlike I - J~+ J with a damped J~+, which
    leaks secondary motion into the task (control.md).
    """
    _, s, Vt = np.linalg.svd(J, full_matrices=True)
    r = int(np.sum(s > rel_tol * (s[0] if len(s) else 0.0)))
    V = Vt[:r]
    return np.eye(J.shape[1]) - V.T @ V


def scale_to_limits(qdot: np.ndarray, v_max: np.ndarray) -> tuple[np.ndarray, float]:
    """qdot scaled by one factor s = min(1, min_j v_max_j/|qdot_j|) (direction kept); returns (qdot, s)."""
    a = np.abs(qdot)
    with np.errstate(divide="ignore"):
        s = float(min(1.0, np.min(np.where(a > 0.0, v_max / np.where(a > 0.0, a, 1.0), np.inf))))
    return qdot * s, s


# ------------------------------------------------------------------ Jacobians from one FK pass
class Frames:
    """One forward-kinematics pass and the Jacobians it gives (computed once per cycle).

    T : list of n + 1 (4, 4) T_world_<DH frame i>. Z, O : (3, n) joint axes
    z_{j} and origins o_{j} of frames 0..n-1, world frame.
    """

    __slots__ = ("model", "T", "Z", "O", "p_tcp", "_rev", "_pris")

    def __init__(self, model: CraneModel, q: Sequence[float]) -> None:
        self.model = model
        self.T = frame_poses(model, q)
        n = model.dof
        F = np.array(self.T[:n])  # (n, 4, 4)
        self.Z = F[:, :3, 2].T.copy()
        self.O = F[:, :3, 3].T.copy()
        self.p_tcp = self.T[-1][:3, 3].copy()
        rev = model._c.revolute
        self._rev = rev
        self._pris = ~rev

    def jacobian(self, point_world: np.ndarray, k: int) -> np.ndarray:
        """(3, dof) position Jacobian of a point fixed to DH frame k (columns j >= k zero)."""
        J = np.zeros((3, self.model.dof))
        Z, O = self.Z[:, :k], self.O[:, :k]
        r = point_world[:, None] - O
        cross = np.empty_like(r)
        cross[0] = Z[1] * r[2] - Z[2] * r[1]
        cross[1] = Z[2] * r[0] - Z[0] * r[2]
        cross[2] = Z[0] * r[1] - Z[1] * r[0]
        J[:, :k] = np.where(self._rev[:k], cross, Z)
        return J

    def tcp_jacobian(self) -> np.ndarray:
        return self.jacobian(self.p_tcp, self.model.dof)

    def link_point_jacobian(self, link: str, point_world: np.ndarray) -> np.ndarray:
        """As kinematics.point_jacobian (the grabber: J_TCP plus z0 x (c - p_TCP) in the yaw column)."""
        m = self.model
        if m.grabber is not None and link == m.grabber.name:
            J = self.jacobian(self.p_tcp, m.dof)
            r = point_world - self.p_tcp
            J[0, m.grabber.yaw_joint] -= r[1]
            J[1, m.grabber.yaw_joint] += r[0]
            return J
        return self.jacobian(point_world, m.link_frame(link))


# ------------------------------------------------------------------ the law
@dataclass
class LawOutput:
    """One step's result.

    qdot : (dof,) joint velocity command, rad/s / m/s. pdot : (3,) commanded TCP
    velocity (after (7) and the rate limit). p_tcp : (3,) world. error_m : |p_d - p|
    to the final goal. state : IDLE | MOVING | ESCAPING | REACHED | STALLED.
    d_min_m : smallest pair distance seen (inf: all clear). scale : the joint
    limit scale factor. terms : a few named intermediate vectors (for tests and plots).
    """

    qdot: np.ndarray
    pdot: np.ndarray
    p_tcp: np.ndarray
    error_m: float
    state: str
    d_min_m: float = math.inf
    scale: float = 1.0
    terms: dict = field(default_factory=dict)


class ControlLaw:
    """The stateful law: per-pair filters, vortex senses, TCP rate limit, stall detection.

    model : the crane. gains : Gains. grabber : the end-effector link name.
    """

    def __init__(self, model: CraneModel, gains: Gains = Gains(), *, grabber: str | None = None) -> None:
        self.model = model
        self.g = gains
        self.grabber = grabber or (model.grabber.name if model.grabber else "")
        self.v_max = model.v_max
        self.lower, self.upper = model.lower, model.upper
        qc = gains.q_centre if gains.q_centre is not None else (self.lower + self.upper) / 2.0
        self.q_centre = np.asarray(qc, dtype=float)
        self.W = np.asarray(gains.posture_weights, dtype=float)
        if self.W.shape != (model.dof,) or self.q_centre.shape != (model.dof,):
            raise ValueError(f"posture_weights and q_centre: expected {model.dof} values each")
        self.goal: np.ndarray | None = None
        self.mode = MODE_AVOID
        self.reset()

    # ------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget filters and the previous command (after a stop: restart from rest)."""
        self._filt: dict[tuple[str, str], np.ndarray] = {}
        self._last_n: dict[tuple[str, str], np.ndarray] = {}
        self._sense: dict[tuple[str, str], float] = {}
        self._pdot_prev = np.zeros(3)
        self._slow_s = 0.0

    def set_goal(self, p_goal_world: Sequence[float] | None, mode: str = MODE_AVOID) -> None:
        """A new TCP goal (3,) world frame, metres (None: hold still); resets the stall logic."""
        self.goal = None if p_goal_world is None else np.asarray(p_goal_world, dtype=float).copy()
        self.mode = mode
        self._via: np.ndarray | None = None
        self._stalls = 0
        self._slow_s = 0.0
        self._stalled = False

    # ------------------------------------------------------------ one step
    def step(self, q: np.ndarray, pairs: Sequence[Any], dt: float) -> LawOutput:
        """One control period: q (dof,) measured joints; pairs: the server's answer (objects
        with a, b, distance_m, point_a_world, direction_world); dt: the period, s."""
        g = self.g
        fr = Frames(self.model, q)
        p = fr.p_tcp
        J_G = fr.tcp_jacobian()
        dof = self.model.dof
        avoid = self.mode == MODE_AVOID
        d_min = min((pr.distance_m for pr in pairs), default=math.inf)

        if self.goal is None:
            self._pdot_prev = np.zeros(3)
            return LawOutput(np.zeros(dof), np.zeros(3), p, math.nan, IDLE, d_min)
        target = self._via if self._via is not None else self.goal
        error = float(np.linalg.norm(self.goal - p))

        # (3) attraction, capped
        pdot_G = attraction(p, target, g.k_v, g.pdot_max_m_s)
        ee_sum = np.zeros(3)
        body: list[tuple[str, np.ndarray, np.ndarray]] = []
        seen = set()
        if avoid:
            alpha = dt / (g.filter_tau_s + dt)
            for pr in pairs:
                key = (pr.a, pr.b)
                seen.add(key)
                rho = pr.distance_m
                active = rho <= g.rho_0_m
                n = self._direction(key, pr) if active else None
                if n is None:
                    v = np.zeros(3)
                    self._sense.pop(key, None)
                else:
                    v = repulsion(rho, n, g.eta if pr.a == self.grabber else g.eta_body, g.rho_0_m, g.rho_min_m)
                vf = self._filt.get(key)
                vf = v * alpha if vf is None else vf + alpha * (v - vf)  # (5), filtered
                self._filt[key] = vf
                if pr.a == self.grabber:
                    ee_sum += vf  # (6)
                    if n is not None:
                        pdot_G = self._slide(key, pdot_G, n, rho, p)
                elif n is not None or float(vf @ vf) > 1e-12:
                    point = np.asarray(pr.point_a_world, dtype=float)
                    if np.isfinite(point).all():
                        body.append((pr.a, point, vf))
            for key in list(self._filt):
                if key not in seen:
                    del self._filt[key]

        pdot = bound_velocity(pdot_G + ee_sum, g.pdot_max_m_s)  # (6), (7)
        dv = pdot - self._pdot_prev
        dv_max = g.tcp_acc_max_m_s2 * dt
        ndv = float(np.linalg.norm(dv))
        if ndv > dv_max:
            pdot = self._pdot_prev + dv * (dv_max / ndv)
        self._pdot_prev = pdot

        # (8)-(11): TCP task with the damped inverse, the rest in the exact null space
        U, s, Vt = np.linalg.svd(J_G, full_matrices=True)
        Jd = _damped_from_svd(U[:, :3], s, Vt[:3], g.lambda_max_m, g.eps_m)
        r = int(np.sum(s > g.svd_rel_tol * s[0]))
        N = np.eye(dof) - Vt[:r].T @ Vt[:r]
        qdot = Jd @ pdot
        z = np.zeros(dof)
        for link, point, vf in body:
            J_O = fr.link_point_jacobian(link, point)
            z += damped_pinv(J_O, g.lambda_max_m, g.eps_m) @ vf  # (11)
        if avoid:
            qa = np.asarray(q, dtype=float)
            z += g.k_posture * self.W * (self.q_centre - qa)
            z += self._limit_push(qa)
        qdot_task = qdot.copy()
        qdot = qdot + N @ z
        qdot = self._limit_guard(np.asarray(q, dtype=float), qdot)
        qdot, scale = scale_to_limits(qdot, self.v_max)

        state = self._state(pdot, error, dt, p)
        return LawOutput(qdot, pdot, p, error, state, d_min, scale,
                         {"pdot_G": pdot_G, "ee_sum": ee_sum, "N": N, "z": z, "qdot_task": qdot_task, "J_G": J_G})

    # ------------------------------------------------------------ pieces
    def _direction(self, key: tuple[str, str], pr: Any) -> np.ndarray | None:
        """The pair's unit direction (b to a); at contact (zeros) the last one seen."""
        n = np.asarray(pr.direction_world, dtype=float)
        nn = float(n @ n)
        if nn > 0.25 and math.isfinite(nn):
            n = n / math.sqrt(nn)
            self._last_n[key] = n
            return n
        return self._last_n.get(key)

    def _slide(self, key: tuple[str, str], pdot_G: np.ndarray, n: np.ndarray, rho: float, p: np.ndarray) -> np.ndarray:
        """Turn the attraction's component into the obstacle sideways (sliding + vortex).

        h(rho) fades the term in; the vortex direction is t = s (z x n), horizontal,
        with the sense s chosen once per approach (toward the goal side when the
        attraction has a tangential part, else toward the slew axis: the free
        side for a crane) and kept until the pair leaves the activation range.
        """
        g = self.g
        h = activation(rho, g.slide_full_m, g.slide_start_m)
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
        tn = float(np.linalg.norm(t))
        if tn < 0.5:  # a floor or a top face: no sideways sense to pick (and none locked from noise)
            return out
        s = self._sense.get(key)
        if s is None:
            tu = t / tn
            a_t = pdot_G + into * n  # the attraction's tangential part
            inward = -(p[0] * tu[0] + p[1] * tu[1]) / max(math.hypot(p[0], p[1]), 1e-9)
            score = float(a_t @ tu) / max(float(np.linalg.norm(pdot_G)), 1e-9) + 0.3 * inward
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
        speed = float(np.linalg.norm(pdot))
        if self._via is not None and float(np.linalg.norm(self._via - p)) < 0.05:
            self._via = None  # via-point passed: on to the goal
            self._slow_s = 0.0
        if error < g.goal_tol_m and speed < g.reached_speed_m_s:
            self._slow_s = 0.0
            return REACHED
        if self._stalled:
            return STALLED
        if speed < g.stall_speed_m_s and error > g.stall_error_m:
            self._slow_s += dt
            if self._slow_s >= g.stall_time_s:
                self._slow_s = 0.0
                self._stalls += 1
                if self._stalls == 1 and self.mode == MODE_AVOID:
                    self._via = p + np.array([0.0, 0.0, g.via_rise_m])
                else:
                    self._stalled = True
                    return STALLED
        else:
            self._slow_s = 0.0
        return ESCAPING if self._via is not None else MOVING

    @property
    def stalled(self) -> bool:
        return self._stalled


# ------------------------------------------------------------------ helpers for set-up
def solve_tcp_ik(model: CraneModel, p_world: Sequence[float], q_seed: Sequence[float], gains: Gains = Gains(),
                 *, tol_m: float = 1e-6, max_iter: int = 2000) -> np.ndarray:
    """q (dof,) with the TCP at ``p_world`` (3,), the redundancy resolved by the posture term.

    Runs the obstacle-free law as a kinematic loop from ``q_seed``; raises
    ValueError when it does not converge (unreachable target).
    """
    law = ControlLaw(model, gains)
    lo, hi = model.lower, model.upper
    q = np.clip(np.asarray(q_seed, dtype=float), lo, hi)
    target = np.asarray(p_world, dtype=float)
    dq_prev = None
    for _ in range(max_iter):
        fr = Frames(model, q)
        J = fr.tcp_jacobian()
        e = target - fr.p_tcp
        free = np.ones(model.dof, dtype=bool)
        for _ in range(model.dof):  # active set: joints at a limit pushed outward are locked
            Jf = J * free
            N = null_projector(Jf) * free[:, None] * free[None, :]
            dq = damped_pinv(Jf, 1e-3, 1e-2) @ (0.5 * e) + N @ (0.5 * law.W * (law.q_centre - q))
            out = ((q + dq > hi) | (q + dq < lo)) & free
            if not out.any():
                break
            free &= ~out
        q = np.clip(q + dq, lo, hi)
        if float(np.linalg.norm(e)) < tol_m and (dq_prev is not None and float(np.linalg.norm(dq)) < 1e-7):
            return q
        dq_prev = dq
    fr = Frames(model, q)
    err = float(np.linalg.norm(target - fr.p_tcp))
    if err < 1e-4:
        return q
    raise ValueError(f"solve_tcp_ik: no configuration puts the TCP at {list(target)} (closest {err:.4f} m away)")
