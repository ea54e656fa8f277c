"""The eq. (19) QP against independent maths: finite differences, a second solver, Theorem 4.

Every barrier and Lyapunov function is written out below from the paper
(eqs. (6), (8)-(10), (17)), with the centroid as the mean p_c = (1/4) sum_k p_k
(Theorem 2 prints the sum but calls it the centroid; likewise u_c in eq. (9)),
and differentiated numerically along p_dot = u; the rows' u-parts must match.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import osqp
import pytest

from controllers import cbf_qp as cbf_qp_module
from controllers import qp_step_compiled
from controllers.cbf_qp import EDGE_RHS_FLUSH, CbfQp, QpParams
from controllers.daqp_c import row_violation
from controllers.geometry import EDGES, lambda_points, signed_distance_to_polygon
from controllers.osqp_session import OsqpSession, OsqpSolution
from controllers.qp_solvers import DAQP_STATUS, DaqpSolver, QpSolution
from controllers.qp_step_compiled import (
    OUT_ACCEPTED,
    OUT_CLEAR,
    OUT_EXITFLAG,
    OUT_STAGE,
    OUT_UPDATE_FLAG,
    OUT_VIOLATION,
    Q_SAMPLED,
    STAGE_BAD_ROWS,
    STAGE_BAD_STATE,
    STAGE_SOLVED,
    STEP_OUT_SIZE,
    accepted,
    compiled_qp_step,
)
from mjsim.guidance import qp_params
from mjsim.kinematic import run_kinematic
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario

FEAS_TOL = 1e-6  # [row units] the documented acceptance bound, qp_solvers.FEASIBILITY_TOL
FD_EPS = 1e-5  # [s] central-difference step along p_dot = u
DATA = Path(__file__).parent / "data"
PAPER_SQUARE = np.array([[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]])


def fd_tol(f0: float) -> float:
    """Allowed |row - central difference| for a function of size f0.

    Truncation is FD_EPS^2 / 6 |f'''| ~ 1e-10 * |f'''| (|u| ~ 1, f''' <~ 1e2
    at the smallest obstacle distances drawn, ~0.1 m); rounding is
    ~ 2^-52 |f| / FD_EPS ~ 2e-11 |f|. 1e-7 (1 + |f|) keeps a >100x margin.
    """
    return 1e-7 * (1.0 + abs(f0))


# ---------------------------------------------------------------- states


def rhombus(d: float, diag13: float, angle: float, center: np.ndarray) -> np.ndarray:
    """Rhombus 1-2-3-4 with side d and |p_13| = diag13, (4, 2) [m]."""
    h13, h24 = diag13 / 2, np.sqrt(d**2 - diag13**2 / 4)
    local = np.array([[-h13, 0.0], [0.0, -h24], [h13, 0.0], [0.0, h24]])
    c, s = np.cos(angle), np.sin(angle)
    return local @ np.array([[c, s], [-s, c]]) + center


def fd_states(rng: np.random.Generator, prm: QpParams, n: int) -> list[np.ndarray]:
    """The paper square, then rhombi in the workspace with vertex noise (breaks h_d = 0)."""
    states = [PAPER_SQUARE.copy()]
    while len(states) < n:
        p = rhombus(prm.edge_length, rng.uniform(prm.delta_min + 0.05, prm.delta_max - 0.05),
                    rng.uniform(0, 2 * np.pi), rng.uniform([1, 1], [11, 7]))
        p = p + rng.normal(0.0, 0.05, p.shape)
        # Keep every distance the FD differentiates >= 0.1 m from a singularity.
        rel = p[None] - np.array(prm.obstacle_centers)[:, None]
        if np.min(np.linalg.norm(rel, axis=2)) > 0.1 and np.min(
                np.abs(signed_distance_to_polygon(p, np.array(prm.obstacle_centers)))) > 0.1:
            states.append(p)
    return states


def safe_states(rng: np.random.Generator, prm: QpParams, n: int) -> list[np.ndarray]:
    """Random states in the safe set of eq. (19): h_d = 0, h_s > 0, every h > 0.

    With vehicle_radius > 0 the per-vehicle barriers are positive too.
    """
    centers = np.array(prm.obstacle_centers).reshape(-1, 2)
    radii = np.array(prm.obstacle_radii)
    states = []
    while len(states) < n:
        p = rhombus(prm.edge_length, rng.uniform(prm.delta_min + 0.01, prm.delta_max - 0.01),
                    rng.uniform(0, 2 * np.pi), rng.uniform([0, 0], [12, 8]))
        if len(radii):
            if np.min(signed_distance_to_polygon(p, centers) - radii) <= 0.01:
                continue
            vehicle = np.linalg.norm(p[None] - centers[:, None], axis=2) - radii[:, None]
            if np.min(vehicle) <= prm.vehicle_radius + 0.01:
                continue
        states.append(p)
    return states


@pytest.fixture(scope="module")
def params(paper: Scenario) -> QpParams:
    """Eq. (19) as printed for Section IV, with the scenario's edge stabilization k = 2."""
    return qp_params(paper, with_safety=False)


@pytest.fixture(scope="module")
def safety_params(paper: Scenario) -> QpParams:
    """With the [safety] obstacle margin and per-vehicle rows of r_v = 0.17 m (set here,
    so that the vehicle rows are tested whatever the scenario's default)."""
    return replace(qp_params(paper, with_safety=True), vehicle_radius=0.17)


# ---------------------------------------------------------------- the functions


def norm(v: np.ndarray) -> float:
    return float(np.sqrt(v @ v))


def h_shape(p: np.ndarray, prm: QpParams) -> float:
    """Eq. (6)."""
    r = norm(p[0] - p[2])
    return (r - prm.delta_min) * (prm.delta_max - r)


def U1(p: np.ndarray, prm: QpParams) -> float:
    """|p_c - p_T|^2 / 2 with the mean centroid."""
    return 0.5 * float(np.sum((p.mean(axis=0) - np.array(prm.target)) ** 2))


def U2(p: np.ndarray, prm: QpParams) -> float:
    """(|p_1c| - R)^2 / 2 with the mean centroid."""
    return 0.5 * (norm(p[0] - p.mean(axis=0)) - prm.standoff_radius) ** 2


def h_obstacle_fixed(p: np.ndarray, lam: np.ndarray, center: np.ndarray, radius: float) -> float:
    """Eq. (10) for a fixed lambda: |sum_k lambda_k p_k - p_o| - R_o."""
    return norm(lam @ p - center) - radius


def central_difference(f, p: np.ndarray, u: np.ndarray) -> float:
    return (f(p + FD_EPS * u) - f(p - FD_EPS * u)) / (2 * FD_EPS)


def row_derivatives(p: np.ndarray, prm: QpParams) -> dict[str, object]:
    """Row name -> the function whose d/dt along p_dot = u the row's u-part must equal."""
    centers = np.array(prm.obstacle_centers).reshape(-1, 2)
    lam = lambda_points(p, centers).weights
    funcs: dict[str, object] = {}
    for i, j in EDGES.tolist():
        funcs[f"edge({i + 1},{j + 1})"] = lambda q, i=i, j=j: norm(q[i] - q[j])
    funcs["shape"] = lambda q: -h_shape(q, prm)
    funcs["clf_target"] = lambda q: 4.0 * U1(q, prm)
    funcs["clf_circle"] = lambda q: U2(q, prm)
    for m, (c, r) in enumerate(zip(centers, prm.obstacle_radii)):
        funcs[f"obstacle{m + 1}"] = lambda q, m=m, c=c, r=r: -h_obstacle_fixed(q, lam[m], c, r)
    if prm.vehicle_radius > 0:
        for m, c in enumerate(centers):
            for k in range(4):
                funcs[f"vehicle{k + 1}_obstacle{m + 1}"] = lambda q, k=k, c=c: -norm(q[k] - c)
    return funcs


# ---------------------------------------------------------------- rows vs FD


@pytest.mark.parametrize("which", ["plain", "safety"])
def test_rows_are_time_derivatives(which: str, params: QpParams,
                                   safety_params: QpParams) -> None:
    prm = params if which == "plain" else safety_params
    qp = CbfQp(prm)
    rng = np.random.default_rng(42)
    checked = set()
    for p in fd_states(rng, prm, 30):
        rows = qp.constraint_rows(p)
        funcs = row_derivatives(p, prm)
        assert set(funcs) | {n for n in rows.names if n.startswith("box")} == set(rows.names)
        for _ in range(3):
            u = rng.uniform(-1, 1, (4, 2))
            for r, name in enumerate(rows.names):
                if name.startswith("box"):
                    continue
                f = funcs[name]
                deriv = central_difference(f, p, u)
                assert rows.A[r, :8] @ u.ravel() == pytest.approx(deriv, abs=fd_tol(f(p))), name
                checked.add(name)
    assert checked == {n for n in rows.names if not n.startswith("box")}


def test_obstacle_rows_match_the_true_min_distance_derivative(params: QpParams) -> None:
    """Danskin: where the closest boundary point is unique, d/dt of h_lambda* (lambda*
    re-optimized) equals the fixed-lambda derivative, so the row is -dh_lambda*/dt."""
    qp = CbfQp(params)
    centers = np.array(params.obstacle_centers)
    rng = np.random.default_rng(9)
    for p in fd_states(rng, params, 20):
        rows = qp.constraint_rows(p)
        for m in range(params.num_obstacles):
            if signed_distance_to_polygon(p, centers[m]) <= 0:
                continue  # the centre inside the polygon is outside the safe set

            def h_true(q: np.ndarray, m: int = m) -> float:
                return float(lambda_points(q, centers[m:m + 1]).distances[0]
                             - params.obstacle_radii[m])

            u = rng.uniform(-1, 1, (4, 2))
            row = rows.A[qp.row_obstacles.start + m, :8] @ u.ravel()
            assert row == pytest.approx(-central_difference(h_true, p, u), abs=fd_tol(h_true(p)))


def test_row_bounds_and_slack_columns(params: QpParams, safety_params: QpParams) -> None:
    rng = np.random.default_rng(5)
    for prm in (params, safety_params):
        qp = CbfQp(prm)
        centers = np.array(prm.obstacle_centers)
        radii = np.array(prm.obstacle_radii)
        for p in fd_states(rng, prm, 10):
            rows = qp.constraint_rows(p)
            A, lo, up = rows.A, rows.lower, rows.upper
            rtol = 1e-12  # [-] same formulas, different operation order: a few ulps
            # Edges: equality, rhs -k (|p_ij| - d).
            for r, (i, j) in enumerate(EDGES.tolist()):
                rhs = -prm.edge_stabilization * (norm(p[i] - p[j]) - prm.edge_length)
                assert lo[r] == up[r] == pytest.approx(rhs, rel=rtol, abs=EDGE_RHS_FLUSH)
            # Rows without a slack may have their bound capped at the largest value
            # A_r u can take inside the box (|A_r|_1 u_max, + 1): same feasible set.
            box_cap = np.abs(A[:, :8]).sum(axis=1) * prm.u_max + 1.0
            assert up[qp.row_shape] == pytest.approx(
                min(prm.eta * h_shape(p, prm) ** 3, box_cap[qp.row_shape]), rel=rtol)
            assert lo[qp.row_shape] == -np.inf
            p_cT = p.mean(axis=0) - np.array(prm.target)
            assert up[qp.row_clf_target] == pytest.approx(-prm.beta_T * p_cT @ p_cT, rel=rtol)
            err = norm(p[0] - p.mean(axis=0)) - prm.standoff_radius
            assert up[qp.row_clf_circle] == pytest.approx(-prm.beta_c * err**2, rel=rtol)
            # Slack columns: -1 on its own CLF row, 0 everywhere else.
            expected_slack = np.zeros((qp.num_rows, 2))
            expected_slack[qp.row_clf_target, 0] = expected_slack[qp.row_clf_circle, 1] = -1.0
            np.testing.assert_array_equal(A[:, 8:], expected_slack)
            # Obstacles: gamma h^3 (+ kappa h, the physics-only linear term) with h from lambda*.
            h = lambda_points(p, centers).distances - radii
            kappa = prm.barrier_linear_gain
            np.testing.assert_allclose(
                up[qp.row_obstacles],
                np.minimum(prm.gamma * h**3 + kappa * h, box_cap[qp.row_obstacles]), rtol=1e-10)
            assert np.all(lo[qp.row_obstacles] == -np.inf)
            if prm.vehicle_radius > 0:
                dist = np.linalg.norm(p[None] - centers[:, None], axis=2)  # (M, 4)
                hv = (dist - radii[:, None] - prm.vehicle_radius).ravel()
                np.testing.assert_allclose(
                    up[qp.row_vehicles],
                    np.minimum(prm.gamma * hv**3 + kappa * hv, box_cap[qp.row_vehicles]),
                    rtol=1e-10)
            # Box: identity on u, +-u_max.
            np.testing.assert_array_equal(A[qp.row_box], np.c_[np.eye(8), np.zeros((8, 2))])
            np.testing.assert_array_equal(lo[qp.row_box], -prm.u_max)
            np.testing.assert_array_equal(up[qp.row_box], prm.u_max)
            # Only the edge and box rows have a lower bound.
            has_lower = np.isfinite(lo)
            expected = np.zeros(qp.num_rows, dtype=bool)
            expected[qp.row_edges] = expected[qp.row_box] = True
            np.testing.assert_array_equal(has_lower, expected)


def test_result_barriers_and_lambda_points(params: QpParams) -> None:
    """QpResult's h and lambda* (the QP's own float loop) vs geometry.lambda_points."""
    qp = CbfQp(params)
    centers = np.array(params.obstacle_centers)
    for p in fd_states(np.random.default_rng(1), params, 15):
        result = qp.solve(p)
        lp = lambda_points(p, centers)
        np.testing.assert_allclose(result.lambda_weights, lp.weights, atol=1e-12)
        np.testing.assert_allclose(result.lambda_points, lp.points, atol=1e-12)
        h_ref = lp.distances - np.array(params.obstacle_radii)
        np.testing.assert_allclose(result.h_obstacle, h_ref, atol=1e-12)
        assert result.h_shape == pytest.approx(h_shape(p, params), rel=1e-12)


# ---------------------------------------------------------------- feasibility


def violation(qp: CbfQp, p: np.ndarray, u: np.ndarray, slack: np.ndarray) -> float:
    rows = qp.constraint_rows(p)
    ax = rows.A @ np.r_[u.ravel(), slack]
    return max(float(np.max(rows.lower - ax)), float(np.max(ax - rows.upper)))


def test_paper_run_solutions_satisfy_every_row(paper_log: RunLog, params: QpParams) -> None:
    """The logged (u, zeta) of every step of the 100 s run meet every row at that state."""
    qp = CbfQp(params)
    assert not paper_log.qp_fallback.any()
    worst = max(violation(qp, p, u, z) for p, u, z in zip(paper_log.p, paper_log.u,
                                                          paper_log.slack))
    assert worst <= FEAS_TOL


@pytest.mark.parametrize("which", ["plain", "safety"])
def test_random_safe_states_solve_feasibly(which: str, params: QpParams,
                                           safety_params: QpParams) -> None:
    prm = params if which == "plain" else safety_params
    states = safe_states(np.random.default_rng(17), prm, 60)
    warm = CbfQp(prm)
    for p in states:
        for qp in (warm, CbfQp(prm)):  # warm-started across unrelated states, and cold
            result = qp.solve(p)
            assert not result.fallback, result.status
            assert violation(qp, p, result.u, result.slack) <= FEAS_TOL
    assert warm.failures == 0


# ---------------------------------------------------------------- optimality


def clarabel_reference(qp: CbfQp, p: np.ndarray) -> tuple[float, np.ndarray]:
    """(objective, x) of the same rows solved by CLARABEL through cvxpy, tight tolerances."""
    cp = pytest.importorskip("cvxpy")
    rows = qp.constraint_rows(p)
    prm = qp.params
    x = cp.Variable(10)
    fu, fl = np.isfinite(rows.upper), np.isfinite(rows.lower)
    cons = [rows.A[fu] @ x <= rows.upper[fu], rows.A[fl] @ x >= rows.lower[fl]]
    cost = 0.5 * cp.sum_squares(x[:8]) + prm.w1 * cp.square(x[8]) + prm.w2 * cp.square(x[9])
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert problem.status == "optimal"
    return float(problem.value), np.asarray(x.value)


def objective(prm: QpParams, u: np.ndarray, slack: np.ndarray) -> float:
    return float(0.5 * np.sum(u**2) + prm.w1 * slack[0] ** 2 + prm.w2 * slack[1] ** 2)


def test_objective_matches_clarabel_on_the_paper_run(paper_log: RunLog, params: QpParams) -> None:
    """Far from the target the CLF slacks dominate the cost and the problem is nearly
    an LP in u: many u give almost the same cost, so u itself is poorly determined
    there. The objective and feasibility are compared everywhere; u only where
    |p_cT| < 0.5 m, where the quadratic u-term dominates and the QP is well conditioned."""
    qp = CbfQp(params)
    near_target = 0
    for k in np.linspace(0, len(paper_log.t) - 1, 30).astype(int):
        p = paper_log.p[k]
        f_ref, x_ref = clarabel_reference(qp, p)
        f_ours = objective(params, paper_log.u[k], paper_log.slack[k])
        # 1e-4 relative: OSQP stops at an absolute 5e-7 residual (active-set certified
        # points are exact); the observed agreement is ~1e-6. 1e-12 absolute covers a
        # vanishing cost.
        assert f_ours == pytest.approx(f_ref, rel=1e-4, abs=1e-12), k
        # The reference is itself feasible for our rows (so both solve one problem).
        assert violation(qp, p, x_ref[:8].reshape(4, 2), x_ref[8:]) <= 1e-9
        if np.linalg.norm(p.mean(axis=0) - np.array(params.target)) < 0.5:
            near_target += 1
            # 1e-6 [m/s]: OSQP's 5e-7 residual over a Hessian with eigenvalues 1..16.
            np.testing.assert_allclose(paper_log.u[k].ravel(), x_ref[:8], atol=1e-6)
    assert near_target >= 10


def kkt_residuals(qp: CbfQp, p: np.ndarray, x: np.ndarray, y: np.ndarray
                  ) -> tuple[float, float, float]:
    """(stationarity, wrong-sign multiplier, complementarity) residuals of (x, y)
    for the rows at p: |P x + A^T y|, the largest y_r > 0 on a row without an
    upper bound or < 0 without a lower one, and max |y_r| * slack_r."""
    rows = qp.constraint_rows(p)
    prm = qp.params
    p_diag = np.r_[np.ones(8), 2 * prm.w1, 2 * prm.w2]
    stationarity = float(np.abs(p_diag * x + rows.A.T @ y).max())
    ax = rows.A @ x
    up, lo = np.maximum(y, 0.0), np.maximum(-y, 0.0)
    wrong = max(float(up[~np.isfinite(rows.upper)].max(initial=0.0)),
                float(lo[~np.isfinite(rows.lower)].max(initial=0.0)))
    with np.errstate(invalid="ignore"):
        comp = np.nan_to_num(up * (rows.upper - ax)) + np.nan_to_num(lo * (ax - rows.lower))
    return stationarity, wrong, float(np.abs(comp).max())


@pytest.mark.parametrize("with_safety", [False, True])
def test_daqp_gives_the_optimum_of_every_step(with_safety: bool, paper: Scenario,
                                              paper_log: RunLog) -> None:
    """Consecutive states of the paper run (with the [safety] rows: of its kinematic
    twin, 15 s): DAQP, warm-started from the last active set, settles every step
    itself, and what it returns is the optimum: Clarabel's objective to 1e-9 (an
    active-set solution is exact to rounding) on every 100th state and on every
    state OSQP alone cannot solve, and OSQP's (solver="osqp", 5e-7 residuals) to
    1e-5 where OSQP can. Its duals are KKT multipliers of the rows.

    OSQP alone (60 iterations, then 4000 at eps 1e-9, then 4000 on a fresh
    instance) fails on some states: in the plain run the consecutive states of
    t = 2.3-2.5 s (degenerate optima; 20 000 ADMM iterations still miss rows by
    1e-5; the old chain finished those with hand-written active-set steps),
    with the [safety] rows 46 of the 1501 (measured). So its failures are
    counted, not excluded."""
    prm = qp_params(paper, with_safety)
    states = (run_kinematic(paper, duration=15.0, with_safety=True).p if with_safety
              else paper_log.p[:1500])
    ours, osqp_only = CbfQp(prm), CbfQp(prm, solver="osqp")
    checked = 0
    for k, p in enumerate(states):
        a, b = ours.solve(p), osqp_only.solve(p)
        assert not a.fallback
        assert a.status == DAQP_STATUS
        assert violation(ours, p, a.u, a.slack) <= FEAS_TOL
        f_a = objective(prm, a.u, a.slack)
        if not b.fallback:
            assert f_a == pytest.approx(objective(prm, b.u, b.slack), rel=1e-5, abs=1e-10), k
        if k % 100 == 0 or b.fallback:
            f_ref, _ = clarabel_reference(ours, p)
            assert f_a == pytest.approx(f_ref, rel=1e-9, abs=1e-12), k
            stat, wrong, comp = kkt_residuals(ours, p, np.r_[a.u.ravel(), a.slack], a.y)
            assert stat <= 1e-9 * (1 + np.abs(a.y).max()) and wrong == 0.0 and comp <= 1e-8
            checked += 1
    assert ours.osqp_fallbacks == 0 and ours.failures == 0
    assert osqp_only.failures <= 0.05 * len(states)
    assert checked >= 10


def test_paper_states_of_the_previous_solver_chain(paper: Scenario) -> None:
    """Every 10th state of the paper kinematic run logged at f7bee7a (hot start +
    OSQP + three hand-written active-set methods; tests/data): DAQP returns the
    input that chain returned, to 1e-8 m/s (measured: 2e-9 on all 10001 states)."""
    ref = np.load(DATA / "paper_kinematic_f7bee7a.npz")
    qp = CbfQp(qp_params(paper, with_safety=False, sampled_data=True))
    worst = max(float(np.abs(qp.solve(p).u - u).max()) for p, u in zip(ref["p"], ref["u"]))
    assert worst <= 1e-8
    assert qp.failures == qp.osqp_fallbacks == 0


def test_unrelated_states_in_a_row_give_a_cold_solvers_optimum(params: QpParams,
                                                               safety_params: QpParams) -> None:
    """Unrelated states in a row: DAQP starts each from a stale working set; every
    answer equals a fresh OSQP's objective and meets every row."""
    for prm in (params, safety_params):
        qp = CbfQp(prm)
        states = safe_states(np.random.default_rng(23), prm, 40)
        for p in states:
            result = qp.solve(p)
            reference = CbfQp(prm, solver="osqp").solve(p)
            assert not result.fallback and not reference.fallback
            assert violation(qp, p, result.u, result.slack) <= FEAS_TOL
            assert objective(prm, result.u, result.slack) == pytest.approx(
                objective(prm, reference.u, reference.slack), rel=1e-5, abs=1e-10)
        assert qp.osqp_fallbacks == 0


@pytest.mark.parametrize("which", ["plain", "safety"])
def test_duals_of_daqp_and_osqp_agree_and_are_kkt_multipliers(
        which: str, params: QpParams, safety_params: QpParams) -> None:
    """QpResult.y, aligned with CbfQp.names: P x + A^T y = 0 with the signs of the
    bounds each row has, for DAQP and for OSQP. The multipliers are unique only when
    the active rows are linearly independent (with the ring's edge rows and the box
    rows active together they are not, and the two solvers then pick different
    valid y); there the two agree."""
    prm = params if which == "plain" else safety_params
    daqp_qp, osqp_qp = CbfQp(prm), CbfQp(prm, solver="osqp")
    unique = 0
    for p in safe_states(np.random.default_rng(31), prm, 25):
        a, b = daqp_qp.solve(p), osqp_qp.solve(p)
        assert not a.fallback and not b.fallback
        assert a.y.shape == (daqp_qp.num_rows,) == (len(daqp_qp.names),)
        stat, wrong, comp = kkt_residuals(daqp_qp, p, np.r_[a.u.ravel(), a.slack], a.y)
        assert stat <= 1e-9 * (1 + np.abs(a.y).max()) and wrong == 0.0 and comp <= 1e-8
        stat, _, _ = kkt_residuals(osqp_qp, p, np.r_[b.u.ravel(), b.slack], b.y)
        assert stat <= 1e-4 * (1 + np.abs(b.y).max())
        rows = daqp_qp.constraint_rows(p)
        x = np.r_[a.u.ravel(), a.slack]
        ax = rows.A @ x
        active = (np.abs(ax - rows.upper) <= 1e-9) | (np.abs(ax - rows.lower) <= 1e-9)
        if np.linalg.matrix_rank(rows.A[active]) == active.sum():
            unique += 1
            np.testing.assert_allclose(a.y, b.y, atol=1e-3 * (1 + np.abs(a.y).max()))
    assert unique >= 5


# ---------------------------------------------------------------- Theorem 4 and fallback


def theorem4_point(p: np.ndarray, prm: QpParams) -> np.ndarray:
    """u = 0, zeta_1 = beta_T |p_cT|^2, zeta_2 = beta_c (|p_1c| - R)^2 (proof of Theorem 4)."""
    p_cT = p.mean(axis=0) - np.array(prm.target)
    err = norm(p[0] - p.mean(axis=0)) - prm.standoff_radius
    return np.r_[np.zeros(8), prm.beta_T * p_cT @ p_cT, prm.beta_c * err**2]


def test_theorem4_zero_input_is_feasible(paper_log: RunLog, params: QpParams,
                                         safety_params: QpParams) -> None:
    # 1e-12: the only non-zero residual is the edge rows' -k (|p_ij| - d), which is
    # round-off (~1e-15 m) in safe states (h_d = 0).
    tol = 1e-12
    cases = [(params, paper_log.p[::50]),
             (params, safe_states(np.random.default_rng(3), params, 50)),
             (safety_params, safe_states(np.random.default_rng(4), safety_params, 50))]
    for prm, states in cases:
        qp = CbfQp(prm)
        for p in states:
            rows = qp.constraint_rows(p)
            ax = rows.A @ theorem4_point(p, prm)
            assert np.all(ax <= rows.upper + tol) and np.all(ax >= rows.lower - tol)


def fake_solution(status_val: osqp.SolverStatus, status: str, x: np.ndarray,
                  y: np.ndarray) -> OsqpSolution:
    return OsqpSolution(int(status_val), status, 25, x, y)


def daqp_failure(self, A, lower, upper, lower_changed=True) -> QpSolution:
    return QpSolution(None, np.full(A.shape[0], np.nan), "cycling (daqp)", 3)


def on_the_compiled_step(mp: pytest.MonkeyPatch, change) -> None:
    """Run ``change(qp, out)`` after each real compiled step of CbfQp's one-call
    path, on what the step wrote (:class:`controllers.qp_step_compiled.StepOut`),
    as if DAQP had answered so: the step's acceptance flag is then written
    again, by the step's own rule (``qp_step_compiled.accepted``)."""
    real_step = cbf_qp_module.compiled_qp_step
    if real_step is None:
        return

    def step(p, context, daqp, first, out):
        real_step(p, context, daqp, first, out)
        if out[OUT_STAGE] == STAGE_SOLVED:
            change(out)
            out[OUT_ACCEPTED] = float(accepted(out, context[Q_SAMPLED] != 0))
    mp.setattr(cbf_qp_module, "compiled_qp_step", step)


def fail_daqp(mp: pytest.MonkeyPatch) -> None:
    """DAQP fails every step, on both of CbfQp's paths: the two calls
    (DaqpSolver.solve) and the one compiled call, whose step then reports
    DAQP's exit flag -2 (cycling)."""
    mp.setattr(DaqpSolver, "solve", daqp_failure)

    def cycling(out: np.ndarray) -> None:
        out[OUT_EXITFLAG] = -2
    on_the_compiled_step(mp, cycling)


def qp_on_path(params: QpParams, fused: bool) -> CbfQp:
    """A CbfQp after one solve, on the one-call path (checked to be taken) or the two-call one."""
    qp = CbfQp(params)
    qp._fusable = qp._fusable and fused
    qp.solve(PAPER_SQUARE)
    if fused and qp._fused_workspace() is None:
        pytest.skip("no compiled QP step here (numba, or DAQP's C API, missing)")
    assert fused or qp._fused_workspace() is None
    return qp


def test_the_compiled_steps_acceptance_is_the_two_call_paths(params: QpParams) -> None:
    """``qp_step_compiled.accepted`` (the OUT_ACCEPTED flag both the QP and the
    compiled sample read) takes an answer exactly when the two-call path
    would return it unchanged: rows solved, update taken, and
    ``DaqpSolver.finish_c`` accepting it, with no certificate to run (the
    skip test passed, or no sampled-data bounds). Every combination of the
    deciding entries, near their thresholds; compiled and Python alike."""
    qp = qp_on_path(params, fused=False)
    solver, A = qp._primary, qp._A
    x, y = np.zeros(10), np.zeros(qp.num_rows)
    out = np.zeros(STEP_OUT_SIZE)
    rules = [accepted] + ([qp_step_compiled.compiled_accepted]
                          if compiled_qp_step is not None else [])
    cases = 0
    for stage, update, exitflag, violation, clear, sampled in itertools.product(
            (STAGE_BAD_STATE, STAGE_BAD_ROWS, STAGE_SOLVED), (0, -1), (1, 2, -2),
            (0.0, FEAS_TOL, np.nextafter(FEAS_TOL, 1.0), np.nan), (0.0, 1.0), (False, True)):
        out[[OUT_STAGE, OUT_UPDATE_FLAG, OUT_EXITFLAG, OUT_VIOLATION, OUT_CLEAR]] = (
            stage, update, exitflag, violation, clear)
        solved = stage == STAGE_SOLVED and update == 0 and solver.finish_c(
            A, exitflag, 1, violation, update, x, y).x is not None
        expected = solved and (clear == 1.0 or not sampled)
        for rule in rules:
            assert rule(out, sampled) == expected, (stage, update, exitflag, violation, clear,
                                                    sampled, rule)
        cases += 1
    assert cases == 3 * 2 * 3 * 4 * 2 * 2


@pytest.mark.parametrize("status_val, status, x", [
    (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, "primal infeasible", np.zeros(10)),
    (osqp.SolverStatus.OSQP_SOLVED, "solved", np.full(10, np.nan)),
    (osqp.SolverStatus.OSQP_NON_CVX, "problem non convex", np.full(10, 3.0)),
])
def test_failed_solve_falls_back_to_zero(monkeypatch: pytest.MonkeyPatch, params: QpParams,
                                         status_val, status, x) -> None:
    qp = CbfQp(params, solver="osqp")  # OSQP on every solve: the path under test
    qp.solve(PAPER_SQUARE)  # a real solve first: OSQP is set up and warm
    before = (qp.failures, qp.refinements, qp.resetups, qp.solves)
    y = np.zeros(qp.num_rows)
    monkeypatch.setattr(OsqpSession, "solve",
                        lambda self, eps=None, max_iter=None: fake_solution(status_val, status, x, y))
    result = qp.solve(PAPER_SQUARE)
    assert result.fallback
    np.testing.assert_array_equal(result.u, 0.0)
    assert np.isnan(result.y).all()
    assert (qp.failures, qp.refinements, qp.resetups, qp.solves) == (
        before[0] + 1, before[1] + 1, before[2] + 1, before[3] + 1)
    assert status in result.status and "not certified" in result.status
    # Barrier values are still reported for the log.
    assert result.h_obstacle.shape == (3,) and np.all(result.h_obstacle > 0)
    monkeypatch.undo()
    recovered = qp.solve(PAPER_SQUARE)
    assert not recovered.fallback and qp.failures == before[0] + 1


@pytest.mark.parametrize("fused", [False, True])
def test_default_chain_falls_back_when_daqp_and_osqp_both_fail(
        monkeypatch: pytest.MonkeyPatch, params: QpParams, fused: bool) -> None:
    """With DAQP failing on every step, OSQP takes each; when OSQP fails too, each
    step is the counted u = 0 fallback (on both of CbfQp's paths)."""
    qp = qp_on_path(params, fused)
    fail_daqp(monkeypatch)
    monkeypatch.setattr(OsqpSession, "solve", lambda self, eps=None, max_iter=None: fake_solution(
        osqp.SolverStatus.OSQP_MAX_ITER_REACHED, "maximum iterations reached",
        np.full(10, np.nan), np.full(qp.num_rows, np.nan)))
    states = safe_states(np.random.default_rng(29), params, 10)
    for p in states:
        result = qp.solve(p)
        assert result.fallback
        np.testing.assert_array_equal(result.u, 0.0)
        assert result.status == "maximum iterations reached (not certified)"
    assert qp.failures == qp.osqp_fallbacks == len(states)


@pytest.mark.parametrize("fused", [False, True])
def test_daqp_failure_is_recovered_by_osqp(monkeypatch: pytest.MonkeyPatch,
                                           params: QpParams, fused: bool) -> None:
    """A step DAQP does not settle goes to OSQP: not a fallback, Clarabel's optimum
    (to OSQP's 5e-7 residuals), counted in osqp_fallbacks; the next step is DAQP's."""
    qp = qp_on_path(params, fused)
    with monkeypatch.context() as mp:
        fail_daqp(mp)
        result = qp.solve(PAPER_SQUARE)
    assert not result.fallback and qp.failures == 0 and qp.osqp_fallbacks == 1
    assert result.status == "solved"
    f_ref, _ = clarabel_reference(qp, PAPER_SQUARE)
    assert objective(params, result.u, result.slack) == pytest.approx(f_ref, rel=1e-5)
    assert violation(qp, PAPER_SQUARE, result.u, result.slack) <= FEAS_TOL
    assert qp.solve(PAPER_SQUARE).status == DAQP_STATUS


class _GarbageModel:
    """Stands in for DAQP's workspace: reports success with a point that violates rows."""

    def __init__(self, m: int) -> None:
        self.m = m

    def update(self, **_) -> int:
        return 0

    def solve(self):
        x = np.r_[np.full(8, 5.0), -1.0, -1.0]
        return x, 0.0, 1, {"lam": np.zeros(self.m), "iterations": 1}


@pytest.mark.parametrize("solver", ["daqp", "daqp-c", "daqp-c-fused", "osqp"])
def test_garbage_solved_iterate_is_never_accepted_unchecked(monkeypatch: pytest.MonkeyPatch,
                                                            params: QpParams, solver: str) -> None:
    """The solver says "solved" but x violates the rows: the result is either the
    fallback or a point that meets every row (another solve may recover one); never
    the garbage. "daqp" is DAQP through daqp.Model, "daqp-c" through its C API
    (controllers.daqp_c) in two calls, "daqp-c-fused" in CbfQp's one compiled call
    (controllers.qp_step_compiled); the C answer is replaced after the real solve."""
    if solver.startswith("daqp-c"):
        qp = qp_on_path(params, fused=solver.endswith("fused"))
        if not qp._primary.uses_c_api:
            pytest.skip("the installed DAQP is not one whose C structs controllers.daqp_c knows")
        real_finish = DaqpSolver.finish_c
        garbage = np.r_[np.full(8, 5.0), -1.0, -1.0]

        def garbage_finish(self, A, exitflag, iterations, worst, update_flag, x=None, y=None):
            self._workspace.x[:] = garbage
            worst = row_violation(A, qp._lower, qp._upper, self._workspace.x)
            return real_finish(self, A, exitflag, iterations, worst, update_flag)
        monkeypatch.setattr(DaqpSolver, "finish_c", garbage_finish)

        def garbage_step(out: np.ndarray) -> None:  # what the compiled step copies out
            out[qp._step_out.x] = garbage
            out[OUT_VIOLATION] = row_violation(qp._A, qp._lower, qp._upper, garbage)
        on_the_compiled_step(monkeypatch, garbage_step)
    else:
        qp = CbfQp(params, solver=solver)
        if solver == "daqp":
            qp._primary.uses_c_api = False
        qp.solve(PAPER_SQUARE)
    if solver == "daqp":
        qp._primary._model = _GarbageModel(qp.num_rows)
    elif solver == "osqp":
        garbage = np.r_[np.full(8, 5.0), -1.0, -1.0]
        monkeypatch.setattr(OsqpSession, "solve", lambda self, eps=None, max_iter=None:
                            fake_solution(osqp.SolverStatus.OSQP_SOLVED, "solved", garbage,
                                          np.zeros(qp.num_rows)))
    result = qp.solve(PAPER_SQUARE)
    if result.fallback:
        np.testing.assert_array_equal(result.u, 0.0)
    else:
        assert violation(qp, PAPER_SQUARE, result.u, result.slack) <= FEAS_TOL
        assert not np.allclose(result.u, 5.0)
    if solver.startswith("daqp"):
        assert not result.fallback and qp.osqp_fallbacks == 1


def test_refinement_recovers_a_single_failed_solve(monkeypatch: pytest.MonkeyPatch,
                                                   params: QpParams) -> None:
    qp = CbfQp(params, solver="osqp")
    qp.solve(PAPER_SQUARE)
    before = qp.refinements  # the cold first solve may need one itself
    real_solve = OsqpSession.solve
    calls = {"n": 0}

    def fail_once(self, eps=None, max_iter=None):
        calls["n"] += 1
        if calls["n"] == 1:
            return fake_solution(osqp.SolverStatus.OSQP_MAX_ITER_REACHED, "maximum iterations "
                                 "reached", np.full(10, np.nan), np.zeros(qp.num_rows))
        return real_solve(self, eps=eps, max_iter=max_iter)

    monkeypatch.setattr(OsqpSession, "solve", fail_once)
    result = qp.solve(PAPER_SQUARE)
    assert not result.fallback and qp.failures == 0 and qp.refinements == before + 1
    assert violation(qp, PAPER_SQUARE, result.u, result.slack) <= FEAS_TOL


# ---------------------------------------------------------------- the benchmark's cvxpy model


@pytest.mark.parametrize("which", ["plain", "safety"])
def test_bench_cvxpy_formulation_matches(which: str, paper_log: RunLog, params: QpParams,
                                         safety_params: QpParams) -> None:
    """mjsim.bench_qp's cvxpy model is the same QP: equal objective on a few states."""
    pytest.importorskip("cvxpy")
    from mjsim.bench_qp import CvxpyQp

    prm = params if which == "plain" else safety_params
    states = (list(paper_log.p[[0, 300, 600, 2000, 9000]]) if which == "plain"
              else safe_states(np.random.default_rng(8), prm, 5))
    qp, model = CbfQp(prm), CvxpyQp(prm, {"max_iter": 50_000})
    for p in states:
        ours = qp.solve(p)
        model.set_state(p)
        theirs = model.solve()
        assert theirs.status == "optimal"
        f_ours = objective(prm, ours.u, ours.slack)
        # Same 1e-4 relative bound as against CLARABEL: ours stops at an absolute 5e-7,
        # cvxpy's OSQP at eps_abs = eps_rel = 1e-7.
        assert theirs.objective == pytest.approx(f_ours, rel=1e-4, abs=1e-12)
        # OSQP's stopping test allows eps_abs + eps_rel |A x| ~ 1e-7 (1 + 1e2) on the
        # CLF rows far from the target; cvxpy does not polish, so 2e-5 here.
        assert violation(qp, p, theirs.u, theirs.slack) <= 2e-5


# ---------------------------------------------------------------- the lean OSQP path


@pytest.mark.parametrize("which", ["plain", "safety"])
def test_lean_osqp_path_matches_public_api(which: str, paper_log: RunLog, params: QpParams,
                                           safety_params: QpParams) -> None:
    """OsqpSession's compiled-object calls are the public API's minus bookkeeping: the
    same states give bit-identical iterates and iteration counts through either path."""
    prm = params if which == "plain" else safety_params
    states = paper_log.p[::25] if which == "plain" else safe_states(
        np.random.default_rng(11), prm, 60)
    lean = CbfQp(prm, solver="osqp")
    public = CbfQp(prm, solver="osqp", use_public_api=True)
    for p in states:
        a, b = lean.solve(p), public.solve(p)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.slack, b.slack)
        assert (a.iterations, a.status) == (b.iterations, b.status)
    assert lean._osqp.session is not None and not lean._osqp.session.uses_public_api
    assert public._osqp.session is not None and public._osqp.session.uses_public_api


@pytest.mark.parametrize("first", [False, True])
@pytest.mark.parametrize("solver, use_public_api", [("daqp", False), ("osqp", False),
                                                    ("osqp", True)])
def test_non_finite_state_falls_back_and_recovers(params: QpParams, first: bool, solver: str,
                                                  use_public_api: bool) -> None:
    """A NaN state is a counted fallback, never an exception or a re-solve of the
    previous problem: first call or later, DAQP or either OSQP path."""
    qp = CbfQp(params, solver=solver, use_public_api=use_public_api)
    good = None if first else qp.solve(PAPER_SQUARE)
    bad = PAPER_SQUARE.copy()
    bad[0, 0] = np.nan
    result = qp.solve(bad)
    assert result.fallback and qp.failures == 1
    assert result.status == "non-finite state (not certified)"
    np.testing.assert_array_equal(result.u, 0.0)
    again = qp.solve(PAPER_SQUARE)
    assert not again.fallback
    if good is not None:
        np.testing.assert_allclose(again.u, good.u, atol=1e-6)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_repeated_state_with_nonzero_edge_rhs_is_never_rejected(params: QpParams,
                                                                solver: str) -> None:
    """Re-solving one state whose edge rows have unchanged, non-zero right-hand sides
    (a measured ring, |p_ij| - d ~ 1e-5 m) sends l with u every time: a u-only update
    was rejected by OSQP's bound check on ~9 % of such repeats. DAQP solves every
    repeat to the same u. OSQP alone does not converge on these states at all (the
    square with every u_x on the box: a degenerate optimum, see
    test_daqp_gives_the_optimum_of_every_step), so for it only the update path is
    checked: no repeat is rejected."""
    rng = np.random.default_rng(12)
    qp = CbfQp(params, solver=solver)
    for _ in range(40):
        p = PAPER_SQUARE + 1e-5 * rng.normal(size=(4, 2))
        first = qp.solve(p)
        for _ in range(5):
            again = qp.solve(p)
            assert "update rejected" not in again.status
            if solver == "daqp":
                assert not again.fallback, again.status
                np.testing.assert_allclose(again.u, first.u, atol=1e-9)
    if solver == "daqp":
        assert qp.failures == 0


# ---------------------------------------------------------------- row families


@pytest.mark.parametrize("which", ["plain", "safety"])
def test_every_family_differentiates_its_own_function(which: str, params: QpParams,
                                                      safety_params: QpParams) -> None:
    """Each row family's rows are the time derivative of the function it names
    (``differentiated``), and that function is the one written above in this test
    (row_derivatives), so a family cannot differentiate the wrong barrier."""
    prm = params if which == "plain" else safety_params
    qp = CbfQp(prm)
    rng = np.random.default_rng(43)
    covered = 0
    for p in fd_states(rng, prm, 15):
        rows = qp.constraint_rows(p)
        funcs = row_derivatives(p, prm)
        for family, block in zip(qp.families, qp.family_rows):
            f = family.differentiated(p)
            names = rows.names[block]
            q = p + rng.normal(0.0, 0.02, p.shape)  # off the state: witnesses stay frozen
            if not names[0].startswith("box"):
                independent = np.array([funcs[n](q) for n in names])
                np.testing.assert_allclose(f(q), independent, rtol=1e-12, atol=1e-12)
            for _ in range(2):
                u = rng.uniform(-1, 1, (4, 2))
                deriv = (f(p + FD_EPS * u) - f(p - FD_EPS * u)) / (2 * FD_EPS)
                for r, name in enumerate(names):
                    assert rows.A[block.start + r, :8] @ u.ravel() == pytest.approx(
                        deriv[r], abs=fd_tol(float(f(p)[r]))), name
            covered += family.num_rows
    assert covered == 15 * qp.num_rows


def monolithic_rows(p: np.ndarray, prm: QpParams
                    ) -> tuple[list[float], list[float], list[float]]:
    """The rows' variable values (fill order), upper bounds and relaxed bounds of the
    single-loop assembly CbfQp had before its rows were split into families, written
    out here operation for operation: the families must reproduce it bit for bit
    (this is what keeps the paper runs bit-identical)."""
    import math

    from controllers.sampled_data import ZohBounds

    zoh = (ZohBounds.for_box(prm.u_max, prm.edge_length, prm.sampled_data_period)
           if prm.sampled_data_period > 0 else None)
    (x1, y1), (x2, y2), (x3, y3), (x4, y4) = p.tolist()
    xs, ys = (x1, x2, x3, x4), (y1, y2, y3, y4)
    edges, vals, upper, relaxed = [], [], [], []
    for i, j in EDGES.tolist():
        dx, dy = xs[i] - xs[j], ys[i] - ys[j]
        n2 = dx * dx + dy * dy
        n = math.sqrt(n2)
        edges.append((xs[i], ys[i], dx, dy, n2))
        vals += (dx / n, dy / n, -dx / n, -dy / n)
        r = -prm.edge_stabilization * (n - prm.edge_length)
        upper.append(r if abs(r) >= EDGE_RHS_FLUSH else 0.0)
    dx, dy = x1 - x3, y1 - y3
    d13 = math.sqrt(dx * dx + dy * dy)
    h_s = (d13 - prm.delta_min) * (prm.delta_max - d13)
    g = -(prm.delta_min + prm.delta_max - 2.0 * d13) / d13
    vals += (g * dx, g * dy, -g * dx, -g * dy)
    upper.append(min(prm.eta * h_s ** 3, 2.0 * abs(g) * (abs(dx) + abs(dy)) * prm.u_max + 1.0))
    cx, cy = 0.25 * (x1 + x2 + x3 + x4), 0.25 * (y1 + y2 + y3 + y4)
    tx, ty = cx - prm.target[0], cy - prm.target[1]
    vals += (tx, ty) * 4
    upper.append(-prm.beta_T * (tx * tx + ty * ty))
    qx, qy = x1 - cx, y1 - cy
    r1c = math.sqrt(qx * qx + qy * qy)
    err = r1c - prm.standoff_radius
    s_c = err / max(r1c, 1e-12)
    vx, vy = s_c * qx, s_c * qy
    vals += (0.75 * vx, 0.75 * vy) + (-0.25 * vx, -0.25 * vy) * 3
    upper.append(-prm.beta_c * err * err)
    e_p = zoh.projection_allowance(d13) if zoh is not None and prm.projection_allowance else 0.0

    def barrier(bound: float, clearance: float) -> float:
        if zoh is None:
            return bound
        relaxed.append(min(bound, max(clearance / zoh.period, 0.0)))
        return min(bound, clearance / zoh.period)

    gamma, kappa = prm.gamma, prm.barrier_linear_gain
    for (ox, oy), radius in zip(prm.obstacle_centers, prm.obstacle_radii):
        best, best_r, best_t, bx, by = math.inf, 0, 0.0, x1, y1
        for r, (xi, yi, ex, ey, n2) in enumerate(edges):
            t = min(max(((ox - xi) * ex + (oy - yi) * ey) / -n2, 0.0), 1.0)
            px, py = xi - t * ex, yi - t * ey
            d2 = (px - ox) * (px - ox) + (py - oy) * (py - oy)
            if d2 < best:
                best, best_r, best_t, bx, by = d2, r, t, px, py
        w = [0.0] * 4
        i, j = EDGES.tolist()[best_r]
        w[i] = 1.0 - best_t
        w[j] += best_t
        dist = math.sqrt(best)
        h = dist - radius
        nx, ny = (bx - ox) / dist, (by - oy) / dist
        vals += [c for k in range(4) for c in (-w[k] * nx, -w[k] * ny)]
        bound = min(gamma * h ** 3 + kappa * h, (abs(nx) + abs(ny)) * prm.u_max + 1.0)
        rot = zoh.rotation_margin(dist) if zoh is not None else 0.0
        upper.append(barrier(bound, max(h, 0.0) - rot - e_p))  # inside: never deeper
    if prm.vehicle_radius > 0:
        for (ox, oy), radius in zip(prm.obstacle_centers, prm.obstacle_radii):
            for k in range(4):
                dx, dy = xs[k] - ox, ys[k] - oy
                dist = math.sqrt(dx * dx + dy * dy)
                nx, ny = dx / dist, dy / dist
                vals += (-nx, -ny)
                h = dist - (float(radius) + prm.vehicle_radius)
                bound = min(gamma * h ** 3 + kappa * h, (abs(nx) + abs(ny)) * prm.u_max + 1.0)
                upper.append(barrier(bound, max(h, 0.0) - e_p))
    return vals, upper, relaxed


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("sampled", [False, True])
@pytest.mark.parametrize("which", ["plain", "safety"])
def test_family_assembly_is_bit_identical_to_the_single_loop(
        which: str, sampled: bool, compiled: bool, params: QpParams, safety_params: QpParams,
        paper_log: RunLog) -> None:
    """Both fills (the families' Python floats, and the compiled kernel of
    controllers.rows_compiled) against the single loop written out above."""
    prm = params if which == "plain" else safety_params
    if sampled:
        prm = replace(prm, sampled_data_period=0.01, barrier_linear_gain=1.5)
    qp = CbfQp(prm, compiled_rows=compiled)
    if compiled and qp._kernel is None:
        pytest.skip("numba is not installed: there is no compiled fill")
    states = fd_states(np.random.default_rng(7), prm, 20) + list(paper_log.p[::500])
    for p in states:
        qp._assemble(p)
        vals, upper, relaxed = monolithic_rows(p, prm)
        assert qp._A_flat[qp._fill_flat].tolist() == vals
        assert qp._upper[: len(upper)].tolist() == upper
        assert qp._relaxed[qp._barrier_rows].tolist() == relaxed or not sampled


def test_barrier_rows_are_copies_of_the_named_barrier_rows(safety_params: QpParams) -> None:
    """barrier_rows(): the obstacle, polygon and vehicle rows of the last assembled
    state, picked here by name from constraint_rows, as copies."""
    qp = CbfQp(safety_params)
    p = PAPER_SQUARE + 0.01
    rows = qp.constraint_rows(p)
    picked = [k for k, name in enumerate(rows.names)
              if name.startswith(("obstacle", "polygon", "vehicle"))]
    A, upper = qp.barrier_rows()
    np.testing.assert_array_equal(A, rows.A[picked, :8])
    np.testing.assert_array_equal(upper, rows.upper[picked])
    A[:] = np.nan
    upper[:] = np.nan
    assert np.isfinite(qp.barrier_rows()[0]).all() and np.isfinite(qp.barrier_rows()[1]).all()


@pytest.mark.parametrize("which", ["plain", "safety", "sampled"])
def test_one_call_step_is_the_two_call_step_bit_for_bit(which: str, paper_log: RunLog,
                                                        params: QpParams,
                                                        safety_params: QpParams) -> None:
    """CbfQp's one compiled call (controllers.qp_step_compiled: rows, checks and
    the DAQP step) against its two-call path, step for step on the paper run's
    states, perturbed ones, a NaN state and coincident UAVs (non-finite rows)
    in between: every field of every result (read after the last step) and
    every counter equal."""
    chosen = {"plain": params, "safety": safety_params,
              "sampled": replace(safety_params, sampled_data_period=0.01)}[which]
    one, two = CbfQp(chosen), CbfQp(chosen)
    two._fusable = False
    rng = np.random.default_rng(17)
    states = []
    for k, p in enumerate(paper_log.p[::4]):
        states.append(p)
        if k % 50 == 10:
            nan_state = p.copy()
            nan_state[2, 1] = np.nan
            coincident = p.copy()
            coincident[1] = coincident[0]
            states += [nan_state, coincident, p + rng.normal(scale=0.05, size=(4, 2))]
    taken = 0
    results = []
    for p in states:
        taken += one._fused_workspace() is not None
        results.append((one.solve(p), two.solve(p)))
    # Read after every step was taken: a result's fields must not alias the
    # buffers of later steps (an accepted compiled step's are read lazily).
    for k, (a, b) in enumerate(results):
        for field_name in ("u", "slack", "y", "lambda_weights", "lambda_points", "h_obstacle",
                           "h_polygon"):
            np.testing.assert_array_equal(getattr(a, field_name), getattr(b, field_name),
                                          err_msg=f"{field_name}, state {k}")
        assert (a.status, a.fallback, a.iterations, a.zoh_scale, a.relaxed) == (
            b.status, b.fallback, b.iterations, b.zoh_scale, b.relaxed), k
        assert a.h_shape == b.h_shape or (math.isnan(a.h_shape) and math.isnan(b.h_shape))
    counters = ("solves", "failures", "osqp_fallbacks", "relaxations", "scaled_steps")
    assert [getattr(one, c) for c in counters] == [getattr(two, c) for c in counters]
    assert one.failures >= 10  # the NaN and coincident states were rejected
    if which == "sampled":  # the compiled skip test of the certificate decided something
        assert one.scaled_steps > 0
    if compiled_qp_step is not None and one._primary.uses_c_api:
        assert taken >= len(states) - 1 - one.failures
