"""The kinematic runner's edge projection against independent projections.

``project_edges`` (mjsim/kinematic.py, moving to controllers/geometry.py)
takes Gauss-Newton steps with the minimum-norm correction towards the
manifold {q : |q_i - q_j| = d on the four ring edges}. It is checked here
against references written in this file:

- an analytic case: a rhombus of any shape scaled about its centre. Its
  nearest point on the manifold is the same rhombus scaled to side d (the
  rhombus's two mirror symmetries map the nearest point to itself, and among
  rhombi with these axes the nearest is the radial scaling), and edge length
  is linear along that direction, so one step must land on it;
- the exact nearest point of a general configuration, from Newton's method
  on the KKT system of min |q - p|^2 s.t. |q_i - q_j|^2 = d^2 (written
  below, quadratically convergent to rounding), cross-checked with scipy's
  SLSQP.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from controllers import geometry
from controllers.geometry import project_edges
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario

RING = ((0, 1), (1, 2), (2, 3), (3, 0))
"""Ring edges of UAVs 1-2, 2-3, 3-4, 4-1, zero-based (written out, not imported)."""

ROUND_OFF_M = 1e-14
"""Edge-length residual that counts as exact [m]: a length of ~2 m from
coordinates of ~10 m is rounded to a few 1e-16 m per operation."""

ZOH_STRETCH_M = 1e-4
"""Largest edge stretch of one zero-order-hold step at 100 Hz (README: up
to ~1e-4 m per step), the drift the runner projects away."""


def rhombus(side: float, diag13: float, angle: float, center: np.ndarray) -> np.ndarray:
    """Rhombus 1-2-3-4 with edge ``side`` and |p_13| = ``diag13``, (4, 2) [m]."""
    h13, h24 = diag13 / 2, np.sqrt(side**2 - diag13**2 / 4)
    local = np.array([[-h13, 0.0], [0.0, -h24], [h13, 0.0], [0.0, h24]])
    c, s = np.cos(angle), np.sin(angle)
    return local @ np.array([[c, s], [-s, c]]) + center


def edge_residual(q: np.ndarray, d: float) -> float:
    """max over the ring edges of abs(|q_i - q_j| - d) [m], by a plain loop."""
    worst = 0.0
    for i, j in RING:
        length = float(np.hypot(q[i, 0] - q[j, 0], q[i, 1] - q[j, 1]))
        worst = max(worst, abs(length - d))
    return worst


def exact_projection(p: np.ndarray, d: float) -> np.ndarray:
    """Nearest point of the edge manifold to p, (4, 2) [m].

    Newton's method on the KKT conditions of min 1/2 |q - p|^2 subject to
    g_e(q) = |q_i - q_j|^2 - d^2 = 0: q - p + sum_e mu_e grad g_e = 0, g = 0.
    The Hessian of each g_e is constant (2 on the (i, i), (j, j) blocks, -2
    on (i, j)), so the Newton matrix is exact. Started at (p, 0), which is
    within the quadratic basin for the small drifts used here; it stops one
    step after the step size fell below 1e-10 m (the next one is at rounding).
    """
    q, mu = p.astype(float).ravel().copy(), np.zeros(4)
    target = p.ravel()
    small_steps = 0
    for _ in range(30):
        grad = np.zeros((4, 8))
        hessian = np.eye(8)
        g = np.zeros(4)
        for e, (i, j) in enumerate(RING):
            diff = q[2 * i:2 * i + 2] - q[2 * j:2 * j + 2]
            g[e] = diff @ diff - d * d
            grad[e, 2 * i:2 * i + 2], grad[e, 2 * j:2 * j + 2] = 2 * diff, -2 * diff
            for a, b, sign in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
                hessian[2 * a:2 * a + 2, 2 * b:2 * b + 2] += 2.0 * sign * mu[e] * np.eye(2)
        residual = np.concatenate((q - target + grad.T @ mu, g))
        kkt = np.block([[hessian, grad.T], [grad, np.zeros((4, 4))]])
        step = np.linalg.solve(kkt, -residual)
        q, mu = q + step[:8], mu + step[8:]
        small_steps += bool(np.abs(step).max() < 1e-10)
        if small_steps == 2:
            break
    assert small_steps == 2, "KKT Newton did not converge"
    return q.reshape(4, 2)


def slsqp_projection(p: np.ndarray, d: float) -> np.ndarray:
    """The same nearest point from scipy's SLSQP (a different algorithm), (4, 2) [m]."""
    constraints = [{"type": "eq",
                    "fun": (lambda x, i=i, j=j: np.hypot(x[2 * i] - x[2 * j],
                                                         x[2 * i + 1] - x[2 * j + 1]) - d)}
                   for i, j in RING]
    result = minimize(lambda x: np.sum((x - p.ravel()) ** 2), p.ravel(), method="SLSQP",
                      constraints=constraints, options={"ftol": 1e-15, "maxiter": 200})
    assert result.success, result.message
    return result.x.reshape(4, 2)


def random_drifted_ring(rng: np.random.Generator, d: float, drift: float) -> np.ndarray:
    """A random rhombus of side d moved off the manifold by a random offset of
    size ``drift`` per coordinate, (4, 2) [m]."""
    ring = rhombus(d, rng.uniform(0.6, 1.9) * d, rng.uniform(0, 2 * np.pi),
                   rng.uniform(-10, 10, 2))
    return ring + rng.uniform(-drift, drift, (4, 2))


# ---------------------------------------------------------------- analytic case


@pytest.mark.parametrize("scale", [1 - 1e-2, 1 - 1e-6, 1 + 1e-6, 1 + 1e-3, 1 + 5e-2])
def test_scaled_rhombus_is_scaled_back_in_one_step(scale: float) -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        d = rng.uniform(1.0, 3.0)
        center = rng.uniform(-10, 10, 2)
        shape = rhombus(d, rng.uniform(0.3, 1.95) * d, rng.uniform(0, 2 * np.pi), center)
        p = center + scale * (shape - center)
        expected = center + (p - center) / scale  # side d again, same centre and axes
        for iterations in (1, 2, 3):
            q = project_edges(p, d, iterations=iterations)
            np.testing.assert_allclose(q, expected, rtol=0, atol=ROUND_OFF_M)
            assert edge_residual(q, d) <= ROUND_OFF_M


def test_the_default_is_the_documented_two_steps() -> None:
    """README and docstring: two Gauss-Newton steps after every ZOH step. From a
    drift of 0.1 m the second step still leaves 1e-11 .. 1e-8 m that a third
    removes, so the default is distinguishable from both neighbours."""
    rng = np.random.default_rng(2)
    p = random_drifted_ring(rng, 2.0, 0.1)
    default = project_edges(p, 2.0)
    np.testing.assert_array_equal(default, project_edges(p, 2.0, iterations=2))
    assert edge_residual(default, 2.0) > 1e3 * ROUND_OFF_M
    assert edge_residual(project_edges(p, 2.0, iterations=3), 2.0) <= ROUND_OFF_M


def test_points_already_on_the_manifold_are_left_where_they_are() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        d = rng.uniform(1.0, 3.0)
        p = rhombus(d, rng.uniform(0.3, 1.95) * d, rng.uniform(0, 2 * np.pi),
                    rng.uniform(-10, 10, 2))
        np.testing.assert_allclose(project_edges(p, d), p, rtol=0, atol=ROUND_OFF_M)


def test_input_is_not_modified_and_zero_iterations_is_a_copy() -> None:
    p = rhombus(2.0, 2.5, 0.3, np.array([4.0, 1.0])) * 1.01
    before = p.copy()
    q = project_edges(p, 2.0)
    np.testing.assert_array_equal(p, before)
    assert q is not p
    unchanged = project_edges(p, 2.0, iterations=0)
    np.testing.assert_array_equal(unchanged, p)
    assert unchanged is not p


def test_one_step_is_the_minimum_norm_gauss_newton_step() -> None:
    """The float implementation against the formula it unrolls, written with
    numpy here: dp = -J^T (J J^T)^-1 c with J the edges' unit-vector rows."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rhombus(2.0, rng.uniform(1.2, 3.7), rng.uniform(0, 6.3), rng.uniform(0, 9, 2))
        p = p + rng.normal(0.0, 0.05, p.shape)
        jac, c = np.zeros((4, 8)), np.zeros(4)
        for r, (i, j) in enumerate(RING):
            e = p[i] - p[j]
            n = e / np.linalg.norm(e)
            jac[r, 2 * i:2 * i + 2], jac[r, 2 * j:2 * j + 2] = n, -n
            c[r] = np.linalg.norm(e) - 2.0
        expected = p - (jac.T @ np.linalg.solve(jac @ jac.T, c)).reshape(4, 2)
        np.testing.assert_allclose(project_edges(p, 2.0, iterations=1), expected,
                                   rtol=0, atol=1e-13)


def test_degenerate_ring_gives_nan_not_an_exception() -> None:
    """A zero-length edge, or a non-finite input: NaN positions, which the runners'
    QP then rejects as a non-finite state."""
    coincident = np.array([[0.0, 0.0], [0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    non_finite = rhombus(2.0, 2.5, 0.3, np.array([4.0, 1.0]))
    non_finite[2, 1] = np.nan
    for p in (coincident, non_finite):
        assert np.isnan(project_edges(p, 2.0)).all()


@pytest.mark.skipif(geometry._project_compiled is None, reason="numba is not installed")
def test_compiled_projection_is_the_python_one_bit_for_bit() -> None:
    """The numba build of the projection's scalar code against the same code
    run by CPython, on 3000 random quadrilaterals (near and far from the
    ring, crossed ones included), coincident UAVs, a NaN and an infinite
    coordinate, and 0 to 3 iterations: the same floats, NaN for NaN."""
    rng = np.random.default_rng(5)
    states = [rng.normal(scale=scale, size=(4, 2)) + rhombus(2.0, 2.5, 0.2, np.zeros(2))
              for scale in (1e-6, 1e-2, 1.0) for _ in range(1000)]
    coincident = np.array([[0.0, 0.0], [0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    states += [coincident, coincident[[1, 2, 3, 0]]]
    for bad in (np.nan, np.inf):
        state = rhombus(2.0, 2.5, 0.3, np.array([4.0, 1.0]))
        state[2, 1] = bad
        states.append(state)
    degenerate = 0
    for k, p in enumerate(states):
        args = (*p.ravel().tolist(), 2.0, k % 4)
        python, compiled = geometry._project(*args), geometry._project_compiled(*args)
        np.testing.assert_array_equal(np.array(compiled), np.array(python))
        degenerate += bool(np.isnan(python).all())
    assert degenerate >= 3  # coincident (one iterated), NaN, inf


# ---------------------------------------------------------------- general configurations


def test_independent_projections_agree_with_each_other() -> None:
    """The references first: the KKT Newton solution meets the constraints to
    rounding, and SLSQP finds the same point (to its own accuracy)."""
    rng = np.random.default_rng(2)
    for _ in range(10):
        d = rng.uniform(1.0, 3.0)
        p = random_drifted_ring(rng, d, 1e-2)
        exact = exact_projection(p, d)
        assert edge_residual(exact, d) <= ROUND_OFF_M
        np.testing.assert_allclose(slsqp_projection(p, d), exact, rtol=0, atol=1e-7)


@pytest.mark.parametrize("drift", [1e-6, 1e-5, ZOH_STRETCH_M])
def test_two_steps_reach_the_manifold_to_round_off(drift: float) -> None:
    """What the runner does after every ZOH step: two Gauss-Newton steps from
    drifts up to the largest ZOH stretch leave a residual at round-off."""
    rng = np.random.default_rng(int(1 / drift))
    for _ in range(50):
        d = rng.uniform(1.0, 3.0)
        p = random_drifted_ring(rng, d, drift)
        assert edge_residual(p, d) > drift / 100  # really off the manifold
        assert edge_residual(project_edges(p, d), d) <= ROUND_OFF_M


@pytest.mark.parametrize("drift", [1e-6, 1e-5, ZOH_STRETCH_M, 1e-3])
def test_projection_is_the_nearest_point_to_second_order(drift: float) -> None:
    """Minimum-norm Gauss-Newton lands on the manifold a second-order distance
    away from the exact nearest point: |q - q*| <= C drift^2 / d. The
    curvature of the manifold is ~1/d, so C = 10 is generous; a projection
    that is not the nearest one (a step along an edge, a damped or scaled
    step) is first order, ~drift, off."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        d = rng.uniform(1.0, 3.0)
        p = random_drifted_ring(rng, d, drift)
        exact = exact_projection(p, d)
        q = project_edges(p, d, iterations=4)
        assert np.abs(q - exact).max() <= 10 * drift**2 / d + ROUND_OFF_M
        # And it moved p by (to first order) the least any point on the manifold can.
        assert np.linalg.norm(q - p) <= np.linalg.norm(exact - p) * (1 + 10 * drift / d) \
            + ROUND_OFF_M


def test_residual_converges_quadratically() -> None:
    """r_(k+1) <= C r_k^2 with C ~ 1/d (the constraints' curvature), until
    rounding: from 1e-2 m of drift the residuals fall 1e-2 -> 1e-5 .. 1e-7 ->
    round-off. A linearly convergent (e.g. damped) step would keep a fixed
    ratio r_(k+1) / r_k instead."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        d = rng.uniform(1.0, 3.0)
        p = random_drifted_ring(rng, d, 1e-2)
        residuals = [edge_residual(project_edges(p, d, iterations=k), d) for k in range(5)]
        assert residuals[0] > 1e-3
        for before, after in zip(residuals, residuals[1:], strict=False):
            if before > 1e-7:  # above that, the next residual is at round-off
                assert after <= 10 * before**2 / d + ROUND_OFF_M, residuals
        assert residuals[3] <= ROUND_OFF_M, residuals
        assert residuals[4] <= ROUND_OFF_M, residuals


# ---------------------------------------------------------------- in the kinematic runner


def test_kinematic_paper_run_holds_every_edge_to_round_off(paper: Scenario,
                                                           paper_log: RunLog) -> None:
    """At every sample of the 100 s run every edge is d to round-off (README:
    1.6e-15 m), and the logged correction is the distance the projection
    moved the zero-order-hold step's end point, recomputed from the log."""
    d = paper.edge_length
    dt = 1.0 / paper.guidance.control_rate
    worst = max(edge_residual(p, d) for p in paper_log.p)
    assert worst <= ROUND_OFF_M
    moved = paper_log.p[:-1] + paper_log.u[:-1] * dt
    correction = np.linalg.norm(paper_log.p[1:] - moved, axis=2).max(axis=1)
    np.testing.assert_allclose(paper_log.extra["edge_projection_m"][1:], correction,
                               rtol=0, atol=ROUND_OFF_M)
    assert paper_log.extra["edge_projection_m"][0] == 0.0
    # The corrections are real (the ZOH does stretch the ring) and no larger than
    # the README's stretch bound.
    assert 1e-6 < correction.max() <= ZOH_STRETCH_M
