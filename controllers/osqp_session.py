"""A persistent OSQP 1.x instance with a lean per-step path.

osqp's Python class ``osqp.OSQP`` wraps the compiled solver object it keeps
as ``OSQP._solver``. Its ``update`` clips the bounds and refreshes a cache
for derivatives, and its ``solve`` copies every info field into a new
namespace; at the size of eq. (19) that wrapper costs about 12 us of a
~45 us control step solved by OSQP (measured with osqp 1.1.3, before the
active-set solvers took most steps off OSQP), more than the
factorization update. :class:`OsqpSession` therefore calls the
compiled object's ``update_data_mat`` / ``update_data_vec`` / ``solve``
directly and reads ``info`` / ``solution`` from it; the same calls the
wrapper makes, without the bookkeeping nothing here uses (derivatives). Set-up
and settings go through the public API. If an osqp release drops the
compiled object's methods, the session falls back to the public API
(``use_public_api``), which tests/test_cbf_qp.py checks gives identical
iterates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
USABLE_STATUS = frozenset(int(s) for s in (osqp.SolverStatus.OSQP_SOLVED,
                                           osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
                                           osqp.SolverStatus.OSQP_MAX_ITER_REACHED))
"""Statuses whose iterate is worth certifying (the rest are infeasibility
certificates or errors)."""

_EXT_METHODS = ("update_data_mat", "update_data_vec", "solve", "info", "solution")


@dataclass(frozen=True)
class OsqpSolution:
    """One solve: status code and string, ADMM iterations, primal x (n,), dual y (m,)."""

    status_val: int
    status: str
    iterations: int
    x: np.ndarray
    y: np.ndarray


class OsqpSession:
    """OSQP set up once; each step updates A's values and the bounds, then solves warm.

    Args:
        P: Objective Hessian, CSC (n, n).
        A: Constraint matrix, CSC (m, n); its pattern is fixed from here on.
        lower, upper: Bounds (m,); +-inf allowed (clipped to OSQP_INFTY).
        settings: OSQP settings, passed to ``setup``.
        use_public_api: Force the public ``update`` / ``solve`` path.
    """

    def __init__(self, P: sp.csc_matrix, A: sp.csc_matrix, lower: np.ndarray,
                 upper: np.ndarray, settings: dict, use_public_api: bool = False) -> None:
        self._public = osqp.OSQP()
        self._public.setup(P, np.zeros(P.shape[0]), A, lower, upper, **settings)
        self._settings = dict(settings)
        self._infinity = float(self._public.constant("OSQP_INFTY"))
        ext = getattr(self._public, "_solver", None)
        self.uses_public_api = use_public_api or not all(hasattr(ext, a) for a in _EXT_METHODS)
        self._ext = None if self.uses_public_api else ext

    def update(self, ax: np.ndarray, lower: np.ndarray | None, upper: np.ndarray | None) -> bool:
        """New values of A's nonzeros (CSC order) and bounds; None keeps a bound vector.

        Returns False when OSQP rejected the bounds (l > u in some row) or
        the matrix (not quasi-definite, e.g. NaN values). Its data are then
        partly updated, so the caller must resend everything before the
        next solve. The public API prints OSQP's error and returns nothing,
        so there a rejection goes unseen; the compiled path reports it.
        """
        inf = self._infinity
        if lower is not None:
            lower = np.maximum(lower, -inf)
        if upper is not None:
            upper = np.minimum(upper, inf)
        if self._ext is None:
            kwargs = {"Ax": ax}
            if lower is not None:
                kwargs["l"] = lower
            if upper is not None:
                kwargs["u"] = upper
            self._public.update(**kwargs)
            return True
        if (lower is not None or upper is not None) and self._ext.update_data_vec(
                q=None, l=lower, u=upper):
            return False
        return not self._ext.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)

    def solve(self, eps: float | None = None, max_iter: int | None = None) -> OsqpSolution:
        """Solve warm-started; ``eps`` (eps_abs = eps_rel) and ``max_iter``
        override the settings for this solve only."""
        override = {}
        if eps is not None:
            override.update(eps_abs=eps, eps_rel=eps)
        if max_iter is not None:
            override.update(max_iter=max_iter)
        if override:
            self._public.update_settings(**override)
        try:
            if self._ext is None:
                result = self._public.solve(raise_error=False)
                info = result.info
                return OsqpSolution(int(info.status_val), str(info.status), int(info.iter),
                                    result.x, result.y)
            ext = self._ext
            ext.solve()
            info, solution = ext.info, ext.solution
            return OsqpSolution(int(info.status_val), info.status, int(info.iter),
                                solution.x, solution.y)
        finally:
            if override:
                self._public.update_settings(**{key: self._settings[key] for key in override})
