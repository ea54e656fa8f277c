"""DAQP through its C API (controllers.daqp_c) against DAQP's own Python wrapper
and against the KKT conditions of the QP it solves.

The wrapper (``daqp.Model``) makes the same C calls, so warm-started sequences
must give the same floats; the KKT conditions (stationarity, primal and dual
feasibility, complementary slackness) check the answers independently of
DAQP.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers import daqp_c
from controllers.daqp_c import DaqpWorkspace, LayoutError, row_violation, workspace_available
from controllers.qp_solvers import DAQP_SETTINGS, EQUALITY_SENSE, DaqpSolver, violation

pytestmark = pytest.mark.skipif(
    not workspace_available(),
    reason="the installed DAQP is not one whose C structs controllers.daqp_c knows")


def random_qp(rng: np.random.Generator, n: int = 10, m: int = 20, equalities: int = 3):
    """A feasible, strictly convex QP of eq. (19)'s shape: diagonal Hessian,
    dense rows, some equalities, some one-sided and some unbounded rows."""
    p_diag = rng.uniform(0.5, 4.0, n)
    A = rng.normal(size=(m, n))
    x0 = rng.normal(size=n)  # a feasible point
    ax = A @ x0
    lower = ax - rng.uniform(0.0, 1.0, m)
    upper = ax + rng.uniform(0.0, 1.0, m)
    lower[equalities:] = np.where(rng.random(m - equalities) < 0.5, -np.inf,
                                  lower[equalities:])
    upper[m - 2:] = np.inf
    lower[:equalities] = upper[:equalities] = ax[:equalities]
    equality = np.zeros(m, dtype=bool)
    equality[:equalities] = True
    return p_diag, A, lower, upper, equality


def perturbed(rng, A, lower, upper, scale=0.02):
    """The next step's rows: small changes, as between two control steps."""
    A2 = A + scale * rng.normal(size=A.shape)
    shift = scale * rng.normal(size=len(lower))
    return A2, lower + shift, upper + shift


def assert_kkt(p_diag, A, lower, upper, x, y, tol=1e-8):
    """diag(p) x + A^T y = 0; lower <= A x <= upper; y_r >= 0 only at the upper
    bound, <= 0 only at the lower bound (the module's dual convention)."""
    np.testing.assert_allclose(p_diag * x + A.T @ y, 0.0, atol=tol)
    ax = A @ x
    assert np.all(ax >= lower - tol) and np.all(ax <= upper + tol)
    at_upper = np.abs(ax - upper) <= 1e-7
    at_lower = np.abs(ax - lower) <= 1e-7
    assert np.all((y <= tol) | at_upper)
    assert np.all((y >= -tol) | at_lower)


def test_warm_started_sequences_equal_the_wrapper_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    failures = 0
    for _ in range(20):
        p_diag, A, lower, upper, equality = random_qp(rng)
        c_api = DaqpSolver(p_diag, equality)
        wrapper = DaqpSolver(p_diag, equality, use_c_api=False)
        assert c_api.uses_c_api and not wrapper.uses_c_api
        for _ in range(15):
            a = c_api.solve(A, lower, upper)
            b = wrapper.solve(A, lower, upper)
            assert a.status == b.status and a.iterations == b.iterations
            if b.x is None:  # (the duals of a failed solve are whatever DAQP left)
                assert a.x is None
                failures += 1
            else:
                np.testing.assert_array_equal(a.x, b.x)
                np.testing.assert_array_equal(a.y, b.y)
                assert_kkt(p_diag, A, lower, upper, a.x, a.y)
            A, lower, upper = perturbed(rng, A, lower, upper)
    assert 0 < failures < 100  # the perturbations also reach infeasible steps, and recover


def test_compiled_row_violation_equals_numpy_violation() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        m = int(rng.integers(1, 30))
        A = rng.normal(size=(m, 10))
        x = rng.normal(size=10)
        lower, upper = rng.normal(size=m) - 1.0, rng.normal(size=m) + 1.0
        lower[rng.random(m) < 0.3] = -np.inf
        upper[rng.random(m) < 0.3] = np.inf
        expected = violation(A, lower, upper, x)
        assert row_violation(A, lower, upper, x) == pytest.approx(expected, abs=1e-12)
    x[3] = np.nan
    assert np.isnan(row_violation(A, lower, upper, x))
    assert np.isnan(violation(A, lower, upper, x))


def test_infeasible_step_fails_and_the_next_step_sets_up_afresh() -> None:
    """Contradictory rows: DAQP reports infeasibility, no point is accepted, and
    the workspace is rebuilt so that the following feasible step is solved."""
    rng = np.random.default_rng(8)
    p_diag, A, lower, upper, equality = random_qp(rng, equalities=0)
    solver = DaqpSolver(p_diag, equality)
    assert solver.solve(A, lower, upper).x is not None
    bad_lower, bad_upper = lower.copy(), upper.copy()
    A_bad = A.copy()
    A_bad[1] = A_bad[0]
    bad_lower[0], bad_upper[0] = 1.0, 2.0  # a^T x in [1, 2] ...
    bad_lower[1], bad_upper[1] = -2.0, -1.0  # ... and in [-2, -1]
    failed = solver.solve(A_bad, bad_lower, bad_upper)
    assert failed.x is None and "infeasible" in failed.status
    assert not solver._workspace.is_set_up
    again = solver.solve(A, lower, upper)
    assert again.x is not None
    assert_kkt(p_diag, A, lower, upper, again.x, again.y)


def test_a_layout_mismatch_falls_back_to_the_wrapper(monkeypatch: pytest.MonkeyPatch) -> None:
    """If the workspace's fields are not where DAQP 0.11 keeps them, set-up
    refuses the C path and the solver answers through daqp.Model instead."""
    monkeypatch.setattr(daqp_c, "_WORK_M", daqp_c._WORK_N)  # reads n where m should be
    rng = np.random.default_rng(4)
    p_diag, A, lower, upper, equality = random_qp(rng)
    with pytest.raises(LayoutError):
        DaqpWorkspace(p_diag, np.where(equality, EQUALITY_SENSE, 0),
                      DAQP_SETTINGS["primal_tol"]).setup(A, lower, upper)
    solver = DaqpSolver(p_diag, equality)
    solution = solver.solve(A, lower, upper)
    assert not solver.uses_c_api and solution.x is not None
    reference = DaqpSolver(p_diag, equality, use_c_api=False).solve(A, lower, upper)
    np.testing.assert_array_equal(solution.x, reference.x)


def test_the_numpy_path_without_numba_gives_the_compiled_answers(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Without numba, DaqpWorkspace.solve clips and checks with numpy around the
    same two C calls: the same x, duals, flags and iteration counts as the
    compiled function, step for step (the violation to rounding: a dot
    product's order)."""
    if daqp_c.compiled_update_and_solve is None:
        pytest.skip("numba is not installed: only the numpy path exists")
    rng = np.random.default_rng(21)
    p_diag, A, lower, upper, equality = random_qp(rng)
    sense = np.where(equality, EQUALITY_SENSE, 0)
    compiled = DaqpWorkspace(p_diag, sense, DAQP_SETTINGS["primal_tol"])
    plain = DaqpWorkspace(p_diag, sense, DAQP_SETTINGS["primal_tol"])
    compiled.setup(A, lower, upper)
    plain.setup(A, lower, upper)
    for _ in range(30):
        a = compiled.solve(A, lower, upper)
        with monkeypatch.context() as patch:
            patch.setattr(daqp_c, "compiled_update_and_solve", None)
            b = plain.solve(A, lower, upper)
        assert a[0] == b[0] and a[1] == b[1] and a[3] == b[3]
        assert a[2] == pytest.approx(b[2], abs=1e-12)
        np.testing.assert_array_equal(compiled.x, plain.x)
        np.testing.assert_array_equal(compiled.lam, plain.lam)
        if a[0] < 0:  # as DaqpSolver does after a failed solve
            compiled.setup(A, lower, upper)
            plain.setup(A, lower, upper)
        A, lower, upper = perturbed(rng, A, lower, upper)
