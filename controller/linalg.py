"""Pseudo-inverses, the null-space projector and a damped least-squares solve; pure numpy.

control.md's pitfalls: the task uses Chiaverini's singular-value-damped inverse
J~+ (bounded near singularities); the projector N = I - J+ J is built from the
SVD-truncated (undamped) inverse, so it is a true projector (N N = N, J N = 0)
and secondary motion cannot leak into the task.
"""
from __future__ import annotations

import numpy as np


def damped_pinv(J: np.ndarray, lambda_max: float, eps: float) -> np.ndarray:
    """J~+ : (n, m) Chiaverini's singular-value-damped right pseudo-inverse of J (m, n).

    lambda^2 = (1 - (s_min/eps)^2) lambda_max^2 when s_min < eps, else 0 (then J~+ = J+).
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    return damped_from_svd(U, s, Vt, lambda_max, eps)


def damped_from_svd(U: np.ndarray, s: np.ndarray, Vt: np.ndarray, lambda_max: float, eps: float) -> np.ndarray:
    """J~+ from a thin SVD J = U diag(s) Vt (as damped_pinv)."""
    if not len(s):
        return np.zeros((Vt.shape[1], U.shape[0]))
    s_min = s[-1]
    lam2 = (1.0 - (s_min / eps) ** 2) * lambda_max ** 2 if s_min < eps else 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where(s * s + lam2 > 0.0, s / (s * s + lam2), 0.0)
    return (Vt.T * gain) @ U.T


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


def damped_lstsq(A: np.ndarray, r: np.ndarray, lambda_max: float, eps: float) -> np.ndarray:
    """x = A~+ r : (n,), the Chiaverini-damped least-squares solution of A x = r (A (m, n), r (m,)).

    A A~+ = U diag(s^2 / (s^2 + lambda^2)) U^T is positive semi-definite, so
    r^T A x >= 0: the solution never works against the requested rates as a whole
    (and for one row, a x has the sign of r).
    """
    if A.shape[0] == 0:
        return np.zeros(A.shape[1])
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    return damped_from_svd(U, s, Vt, lambda_max, eps) @ r


def scale_to_limits(qdot: np.ndarray, v_max: np.ndarray) -> tuple[np.ndarray, float]:
    """qdot scaled by one factor s = min(1, min_j v_max_j/|qdot_j|) (direction kept); returns (qdot, s)."""
    s = common_scale(qdot, v_max)
    return qdot * s, s


def common_scale(x: np.ndarray, bound: np.ndarray) -> float:
    """The largest s in [0, 1] with |s x_j| <= bound_j for every j."""
    a = np.abs(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(a > 0.0, bound / np.where(a > 0.0, a, 1.0), np.inf)
    return float(min(1.0, float(np.min(r)) if len(r) else 1.0))


def saturate_priority(base: np.ndarray, extra: np.ndarray, v_max: np.ndarray) -> tuple[np.ndarray, float, float]:
    """base + beta * extra within |qdot_j| <= v_max_j, giving way on ``extra`` first.

    beta is the largest value in [0, 1] keeping base + beta extra within the box;
    when base alone is outside, beta = 0 and base is scaled by one common factor
    (direction kept). Returns (qdot, beta, s_base).
    """
    s_base = common_scale(base, v_max)
    if s_base < 1.0:
        return base * s_base, 0.0, s_base
    beta = 1.0
    for j in range(len(base)):
        e = extra[j]
        if e == 0.0:
            continue
        room = (v_max[j] - base[j]) if e > 0.0 else (v_max[j] + base[j])
        beta = min(beta, max(0.0, room / abs(e)))
    return base + beta * extra, beta, 1.0


def rotation_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector (3,) of a rotation matrix R (3, 3): axis * angle, angle in [0, pi] (the log map).

    R = R_goal R^T gives the world-frame orientation error of the pose task.
    """
    R = np.asarray(R, dtype=float)
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    angle = float(np.arccos(c))
    if angle < 1e-6:
        return 0.5 * w  # sin(angle) ~ angle
    if np.pi - angle > 1e-4:
        return w * (angle / (2.0 * np.sin(angle)))
    # near pi: the axis from the symmetric part, R = 2 a a^T - I (its sign from w)
    B = (R + np.eye(3)) / 2.0
    k = int(np.argmax(np.diag(B)))
    a = B[:, k] / np.sqrt(max(B[k, k], 1e-12))
    if float(a @ w) < 0.0:
        a = -a
    return a * angle


def _ball_directions() -> np.ndarray:
    d = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)],
                 dtype=float)
    return d / np.linalg.norm(d, axis=1)[:, None]


#: The 26 unit directions of a cube's faces, edges and corners, and the cosine of the widest angle from any unit
#: vector to the nearest of them (27.6 deg; 0.88645 found by optimisation, rounded down).
BALL_DIRECTIONS = _ball_directions()
BALL_COS = 0.886


def ball_rows(J: np.ndarray, x0: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear rows G x <= h (G (26, n), h (26,)) inside the ball |J (x - x0)| <= radius (J (3, n)).

    n_k . J (x - x0) <= radius * BALL_COS for the 26 directions n_k: every x meeting them is within the
    ball (the nearest direction to J (x - x0) is within 27.6 deg of it), and every x within BALL_COS * radius
    meets them. A norm limit (the TCP's acceleration) as rows a QP can hold."""
    G = BALL_DIRECTIONS @ J
    return G, radius * BALL_COS + G @ x0
