"""controller.qp (the law's QPs straight to DAQP) against qpsolvers' DAQP and quadprog on random programmes:
the same minimiser when feasible, None when infeasible, with and without the box and the rows."""
from __future__ import annotations

import numpy as np
import qpsolvers

from clearance.controller.qp import solve_qp


def _problem(rng, n, m, feasible):
    L = rng.normal(size=(n, n))
    P = L @ L.T + 0.1 * np.eye(n)
    c = rng.normal(size=n)
    G = rng.normal(size=(m, n))
    x0 = rng.uniform(-0.5, 0.5, n)
    h = G @ x0 + rng.uniform(0.0, 1.0, m)  # x0 meets every row
    lb, ub = -np.ones(n), np.ones(n)
    if not feasible:  # two rows no x meets: g . x <= -1 and g . x >= 1
        g = rng.normal(size=n)
        G, h = np.vstack([G, g, -g]), np.r_[h, -1.0, -1.0]
    return P, c, G, h, lb, ub


def test_direct_daqp_equals_qpsolvers_on_random_programmes():
    rng = np.random.default_rng(3)
    found = refused = 0
    for i in range(300):
        n, m = int(rng.integers(2, 12)), int(rng.integers(0, 20))
        feasible = i % 5 != 0
        P, c, G, h, lb, ub = _problem(rng, n, m, feasible)
        box = i % 3 != 0
        args = (P, c, G if len(h) else None, h if len(h) else None)
        kw = {"lb": lb, "ub": ub} if box else {}
        got = solve_qp(*args, **kw)
        want = qpsolvers.solve_qp(*args, solver="daqp", **kw)
        ref = qpsolvers.solve_qp(*args, solver="quadprog", **kw)
        assert (got is None) == (want is None) == (ref is None), i
        if got is None:
            refused += 1
            continue
        found += 1
        np.testing.assert_allclose(got, want, atol=1e-9)
        np.testing.assert_allclose(got, ref, atol=1e-6)
    assert found > 150 and refused > 30


def test_another_backend_goes_through_qpsolvers():
    rng = np.random.default_rng(4)
    P, c, G, h, lb, ub = _problem(rng, 5, 6, True)
    np.testing.assert_allclose(solve_qp(P, c, G, h, lb, ub, solver="quadprog"),
                               qpsolvers.solve_qp(P, c, G, h, lb=lb, ub=ub, solver="quadprog"), atol=1e-12)
