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
                      (one per contact witness, :mod:`controllers.convex`)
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

Each step first re-solves the previous step's active set on the new rows
(the hot start of :meth:`CbfQp.solve`), which certifies the exact optimum on
almost every step at the control rate. When it does not, OSQP runs: set up
once with a fixed sparsity pattern, each step updates the matrix values and
bounds and warm-starts (:class:`~controllers.osqp_session.OsqpSession`),
and an iterate is accepted only when certified (:meth:`CbfQp._certified`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.linalg.lapack import dposv as _dposv

from controllers.cbf_rows import (
    EDGE_RHS_FLUSH,  # noqa: F401  (re-exported: mjsim.bench_qp, tests)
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
from controllers.osqp_session import SOLVED, USABLE_STATUS, OsqpSession, OsqpSolution
from controllers.sampled_data import ZohBounds, safe_input_scale

OSQP_SETTINGS = {
    "eps_abs": 5e-7,
    "eps_rel": 0.0,
    "polishing": False,
    "max_iter": 60,
    "check_termination": 10,
    "warm_starting": True,
    "verbose": False,
}
"""OSQP settings, for the steps the hot start of :meth:`CbfQp.solve` does
not certify (0.2 % of a physics run; every step with ``hot_start=False``).
The stopping test is absolute, 5e-7 on the primal and dual residuals, so a
"solved" iterate meets every row to about that, under FEASIBILITY_TOL (a
relative test would scale with |A x| ~ 1e2 on the CLF rows far from the
target). Warm-started, most steps stop at the first or second check (every
10 iterations). The rest, LP-like states far from the target and about a
fifth of a physics run's (vehicle rows, noisy states), are finished by the
active-set steps of :meth:`CbfQp._certified` from OSQP's iterate, which is
why ADMM is capped at 60 iterations rather than OSQP's default 4000
(measured with OSQP on every step of the paper's physics states: mean step
71 us against 85 us at a cap of 200). OSQP's own polishing is off: it
regularizes the KKT system and misses bounds by ~1e-6 here."""

FEASIBILITY_TOL = 1e-6
"""Largest constraint violation an accepted solution may have [row units]."""

REFINE_EPS = 1e-9
"""Tolerance of the second OSQP solve when the first one cannot be certified."""

RECOVERY_MAX_ITER = 4000
"""ADMM cap of the two recovery solves (OSQP's default). They run only when
every active-set certificate has failed, which no state of the paper's
physics runs or mass sweeps reached after the dual active-set method was
added (it took degenerate states, with as many active rows as variables,
just outside the safe set)."""

ACTIVE_TOL = 1e-7
"""|y| above which OSQP's dual marks a row active (the first active-set guess)."""

PRIMAL_ACTIVE_TOL = 1e-4
"""Relative distance to a bound at which OSQP's iterate marks a row active
(the second active-set guess)."""

ACTIVE_SET_ITERATIONS = 20
"""Cap on the active-set iterations that certify a solution OSQP left inexact."""

DUAL_ACTIVE_SET_ITERATIONS = 50
"""Cap on the rows the last-resort dual active-set method adds."""

HOT_START_STATUS = "solved (active set, hot start)"
"""QpResult.status of a step certified from the previous step's active set."""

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
class QpResult:
    """Outcome of one control step.

    Attributes:
        u: Velocity input per UAV, shape (4, 2) [m/s]; zero after a fallback.
        slack: (zeta_1, zeta_2).
        status: OSQP's status string ("solved", "primal infeasible", ...),
            or HOT_START_STATUS when the previous step's active set,
            re-solved on this step's rows, certified the optimum without OSQP.
        fallback: True when the solution was rejected and u = 0 was sent.
        iterations: ADMM iterations (0 on a hot start).
        lambda_weights: lambda*_m, (M, 4); lambda_points: (M, 2) [m].
        h_obstacle: h_lambda*_m = |p_lambda*,o| - R_o, (M,) [m], with the
            radii the QP used.
        h_shape: h_s of eq. (6) [m^2].
        h_polygon: h per convex obstacle, (P,) [m], with the inflation the
            QP used (:class:`~controllers.cbf_rows.PolygonObstacleRows`).
        zoh_scale: alpha in [0, 1] by which the sampled-data certificate
            scaled the input (1: unchanged; always 1 without it).
        relaxed: The sampled-data rows' bounds were raised to 0 for this
            step, because the QP had no solution with them.
    """

    u: np.ndarray
    slack: np.ndarray
    status: str
    fallback: bool
    iterations: int
    lambda_weights: np.ndarray
    lambda_points: np.ndarray
    h_obstacle: np.ndarray
    h_shape: float
    zoh_scale: float = 1.0
    relaxed: bool = False
    h_polygon: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class ConstraintRows:
    """Dense rows of eq. (19) at one state: lower <= A x <= upper.

    A has shape (m, 10); ``names`` labels each row.
    """

    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: list[str] = field(default_factory=list)


def _solve_gram(gram: np.ndarray, b: np.ndarray) -> np.ndarray:
    """nu with gram nu = b for a symmetric positive semidefinite gram:
    Cholesky (LAPACK dposv) when it is positive definite, else least squares
    (a rank-deficient, degenerate working set). The callers' gram and b are
    finite (rows of a finite state), so a successful factorization gives a
    finite nu; their row checks would reject a non-finite one anyway."""
    if b.size == 0:
        return b.copy()
    _, nu, info = _dposv(gram, b)
    if info == 0:
        return nu
    return np.linalg.lstsq(gram, b, rcond=None)[0]


class CbfQp:
    """Eq. (19) with a persistent OSQP instance.

    Args:
        params: QP parameters.
        use_public_api: Drive OSQP through ``osqp.OSQP``'s public
            ``update``/``solve`` instead of the lean path of
            :class:`~controllers.osqp_session.OsqpSession` (same iterates).
        hot_start: Try the previous step's active set first (see
            :meth:`solve`); False runs OSQP on every step.
    """

    def __init__(self, params: QpParams, use_public_api: bool = False,
                 hot_start: bool = True) -> None:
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
        self._fills = [f.fill for f in self._filled_families]
        self._num_state_rows = sum(f.num_rows for f in self._filled_families)
        """Rows whose bound _assemble writes (the leading ones)."""
        self._ring = RingFloats()
        self._barrier_rows = np.concatenate(
            [np.arange(r.start, r.stop) for f, r in zip(self.families, self.family_rows)
             if f.barrier] or [np.zeros(0, dtype=int)])
        self._relaxed_upper: list[float] = []  # the barrier rows' bounds with u = 0 feasible
        # Every row as an upper bound, G x <= h (the active-set methods'
        # form): rows 0..m-1 are A x <= upper, the last 8 are -u <= u_max,
        # the box's lower sides (the only two-sided inequality rows, and
        # constant). A and upper are views of G's and h's leading rows, so
        # assembly keeps both forms current.
        self._G = np.zeros((self.num_rows + 8, 10))
        self._h = np.full(self.num_rows + 8, np.inf)
        self._A = self._G[: self.num_rows]
        self._A_flat = self._A.reshape(-1)  # a view: writes land in _A and _G
        self._upper = self._h[: self.num_rows]
        self._G[self.num_rows:, :8] = -np.eye(8)
        self._h[self.num_rows:] = params.u_max
        for r, c, v in constants:
            self._A[r, c] = v
        self._lower = np.full(self.num_rows, -np.inf)
        self._has_lower = np.zeros(self.num_rows, dtype=bool)
        self._is_equality = np.zeros(self.num_rows, dtype=bool)
        for family, rows in zip(self.families, self.family_rows):
            if family.fixed_bounds is not None:
                self._lower[rows], self._upper[rows] = family.fixed_bounds
                self._has_lower[rows] = True
            if family.equality:
                self._has_lower[rows] = self._is_equality[rows] = True
        self._equality_rows = np.flatnonzero(self._is_equality).tolist()
        self._lower_only = np.flatnonzero(self._has_lower & ~self._is_equality)
        if not np.array_equal(self._lower_only, np.arange(self.num_rows)[self.row_box]):
            raise AssertionError("G's lower rows must be the box rows")
        self._num_equality = int(self._is_equality.sum())
        if not self._is_equality[: self._num_equality].all():
            raise AssertionError("equality families must come first")
        self._edge_rhs: list[float] = []
        self._lower_changed = False
        self._previous_active: np.ndarray | list[int] | None = None
        """The last certified solution's active set: OSQP's dual y, or the
        working set of :meth:`_active_set`."""
        self._use_public_api = use_public_api
        self._hot_start = hot_start

        p_diag = np.r_[np.ones(8), 2 * params.w1, 2 * params.w2]
        self._p_diag = p_diag
        self._p_inv = 1.0 / p_diag
        P = sp.diags(p_diag).tocsc()
        self._P = P
        self._solver: OsqpSession | None = None
        self.failures = 0
        self.refinements = 0
        self.resetups = 0
        self.hot_starts = 0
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
        one call per buffer.

        Returns:
            (block, h_s): per disc obstacle [lambda*_m weights (4),
            p_lambda*_m (2), h_m], shape (M, 7), and h_s of eq. (6).
        """
        ring = self._ring
        ring.update(p)
        if self._zoh is not None and self.params.projection_allowance:
            ring.projection_allowance = self._zoh.projection_allowance(ring.d13)
        relaxed = self._relaxed_upper
        relaxed.clear()
        vals: list[float] = []
        upper: list[float] = []
        for fill in self._fills:
            fill(ring, vals, upper, relaxed)
        self._A_flat[self._fill_flat] = vals
        self._upper[: self._num_state_rows] = upper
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

    # ------------------------------------------------------------- solve

    def solve(self, p: np.ndarray) -> QpResult:
        """Solve eq. (19) at positions p (4, 2) [m].

        Hot start: at the control rate the optimal active set rarely
        changes between steps, so the previous step's working set is first
        re-solved on this step's rows by :meth:`_active_set` (usually one
        Cholesky solve of the working rows' Gram matrix). It returns only a KKT point,
        which for this strictly convex QP is the unique optimum, exact to
        rounding rather than to OSQP's tolerance. On the paper scenario
        99.7 % of the kinematic run's steps and 99.8 % of the physics run's
        end here (README, "How the QP is solved"); :attr:`hot_starts`
        counts them.

        Otherwise OSQP runs, warm-started, and its answer is accepted only
        when it is certified (see :meth:`_certified`): OSQP reports
        ``solved`` and it meets every row to FEASIBILITY_TOL, or an
        active-set step finishes OSQP's iterate. Otherwise OSQP is re-run
        at REFINE_EPS, then re-set-up on this state; if that fails too, the
        documented fallback u = 0 is returned (hover: Theorem 4's
        always-feasible input), ``fallback`` is set and :attr:`failures` is
        incremented.

        With ``sampled_data_period`` > 0 two steps follow (see
        :mod:`controllers.sampled_data`): if the QP has no certified solution
        with the sampled-data bounds, it is solved again with those bounds
        raised to 0 (u = 0 then meets every barrier row: Theorem 4), counted
        in :attr:`relaxations`; and the input is scaled by the certificate
        :func:`~controllers.sampled_data.safe_input_scale`, so that every
        barrier holds on the whole held period (``QpResult.zoh_scale``,
        :attr:`scaled_steps`).
        """
        block, h_s = self._assemble(p)
        self.solves += 1
        if not math.isfinite(float(p.sum())):  # NaN or inf: rows OSQP cannot take
            return self._rejected(block, h_s, "non-finite state")
        x, status, iterations = self._solve_assembled()
        relaxed = False
        if x is None and self._zoh is not None and self._relax():
            relaxed = True
            self.relaxations += 1
            x, status, more = self._solve_assembled()
            iterations += more
        if x is None:
            self.failures += 1
        result = self._result(x, status, iterations, block, h_s)
        result.relaxed = relaxed
        if self._polygon_family is not None:
            result.h_polygon = np.array(self._polygon_family.h[::2])
        if self._zoh is not None and x is not None:
            result.zoh_scale = self._certify(p, result)
        return result

    def _solve_assembled(self) -> tuple[np.ndarray | None, str, int]:
        """The hot start, then the OSQP chain, on the assembled rows.

        Returns (x, status, ADMM iterations); x is None when nothing could
        be certified."""
        previous = self._previous_working_set() if self._hot_start else None
        if previous is not None:
            try:
                refined = self._active_set(previous)
            except np.linalg.LinAlgError:
                refined = None
            if refined is not None:
                x, self._previous_active = refined
                self.hot_starts += 1
                return x, HOT_START_STATUS, 0
        # A set the hot start just rejected fails again on the same rows.
        retry_previous = previous is None
        if self._solver is None:
            self._setup()
        elif not self._solver.update(self._A_flat.take(self._nz_flat),
                                     self._lower if self._lower_changed else None,
                                     self._upper):
            self._lower_changed = True  # resend both bound vectors next time
            return None, "update rejected", 0
        self._lower_changed = False
        solution = self._solver.solve()
        iterations = solution.iterations
        x = self._certified(solution, retry_previous)
        if x is None:
            # Recovery 1: tighter tolerance, warm-started.
            self.refinements += 1
            solution = self._solver.solve(eps=REFINE_EPS, max_iter=RECOVERY_MAX_ITER)
            iterations += solution.iterations
            x = self._certified(solution, retry_previous)
        if x is None:
            # Recovery 2: a fresh OSQP instance on this state (new scaling, cold start).
            self.resetups += 1
            self._setup()
            solution = self._solver.solve(max_iter=RECOVERY_MAX_ITER)
            iterations += solution.iterations
            x = self._certified(solution, retry_previous)
        return x, solution.status, iterations

    def barrier_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Every barrier family's rows (obstacles, polygons, vehicles) at the
        last assembled state as (A (R, 8), upper (R,)): A vec(u) <= upper
        [m/s]; copies."""
        rows = self._barrier_rows
        return self._A[rows, :8], self._upper[rows]

    def _relax(self) -> bool:
        """Raise the sampled-data bounds of the barrier rows to 0 (u = 0
        feasible again); False when none was negative."""
        rows = self._barrier_rows
        relaxed = self._relaxed_upper
        if relaxed == self._upper[rows].tolist():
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
        speed = math.sqrt(float((u * u).sum(axis=1).max()))
        e_p = zoh.projection_allowance(self.params.delta_min) if self.params.projection_allowance \
            else 0.0
        nearest = min(min(result.h_obstacle.tolist(), default=math.inf),
                      min(self._vehicle_family.h if self._vehicle_rows else (),
                          default=math.inf))
        for family in self._polygon_families:
            nearest = min(nearest, min(family.h, default=math.inf))
        if nearest >= zoh.period * speed + e_p:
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
        """The counted fallback for a state OSQP was not given (or refused)."""
        self._lower_changed = True  # resend both bound vectors next time
        self.failures += 1
        return self._result(None, reason, 0, block, h_s)

    @staticmethod
    def _result(x: np.ndarray | None, status: str, iterations: int, block: np.ndarray,
                h_s: float) -> QpResult:
        """QpResult of solution x (10,), or of the fallback u = 0 when x is None."""
        if x is None:
            u, slack, status = np.zeros((4, 2)), np.zeros(2), f"{status} (not certified)"
        else:
            u, slack = x[:8].reshape(4, 2), x[8:10]
        return QpResult(u=u, slack=slack, status=status, fallback=x is None,
                        iterations=iterations, lambda_weights=block[:, :4],
                        lambda_points=block[:, 4:6], h_obstacle=block[:, 6], h_shape=h_s)

    def _previous_working_set(self) -> list[int] | None:
        """The last certified step's active set as a working set, or None."""
        previous = self._previous_active
        if isinstance(previous, np.ndarray):  # OSQP's dual of the last solve
            return self._active_from_dual(previous)
        return previous

    def _setup(self) -> None:
        """Create the OSQP instance on the current state's data, so that its
        Ruiz equilibration sees real magnitudes; the pattern is fixed."""
        ax = self._A_flat.take(self._nz_flat)
        A0 = sp.csc_matrix((ax, (self._nz_rows, self._nz_cols)), shape=(self.num_rows, 10))
        A0.sort_indices()
        if A0.nnz != self._nz_rows.size:
            raise RuntimeError("OSQP pattern lost an explicit zero")
        self._solver = OsqpSession(self._P, A0, self._lower, self._upper, OSQP_SETTINGS,
                                   use_public_api=self._use_public_api)
        self._lower_changed = False

    def _violation(self, x: np.ndarray) -> float:
        """Largest amount by which A x leaves [lower, upper]."""
        ax = self._A @ x
        over = ax - self._upper
        np.maximum(over, self._lower - ax, out=over)
        return float(over.max())

    def _certified(self, solution: OsqpSolution, retry_previous: bool = True
                   ) -> np.ndarray | None:
        """A feasible, optimal point from this OSQP result, or None.

        OSQP's iterate is taken when OSQP reports ``solved`` and it meets
        every row to FEASIBILITY_TOL (the common case; a non-finite iterate
        fails that test too). Otherwise :meth:`_active_set`, which returns
        only KKT points, is seeded with the previous step's active set
        (unless ``retry_previous`` is False: the hot start just failed with
        it on these rows), then with
        the active set guessed from OSQP's dual and from its primal iterate;
        last, :meth:`_dual_active_set` solves from scratch.
        """
        status, x = solution.status_val, solution.x
        if status not in USABLE_STATUS:
            # An infeasibility verdict or an error: no iterate to start from,
            # but the dual method needs none (and returns None if the rows
            # really are infeasible).
            return self._dual_active_set()
        if status == SOLVED and self._violation(x) <= FEASIBILITY_TOL:
            self._previous_active = solution.y  # the next step's first guess, if needed
            return x
        y = solution.y
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            return None
        guesses = [self._active_from_dual(y), self._active_from_primal(x)]
        previous = self._previous_working_set() if retry_previous else None
        if previous is not None:
            guesses.insert(0, previous)
        try:
            for working in guesses:
                refined = self._active_set(working)
                if refined is not None:
                    x, self._previous_active = refined
                    return x
            return self._dual_active_set()
        except np.linalg.LinAlgError:  # numerically singular working set: not certified
            return None

    def _active_from_dual(self, y: np.ndarray) -> list[int]:
        """Working set (rows of G x <= h, see ``__init__``) from OSQP's dual y:
        the equality rows, then y > ACTIVE_TOL at the upper bound and
        y < -ACTIVE_TOL at the lower one."""
        upper = np.flatnonzero((y > ACTIVE_TOL) & ~self._is_equality)
        lower = np.flatnonzero(y[self._lower_only] < -ACTIVE_TOL) + self.num_rows
        return self._equality_rows + upper.tolist() + lower.tolist()

    def _active_from_primal(self, x: np.ndarray) -> list[int]:
        """Working set from OSQP's iterate: rows within PRIMAL_ACTIVE_TOL
        (relative) of a bound."""
        ax = self._A @ x
        upper = self._upper - ax <= PRIMAL_ACTIVE_TOL * (1.0 + np.abs(self._upper))
        upper = np.flatnonzero(upper & ~self._is_equality)
        lower_rows = self._lower_only
        bound = self._lower[lower_rows]
        lower = np.flatnonzero(ax[lower_rows] - bound
                               <= PRIMAL_ACTIVE_TOL * (1.0 + np.abs(bound))) + self.num_rows
        return self._equality_rows + upper.tolist() + lower.tolist()

    def _dual_active_set(self) -> np.ndarray | None:
        """Goldfarb-Idnani dual active-set method on the signed rows G x <= h.

        The last-resort certificate: it needs no feasible start (unlike a
        primal method from Theorem 4's hover point, which fails for states
        just outside the safe set) and keeps its working set linearly
        independent, so degenerate optima (as many active rows as
        variables) do not make it cycle. Goldfarb and Idnani, Math.
        Programming 27 (1983) 1-33, with P = diag and the working-set solves
        redone each iteration (at most 10 rows).

        Starts at the minimum of 1/2 x^T P x on the equality rows; the
        multipliers of the working inequality rows stay >= 0 throughout
        (dual feasibility), and the most violated row is added, releasing
        working rows whose multiplier would turn negative, until every row
        holds. Returns the optimum, or None (infeasible, or the cap).
        """
        G, h = self._G, self._h
        p_inv = self._p_inv
        eq = self._equality_rows
        n_eq = len(eq)
        a = G[eq]
        nu = _solve_gram((a * p_inv) @ a.T, h[eq])
        x = (nu @ a) * p_inv
        working = list(eq)
        multipliers = (-nu).tolist()  # lambda of P x + G_W^T lambda = 0
        for _ in range(DUAL_ACTIVE_SET_ITERATIONS):
            excess = G @ x - h
            excess[working] = -np.inf
            row = int(excess.argmax())
            violation = float(excess[row])
            if violation <= FEASIBILITY_TOL:
                # A posteriori KKT check: the working set, solved again from
                # scratch, must be a KKT point (multiplier signs included)
                # at this x.
                verified = self._active_set(working)
                if verified is None or np.abs(verified[0] - x).max() > FEASIBILITY_TOL:
                    return None
                return x
            n_p = G[row]
            added = 0.0  # the new row's multiplier
            while True:  # take the step that satisfies `row`, releasing rows on the way
                a = G.take(working, axis=0)
                a_pinv = a * p_inv
                r = _solve_gram(a_pinv @ a.T, a_pinv @ n_p)
                z = (n_p - r @ a) * p_inv  # primal direction, G_W z = 0
                curvature = float(n_p @ z)
                full = violation / curvature if curvature > 1e-12 * float(n_p @ n_p) else math.inf
                partial, release = math.inf, -1
                for position in range(n_eq, len(working)):
                    if r[position] > 1e-12 and multipliers[position] / r[position] < partial:
                        partial, release = multipliers[position] / r[position], position
                step = min(full, partial)
                if step == math.inf:
                    return None  # the rows cannot all hold: infeasible
                if full < math.inf:
                    x = x - step * z
                    violation -= step * curvature
                multipliers = [m - step * ri for m, ri in zip(multipliers, r.tolist())]
                added += step
                if step == full:
                    working.append(row)
                    multipliers.append(added)
                    break
                del working[release], multipliers[release]
        return None

    def _active_set(self, working: list[int]) -> tuple[np.ndarray, list[int]] | None:
        """Primal-dual active-set iterations from a guessed working set.

        On the rows as upper bounds, G x <= h (see ``__init__``; an equality
        row is its upper copy with a multiplier of free sign), each
        iteration solves min 1/2 x^T P x with the working rows held at
        equality: x = P^-1 G_W^T nu with (G_W P^-1 G_W^T) nu = h_W,
        multipliers lambda = -nu. An inequality row with lambda < 0 (nu > 0)
        is released; else the most violated row is added; else x is returned
        with the final working set if it is a KKT point of this strictly
        convex QP, hence its unique optimum: every row met to
        FEASIBILITY_TOL, the working rows held to FEASIBILITY_TOL,
        stationarity exact by construction. None after ACTIVE_SET_ITERATIONS
        or when the working set cannot be solved accurately.
        """
        G, h = self._G, self._h
        p_inv = self._p_inv
        n_eq = len(self._equality_rows)
        working = list(working)
        for _ in range(ACTIVE_SET_ITERATIONS):
            a = G.take(working, axis=0)
            a_pinv = a * p_inv
            nu = _solve_gram(a_pinv @ a.T, h.take(working))
            multipliers = nu.tolist()
            inequality = multipliers[n_eq:]
            if inequality:
                worst = max(inequality)
                if worst > ACTIVE_TOL * (1.0 + max(map(abs, multipliers))):
                    del working[n_eq + inequality.index(worst)]
                    continue
            x = nu @ a_pinv
            excess = G @ x
            excess -= h
            row = int(excess.argmax())
            if excess[row] <= FEASIBILITY_TOL:
                held = max(map(abs, excess.take(working).tolist()), default=0.0)
                return (x, working) if held <= FEASIBILITY_TOL else None
            if row in working:  # a working row not held: the solve was inaccurate
                return None
            working.append(row)
        return None
