"""The sequential-LP phase's LP without the 2n distance rows (``_LinfRowsLP``), judged by scipy's
``linprog`` on the LP with them: the same optimal t, a feasible point, the same infeasibility, and the
root reached by Newton steps (a few HiGHS solves, not a bisection's thirty), also after rows are added
to a solved LP."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from wamival.dnntest.engines.lp import _LinfRowsLP


def _instance(seed: int, n: int, m: int):
    """Seed x0 and linearisation point x_lin in [0, 1] (some elements at the range's ends), rows
    ``a delta <= b`` over ``delta = x' - x_lin`` that a point within 0.04 of x0 meets and x0 violates."""
    rng = np.random.default_rng(seed)
    x0 = rng.random(n)
    x0[rng.random(n) < 0.2] = 0.0
    x0[rng.random(n) < 0.2] = 1.0
    x_lin = np.clip(x0 + rng.uniform(-0.05, 0.05, n), 0.0, 1.0)
    target = np.clip(x0 + 0.04 * rng.choice([-1.0, 1.0], n), 0.0, 1.0)
    a = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.7)
    a[:, 0] += 0.1  # no empty row
    a *= np.sign(a @ (x0 - target))[:, None]  # x0 on the wrong side of every row
    slack = rng.uniform(0.0, 0.5) * (a @ (x0 - target))
    return x0, x_lin, a, a @ (target - x_lin) + slack


def _with_distance_rows(x0, x_lin, a, b, eps):
    """min t over (delta, t) with the rows, |x_lin + delta - x0| <= t <= eps and x' in [0, 1]."""
    n = x0.size
    diff = x0 - x_lin
    eye = np.eye(n)
    rows = np.block([[eye, -np.ones((n, 1))], [-eye, -np.ones((n, 1))], [a, np.zeros((a.shape[0], 1))]])
    rhs = np.concatenate([diff, -diff, b])
    bounds = [(-xl, 1.0 - xl) for xl in x_lin] + [(0.0, eps)]
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    return linprog(cost, A_ub=rows, b_ub=rhs, bounds=bounds, method="highs")


def _parametric(x0, x_lin, a, b, eps):
    lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, x0 - x_lin, eps)
    lp.add_rows(sp.csr_matrix(a[:1]), b[:1])
    if a.shape[0] > 1:  # rows added after construction, as the cutting-plane rounds add them
        lp.add_rows(sp.csr_matrix(a[1:]), b[1:])
    status, z = lp.solve(60.0)
    return lp, status, z


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(("n", "m"), [(1, 1), (9, 2), (60, 5), (300, 12)])
def test_optimal_t_and_point_equal_the_lp_with_distance_rows(seed: int, n: int, m: int) -> None:
    x0, x_lin, a, b = _instance(seed, n, m)
    judge = _with_distance_rows(x0, x_lin, a, b, 1.0)
    assert judge.status == 0
    lp, status, z = _parametric(x0, x_lin, a, b, 1.0)
    assert status == "optimal"
    delta, t = z[:-1], z[-1]
    assert t == pytest.approx(judge.x[-1], abs=1e-8)
    # the point meets every constraint of the judge's LP
    assert np.all(a @ delta <= b + 1e-7)
    assert np.all(np.abs(x_lin + delta - x0) <= t + 1e-9)
    assert np.all((x_lin + delta >= -1e-9) & (x_lin + delta <= 1 + 1e-9))
    # Newton steps from below: a handful of solves (a bisection to this precision takes 30 or more)
    assert lp.runs <= 12


@pytest.mark.parametrize("seed", range(4))
def test_infeasible_within_epsilon_as_the_lp_with_distance_rows(seed: int) -> None:
    x0, x_lin, a, b = _instance(seed, 40, 3)
    t_star = _with_distance_rows(x0, x_lin, a, b, 1.0).x[-1]
    assert t_star > 1e-3
    judge = _with_distance_rows(x0, x_lin, a, b, 0.5 * t_star)
    assert judge.status == 2  # infeasible
    assert _parametric(x0, x_lin, a, b, 0.5 * t_star)[1] == "infeasible"
    # epsilon exactly the optimum is feasible
    status, z = _parametric(x0, x_lin, a, b, t_star)[1:]
    assert status == "optimal" and z[-1] == pytest.approx(t_star, abs=1e-8)


def test_rows_met_at_the_seed_and_no_rows_give_the_seed() -> None:
    rng = np.random.default_rng(0)
    x0 = rng.random(5)
    x_lin = np.clip(x0 + 0.03, 0, 1)
    for rows in (0, 1):
        lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, x0 - x_lin, 0.1)
        if rows:
            a = rng.normal(size=(1, 5))
            lp.add_rows(sp.csr_matrix(a), a @ (x0 - x_lin) + 0.5)  # slack at x0
        status, z = lp.solve(10.0)
        assert status == "optimal" and z[-1] == 0.0
        np.testing.assert_allclose(x_lin + z[:-1], x0, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_rows_added_after_a_solve_give_the_optimum_of_all_rows(seed: int) -> None:
    """The cutting-plane rounds add rows to a solved LP; the next solve starts from the last optimum."""
    x0, x_lin, a, b = _instance(seed, 80, 6)
    lp = _LinfRowsLP(0.0 - x0, 1.0 - x0, x0 - x_lin, 1.0)
    for rows in (slice(0, 3), slice(3, 6)):
        lp.add_rows(sp.csr_matrix(a[rows]), b[rows])
        status, z = lp.solve(60.0)
        upto = rows.stop
        judge = _with_distance_rows(x0, x_lin, a[:upto], b[:upto], 1.0)
        assert status == "optimal" and z[-1] == pytest.approx(judge.x[-1], abs=1e-8)
