"""The shield's dense dual active-set QP solver on random problems of the shield's shape: feasible to 1e-9,
optimal by a KKT certificate (non-negative multipliers of the binding rows), the optimum OSQP finds, and
infeasibility proved where OSQP finds it too."""

import math

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from scipy.optimize import nnls
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idc_control import dense_qp

PROPS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _osqp(g, q, A, lo, hi):
    m = osqp.OSQP()
    m.setup(sp.csc_matrix(np.diag(g)), q, sp.csc_matrix(A), lo, hi, verbose=False, polishing=True, eps_abs=1e-8,
            eps_rel=1e-8, max_iter=100000)
    return m.solve(raise_error=False)


def _kkt_residual(g, q, A, lo, hi, x, tol=1e-8) -> float:
    """Smallest |g x + q - sum_i mu_i n_i| over multipliers mu >= 0 of the binding rows (n_i = a_i at a lower
    bound, -a_i at an upper one): 0 proves ``x`` optimal (the problem is convex)."""
    v = A @ x
    cols = [A[i] for i in range(len(lo)) if v[i] <= lo[i] + tol] + [-A[i] for i in range(len(hi)) if v[i] >= hi[i] - tol]
    grad = g * x + q
    if not cols:
        return float(np.abs(grad).max())
    return float(nnls(np.array(cols).T, grad)[1])


def _problem(seed: int, n: int, m: int, feasible: bool):
    """Box rows on every unknown, then ``m`` general rows (some one-sided, some free, some all zero) that a
    random point satisfies; an infeasible problem gets a row and its contradiction."""
    rng = np.random.default_rng(seed)
    g = rng.uniform(0.1, 20.0, n)
    q = rng.normal(0.0, 5.0, n)
    G = rng.normal(0.0, 1.0, (m, n)) * rng.uniform(0.01, 3.0, (m, 1))
    G[rng.random(m) < 0.1] = 0.0
    x_in = rng.uniform(-0.5, 0.5, n)
    v = G @ x_in
    lo = v - rng.exponential(0.3, m)
    hi = v + rng.exponential(0.3, m)
    lo[rng.random(m) < 0.5] = -math.inf
    hi[rng.random(m) < 0.6] = math.inf
    free = rng.random(m) < 0.1
    lo[free], hi[free] = -math.inf, math.inf
    A = np.vstack([np.eye(n), G])
    lo = np.concatenate([np.full(n, -1.0), lo])
    hi = np.concatenate([np.full(n, 1.0), hi])
    if not feasible:
        a = rng.normal(0.0, 1.0, n)
        A = np.vstack([A, a, -a])
        lo = np.concatenate([lo, [0.5 + rng.exponential(1.0)], [0.0]])
        hi = np.concatenate([hi, [math.inf, math.inf]])
    return g, q, A, lo, hi


def _solve(g, q, A, lo, hi):
    x = np.empty(len(q))
    status, changes = dense_qp.solve(g, q, A, lo, hi, x, 500)
    return status, x, changes


@PROPS
@given(st.integers(0, 2**31), st.integers(1, 12), st.integers(0, 80))
def test_dense_solution_is_the_optimum_osqp_finds(seed, n, m):
    g, q, A, lo, hi = _problem(seed, n, m, feasible=True)
    status, x, _ = _solve(g, q, A, lo, hi)
    assert status == dense_qp.SOLVED
    v = A @ x
    assert np.all(v >= lo - 1e-9) and np.all(v <= hi + 1e-9)
    assert _kkt_residual(g, q, A, lo, hi, x) < 1e-7
    ref = _osqp(g, q, A, lo, hi)
    if ref.info.status_val == osqp.SolverStatus.OSQP_SOLVED:  # strictly convex: one optimum
        np.testing.assert_allclose(x, ref.x, atol=1e-4)


@PROPS
@given(st.integers(0, 2**31), st.integers(1, 12), st.integers(0, 40))
def test_dense_solver_proves_infeasibility(seed, n, m):
    g, q, A, lo, hi = _problem(seed, n, m, feasible=False)
    status, _, _ = _solve(g, q, A, lo, hi)
    assert status == dense_qp.INFEASIBLE
    assert _osqp(g, q, A, lo, hi).info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE


def test_unconstrained_minimum_when_no_row_binds_and_a_zero_row_that_cannot_hold():
    g, q = np.array([2.0, 4.0]), np.array([-2.0, 4.0])
    A = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    status, x, changes = _solve(g, q, A, np.array([-5.0, -5.0, -1.0]), np.array([5.0, 5.0, math.inf]))
    assert status == dense_qp.SOLVED and changes == 0
    np.testing.assert_allclose(x, [1.0, -1.0])
    status, _, _ = _solve(g, q, A, np.array([-5.0, -5.0, 1.0]), np.array([5.0, 5.0, math.inf]))
    assert status == dense_qp.INFEASIBLE


def test_degenerate_rows_repeated_and_parallel():
    """The same row three times and a parallel one: the dependent normals must not break the factor."""
    g, q = np.ones(2), np.zeros(2)
    a = np.array([1.0, 1.0])
    A = np.vstack([np.eye(2), a, a, a, 2 * a])
    lo = np.array([-1.0, -1.0, 1.0, 1.0, 1.0, 2.0])
    hi = np.array([1.0, 1.0, math.inf, math.inf, math.inf, math.inf])
    status, x, _ = _solve(g, q, A, lo, hi)
    assert status == dense_qp.SOLVED
    np.testing.assert_allclose(x, [0.5, 0.5], atol=1e-12)


@pytest.mark.parametrize("limit", [1, 2])
def test_too_few_active_set_changes_is_reported_not_returned_as_solved(limit):
    g, q = np.ones(3), np.zeros(3)
    A = np.eye(3)
    lo, hi = np.array([1.0, 1.0, 1.0]), np.full(3, math.inf)  # needs three additions
    x = np.empty(3)
    status, changes = dense_qp.solve(g, q, A, lo, hi, x, limit)
    assert status == dense_qp.MAX_ITERATIONS and changes == limit
