"""Late distance answers: how far the robot can have moved since an answer's poses, and whether the answer still proves every pair safe.

A distance answer describes the robot at the joint state it was asked for
(q0, q̇0, stamped at t0). Acted on at t0 + age, each point of a link has moved
by at most

    delta_link(age) = sum_j travel_j L_j  +  s (Theta R + 2 D),    D = (delta1 + s Theta R) / (1 - 2 s)

- travel_j(age) = min(v_max_j age, |q̇0_j| age + a_max_j age² / 2): how far joint
  j can have gone, from its measured speed and its acceleration limit (the
  valve driver ramps at a_max; the speed never exceeds v_max);
- L_j, the lever arm of joint j on the link: |J_j(c)| + |omega_j| r, for the
  sphere (centre c, radius r) that holds every point of the link's cloud
  (the server reports it in ``objects``: CloudInfo.centre_local_m /
  radius_m), J_j(c) the point Jacobian column of its centre and omega_j the
  link's angular velocity per unit q̇_j;
- the second term bounds what the first order leaves out: along the way the
  lever arms change too, |J_j(q(t)) - J_j(q0)| <= Theta R + 2 D, with s the sum
  of the travels, Theta the sum of the revolute joints' travels (the most any
  joint axis can have turned), R the diameter of the robot's link spheres
  (they hold the joint origins too: each joint sits in the links it joins) and
  D the farthest any point of the robot moved, bounded by solving
  D <= delta1 + s (Theta R + 2 D) (delta1: the first-order term's largest value
  over the links; s < 1/2, i.e. short ages).

A pair's distance d (link a to an obstacle, or to link b of the same robot)
then is at least d - delta_a (- delta_b) - v_obs age now, v_obs the pair's
obstacle speed bound (``obstacle_speed_m_s``: what its other side may have
closed on its own since; 0 for static clouds). A late answer is used only when
that still exceeds the pair's safety distance for every pair (a clear pair:
its proven lower bound); the law then sees those reduced distances. Otherwise
the cycle is a protective stop, as before. Answers older than the budget's
latency allows (controller.budget.answer_age_bound_s) are never used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np

from clearance.controller.trust import PairView, SeenRange, UntrustedDistance, seen_range_of


@dataclass(frozen=True)
class LinkSphere:
    """A sphere in a link's frame holding every point of the link's cloud: centre (3,) m, radius m."""

    centre_local: np.ndarray
    radius_m: float


def joint_travel_bound(qdot0: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, age_s: float) -> np.ndarray:
    """(dof,) the most each joint can have moved in ``age_s`` from speed q̇0 (rad or m)."""
    w = np.abs(np.asarray(qdot0, dtype=float))
    return np.minimum(v_max * age_s, w * age_s + 0.5 * a_max * age_s * age_s)


class MotionBound:
    """delta_link(age) for the links of a robot (module docstring).

    kin : the robot (controller.robot.RobotKinematics). spheres : cloud / link
    name -> LinkSphere (the robot's link clouds; names are link names).
    revolute : (dof,) bool, True for revolute joints (None: the kinematics' ``revolute``, else its model's).
    """

    def __init__(self, kin: Any, spheres: Mapping[str, LinkSphere], revolute: Sequence[bool] | None = None) -> None:
        self.kin = kin
        self.spheres = {k: v for k, v in spheres.items() if k in kin.links}
        if revolute is None:  # the robot's own list (an arm's: controller.arm), else the crane model's
            revolute = getattr(kin, "revolute", None)
        if revolute is None:
            revolute = kin.model._c.revolute
        self.revolute = np.asarray(revolute, dtype=bool)
        self.v_max = np.asarray(kin.v_max, dtype=float)
        self.a_max = np.asarray(kin.a_max, dtype=float)
        # the spheres stacked (names in order, centres (L, 3) link frame, radii (L,)): one product per pose
        self._names = list(self.spheres)
        self._c_local = np.array([self.spheres[n].centre_local for n in self._names], dtype=float).reshape(-1, 3)
        self._r = np.array([self.spheres[n].radius_m for n in self._names], dtype=float)
        self._memo: list[tuple[bytes, tuple[np.ndarray, np.ndarray]]] = []
        self._levers: tuple[bytes, tuple[dict[str, np.ndarray], float]] | None = None

    def sphere_poses(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(R (L, 3, 3) T_world_link's rotations, c (L, 3) the spheres' centres, world frame, m) at joints q,
        the links in ``spheres`` order. The last few joint vectors are remembered: a cycle asks for the same q
        up to three times (the continuity check's two answers, the sides' check), the next cycle for its q again."""
        key = np.asarray(q, dtype=float).tobytes()
        for k, v in self._memo:
            if k == key:
                return v
        poses = self.kin.link_poses(q)
        if self._names:
            T = np.stack([poses[n] for n in self._names])
            R = T[:, :3, :3]
            c = np.einsum("lij,lj->li", R, self._c_local) + T[:, :3, 3]
        else:
            R, c = np.zeros((0, 3, 3)), np.zeros((0, 3))
        R.flags.writeable = c.flags.writeable = False  # shared by every caller of this q
        self._memo = [(key, (R, c))] + self._memo[:3]
        return R, c

    def levers(self, q0: Sequence[float]) -> tuple[dict[str, np.ndarray], float]:
        """Per link the lever arms L (dof,) at q0, and R, the diameter of the robot's link spheres (m). The last
        joint vector's are remembered (a late answer is proven for its age, then again for the command's)."""
        key = np.asarray(q0, dtype=float).tobytes()
        if self._levers is not None and self._levers[0] == key:
            return self._levers[1]
        out = self._levers_at(q0)
        self._levers = (key, out)
        return out

    def _levers_at(self, q0: Sequence[float]) -> tuple[dict[str, np.ndarray], float]:
        fr = self.kin.frames(q0)
        poses = self.kin.link_poses(q0)
        out: dict[str, np.ndarray] = {}
        centres = []
        for link, sp in self.spheres.items():
            T = poses[link]
            c = T[:3, :3] @ sp.centre_local + T[:3, 3]
            Jc = fr.point_jacobian(link, c)
            # the link is rigid: J(c + u) = J(c) + omega x u; two offsets give omega per column
            Jx = fr.point_jacobian(link, c + (1.0, 0.0, 0.0)) - Jc  # omega x e_x = (0, w_z, -w_y)
            Jy = fr.point_jacobian(link, c + (0.0, 1.0, 0.0)) - Jc  # omega x e_y = (-w_z, 0, w_x)
            omega = np.stack([Jy[2], -Jx[2], Jx[1]])
            out[link] = np.linalg.norm(Jc, axis=0) + np.linalg.norm(omega, axis=0) * sp.radius_m
            centres.append((c, sp.radius_m))
        if not centres:
            return out, 0.0
        C = np.array([c for c, _ in centres])
        r = np.array([r for _, r in centres])
        R = float((np.linalg.norm(C[:, None, :] - C[None, :, :], axis=2) + r[:, None] + r[None, :]).max())
        return out, R

    def displacement_m(self, q0: Sequence[float], q1: Sequence[float]) -> dict[str, float]:
        """Link name -> the farthest any of its points lies between the link posed at joints q0 and at q1 (m).

        Exact for a rigid link in its extent sphere (centre c, radius r; the link's pose (R, t)): a point
        u of the sphere moves by (R1 - R0) u + t1 - t0, at most |c1 - c0| + ||R1 - R0|| r, where
        ||R1 - R0|| = ||R1 R0^T - I|| = 2 sin(theta / 2), theta the angle of the relative rotation. It
        depends on the two poses alone: no joint speed, acceleration or path enters."""
        R0, c0 = self.sphere_poses(q0)
        R1, c1 = self.sphere_poses(q1)
        cos_t = (np.einsum("lij,lij->l", R1, R0) - 1.0) / 2.0  # trace(R1 R0^T) = sum of the elementwise product
        rot = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * np.minimum(1.0, cos_t)))  # 2 sin(theta/2) = sqrt(2 - 2 cos theta)
        moved = np.linalg.norm(c1 - c0, axis=1) + rot * self._r
        return dict(zip(self._names, moved.tolist()))

    def per_link(self, q0: Sequence[float], qdot0: Sequence[float], age_s: float) -> dict[str, float]:
        """Link name -> the farthest any of its points can have moved since (q0, q̇0), age_s later (m)."""
        travel = joint_travel_bound(np.asarray(qdot0, dtype=float), self.v_max, self.a_max, max(0.0, age_s))
        levers, R = self.levers(q0)
        first = {link: float(L @ travel) for link, L in levers.items()}
        d1 = max(first.values(), default=0.0)
        theta = float(travel[self.revolute].sum())
        s = float(travel.sum())
        if not s < 0.5:
            return {link: math.inf for link in first}  # far beyond any age the loop accepts: no bound
        D = (d1 + s * theta * R) / (1.0 - 2.0 * s)
        second = s * (theta * R + 2.0 * D)
        return {link: v + second for link, v in first.items()}


def obstacle_age_s(view: PairView, age_s: float) -> float:
    """How long the pair's obstacle can have been moving unseen by the command, s: the answer's age (``age_s``)
    and, for a cross pair, the age of the other robot's state it was posed at (PairView.obstacle_state_age_s)."""
    return max(0.0, age_s) + (view.obstacle_state_age_s or 0.0)


def reserve_m(view: PairView, moved: Mapping[str, float], age_s: float = 0.0) -> float:
    """How much a pair's distance may have shrunk in ``age_s``: the motion of its robot link(s) (``moved``),
    and the obstacle's at its speed bound since its state (``obstacle_age_s``)."""
    return moved.get(view.a, 0.0) + moved.get(view.b, 0.0) + view.obstacle_speed_m_s * obstacle_age_s(view, age_s)


def cross_views(views: Sequence[PairView], *, age_s: float, seen_range_m: SeenRange, what: str
                ) -> tuple[list[PairView], float]:
    """An on-time answer's pairs with each cross pair's distance reduced by how far the other robot can have
    moved since its state: obstacle_speed_m_s (state age + ``age_s``, the answer's age by the command). The robot's
    own links are where the answer posed them (on time); every other pair is as it came. A reduced pair inside its
    safety distance is the law's to recede from; a clear one stays clear when its proven range less the reduction
    is still beyond its safety distance, else UntrustedDistance (``what`` names the answer). Returns (the views in
    the answer's order, the largest reduction, m)."""
    out, worst = [], 0.0
    for v in views:
        if v.obstacle_state_age_s is None:
            out.append(v)
            continue
        r = v.obstacle_speed_m_s * obstacle_age_s(v, age_s)
        worst = max(worst, r)
        if math.isinf(v.distance_m):
            left = seen_range_of(seen_range_m, v.a, v.b) - r
            if not left > v.margin_m:
                raise UntrustedDistance(f"{what}: cross pair ({v.a}, {v.b}) clear, less {r:.3f} m the other robot "
                                        f"may have come since its state, is not beyond its safety distance "
                                        f"{v.margin_m:.3f} m")
            out.append(v)
        else:
            out.append(replace(v, distance_m=v.distance_m - r))
    return out, worst


def late_views(views: Sequence[PairView], moved: Mapping[str, float], *, links: Any, seen_range_m: SeenRange,
               what: str, age_s: float = 0.0) -> tuple[list[PairView], float]:
    """The pairs of a late answer, each distance reduced by what its link(s) may have moved
    since; UntrustedDistance (a protective stop) when a pair is then no longer proven beyond its
    safety distance, or a robot link of a pair (``links``: the robot's link names) has no
    known extent. A clear pair is proven beyond
    ``seen_range_m`` (controller.trust: one number, or per pair, the law's ``influence_m``) and stays clear. Returns (the views in the answer's
    order, the largest reserve taken, m). ``what`` names the answer in the message; ``age_s`` the answer's age
    (s), over which a pair's obstacle may have come on at its speed bound."""
    out = []
    worst = 0.0
    for v in views:
        unknown = [n for n in (v.a, v.b) if n in links and n not in moved]
        if unknown or not (v.a in links or v.b in links):
            raise UntrustedDistance(f"{what}: no extent known for {', '.join(unknown) or 'a robot link'} "
                                    f"of pair ({v.a}, {v.b})")
        r = reserve_m(v, moved, age_s)
        worst = max(worst, r)
        left = (seen_range_of(seen_range_m, v.a, v.b) if math.isinf(v.distance_m) else v.distance_m) - r
        if not left > v.margin_m:
            d = "clear" if math.isinf(v.distance_m) else f"at {v.distance_m:.3f} m"
            raise UntrustedDistance(f"{what}: pair ({v.a}, {v.b}) {d}, less {r:.3f} m it may have closed "
                                    f"since, is not beyond its safety distance {v.margin_m:.3f} m")
        out.append(v if math.isinf(v.distance_m) else replace(v, distance_m=left))
    return out, worst
