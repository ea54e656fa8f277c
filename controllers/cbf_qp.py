"""The centralized CLF-CBF quadratic program, eq. (19) of the paper.

Decision vector x = [u_1, u_2, u_3, u_4, zeta_1, zeta_2] in R^10 (u_k in R^2,
m/s). The objective is 1/2 u^T Q u + w1 zeta_1^2 + w2 zeta_2^2 with Q = I_8.
The constraints, in row order, are

====================  ==========================================================
rows                  constraint
====================  ==========================================================
0..3   edges (4)      <u_i - u_j, e_ij> = -k (|p_ij| - d)   (k = 0: eq. (4))
4      shape (7)      -<u_1 - u_3, e_13> (dmin + dmax - 2|p_13|) <= eta h_s^3
5      CLF 1 (19)     <sum_k u_k, p_cT> + beta_T |p_cT|^2 <= zeta_1
6      CLF 2 (19)     (|p_1c| - R) <u_1 - u_c, e_1c> + beta_c (|p_1c| - R)^2 <= zeta_2
7..    obstacles (18) -<u_lambda*_m, n_m> <= gamma h_m^3,  n_m = unit(p_lambda*_m,o)
...    polygons       -<u_lambda, n> <= gamma h^3, two rows per convex obstacle
                      (the closest pair, then the other end of a parallel
                      contact or the next-nearest feature at its own h,
                      :mod:`controllers.convex`)
...    vehicles       -<u_k, unit(p_k,o)> <= gamma (|p_k,o| - R_o - r_v)^3
                      (safety extension, only when vehicle_radius > 0)
...    vehicles vs    -<u_k, n_k> <= gamma (sd(p_k, obstacle) - r_v)^3, per
       polygons       convex obstacle and UAV (same condition)
last 8 box (2)        -u_max <= u_k^x, u_k^y <= u_max
====================  ==========================================================

Here e_ij is the unit vector of p_i - p_j, p_c and u_c are the *means* of the
positions and inputs (Theorem 2 and eq. (9) print the sums but call them the centroid), h_s is eq. (6) and
h_m = |p_lambda*_m,o| - R_o. The obstacle rows are eq. (18) divided by
|p_lambda*_m,o| > 0, which leaves the half-space unchanged and keeps the rows
unit-scaled. In each row, the u-part of A x is the time derivative of a
function of p under p_dot = u: edge rows d|p_ij|/dt; shape row -dh_s/dt;
CLF 1 4 dU_1/dt with U_1 = |p_cT|^2 / 2; CLF 2 dU_2/dt with
U_2 = (|p_1c| - R)^2 / 2; obstacle rows -dh_m/dt with lambda* held fixed;
vehicle rows -d|p_k,o|/dt.

Each group of rows is a row family of :mod:`controllers.cbf_rows` (its
count, sparsity, names, float fill, sampled-data bound and the function it
differentiates); :func:`row_families` lists them in the order above and
:class:`CbfQp` lays them out, so a new group of rows is one new family.
With numba, the edge, shape, CLF, disc and vehicle-disc families are
filled by one compiled call (:mod:`controllers.rows_compiled`, bit for bit
their Python fill).

Solving is :mod:`controllers.qp_solvers`' business: by default DAQP (a
dual active-set method, warm-started from the previous step's active set,
exact to rounding; through its C API, :mod:`controllers.daqp_c`), with
OSQP (the design card's solver) as the fallback for any step DAQP does not
settle, or as the primary solver with ``CbfQp(..., solver="osqp")``. A solution is accepted only when it meets
every row to FEASIBILITY_TOL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controllers import rows_compiled as layout
from controllers.cbf_rows import (
    EDGE_RHS_FLUSH,  # also re-exported: mjsim.bench_qp, tests
    NORM_EPS,
    BoxRows,
    ClfCircleRows,
    ClfTargetRows,
    DiscObstacleRows,
    EdgeRows,
    PolygonObstacleRows,
    RingFloats,
    RowFamily,
    ShapeRows,
    VehicleDiscRows,
    VehiclePolygonRows,
)
from controllers.convex import ConvexObstacle
from controllers.daqp_c import DaqpWorkspace
from controllers.qp_result import QpResult
from controllers.qp_solvers import (
    OSQP_SETTINGS,  # noqa: F401  (re-exported: mjsim.bench_qp's docs)
    SOLVERS,
    DaqpSolver,
    OsqpSolver,
    QpSolution,
)
from controllers.qp_step_compiled import (
    OUT_ACCEPTED,
    OUT_LOWER_CHANGED,
    OUT_NEAREST,
    STAGE_BAD_STATE,
    STAGE_SOLVED,
    StepOut,
    compiled_qp_step,
    step_context,
)
from controllers.rows_compiled import NUM_CONSTANTS, compiled_fill_ring_rows
from controllers.sampled_data import PROJECTION_SAFETY_FACTOR, ZohBounds, safe_input_scale


@dataclass(frozen=True)
class QpParams:
    """What the QP needs to know; the runners build it from a Scenario.

    Attributes:
        edge_length: d [m].
        eta, delta_min [m], delta_max [m]: shape barrier, eqs. (5)-(7).
        beta_T, beta_c [1/s], w1, w2: CLF rows and slack penalties.
        gamma: obstacle barrier gain, eq. (18).
        u_max: per-component input bound, eq. (2) [m/s].
        edge_stabilization: k of the edge rows [1/s]; 0 is eq. (4).

    The defaults of the paper's parameters (Section IV) live here; the
    scenario's ``[guidance]`` table takes its defaults from them.
        target: p_T, shape (2,) [m]; standoff_radius: R [m].
        obstacle_centers: (M, 2) [m]; obstacle_radii: (M,) [m], already
            inflated by any safety margin.
        polygon_obstacles: convex obstacles (boxes, polygons), already
            inflated by any safety margin (:mod:`controllers.convex`).
        vehicle_radius: r_v of the per-vehicle barrier [m]; 0 disables.
        barrier_linear_gain: kappa [1/s] of an extra linear class-K term in
            the obstacle and vehicle rows, bound gamma h^3 + kappa h. 0 is
            eq. (18) as printed. The cubic alone has zero slope at h = 0, so a
            velocity disturbance d holds the state at h = -(d / gamma)^(1/3)
            inside the boundary; with kappa the offset is about -d / kappa.
        sampled_data_period: T [s] of the zero-order hold the input is held
            for; > 0 adds the sampled-data bound (h - c) / T to the obstacle
            and vehicle rows and certifies each input over the period
            (:mod:`controllers.sampled_data`). 0 is eq. (19) as printed.
        projection_allowance: Include the edge projection's step in c (the
            kinematic runner projects after each period; a physics plant
            does not).
    """

    edge_length: float
    target: tuple[float, float]
    standoff_radius: float
    obstacle_centers: tuple[tuple[float, float], ...] = ()
    obstacle_radii: tuple[float, ...] = ()
    polygon_obstacles: tuple[ConvexObstacle, ...] = ()
    eta: float = 5.0
    delta_min: float = 1.0
    delta_max: float = 3.87
    beta_T: float = 2.0
    beta_c: float = 2.0
    w1: float = 2.0
    w2: float = 4.0
    gamma: float = 10.0
    u_max: float = 1.0
    edge_stabilization: float = 2.0
    vehicle_radius: float = 0.0
    barrier_linear_gain: float = 0.0
    sampled_data_period: float = 0.0
    projection_allowance: bool = True

    @property
    def num_obstacles(self) -> int:
        return len(self.obstacle_radii)


def row_families(params: QpParams, zoh: ZohBounds | None = None) -> list[RowFamily]:
    """The row families of eq. (19) for ``params``, in row order (see the
    module docstring); ``zoh``: the hold period's bounds, None without the
    sampled-data rows."""
    centers = np.array(params.obstacle_centers, dtype=float).reshape(-1, 2)
    radii = np.array(params.obstacle_radii, dtype=float)
    kappa = params.barrier_linear_gain
    families: list[RowFamily] = [
        EdgeRows(params.edge_length, params.edge_stabilization),
        ShapeRows(params.eta, params.delta_min, params.delta_max, params.u_max),
        ClfTargetRows(params.target, params.beta_T),
        ClfCircleRows(params.standoff_radius, params.beta_c),
        DiscObstacleRows(centers, radii, params.gamma, kappa, params.u_max, zoh),
    ]
    polygons = tuple(params.polygon_obstacles)
    if polygons:
        families.append(PolygonObstacleRows(polygons, params.gamma, kappa, params.u_max, zoh))
    if params.vehicle_radius > 0 and params.num_obstacles > 0:
        families.append(VehicleDiscRows(centers, radii, params.vehicle_radius, params.gamma,
                                        kappa, params.u_max, zoh))
    if params.vehicle_radius > 0 and polygons:
        families.append(VehiclePolygonRows(polygons, params.vehicle_radius, params.gamma,
                                           kappa, params.u_max, zoh))
    families.append(BoxRows(params.u_max))
    return families


@dataclass
class ConstraintRows:
    """Dense rows of eq. (19) at one state: lower <= A x <= upper.

    A has shape (m, 10); ``names`` labels each row.
    """

    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: list[str] = field(default_factory=list)


class CbfQp:
    """Eq. (19) with persistent row buffers and a persistent solver.

    Args:
        params: QP parameters.
        solver: "daqp" (default: DAQP, OSQP as its fallback) or "osqp"
            (OSQP alone, the design card's solver; :mod:`controllers.qp_solvers`).
        use_public_api: Drive OSQP through ``osqp.OSQP``'s public
            ``update``/``solve`` instead of the lean path of
            :class:`~controllers.osqp_session.OsqpSession` (same iterates).
        compiled_rows: Fill the ring's and the discs' rows with the compiled
            kernel of :mod:`controllers.rows_compiled` when numba is
            installed (the same floats as the families' Python fill, which
            False selects).
    """

    def __init__(self, params: QpParams, solver: str = "daqp",
                 use_public_api: bool = False, compiled_rows: bool = True) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        self.params = params
        self._centers = np.array(params.obstacle_centers, dtype=float).reshape(-1, 2)
        self._radii = np.array(params.obstacle_radii, dtype=float)
        self._target = np.array(params.target, dtype=float)
        self._zoh = (ZohBounds.for_box(params.u_max, params.edge_length, params.sampled_data_period)
                     if params.sampled_data_period > 0 else None)
        self.families = row_families(params, self._zoh)
        fam = {type(f): f for f in self.families}
        self._shape_family: ShapeRows = fam[ShapeRows]
        self._disc_family: DiscObstacleRows = fam[DiscObstacleRows]
        self._vehicle_family: VehicleDiscRows | None = fam.get(VehicleDiscRows)
        self._vehicle_rows = self._vehicle_family is not None
        self._polygon_families = [f for f in self.families
                                  if isinstance(f, (PolygonObstacleRows, VehiclePolygonRows))]
        self._polygon_family: PolygonObstacleRows | None = fam.get(PolygonObstacleRows)

        offsets, start = {}, 0
        for family in self.families:
            offsets[type(family)] = slice(start, start + family.num_rows)
            start += family.num_rows
        self.num_rows = start
        self.family_rows = [offsets[type(f)] for f in self.families]
        """The rows of each family of :attr:`families`, as slices."""
        self.row_edges = offsets[EdgeRows]
        self.row_shape = offsets[ShapeRows].start
        self.row_clf_target = offsets[ClfTargetRows].start
        self.row_clf_circle = offsets[ClfCircleRows].start
        self.row_obstacles = offsets[DiscObstacleRows]
        after_obstacles = self.row_obstacles.stop
        self.row_polygons = offsets.get(PolygonObstacleRows,
                                        slice(after_obstacles, after_obstacles))
        after_polygons = self.row_polygons.stop
        self.row_vehicles = offsets.get(VehicleDiscRows, slice(after_polygons, after_polygons))
        self.row_box = offsets[BoxRows]
        self.names = [name for family in self.families for name in family.names]

        # (row, col) of every value _assemble writes, in the order it writes them;
        # the pattern adds each family's constant entries.
        fill, constants = [], []
        for family, rows in zip(self.families, self.family_rows):
            fill += [(rows.start + r, c) for r, cols in enumerate(family.columns) for c in cols]
            constants += [(rows.start + r, c, v) for r, c, v in family.constants]
        pattern = np.zeros((self.num_rows, 10), dtype=bool)
        for r, c in fill:
            pattern[r, c] = True
        for r, c, _ in constants:
            pattern[r, c] = True
        # CSC order: column by column, rows ascending within a column.
        cols, rows = np.nonzero(pattern.T)
        self._nz_rows, self._nz_cols = rows, cols
        fill_r, fill_c = (np.array(v, dtype=int) for v in zip(*fill))
        self._fill_flat = fill_r * 10 + fill_c
        self._nz_flat = self._nz_rows * 10 + self._nz_cols
        fixed = [f.fixed_bounds is not None for f in self.families]
        if fixed != sorted(fixed):
            raise AssertionError("families with fixed bounds must come last")
        self._filled_families = [f for f in self.families if f.fixed_bounds is None]
        self._num_state_rows = sum(f.num_rows for f in self._filled_families)
        """Rows whose bound _assemble writes (the leading ones)."""
        self._ring = RingFloats()
        self._barrier_rows = np.concatenate(
            [np.arange(r.start, r.stop) for f, r in zip(self.families, self.family_rows)
             if f.barrier] or [np.zeros(0, dtype=int)])
        if self._barrier_rows.size and np.array_equal(
                self._barrier_rows, np.arange(self._barrier_rows[0], self._barrier_rows[-1] + 1)):
            # Consecutive families: a slice reads them as a view (barrier_views()
            # runs at every physics control step), not through a fancy index.
            self._barrier_rows = slice(int(self._barrier_rows[0]), int(self._barrier_rows[-1]) + 1)
        self._relaxed = np.zeros(self.num_rows)
        """The barrier rows' bounds with u = 0 feasible, at the barrier rows
        (sampled-data QPs; written by every assembly)."""
        self._A = np.zeros((self.num_rows, 10))
        self._A_flat = self._A.reshape(-1)  # a view: writes land in _A
        self._upper = np.full(self.num_rows, np.inf)
        for r, c, v in constants:
            self._A[r, c] = v
        self._lower = np.full(self.num_rows, -np.inf)
        self._barrier_views = ((self._A[self._barrier_rows, :8], self._upper[self._barrier_rows])
                               if isinstance(self._barrier_rows, slice) else None)
        self._is_equality = np.zeros(self.num_rows, dtype=bool)
        for family, rows in zip(self.families, self.family_rows):
            if family.fixed_bounds is not None:
                self._lower[rows], self._upper[rows] = family.fixed_bounds
            if family.equality:
                self._is_equality[rows] = True
        self._num_equality = int(self._is_equality.sum())
        if not self._is_equality[: self._num_equality].all():
            raise AssertionError("equality families must come first")
        self._edge_rhs: list[float] = []
        self._lower_changed = True
        """The lower bounds changed since the solver last saw them (OSQP
        then needs them resent; DAQP takes them every step)."""
        self._rows_finite = True
        """Every row of the last assembly is finite (False after a zero
        distance; the step is then the counted fallback)."""

        self._kernel = (_RingRowsKernel(self, fam)
                        if compiled_rows and compiled_fill_ring_rows is not None else None)
        """The compiled fill of the ring's and discs' families, or None."""

        self._p_diag = np.r_[np.ones(8), 2 * params.w1, 2 * params.w2]
        self.solver = solver
        self._osqp = OsqpSolver(self._p_diag, (self._nz_rows, self._nz_cols),
                                use_public_api=use_public_api)
        self._primary = (DaqpSolver(self._p_diag, self._is_equality) if solver == "daqp"
                         else self._osqp)
        self._fusable = (compiled_qp_step is not None and self._kernel is not None
                         and not self._kernel.python_families
                         and isinstance(self._primary, DaqpSolver))
        """A step can be one compiled call once DAQP's workspace is set up
        (:meth:`fused_step`)."""
        self._step_out = StepOut(self.num_rows, params.num_obstacles)
        self._skip_test = np.array((0.0, 0.0) if self._zoh is None else (
            self._zoh.period, self._zoh.projection_allowance(params.delta_min)
            if params.projection_allowance else 0.0))
        """(T [s], e_p [m]) of the certificate's skip test (:meth:`_certify`)."""
        self._step_context = self._kernel.step_context(self._skip_test) if self._fusable \
            else None
        """The fused step's buffers by address (:func:`~controllers.qp_step_compiled.step_context`)."""
        self.failures = 0
        self.osqp_fallbacks = 0
        """Steps (or relaxed re-solves) the primary DAQP solver did not
        settle and OSQP solved instead."""
        self.solves = 0
        self.relaxations = 0
        self.scaled_steps = 0

    # ------------------------------------------------------------- assembly

    def constraint_rows(self, p: np.ndarray) -> ConstraintRows:
        """The rows of eq. (19) at positions p (4, 2) [m], as dense copies."""
        self._assemble(p)
        return ConstraintRows(self._A.copy(), self._lower.copy(), self._upper.copy(),
                              list(self.names))

    def _assemble(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """Fill the persistent row buffers at positions p (4, 2) [m].

        Each family of :attr:`families` appends its values and bounds, in
        Python floats (:mod:`controllers.cbf_rows`); they are written with
        one call per buffer. With the compiled kernel, the ring's and the
        discs' families are written by it instead, and only the convex
        -obstacle families take the Python path.

        Returns:
            (block, h_s): per disc obstacle [lambda*_m weights (4),
            p_lambda*_m (2), h_m], shape (M, 7), and h_s of eq. (6).
        """
        if self._kernel is not None:
            return self._kernel.fill(p)
        try:
            return self._fill_python(p)
        except ZeroDivisionError:  # a zero distance (coincident UAVs, a point at a centre)
            self._rows_finite = False
            return np.full((self.params.num_obstacles, 7), np.nan), math.nan

    def _fill_families(self, p: np.ndarray, families: list[RowFamily], flat: np.ndarray,
                       rows: slice | np.ndarray, relaxed_rows: slice | np.ndarray
                       ) -> list[float]:
        """Fill ``families`` in Python floats at positions p (4, 2) [m]: their
        values at the entries ``flat`` of A (row * 10 + column), their bounds
        at ``rows`` and their relaxed bounds at ``relaxed_rows``; returns the
        bounds."""
        ring = self._ring
        ring.update(p)
        if self._zoh is not None and self.params.projection_allowance:
            ring.projection_allowance = self._zoh.projection_allowance(ring.d13)
        vals: list[float] = []
        upper: list[float] = []
        relaxed: list[float] = []
        for family in families:
            family.fill(ring, vals, upper, relaxed)
        self._A_flat[flat] = vals
        self._upper[rows] = upper
        if relaxed:
            self._relaxed[relaxed_rows] = relaxed
        return upper

    def _fill_python(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """_assemble by the families' Python fill."""
        self._rows_finite = True
        upper = self._fill_families(p, self._filled_families, self._fill_flat,
                                    slice(0, self._num_state_rows), self._barrier_rows)
        rhs = upper[: self._num_equality]
        if rhs != self._edge_rhs:
            self._edge_rhs = rhs
            self._lower[: self._num_equality] = rhs
            self._lower_changed = True
        elif any(rhs):
            # Unchanged but non-zero: OSQP compares a new u against its scaled
            # copy of l and can reject a u-only update as l > u (measured:
            # ~9 % of repeated solves of one state with 1e-5 m/s right-hand
            # sides), so l goes with it. Only the exact zeros of a projected
            # ring are skipped.
            self._lower_changed = True
        return (np.array(self._disc_family.block).reshape(self.params.num_obstacles, 7),
                self._shape_family.h_s)

    def _nearest_barrier(self) -> float:
        """The smallest h of every barrier row at the last assembled state [m]."""
        if self._kernel is not None:
            nearest = self._kernel.nearest()
        else:
            nearest = min(min(self._disc_family.h, default=math.inf),
                          min(self._vehicle_family.h if self._vehicle_rows else (),
                              default=math.inf))
        for family in self._polygon_families:
            nearest = min(nearest, min(family.h, default=math.inf))
        return nearest

    # ------------------------------------------------------------- solve

    def solve(self, p: np.ndarray) -> QpResult:
        """Solve eq. (19) at positions p (4, 2) [m].

        The primary solver (DAQP by default, warm-started from the previous
        step's active set) runs on the assembled rows; when it returns no
        accepted point (:mod:`controllers.qp_solvers`: a success status and
        every row met to FEASIBILITY_TOL), OSQP runs with its recovery solves
        (counted in :attr:`osqp_fallbacks`). If that fails too, the
        documented fallback u = 0 is returned (hover: Theorem 4's
        always-feasible input), ``fallback`` is set and :attr:`failures` is
        incremented.

        With ``sampled_data_period`` > 0 two steps follow (see
        :mod:`controllers.sampled_data`): if the QP has no accepted solution
        with the sampled-data bounds, it is solved again with those bounds
        raised to 0 (u = 0 then meets every barrier row: Theorem 4), counted
        in :attr:`relaxations`; and the input is scaled by the certificate
        :func:`~controllers.sampled_data.safe_input_scale`, so that every
        barrier holds on the whole held period (``QpResult.zoh_scale``,
        :attr:`scaled_steps`).
        """
        fused = self.fused_step()
        if fused is not None:  # one compiled call: rows, checks, DAQP
            workspace, first, out = fused
            c = self._kernel.constants
            c[layout.TARGET_X], c[layout.TARGET_Y] = self._kernel.clf.target
            compiled_qp_step(p, self._step_context, workspace.step_context, first, out)
            return self.finish_fused(p, out, first, workspace)
        block, h_s = self._assemble(p)
        rejected = ("non-finite state" if not np.isfinite(p).all()
                    else None if self._rows_finite else "non-finite rows")
        return self._finish(p, block, h_s, None if rejected else self._solve_assembled(),
                            rejected, False)

    def fused_step(self) -> tuple[DaqpWorkspace, bool, np.ndarray] | None:
        """What one compiled step of eq. (19) needs, when :meth:`solve` would
        take one (every row family compiled, DAQP's C-API workspace set up),
        else None: (the workspace, whether it is its first step since set-up,
        taken here; a fresh output array, :class:`~controllers.qp_step_compiled.StepOut`,
        of which the result keeps views).
        The step's arguments are then (p, :attr:`step_context`,
        ``workspace.step_context``, first, out), with the CLF target written
        into the constants (``rows_compiled.TARGET_X/Y``); its result is
        :meth:`finish_fused`'s."""
        workspace = self._fused_workspace()
        if workspace is None:
            return None
        return workspace, workspace.take_first(), np.empty(self._step_out.size)

    def fused_ready(self) -> DaqpWorkspace | None:
        """The DAQP workspace when the next step can be a compiled call that
        is not the workspace's first since set-up (compiled code that takes
        many steps passes ``first`` = False, :mod:`mjsim.fused_sample`), else None."""
        workspace = self._fused_workspace()
        return None if workspace is None or workspace.first else workspace

    @property
    def step_out(self) -> StepOut:
        """Where the compiled step writes in its output array."""
        return self._step_out

    def took_fused_steps(self, count: int, lower_changed: bool, nearest_h: float) -> None:
        """Account for ``count`` >= 1 accepted compiled steps whose results
        were logged without :meth:`finish_fused` (:mod:`mjsim.fused_sample`):
        what its accepted branch does for each of them, in sum
        (``lower_changed``: whether any step changed the lower bounds;
        ``nearest_h``: the last step's nearest barrier value)."""
        if lower_changed:
            self._lower_changed = True
        self._kernel.nearest_h = nearest_h
        self._rows_finite = True
        self.solves += count

    @property
    def step_context(self) -> np.ndarray | None:
        """The compiled step's context of this QP's buffers (None when it takes none)."""
        return self._step_context

    def finish_fused(self, p: np.ndarray, out: np.ndarray, first: bool,
                     workspace: DaqpWorkspace) -> QpResult:
        """The result of the compiled step at positions p (4, 2) [m] that
        wrote ``out`` (:meth:`fused_step`): DAQP's answer as it is when it is
        accepted and needs no certificate (no sampled-data bounds, or its skip
        test passed); else the rest of :meth:`solve` (OSQP, the relaxation,
        the certificate, the fallback), on the same floats and decisions as
        the two-call path."""
        layout_out = self._step_out
        if out[OUT_ACCEPTED] == 1.0:  # finish_c's accepted answer, and _finish's QpResult of it
            if out[OUT_LOWER_CHANGED]:
                self._lower_changed = True
            self._kernel.nearest_h = out[OUT_NEAREST]
            self._rows_finite = True
            self.solves += 1
            return QpResult.of_step(out, layout_out)
        (h_s, lower_changed, rows_finite, nearest, stage, exitflag, iterations, violation,
         update_flag, clear) = out[:OUT_ACCEPTED].tolist()
        self._kernel.nearest_h = nearest
        self._rows_finite = rows_finite == 1.0
        if lower_changed:
            self._lower_changed = True
        block = out[layout_out.block].reshape(-1, 7)
        if stage != STAGE_SOLVED:
            workspace.restore_first(first)  # nothing was handed to DAQP
            return self._finish(p, block, h_s, None, "non-finite state"
                                if stage == STAGE_BAD_STATE else "non-finite rows", False)
        solution = self._primary.finish_c(self._A, int(exitflag), int(iterations), violation,
                                          int(update_flag), out[layout_out.x], out[layout_out.y])
        if solution.x is None:
            self.osqp_fallbacks += 1
            solution = self._osqp.solve(self._A, self._lower, self._upper, True)
            self._lower_changed = False
            return self._finish(p, block, h_s, solution, None, False)  # the full certificate
        return self._finish(p, block, h_s, solution, None, clear == 1.0)

    def _finish(self, p: np.ndarray, block: np.ndarray, h_s: float,
                solution: QpSolution | None, rejected: str | None, clear: bool) -> QpResult:
        """:meth:`solve` after the first solve of the assembled rows at p:
        the rejection of rows no solver can take, the sampled-data
        relaxation, the fallback count and the certificate (skipped when
        ``clear``: its skip test passed on the compiled step)."""
        self.solves += 1
        if rejected is not None:  # rows no solver can take
            return self._rejected(block, h_s, rejected)
        iterations = solution.iterations
        relaxed = False
        if solution.x is None and self._zoh is not None and self._relax():
            relaxed = True
            self.relaxations += 1
            solution = self._solve_assembled()
            iterations += solution.iterations
        if solution.x is None:
            self.failures += 1
        result = self._result(solution, iterations, block, h_s)
        result.relaxed = relaxed
        if self._polygon_family is not None:
            result.h_polygon = np.array(self._polygon_family.h[::2])
        if self._zoh is not None and solution.x is not None:
            result.zoh_scale = 1.0 if clear and not relaxed else self._certify(p, result)
        return result

    def _fused_workspace(self) -> DaqpWorkspace | None:
        """The DAQP workspace when this step can be one compiled call
        (:mod:`controllers.qp_step_compiled`: every row family compiled, the
        C-API workspace set up), else None."""
        return self._primary.ready_workspace() if self._fusable else None

    def _solve_assembled(self) -> QpSolution:
        """The primary solver, then OSQP if it was DAQP and failed, on the
        assembled rows."""
        A, lower, upper = self._A, self._lower, self._upper
        solution = self._primary.solve(A, lower, upper, self._lower_changed)
        if solution.x is None and self._primary is not self._osqp:
            self.osqp_fallbacks += 1
            solution = self._osqp.solve(A, lower, upper, True)
        elif self._primary is not self._osqp:
            # OSQP has not seen these lower bounds; it gets them when it next runs.
            return solution
        self._lower_changed = False
        return solution

    @property
    def refinements(self) -> int:
        """OSQP solves re-run at REFINE_EPS (:class:`~controllers.qp_solvers.OsqpSolver`)."""
        return self._osqp.refinements

    @property
    def resetups(self) -> int:
        """OSQP instances set up afresh on a state as the last recovery."""
        return self._osqp.resetups

    def barrier_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Every barrier family's rows (obstacles, polygons, vehicles) at the
        last assembled state as (A (R, 8), upper (R,)): A vec(u) <= upper
        [m/s]; copies."""
        rows = self._barrier_rows
        return self._A[rows, :8].copy(), self._upper[rows].copy()

    def barrier_views(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`barrier_rows` without the copies when the barrier families
        are consecutive (views into the row buffers, made once: they show the
        last assembled state; the physics loop reads them once per control
        period and must not write them), else the copies."""
        if self._barrier_views is not None:
            return self._barrier_views
        return self.barrier_rows()

    def _relax(self) -> bool:
        """Raise the sampled-data bounds of the barrier rows to 0 (u = 0
        feasible again); False when none was negative."""
        rows = self._barrier_rows
        relaxed = self._relaxed[rows]
        if np.array_equal(relaxed, self._upper[rows]):
            return False
        self._upper[rows] = relaxed
        return True

    def _certify(self, p: np.ndarray, result: QpResult) -> float:
        """Scale ``result.u`` in place by the sampled-data certificate; returns alpha.

        Skipped (alpha = 1) when every barrier exceeds the distance any point
        can travel in the period, T max_k |u_k|, plus the projection's step:
        then no barrier can reach 0 within it."""
        zoh = self._zoh
        u = result.u
        (a0, b0), (a1, b1), (a2, b2), (a3, b3) = u.tolist()  # floats: 4 rows, no numpy calls
        speed = math.sqrt(max(a0 * a0 + b0 * b0, a1 * a1 + b1 * b1, a2 * a2 + b2 * b2,
                              a3 * a3 + b3 * b3))
        e_p = zoh.projection_allowance(self.params.delta_min) if self.params.projection_allowance \
            else 0.0
        if self._nearest_barrier() >= zoh.period * speed + e_p:
            return 1.0
        vehicle_radius = self.params.vehicle_radius
        if not (self._vehicle_rows or self._polygon_families and vehicle_radius > 0):
            vehicle_radius = 0.0
        alpha = safe_input_scale(p, u, zoh.period, self._centers, self._radii, vehicle_radius,
                                 projection=self.params.projection_allowance,
                                 polygons=tuple(self.params.polygon_obstacles))
        if alpha < 1.0:
            self.scaled_steps += 1
            u *= alpha
        return alpha

    def _rejected(self, block: np.ndarray, h_s: float, reason: str) -> QpResult:
        """The counted fallback for a state no solver was given."""
        self._lower_changed = True  # resend both bound vectors next time
        self.failures += 1
        return self._result(QpSolution(None, np.full(self.num_rows, np.nan), reason, 0), 0,
                            block, h_s)

    @staticmethod
    def _result(solution: QpSolution, iterations: int, block: np.ndarray,
                h_s: float) -> QpResult:
        """QpResult of an accepted solution, or of the fallback u = 0 when x is None."""
        x, status = solution.x, solution.status
        if x is None:
            u, slack, status = np.zeros((4, 2)), np.zeros(2), f"{status} (not certified)"
            y = np.full(solution.y.shape, np.nan)
        else:
            u, slack, y = x[:8].reshape(4, 2), x[8:10], solution.y
        return QpResult(u, slack, status, x is None, iterations, block, h_s, y=y)


class _RingRowsKernel:
    """CbfQp's row buffers filled by :func:`~controllers.rows_compiled.fill_ring_rows`.

    The edge, shape, CLF, disc and vehicle-disc families are written by the
    compiled kernel (bit for bit their Python fill); the convex-obstacle
    families, if any, keep their Python fill, written at their own rows.
    The constants are those the families hold, so both paths read the same
    floats; the CLF target is read from its family at every fill (the
    escape layer moves it).
    """

    def __init__(self, qp: CbfQp, families: dict[type, RowFamily]) -> None:
        params, zoh = qp.params, qp._zoh
        self._qp = qp
        self.clf: ClfTargetRows = families[ClfTargetRows]
        edges: EdgeRows = families[EdgeRows]
        shape: ShapeRows = families[ShapeRows]
        circle: ClfCircleRows = families[ClfCircleRows]
        discs: DiscObstacleRows = families[DiscObstacleRows]
        vehicles: VehicleDiscRows | None = families.get(VehicleDiscRows)
        c = np.zeros(NUM_CONSTANTS)
        c[layout.EDGE_LENGTH], c[layout.EDGE_GAIN] = edges.edge_length, edges.gain
        c[layout.ETA], c[layout.DELTA_MIN], c[layout.DELTA_MAX] = (shape.eta, shape.delta_min,
                                                                   shape.delta_max)
        c[layout.U_MAX] = shape.u_max
        c[layout.BETA_T] = self.clf.beta_T
        c[layout.STANDOFF], c[layout.BETA_C] = circle.standoff_radius, circle.beta_c
        c[layout.NORM_EPS] = NORM_EPS
        c[layout.GAMMA], c[layout.KAPPA] = discs.gamma, discs.kappa
        c[layout.EDGE_RHS_FLUSH] = EDGE_RHS_FLUSH
        if zoh is not None:
            T, V, W = zoh.period, zoh.vertex_speed, zoh.edge_rate
            c[layout.PERIOD] = T
            c[layout.ROT_TT], c[layout.ROT_WW] = T * T, W * W
            c[layout.ROT_TV], c[layout.ROT_WV] = T * V, W * V
            if params.projection_allowance:
                relative = 2.0 * V  # sampled_data.projection_allowance's stretch
                c[layout.STRETCH] = relative * relative * T * T / (2.0 * zoh.edge_length)
                c[layout.SAFETY_FACTOR] = PROJECTION_SAFETY_FACTOR
        self.constants = c
        self.rows = np.array([qp.row_shape, qp.row_clf_target, qp.row_clf_circle,
                               qp.row_obstacles.start,
                               qp.row_vehicles.start if vehicles is not None else -1],
                              dtype=np.int64)
        self.discs = np.array(discs.obstacles, dtype=float).reshape(-1, 3)
        self.vehicle_discs = (np.array(vehicles.obstacles, dtype=float).reshape(-1, 3)
                               if vehicles is not None else np.zeros((0, 3)))
        self.block = np.zeros((params.num_obstacles, 7))
        self.vehicle_h = np.full(4 * len(self.discs) if vehicles is not None else 0, math.inf)
        self.nearest_h = math.inf
        # The convex-obstacle families: Python fill, at their own entries and rows.
        self.python_families = [f for f in qp.families
                        if isinstance(f, (PolygonObstacleRows, VehiclePolygonRows))]
        flat, rows = [], []
        for family, block in zip(qp.families, qp.family_rows):
            if family in self.python_families:
                flat += [(block.start + r) * 10 + col for r, cols in enumerate(family.columns)
                         for col in cols]
                rows += range(block.start, block.stop)
        self.python_families_flat = np.array(flat, dtype=int)
        self.python_families_rows = np.array(rows, dtype=int)

    def step_context(self, skip: np.ndarray) -> np.ndarray:
        """The fused step's context of these buffers and the QP's (they live
        as long as the QP), with the skip test's (T, e_p) ``skip``."""
        qp = self._qp
        rows = qp._barrier_rows
        return step_context(self.constants, self.rows, self.discs, self.vehicle_discs, qp._A,
                            qp._lower, qp._upper, qp._relaxed, self.block, self.vehicle_h, skip,
                            sampled=qp._zoh is not None,
                            barrier_rows=rows if isinstance(rows, slice) else None)

    def fill(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """CbfQp._assemble at positions p (4, 2) [m]: (block (M, 7), h_s)."""
        qp, c = self._qp, self.constants
        c[layout.TARGET_X], c[layout.TARGET_Y] = self.clf.target
        h_s, lower_changed, qp._rows_finite, self.nearest_h = compiled_fill_ring_rows(
            p, c, self.rows, self.discs, self.vehicle_discs, qp._A, qp._lower, qp._upper,
            qp._relaxed, self.block, self.vehicle_h)
        if lower_changed:
            qp._lower_changed = True
        if self.python_families:
            try:
                self._fill_python(p)
            except ZeroDivisionError:
                qp._rows_finite = False
        return self.block.copy(), h_s

    def _fill_python(self, p: np.ndarray) -> None:
        """The convex-obstacle families' Python fill, at their rows."""
        rows = self.python_families_rows
        self._qp._fill_families(p, self.python_families, self.python_families_flat, rows, rows)

    def nearest(self) -> float:
        """The smallest h of the disc and vehicle-disc rows at the last fill [m]
        (inf without any; NaN propagates, so a degenerate state is always certified)."""
        return self.nearest_h
