"""Solvers of the dense, strictly convex QP of eq. (19), behind one interface.

    minimize 1/2 x^T diag(p_diag) x   subject to   lower <= A x <= upper

with x in R^n (n = 10 for eq. (19)), A dense (m, n), the bounds (m,) and
+-inf allowed. :class:`~controllers.cbf_qp.CbfQp` assembles A and the
bounds in place at every control step and hands them to a solver's
``solve(A, lower, upper, lower_changed)``, which returns a
:class:`QpSolution`: x, the dual vector y (one multiplier per row of A,
in A's row order), a status string and an iteration count.

* :class:`DaqpSolver` (the default): DAQP, a dual active-set method with a
  C core (``daqp`` on PyPI). One workspace per QP; each step updates A and
  the bounds and starts from the previous step's active set, which at the
  control rate is almost always the optimal one (about one iteration per
  step on the paper run). An active-set solution is exact to rounding.
* :class:`OsqpSolver`: OSQP, the design card's solver (ADMM), warm-started
  on a fixed sparsity pattern, with two recovery solves. Selectable as the
  primary solver (``CbfQp(..., solver="osqp")``) for cross-checks, and the
  fallback whenever DAQP returns no accepted point.

Acceptance is the same for both: a point is returned only when its status
is a success and it meets every row to FEASIBILITY_TOL (a non-finite point
fails that test); otherwise ``x`` is None.

Dual convention (both solvers): y_r > 0 when row r is held at its upper
bound, y_r < 0 at its lower bound, 0 when inactive; stationarity reads
diag(p_diag) x + A^T y = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from controllers.daqp_c import EXIT_OPTIMAL, DaqpWorkspace, LayoutError, workspace_available
from controllers.osqp_session import SOLVED, OsqpSession

FEASIBILITY_TOL = 1e-6
"""Largest constraint violation an accepted solution may have [row units]."""

DAQP_SETTINGS = {"primal_tol": 1e-9}
"""DAQP's settings that differ from its defaults. primal_tol is the
violation below which DAQP stops adding rows to its working set; its
default, 1e-6, let solutions of paper states miss a row by up to 3e-7
(measured), and 1e-9 leaves at most 2e-12 on the 10001 states of the
paper run."""

DAQP_STATUS = "solved (daqp)"
"""QpSolution.status of an accepted DAQP solve."""

DAQP_EXIT_NAMES = {1: "solved (daqp)", 2: "soft optimal (daqp)", -1: "infeasible (daqp)",
                   -2: "cycling (daqp)", -3: "unbounded (daqp)",
                   -4: "iteration limit (daqp)", -5: "non-convex (daqp)",
                   -6: "overdetermined initial active set (daqp)"}
"""DAQP's exit flags as status strings (its documented codes)."""

DAQP_INFINITY = 1e30
"""Bounds are clipped to +-DAQP_INFINITY before they reach DAQP, the magnitude
its C core reads as "no bound". An infinite bound passed to ``Model.update``
turned the next solution into NaN with a success flag (daqp 0.11, measured
on random QPs whose unbounded rows change from one update to the next);
``setup`` took it."""

EQUALITY_SENSE = 5
"""DAQP's sense flag of an equality row (lower = upper)."""

OSQP_SETTINGS = {
    "eps_abs": 5e-7,
    "eps_rel": 0.0,
    "polishing": False,
    "max_iter": 60,
    "check_termination": 10,
    "warm_starting": True,
    "verbose": False,
}
"""OSQP settings of a step's first solve. The stopping test is absolute,
5e-7 on the primal and dual residuals, so a "solved" iterate meets every row
to about that, under FEASIBILITY_TOL (a relative test would scale with
|A x| ~ 1e2 on the CLF rows far from the target). Warm-started, most steps
stop at the first or second check (every 10 iterations); the 60-iteration
cap keeps a step that ADMM does not finish quickly cheap before the
recovery solves. OSQP's own polishing is off: it regularizes the KKT
system and misses bounds by ~1e-6 here."""

REFINE_EPS = 1e-9
"""Tolerance of the second OSQP solve when the first one is not accepted."""

RECOVERY_MAX_ITER = 4000
"""ADMM cap of the two recovery solves (OSQP's default)."""


@dataclass(frozen=True)
class QpSolution:
    """One solve.

    Attributes:
        x: The accepted minimizer, (n,); None when no point was accepted.
        y: Dual vector, (m,), aligned with A's rows (see the module
            docstring for its sign); NaN where the solver gave none.
        status: The solver's status string.
        iterations: Solver iterations (DAQP active-set changes, or ADMM
            iterations summed over OSQP's solves).
    """

    x: np.ndarray | None
    y: np.ndarray
    status: str
    iterations: int


def violation(A: np.ndarray, lower: np.ndarray, upper: np.ndarray, x: np.ndarray) -> float:
    """Largest amount by which A x leaves [lower, upper] [row units]; NaN -> NaN."""
    ax = A @ x
    over = ax - upper
    np.maximum(over, lower - ax, out=over)
    return float(over.max())


def _accepted(A, lower, upper, x) -> bool:
    """x meets every row to FEASIBILITY_TOL (False for a non-finite x)."""
    return violation(A, lower, upper, x) <= FEASIBILITY_TOL


class DaqpSolver:
    """DAQP with one persistent workspace, warm-started from the last active set.

    The workspace is driven through DAQP's C API
    (:class:`~controllers.daqp_c.DaqpWorkspace`: the same C calls as
    ``daqp.Model``'s ``update`` and ``solve``, the same answers, without the
    wrapper's per-call cost) when the installed DAQP is one whose C structs
    that module knows, and through ``daqp.Model`` otherwise or with
    ``use_c_api=False``.

    Args:
        p_diag: The objective's diagonal Hessian, (n,), positive.
        equality: Which rows are equalities, (m,) bool.
        use_c_api: Allow the C API path.
    """

    name = "daqp"

    def __init__(self, p_diag: np.ndarray, equality: np.ndarray, use_c_api: bool = True) -> None:
        import daqp

        self._daqp = daqp
        self._p_diag = np.asarray(p_diag, dtype=float)
        self._H = np.diag(self._p_diag)
        self._f = np.zeros(len(p_diag))
        self._sense = np.where(np.asarray(equality, dtype=bool), EQUALITY_SENSE, 0).astype(np.int32)
        self._model = None
        self._lower = self._upper = None
        self._workspace: DaqpWorkspace | None = None
        self.uses_c_api = use_c_api and workspace_available()
        """Steps go through DAQP's C API (False: through ``daqp.Model``)."""

    def solve(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              lower_changed: bool = True) -> QpSolution:
        """Solve at A (m, n) C-contiguous, bounds (m,); ``lower_changed`` is
        ignored (DAQP takes both bound vectors every step)."""
        if self.uses_c_api:
            try:
                return self._solve_c(A, lower, upper)
            except LayoutError:
                self.uses_c_api = False  # not DAQP 0.11's structs: the wrapper from now on
                self._workspace = None
        return self._solve_model(A, lower, upper)

    def _solve_c(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> QpSolution:
        """One step through :class:`~controllers.daqp_c.DaqpWorkspace`."""
        workspace = self._workspace
        if workspace is None:
            workspace = DaqpWorkspace(self._p_diag, self._sense, DAQP_SETTINGS["primal_tol"])
            self._workspace = workspace
        if not workspace.is_set_up:
            flag = workspace.setup(A, lower, upper)
            if flag < 0:
                return self._failed(A, f"setup failed ({flag}) (daqp)")
        return self.finish_c(A, *workspace.solve(A, lower, upper))

    def ready_workspace(self) -> DaqpWorkspace | None:
        """The C-API workspace when it is set up (a step can then be taken on
        it directly, :func:`controllers.qp_step_compiled.rows_and_solve`), else None."""
        workspace = self._workspace
        return workspace if self.uses_c_api and workspace is not None and workspace.is_set_up \
            else None

    def finish_c(self, A: np.ndarray, exitflag: int, iterations: int, worst: float,
                 update_flag: int, x: np.ndarray | None = None,
                 y: np.ndarray | None = None) -> QpSolution:
        """The QpSolution of a C-API step that returned (exitflag, iterations,
        violation, update_flag) (``DaqpWorkspace.solve``) on rows A; its x
        and y are copies of the workspace's answer, or ``x`` and ``y`` when
        the step has already copied it."""
        workspace = self._workspace
        if update_flag < 0:
            workspace.release()  # set up afresh next time
            return self._failed(A, "update rejected (daqp)")
        status = DAQP_EXIT_NAMES.get(exitflag) or f"exit flag {exitflag} (daqp)"
        ok = exitflag == EXIT_OPTIMAL and worst <= FEASIBILITY_TOL
        y = workspace.lam.copy() if y is None else y
        x = (workspace.x.copy() if x is None else x) if ok else None
        if exitflag < 0:
            workspace.release()  # as below: a failed solve leaves the working set unknown
        return QpSolution(x, y, status, iterations)

    def _solve_model(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> QpSolution:
        """One step through ``daqp.Model``."""
        if self._lower is None or self._lower.shape != lower.shape:
            self._lower, self._upper = np.empty_like(lower), np.empty_like(upper)
        lower = np.maximum(lower, -DAQP_INFINITY, out=self._lower)
        upper = np.minimum(upper, DAQP_INFINITY, out=self._upper)
        model = self._model
        if model is None:
            model = self._daqp.Model()
            flag = model.setup(self._H, self._f, A, upper, lower, self._sense)
            flag = flag[0] if isinstance(flag, tuple) else flag
            if flag < 0:
                return self._failed(A, f"setup failed ({flag}) (daqp)")
            model.settings = DAQP_SETTINGS
            self._model = model
        elif model.update(A=A, bupper=upper, blower=lower) < 0:
            self._model = None  # set up afresh next time
            return self._failed(A, "update rejected (daqp)")
        x, _, exitflag, info = model.solve()
        y = np.array(info["lam"], dtype=float)
        status = DAQP_EXIT_NAMES.get(exitflag) or f"exit flag {exitflag} (daqp)"
        ok = exitflag == 1 and _accepted(A, lower, upper, x)
        if exitflag < 0:
            # A failed solve leaves DAQP's working set in an unknown state;
            # the next step starts from a fresh workspace.
            self._model = None
        return QpSolution(np.array(x) if ok else None, y, status, int(info["iterations"]))

    @staticmethod
    def _failed(A: np.ndarray, status: str) -> QpSolution:
        return QpSolution(None, np.full(A.shape[0], np.nan), status, 0)


class OsqpSolver:
    """OSQP on a fixed sparsity pattern, warm-started, with two recovery solves.

    Each step updates A's values (at ``pattern``) and the bounds, then:
    a solve with OSQP_SETTINGS; if not accepted, one at REFINE_EPS (warm);
    if still not, a fresh OSQP instance on this state (new scaling, cold).
    :attr:`refinements` and :attr:`resetups` count the two recoveries.

    Args:
        p_diag: The objective's diagonal Hessian, (n,), positive.
        pattern: (rows, cols) of every entry of A that may be non-zero, in
            CSC order (column by column, rows ascending); fixed.
        use_public_api: Drive OSQP through ``osqp.OSQP``'s public update /
            solve (see :class:`~controllers.osqp_session.OsqpSession`).
    """

    name = "osqp"

    def __init__(self, p_diag: np.ndarray, pattern: tuple[np.ndarray, np.ndarray],
                 use_public_api: bool = False) -> None:
        self._P = sp.diags(np.asarray(p_diag, dtype=float)).tocsc()
        self._rows, self._cols = (np.asarray(v, dtype=int) for v in pattern)
        self._n = len(p_diag)
        self._flat = self._rows * self._n + self._cols
        self._use_public_api = use_public_api
        self.session: OsqpSession | None = None
        self.refinements = 0
        self.resetups = 0
        self._send_lower = False

    def setup(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Create the OSQP instance on this state's data (so that its Ruiz
        equilibration sees real magnitudes)."""
        m = A.shape[0]
        ax = A.reshape(-1).take(self._flat)
        A0 = sp.csc_matrix((ax, (self._rows, self._cols)), shape=(m, self._n))
        A0.sort_indices()
        if A0.nnz != self._rows.size:
            raise RuntimeError("OSQP pattern lost an explicit zero")
        self.session = OsqpSession(self._P, A0, lower, upper, OSQP_SETTINGS,
                                   use_public_api=self._use_public_api)
        self._send_lower = False

    def solve(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              lower_changed: bool = True) -> QpSolution:
        """Solve at A (m, n), bounds (m,). ``lower_changed`` False lets the
        update skip the lower bounds (unchanged since the last call)."""
        if self.session is None:
            self.setup(A, lower, upper)
        elif not self.session.update(A.reshape(-1).take(self._flat),
                                     lower if (lower_changed or self._send_lower) else None,
                                     upper):
            self._send_lower = True  # OSQP's data are partly updated: resend both next time
            return QpSolution(None, np.full(A.shape[0], np.nan), "update rejected", 0)
        else:
            self._send_lower = False
        solution = self.session.solve()
        iterations = solution.iterations
        if not self._ok(solution, A, lower, upper):
            self.refinements += 1
            solution = self.session.solve(eps=REFINE_EPS, max_iter=RECOVERY_MAX_ITER)
            iterations += solution.iterations
        if not self._ok(solution, A, lower, upper):
            self.resetups += 1
            self.setup(A, lower, upper)
            solution = self.session.solve(max_iter=RECOVERY_MAX_ITER)
            iterations += solution.iterations
        ok = self._ok(solution, A, lower, upper)
        return QpSolution(np.array(solution.x) if ok else None, np.array(solution.y),
                          solution.status, iterations)

    @staticmethod
    def _ok(solution, A, lower, upper) -> bool:
        return solution.status_val == SOLVED and _accepted(A, lower, upper, solution.x)


SOLVERS = ("daqp", "osqp")
"""Names accepted by :class:`~controllers.cbf_qp.CbfQp`'s ``solver``."""
