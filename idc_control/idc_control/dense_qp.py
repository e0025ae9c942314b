"""Exact dense QP solver (Goldfarb-Idnani dual active set, numba) for the shield's small problems.

    minimise 1/2 x' diag(g) x + q' x   subject to   lo <= A x <= hi

with a positive diagonal Hessian ``g`` (n,), ``A`` (m, n) dense, infinite bounds for free sides (a row free
on both sides, or all zero and satisfied, is skipped). The shield's QP has n = 2 x steps = 10 unknowns and
~80 rows of which a few are active: an iterative first-order solver (OSQP: median 75, p99 550 iterations,
up to its limit of 4000 on the recorded states) spends milliseconds where the dual active-set method takes
a handful of steps, each a Gram-Schmidt factorization of at most n active normals, and finds the exact
optimum or proves infeasibility (a violated row whose normal lies in the span of the active ones, with no
active row to release).

Scaling ``z = sqrt(g) x`` makes the Hessian the identity, so the primal step is the new normal projected
onto the orthogonal complement of the active normals and the dual step solves with their triangular factor.
Reference: D. Goldfarb, A. Idnani, "A numerically stable dual method for solving strictly convex quadratic
programs", Math. Programming 27 (1983).
"""

from __future__ import annotations

import functools
import math

import numba as nb
import numpy as np

SOLVED, INFEASIBLE, MAX_ITERATIONS = 0, 1, 2
FEAS_TOL = 1e-9  # a row counts as satisfied within this [its own units]
DEP_TOL = 1e-10  # a normal counts as dependent on the active ones below this relative residual


@nb.njit(cache=True)
def _factor(normals, active, n_active, Q, R):
    """Q (n, q) orthonormal and R (q, q) upper triangular of the active normals (Gram-Schmidt, twice)."""
    n = normals.shape[1]
    for c in range(n_active):
        v = normals[active[c]]
        for i in range(n):
            Q[i, c] = v[i]
        for r in range(c):
            R[r, c] = 0.0
        for _ in range(2):  # re-orthogonalize once: "twice is enough"
            for r in range(c):
                h = 0.0
                for i in range(n):
                    h += Q[i, r] * Q[i, c]
                R[r, c] += h
                for i in range(n):
                    Q[i, c] -= h * Q[i, r]
        nrm = 0.0
        for i in range(n):
            nrm += Q[i, c] * Q[i, c]
        nrm = math.sqrt(nrm)
        R[c, c] = nrm
        for i in range(n):
            Q[i, c] /= nrm


@nb.njit(cache=True)
def _directions(normal, Q, R, n_active, d, r):
    """Primal direction ``d`` = ``normal`` less its projection on the active normals; dual direction ``r``
    (the active rows' multiplier change per unit step) from R r = Q' normal."""
    n = normal.shape[0]
    for i in range(n):
        d[i] = normal[i]
    for c in range(n_active):
        h = 0.0
        for i in range(n):
            h += Q[i, c] * normal[i]
        r[c] = h
    for _ in range(2):
        for c in range(n_active):
            h = 0.0
            for i in range(n):
                h += Q[i, c] * d[i]
            for i in range(n):
                d[i] -= h * Q[i, c]
    for c in range(n_active - 1, -1, -1):
        h = r[c]
        for j in range(c + 1, n_active):
            h -= R[c, j] * r[j]
        r[c] = h / R[c, c]


@nb.njit(cache=True)
def solve(g, q, A, lo, hi, x, max_iterations):
    """Minimize ``1/2 x' diag(g) x + q' x`` s.t. ``lo <= A x <= hi`` into ``x`` (n,); returns the status
    (:data:`SOLVED`, :data:`INFEASIBLE`, :data:`MAX_ITERATIONS`) and the number of active-set changes."""
    n, m = A.shape[1], A.shape[0]
    scale = np.empty(n)
    for i in range(n):
        scale[i] = 1.0 / math.sqrt(g[i])
    # inequality list: normals (in z) and bounds, n_j' z >= b_j
    normals = np.empty((2 * m, n))
    b = np.empty(2 * m)
    n_rows = 0
    for i in range(m):
        nrm = 0.0
        for j in range(n):
            nrm += A[i, j] * A[i, j]
        for side in range(2):
            bound = lo[i] if side == 0 else -hi[i]
            if not bound > -math.inf:
                continue
            if nrm == 0.0:
                if bound > FEAS_TOL:
                    return INFEASIBLE, 0
                continue
            sign = 1.0 if side == 0 else -1.0
            for j in range(n):
                normals[n_rows, j] = sign * A[i, j] * scale[j]
            b[n_rows] = bound
            n_rows += 1
    z = np.empty(n)
    for j in range(n):
        z[j] = -q[j] * scale[j]  # the unconstrained minimum
    active = np.empty(n, dtype=np.int64)
    is_active = np.zeros(n_rows, dtype=np.bool_)
    u = np.zeros(n + 1)  # multipliers of the active rows, then of the row being added
    Q = np.empty((n, n))
    R = np.empty((n, n))
    d = np.empty(n)
    r = np.empty(n)
    n_active = 0
    changes = 0
    status = MAX_ITERATIONS
    while changes < max_iterations:
        # most violated row (in distance: slack over the normal's length)
        p, worst = -1, -FEAS_TOL
        for j in range(n_rows):
            if is_active[j]:
                continue
            s = -b[j]
            nn = 0.0
            for i in range(n):
                s += normals[j, i] * z[i]
                nn += normals[j, i] * normals[j, i]
            s /= max(1.0, math.sqrt(nn))
            if s < worst:
                worst, p = s, j
        if p < 0:
            status = SOLVED
            break
        u_p = 0.0
        while changes < max_iterations:
            _directions(normals[p], Q, R, n_active, d, r)
            dd, dn, nn = 0.0, 0.0, 0.0
            for i in range(n):
                dd += d[i] * d[i]
                dn += d[i] * normals[p, i]
                nn += normals[p, i] * normals[p, i]
            t1, k = math.inf, -1  # dual step limit: the first active multiplier to reach zero
            for c in range(n_active):
                if r[c] > 0.0 and u[c] / r[c] < t1:
                    t1, k = u[c] / r[c], c
            t2 = math.inf  # full primal step: row p satisfied with equality
            if dd > DEP_TOL * DEP_TOL * nn:
                s = -b[p]
                for i in range(n):
                    s += normals[p, i] * z[i]
                t2 = max(-s / dn, 0.0)
            t = min(t1, t2)
            if t == math.inf:
                return INFEASIBLE, changes
            if t2 < math.inf:
                for i in range(n):
                    z[i] += t * d[i]
            for c in range(n_active):
                u[c] -= t * r[c]
            u_p += t
            changes += 1
            if t == t2:  # add p
                active[n_active] = p
                u[n_active] = u_p
                is_active[p] = True
                n_active += 1
                _factor(normals, active, n_active, Q, R)
                break
            is_active[active[k]] = False  # release row k, keep adding p
            for c in range(k, n_active - 1):
                active[c] = active[c + 1]
                u[c] = u[c + 1]
            n_active -= 1
            _factor(normals, active, n_active, Q, R)
    for j in range(n):
        x[j] = z[j] * scale[j]
    return status, changes


@functools.cache
def warm_up() -> None:
    """Compile (or load from numba's cache) once per process."""
    x = np.empty(2)
    solve(np.ones(2), np.array([-1.0, 0.0]), np.array([[1.0, 0.0], [1.0, 1.0]]), np.array([-0.5, -math.inf]),
          np.array([0.5, 1.0]), x, 50)
