"""The compiled fill of eq. (19)'s rows (controllers.rows_compiled) against the
row families' Python fill, bit for bit.

The Python fill is itself checked against a single loop written out by hand
(tests/test_cbf_qp.py::test_family_assembly_is_bit_identical_to_the_single_loop)
and against finite differences of the functions each family differentiates;
here the two fills are compared on states far wider than any run visits:
arbitrary quadrilaterals, UAVs inside obstacles, coincident UAVs (NaN rows),
moved CLF targets, and every parameter switch the kernel reads.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controllers.cbf_qp import CbfQp, QpParams
from controllers.convex import convex_polygon
from controllers.rows_compiled import compiled_fill_ring_rows

pytestmark = pytest.mark.skipif(compiled_fill_ring_rows is None,
                                reason="numba is not installed: there is no compiled fill")

BASE = QpParams(edge_length=2.0, target=(10.0, 6.0), standoff_radius=2.0,
                obstacle_centers=((4.0, 3.0), (6.5, 5.0), (8.0, 2.0)),
                obstacle_radii=(0.8, 0.6, 1.0))


def variants() -> dict[str, QpParams]:
    return {
        "paper": BASE,
        "no_discs": replace(BASE, obstacle_centers=(), obstacle_radii=()),
        "vehicles_sampled": replace(BASE, vehicle_radius=0.25, sampled_data_period=0.01,
                                    barrier_linear_gain=1.5),
        "sampled_no_projection": replace(BASE, sampled_data_period=0.02,
                                         projection_allowance=False, vehicle_radius=0.1),
        "polygons_between": replace(
            BASE, vehicle_radius=0.2, sampled_data_period=0.01,
            polygon_obstacles=(
                convex_polygon([(4.6, 0.7), (5.4, 0.7), (5.4, 1.3), (4.6, 1.3)], 0.1),
                convex_polygon([(7.0, 6.0), (8.0, 6.2), (7.5, 7.0)], 0.05))),
    }


def random_states(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Quadrilaterals of every kind: near-squares, thin and crossed ones, UAVs
    on and inside obstacles, and a few with coincident UAVs (degenerate rows)."""
    states = []
    for k in range(n):
        kind = k % 5
        centre = rng.uniform([0.0, 0.0], [12.0, 8.0])
        if kind == 0:  # a perturbed square
            angle = rng.uniform(0, 2 * np.pi)
            corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)
            rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
            p = centre + corners @ rot.T + rng.normal(0, 0.1, (4, 2))
        elif kind == 1:  # arbitrary points (crossed, thin, large)
            p = centre + rng.normal(0, 1.5, (4, 2))
        elif kind == 2:  # a vertex on an obstacle centre's neighbourhood
            p = centre + rng.normal(0, 1.0, (4, 2))
            p[rng.integers(4)] = np.array(BASE.obstacle_centers[rng.integers(3)]) \
                + rng.normal(0, 0.3, 2)
        elif kind == 3:  # around an obstacle: payload edges through it
            p = np.array(BASE.obstacle_centers[rng.integers(3)]) + rng.normal(0, 0.7, (4, 2))
        else:  # degenerate: two UAVs on one point, or all four
            p = centre + rng.normal(0, 1.0, (4, 2))
            p[(k // 5) % 4] = p[(k // 5 + 1) % 4] if k % 2 else p[0]
        states.append(p)
    return states


def assert_same_buffers(fast: CbfQp, slow: CbfQp, fast_out, slow_out) -> None:
    (block_f, hs_f), (block_s, hs_s) = fast_out, slow_out
    np.testing.assert_array_equal(fast._A, slow._A)
    np.testing.assert_array_equal(fast._upper, slow._upper)
    np.testing.assert_array_equal(fast._lower, slow._lower)
    np.testing.assert_array_equal(block_f, block_s)
    assert hs_f == hs_s or (np.isnan(hs_f) and np.isnan(hs_s))
    assert fast._lower_changed == slow._lower_changed
    if fast._zoh is not None:
        np.testing.assert_array_equal(fast._relaxed[fast._barrier_rows],
                                      slow._relaxed[slow._barrier_rows])
    assert fast._nearest_barrier() == slow._nearest_barrier() or np.isnan(
        block_s[:, 6]).any()


@pytest.mark.parametrize("name", list(variants()))
def test_compiled_fill_equals_the_python_fill_bit_for_bit(name: str) -> None:
    params = variants()[name]
    fast, slow = CbfQp(params), CbfQp(params, compiled_rows=False)
    assert fast._kernel is not None and slow._kernel is None
    rng = np.random.default_rng(2024)
    degenerate = compared = 0
    for p in random_states(rng, 1500):
        out_f, out_s = fast._assemble(p), slow._assemble(p)
        if not slow._rows_finite:
            # Where Python floats divide by zero (the Python fill raises, and
            # CbfQp catches it), the compiled rows are not finite (numpy's
            # error model): both say so, and a solve is the counted fallback.
            degenerate += 1
            assert not fast._rows_finite
            assert not np.isfinite(fast._A).all() or not np.isfinite(fast._upper).all()
            for qp in (fast, slow):
                result = qp.solve(p)
                assert result.fallback and not result.u.any()
                assert result.status == "non-finite rows (not certified)"
            continue
        compared += 1
        assert fast._rows_finite
        assert_same_buffers(fast, slow, out_f, out_s)
        fast._lower_changed = slow._lower_changed = False
    assert degenerate >= 100 and compared >= 1000  # both kinds of state were met


def test_moved_clf_target_is_read_at_every_fill() -> None:
    """The escape layer moves the CLF target by writing ClfTargetRows.target;
    the compiled fill must use the moved target, as the Python fill does."""
    fast, slow = CbfQp(BASE), CbfQp(BASE, compiled_rows=False)
    rng = np.random.default_rng(5)
    for p in random_states(rng, 40):
        goal = tuple(rng.uniform(0, 12, 2).tolist())
        for qp in (fast, slow):
            next(f for f in qp.families if type(f).__name__ == "ClfTargetRows").target = goal
        out_f, out_s = fast._assemble(p), slow._assemble(p)
        if not slow._rows_finite:
            continue
        assert_same_buffers(fast, slow, out_f, out_s)
        row = fast.row_clf_target
        centroid = p.mean(axis=0)
        # The CLF row's u-part is the centroid's offset from the moved goal.
        np.testing.assert_allclose(fast._A[row, 0:2], centroid - np.array(goal), atol=1e-12)


def test_edge_lower_bounds_follow_the_python_rule_over_repeated_states() -> None:
    """lower_changed: set when the edge right-hand sides change or are non-zero,
    so OSQP is resent its lower bounds exactly when the Python fill would."""
    fast, slow = CbfQp(BASE), CbfQp(BASE, compiled_rows=False)
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]]) + 3.37
    stretched = square * np.array([1.01, 1.0])
    flags = []
    for p in (square, square, stretched, stretched, square):
        out_f, out_s = fast._assemble(p), slow._assemble(p)
        assert_same_buffers(fast, slow, out_f, out_s)
        flags.append(fast._lower_changed)
        fast._lower_changed = slow._lower_changed = False
    # The exact square has zero right-hand sides: only the first fill (from
    # -inf) and the changes flag it; the stretched ring flags every time.
    assert flags == [True, False, True, True, True]


def test_solutions_equal_with_either_fill_on_the_paper_run(paper, paper_log) -> None:
    """Whole solves (DAQP, the certificate) from either fill are the same floats."""
    from mjsim.guidance import qp_params

    params = qp_params(paper, True, sampled_data=True)
    fast, slow = CbfQp(params), CbfQp(params, compiled_rows=False)
    for p in paper_log.p[::20]:
        a, b = fast.solve(p), slow.solve(p)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.slack, b.slack)
        assert a.zoh_scale == b.zoh_scale and a.status == b.status
