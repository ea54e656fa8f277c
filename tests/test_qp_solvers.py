"""controllers.qp_solvers against an independent solver (Clarabel, an interior-point
method, through cvxpy) on random strictly convex QPs of eq. (19)'s size, and against
the KKT conditions of each QP."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.qp_solvers import (
    DAQP_STATUS,
    FEASIBILITY_TOL,
    DaqpSolver,
    OsqpSolver,
    violation,
)

N, M = 10, 18  # eq. (19)'s size on the paper scenario (4 equality rows, 8 box rows)


def random_qp(rng: np.random.Generator):
    """(p_diag, A, lower, upper, equality) with a known feasible point: four
    equality rows, two-sided, upper-only and lower-only rows, some of them
    active at the feasible point, and an unconstrained objective minimum
    (x = 0) that violates rows, so the optimum has an active set."""
    p_diag = rng.uniform(0.5, 10.0, N)
    A = rng.normal(size=(M, N))
    A[rng.random((M, N)) < 0.4] = 0.0
    A[np.arange(4), np.arange(4)] += 1.0  # keep the equality rows independent
    x0 = rng.normal(size=N)
    ax0 = A @ x0
    gap = rng.exponential(0.5, M) * (rng.random(M) < 0.7)
    upper = ax0 + gap
    lower = ax0 - rng.exponential(0.5, M)
    kind = rng.integers(0, 3, M)  # 0: two-sided, 1: upper only, 2: lower only
    lower[kind == 1] = -np.inf
    upper[kind == 2] = np.inf
    lower[kind == 2] = ax0[kind == 2] - gap[kind == 2]
    equality = np.zeros(M, dtype=bool)
    equality[:4] = True
    lower[:4] = upper[:4] = ax0[:4]
    return p_diag, A, lower, upper, equality


def clarabel(p_diag, A, lower, upper) -> np.ndarray:
    cp = pytest.importorskip("cvxpy")
    x = cp.Variable(N)
    fu, fl = np.isfinite(upper), np.isfinite(lower)
    problem = cp.Problem(cp.Minimize(0.5 * cp.sum(cp.multiply(p_diag, cp.square(x)))),
                         [A[fu] @ x <= upper[fu], A[fl] @ x >= lower[fl]])
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert problem.status == "optimal"
    return np.asarray(x.value)


def dense_pattern() -> tuple[np.ndarray, np.ndarray]:
    """Every entry of an (M, N) matrix, in CSC order."""
    cols, rows = np.divmod(np.arange(M * N), M)
    return rows, cols


def kkt(p_diag, A, lower, upper, x, y) -> tuple[float, float, float]:
    """(|P x + A^T y|, wrong-sign multiplier, max |y| * slack) of (x, y)."""
    up, lo = np.maximum(y, 0.0), np.maximum(-y, 0.0)
    wrong = max(float(up[~np.isfinite(upper)].max(initial=0.0)),
                float(lo[~np.isfinite(lower)].max(initial=0.0)))
    ax = A @ x
    with np.errstate(invalid="ignore"):
        comp = np.nan_to_num(up * (upper - ax)) + np.nan_to_num(lo * (ax - lower))
    return float(np.abs(p_diag * x + A.T @ y).max()), wrong, float(np.abs(comp).max())


def test_daqp_and_osqp_match_clarabel_on_random_qps() -> None:
    """One DAQP and one OSQP instance each solve 60 unrelated QPs of one size in a row
    (warm starts from an unrelated problem): DAQP's x equals Clarabel's to 1e-7 and is
    a KKT point with its y to rounding; OSQP's to its 5e-7 residuals."""
    rng = np.random.default_rng(5)
    p_diag, _, _, _, equality = random_qp(rng)  # the Hessian is fixed for a solver's life
    daqp_solver = DaqpSolver(p_diag, equality)
    osqp_solver = OsqpSolver(p_diag, dense_pattern())
    active = []
    for _ in range(60):
        _, A, lower, upper, _ = random_qp(rng)
        ref = clarabel(p_diag, A, lower, upper)
        a = daqp_solver.solve(A, lower, upper)
        b = osqp_solver.solve(A, lower, upper)
        assert a.status == DAQP_STATUS and a.x is not None and b.x is not None
        np.testing.assert_allclose(a.x, ref, atol=1e-7 * (1 + np.abs(ref).max()))
        np.testing.assert_allclose(b.x, ref, atol=1e-4 * (1 + np.abs(ref).max()))
        assert violation(A, lower, upper, a.x) <= 1e-9
        stat, wrong, comp = kkt(p_diag, A, lower, upper, a.x, a.y)
        scale = 1 + np.abs(a.y).max()
        assert stat <= 1e-9 * scale and wrong == 0.0 and comp <= 1e-9 * scale
        stat, _, _ = kkt(p_diag, A, lower, upper, b.x, b.y)
        assert stat <= 1e-4 * (1 + np.abs(b.y).max())
        active.append(int((np.abs(a.y[4:]) > 1e-9).sum()))
    # The draws exercise the active-set logic: inequality rows are active at the optimum.
    assert np.mean(active) >= 1.0


def test_infeasible_rows_return_no_point() -> None:
    """Two rows that cannot both hold (a x <= -1 and a x >= 1): neither solver
    returns a point, and the dual vector keeps the row count."""
    rng = np.random.default_rng(9)
    p_diag, A, lower, upper, equality = random_qp(rng)
    A[10] = A[11]
    upper[10], lower[10] = -1.0, -np.inf
    upper[11], lower[11] = np.inf, 1.0
    a = DaqpSolver(p_diag, equality).solve(A, lower, upper)
    b = OsqpSolver(p_diag, dense_pattern()).solve(A, lower, upper)
    assert a.x is None and b.x is None
    assert a.y.shape == b.y.shape == (M,)
    assert "daqp" in a.status


def test_acceptance_is_feasibility_to_the_documented_tolerance() -> None:
    rng = np.random.default_rng(2)
    p_diag, A, lower, upper, _ = random_qp(rng)
    x = clarabel(p_diag, A, lower, upper)
    assert violation(A, lower, upper, x) <= 1e-9
    bumped = upper.copy()
    row = int(np.flatnonzero(np.isfinite(upper) & ~np.isclose(A @ x, lower))[0])
    bumped[row] = (A @ x)[row] - 2 * FEASIBILITY_TOL
    assert violation(A, lower, bumped, x) == pytest.approx(2 * FEASIBILITY_TOL, rel=1e-6)
    assert np.isnan(violation(A, lower, upper, np.full(N, np.nan)))
