"""The paper's potential-field pieces, eqs. (3)-(7), and the smooth activation gain; pure numpy.

All vectors are world-frame, metres and m/s. n is a pair's unit direction from
the obstacle point to the robot point (the server's ``direction_world``).
"""
from __future__ import annotations

import math

import numpy as np


def attraction(p_world: np.ndarray, p_goal_world: np.ndarray, k_v: float, cap_m_s: float = math.inf) -> np.ndarray:
    """(3): pdot_G = k_v (p_d - p), (3,) m/s; its magnitude capped at ``cap_m_s``."""
    v = k_v * (np.asarray(p_goal_world, dtype=float) - np.asarray(p_world, dtype=float))
    n = float(np.linalg.norm(v))
    return v * (cap_m_s / n) if n > cap_m_s else v


def khatib_magnitude(rho_m: float, eta: float, rho_0_m: float, rho_min_m: float = 0.0) -> float:
    """|pdot_O| of (5): eta (1/rho - 1/rho_0) / rho^2 for rho <= rho_0, else 0 (m/s).

    rho is clamped to ``rho_min_m`` from below (contact gives a finite value).
    Non-increasing in rho, 0 at and beyond rho_0. NaN is not "clear": it raises
    (the law never sees one: controller.trust refuses it first).
    """
    if math.isnan(rho_m):
        raise ValueError("khatib_magnitude: rho is NaN (an untrusted distance is a protective stop, not clear)")
    if not rho_m <= rho_0_m:  # inf: clear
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
    """The eta (m^4/s) for which (5) has magnitude ``pdot_m_s`` at distance ``rho_m`` (< rho_0)."""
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
