"""The outcome of one control step of eq. (19): :class:`QpResult`.

:class:`controllers.cbf_qp.CbfQp` returns one per :meth:`~controllers.cbf_qp.CbfQp.solve`.
A result built from the compiled step's output (:meth:`QpResult.of_step`,
an answer DAQP settled that needs no certificate, the common case) holds
``u`` as a view of that output and reads its other fields from it when
they are first asked for: on a slow interpreter each numpy view costs
about 0.5 us, and a controller needs only u.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controllers.qp_solvers import DAQP_STATUS
from controllers.qp_step_compiled import OUT_H_S, OUT_ITERATIONS, StepOut


class _FromStep:
    """A field of :class:`QpResult` kept in the slot of its name with a
    leading underscore; None there means "not read yet", and ``read(out,
    layout)`` then reads it from the step's output (:meth:`QpResult.of_step`)."""

    __slots__ = ("read", "slot")

    def __init__(self, read: Callable[[np.ndarray, StepOut], object]) -> None:
        self.read = read

    def __set_name__(self, owner: type, name: str) -> None:
        self.slot = owner.__dict__["_" + name]  # the slot's member descriptor

    def __get__(self, result: QpResult | None, owner: type | None = None) -> object:
        if result is None:
            return self
        value = self.slot.__get__(result)
        if value is None:
            value = self.read(*result._step)
            self.slot.__set__(result, value)
        return value


class QpResult:
    """Outcome of one control step.

    Attributes:
        u: Velocity input per UAV, shape (4, 2) [m/s]; zero after a fallback.
        slack: (zeta_1, zeta_2).
        status: The accepting solver's status string: DAQP_STATUS, or
            OSQP's ("solved"); "<status> (not certified)" on a fallback.
        fallback: True when the solution was rejected and u = 0 was sent.
        iterations: Iterations of the solver that produced ``u`` (DAQP
            working-set changes, or OSQP's ADMM iterations), summed over
            the relaxed re-solve.
        block: per disc obstacle m, [lambda*_m weights (4), p_lambda*_m (2)
            [m], h_m [m]], (M, 7); read as :attr:`lambda_weights`,
            :attr:`lambda_points` and :attr:`h_obstacle`.
        h_shape: h_s of eq. (6) [m^2].
        h_polygon: h per convex obstacle, (P,) [m], with the inflation the
            QP used (:class:`~controllers.cbf_rows.PolygonObstacleRows`).
        zoh_scale: alpha in [0, 1] by which the sampled-data certificate
            scaled the input (1: unchanged; always 1 without it).
        relaxed: The sampled-data rows' bounds were raised to 0 for this
            step, because the QP had no solution with them.
        y: The dual multipliers of the accepted solve, (num_rows,), aligned
            with :attr:`CbfQp.names`: y_r > 0 with row r at its upper bound,
            < 0 at its lower bound, 0 inactive; stationarity is
            P x + A^T y = 0 with P = diag(1 (x8), 2 w1, 2 w2) (eq. (19)'s
            KKT conditions). NaN on a fallback.

    A result of :meth:`of_step` reads slack, iterations, block, h_shape and
    y from the step's output when first asked (module docstring).
    """

    __slots__ = ("_block", "_h_shape", "_iterations", "_slack", "_step", "_y", "fallback",
                 "h_polygon", "relaxed", "status", "u", "zoh_scale")

    def __init__(self, u: np.ndarray, slack: np.ndarray, status: str, fallback: bool,
                 iterations: int, block: np.ndarray, h_shape: float, zoh_scale: float = 1.0,
                 relaxed: bool = False, h_polygon: np.ndarray | None = None,
                 y: np.ndarray | None = None) -> None:
        self.u, self._slack, self.status, self.fallback = u, slack, status, fallback
        self._iterations, self._block, self._h_shape = iterations, block, h_shape
        self.zoh_scale, self.relaxed = zoh_scale, relaxed
        self.h_polygon = np.zeros(0) if h_polygon is None else h_polygon
        self._y = np.zeros(0) if y is None else y
        self._step: tuple[np.ndarray, StepOut] | None = None

    @classmethod
    def of_step(cls, out: np.ndarray, layout_out: StepOut) -> QpResult:
        """The result of the accepted answer (DAQP_STATUS, no relaxation, no
        polygon rows, zoh_scale 1) that the compiled step wrote into ``out``."""
        result = cls.__new__(cls)
        result.u = out[layout_out.u].reshape(4, 2)
        result.status, result.fallback, result.zoh_scale, result.relaxed = (
            DAQP_STATUS, False, 1.0, False)
        result.h_polygon = NO_POLYGONS
        result._slack = result._iterations = result._block = result._h_shape = result._y = None
        result._step = (out, layout_out)
        return result

    slack = _FromStep(lambda out, layout_out: out[layout_out.slack])
    iterations = _FromStep(lambda out, layout_out: int(out[OUT_ITERATIONS]))
    block = _FromStep(lambda out, layout_out: out[layout_out.block].reshape(-1, 7))
    h_shape = _FromStep(lambda out, layout_out: float(out[OUT_H_S]))
    y = _FromStep(lambda out, layout_out: out[layout_out.y])

    @property
    def lambda_weights(self) -> np.ndarray:
        """lambda*_m of eq. (9), (M, 4)."""
        return self.block[:, :4]

    @property
    def lambda_points(self) -> np.ndarray:
        """p_lambda*_m, (M, 2) [m]."""
        return self.block[:, 4:6]

    @property
    def h_obstacle(self) -> np.ndarray:
        """h_lambda*_m = |p_lambda*,o| - R_o, (M,) [m], with the radii the QP used."""
        return self.block[:, 6]

    def __repr__(self) -> str:
        return (f"QpResult(status={self.status!r}, fallback={self.fallback}, "
                f"u={self.u.tolist()}, slack={self.slack.tolist()})")


NO_POLYGONS = np.zeros(0)
NO_POLYGONS.flags.writeable = False
"""QpResult.h_polygon of a QP without convex obstacles (shared: it has no entries)."""
