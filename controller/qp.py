"""The law's small QPs: min 1/2 x^T P x + c^T x s.t. G x <= h, lb <= x <= ub, through qpsolvers, or straight to DAQP.

qpsolvers wraps each call in a Problem, checks and converts it, and copies the bounds into DAQP's form: for the
law's problems (7-20 variables, a few dozen rows, solved in tens of microseconds) that wrapping costs as much as
the solve. For ``solver="daqp"`` the arrays go to ``daqp.solve`` directly, in the form qpsolvers would give it
(the box first, then the rows; -1e30 for "no lower bound"), and a solution counts only with a positive exit
flag, as qpsolvers decides; any other backend goes through qpsolvers as before.
"""
from __future__ import annotations

import numpy as np

_INF = 1e30


def solve_qp(P: np.ndarray, c: np.ndarray, G: np.ndarray | None, h: np.ndarray | None,
             lb: np.ndarray | None = None, ub: np.ndarray | None = None, *, solver: str = "daqp") -> np.ndarray | None:
    """x (n,) or None (infeasible, or the solver failed). P (n, n) symmetric, c (n,); G (m, n), h (m,) or None;
    lb, ub (n,) or None (both or neither for the DAQP path)."""
    if solver != "daqp":
        import qpsolvers

        return qpsolvers.solve_qp(P, c, G, h, lb=lb, ub=ub, solver=solver)
    from ctypes import c_int

    import daqp

    n = len(c)
    m = 0 if G is None else len(G)
    box = 0 if lb is None and ub is None else n
    upper = np.empty(box + m)
    lower = np.full(box + m, -_INF)
    if box:
        upper[:n] = _INF if ub is None else ub
        if lb is not None:
            lower[:n] = lb
    if m:
        upper[box:] = h
    A = np.ascontiguousarray(G, dtype=float) if m else np.zeros((0, n))
    x, _, exitflag, _ = daqp.solve(np.ascontiguousarray(P, dtype=float), np.ascontiguousarray(c, dtype=float), A,
                                   upper, lower, np.zeros(box + m, dtype=c_int))
    return np.asarray(x, dtype=float) if exitflag > 0 else None


def available(solver: str) -> bool:
    """Whether qpsolvers (hence this module) can use ``solver``."""
    import qpsolvers

    return solver in qpsolvers.available_solvers
