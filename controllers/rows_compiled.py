"""The ring's rows of eq. (19) as scalar code on preallocated arrays, compiled by numba.

:class:`~controllers.cbf_qp.CbfQp` fills its row buffers at every control
step. The row families of :mod:`controllers.cbf_rows` do it in Python
floats, appending to lists that are written with one call per buffer
(58 us a step on the paper states here, 94 us with the safety rows and
the sampled-data bound, measured alone: most of a QP step; compiled, 8.6
and 9.8 us a call from Python).
:func:`fill_ring_rows` writes the same rows straight into the buffers, for
every family whose rows depend only on the ring and on discs:

==================  ====================================  ==========================
family              rows                                  paper
==================  ====================================  ==========================
EdgeRows            <u_i - u_j, e_ij> = -k (|p_ij| - d)    eq. (4), stabilized
ShapeRows           -dh_s/dt <= eta h_s^3                  eq. (7)
ClfTargetRows       4 dU_1/dt + beta_T |p_cT|^2 <= zeta_1  eq. (19), first CLF
ClfCircleRows       dU_2/dt + beta_c (|p_1c|-R)^2 <= zeta_2  eq. (19), second CLF
DiscObstacleRows    -<u_lambda*, n> <= gamma h^3 + kappa h  eq. (18) (+ sampled data)
VehicleDiscRows     -<u_k, n_k> <= gamma h^3 + kappa h      safety extension
==================  ====================================  ==========================

Each family is written out term for term and in the same order as its
``fill`` (the families' docstrings give the rows' meaning), with Python's
``min``/``max``/``abs`` spelled as the comparisons they make (``min(a, b)``
is ``b if b < a else a``; NaN included) and Python's ``x ** 3`` (C ``pow``)
as ``x ** 3.0``. Compiled without fastmath, the arithmetic is IEEE as
written, so the buffers hold the Python families' floats bit for bit
(tests/test_rows_compiled.py). The convex-obstacle families keep their
Python fill around the compiled witness search of
:mod:`controllers.convex_compiled`.

numba is optional (the ``[fast]`` extra): without it, or with
``NUMBA_DISABLE_JIT=1``, :data:`compiled_fill_ring_rows` is None and
CbfQp keeps the families' Python fill.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit

# Layout of the ``constants`` vector of fill_ring_rows (float64).
EDGE_LENGTH, EDGE_GAIN, ETA, DELTA_MIN, DELTA_MAX, U_MAX = range(6)
TARGET_X, TARGET_Y, BETA_T, STANDOFF, BETA_C, NORM_EPS = range(6, 12)
GAMMA, KAPPA, PERIOD = range(12, 15)
"""PERIOD: T of the zero-order hold [s]; 0 without the sampled-data bound."""
ROT_TT, ROT_WW, ROT_TV, ROT_WV = range(15, 19)
"""The rotation margin's products T T, Omega Omega, T V, Omega V, each
computed once as ``ZohBounds.rotation_margin`` computes it."""
STRETCH, SAFETY_FACTOR, EDGE_RHS_FLUSH = range(19, 22)
"""STRETCH: the projection allowance's D^2 T^2 / (2 d) [m], 0 without it."""
NUM_CONSTANTS = 22

# Layout of the ``rows`` vector (int64): the first row of each family.
ROW_SHAPE, ROW_CLF_TARGET, ROW_CLF_CIRCLE, ROW_DISCS, ROW_VEHICLES = range(5)
"""ROW_VEHICLES: the first vehicle-disc row, -1 without those rows."""


def fill_ring_rows(p: np.ndarray, constants: np.ndarray, rows: np.ndarray,
                   discs: np.ndarray, vehicle_discs: np.ndarray, A: np.ndarray,
                   lower: np.ndarray, upper: np.ndarray, relaxed: np.ndarray,
                   block: np.ndarray, vehicle_h: np.ndarray) -> tuple[float, bool, bool, float]:
    """Write the ring's and the discs' rows of eq. (19) at positions p.

    Args:
        p: UAV positions, (4, 2) [m].
        constants: (NUM_CONSTANTS,), the parameters at the indices above.
        rows: (5,) int64, the first row of each family (layout above); the
            edge rows are rows 0-3.
        discs: (M, 3), per disc obstacle (o_x, o_y, R_o) [m], inflated.
        vehicle_discs: (M, 3), (o_x, o_y, R_o + r_v) [m]; read only when
            ``rows[ROW_VEHICLES] >= 0``.
        A: (m, 10) row buffer; only the families' variable entries are
            written (the slacks' -1 and the box rows are set once).
        lower, upper: (m,) bound buffers; ``upper`` gets every row's bound,
            ``lower`` the edge rows' right-hand sides when they changed.
        relaxed: (m,) the barrier rows' bounds with u = 0 feasible (written
            for the disc and vehicle rows, with a hold period only).
        block: (M, 7) out: per disc [lambda* weights (4), p_lambda* (2), h_m].
        vehicle_h: (4 M,) out: the vehicle rows' h [m].

    Returns:
        (h_s [m^2] of eq. (6), lower_changed, finite, nearest): nearest is
        the smallest h of the disc and vehicle rows [m] (inf without any,
        NaN if any is NaN); lower_changed is True
        when the edge rows' right-hand sides changed (now in ``lower``) or
        are not all zero (the condition under which OSQP needs the lower
        bounds resent, :meth:`~controllers.cbf_qp.CbfQp._assemble`); finite
        is False when a row written here is not finite (a zero distance:
        coincident UAVs, or a payload point at a disc centre, where the
        Python fill raises ZeroDivisionError).
    """
    c = constants
    xs = np.empty(4)
    ys = np.empty(4)
    for k in range(4):
        xs[k] = p[k, 0]
        ys[k] = p[k, 1]
    # RingFloats.update: edges (i, i + 1 mod 4), (dx, dy) = p_i - p_j.
    ex = np.empty(4)
    ey = np.empty(4)
    en2 = np.empty(4)
    for r in range(4):
        i, j = r, (r + 1) % 4
        ex[r] = xs[i] - xs[j]
        ey[r] = ys[i] - ys[j]
        en2[r] = ex[r] * ex[r] + ey[r] * ey[r]
    dx13, dy13 = xs[0] - xs[2], ys[0] - ys[2]
    d13 = math.sqrt(dx13 * dx13 + dy13 * dy13)
    period = c[PERIOD]
    e_p = 0.0
    if period > 0.0 and c[STRETCH] > 0.0:  # sampled_data.projection_allowance
        length = c[EDGE_LENGTH]
        cos_alpha = 1.0 - d13 * d13 / (2.0 * length * length)
        slack = 2.0 - 2.0 * (cos_alpha if cos_alpha >= 0.0 else -cos_alpha)
        sigma_min = math.sqrt(1e-6 if 1e-6 > slack else slack)
        e_p = c[SAFETY_FACTOR] * 2.0 * c[STRETCH] / sigma_min

    # EdgeRows: 4 equality rows.
    changed = False
    nonzero = False
    for r in range(4):
        i, j = r, (r + 1) % 4
        n = math.sqrt(en2[r])
        ux, uy = ex[r] / n, ey[r] / n
        A[r, 2 * i] = ux
        A[r, 2 * i + 1] = uy
        A[r, 2 * j] = -ux
        A[r, 2 * j + 1] = -uy
        rhs = -c[EDGE_GAIN] * (n - c[EDGE_LENGTH])
        if not (rhs if rhs >= 0.0 else -rhs) >= c[EDGE_RHS_FLUSH]:
            rhs = 0.0
        upper[r] = rhs
        if rhs != lower[r]:
            changed = True
        if rhs != 0.0:
            nonzero = True
    if changed:
        for r in range(4):
            lower[r] = upper[r]

    # ShapeRows, eq. (7).
    row = rows[ROW_SHAPE]
    h_s = (d13 - c[DELTA_MIN]) * (c[DELTA_MAX] - d13)
    g = -(c[DELTA_MIN] + c[DELTA_MAX] - 2.0 * d13) / d13
    A[row, 0] = g * dx13
    A[row, 1] = g * dy13
    A[row, 4] = -g * dx13
    A[row, 5] = -g * dy13
    bound = c[ETA] * h_s ** 3.0
    cap = (2.0 * (g if g >= 0.0 else -g) * ((dx13 if dx13 >= 0.0 else -dx13)
                                             + (dy13 if dy13 >= 0.0 else -dy13))
           * c[U_MAX] + 1.0)
    upper[row] = cap if cap < bound else bound

    # ClfTargetRows and ClfCircleRows, eq. (19), mean centroid.
    cx = 0.25 * (xs[0] + xs[1] + xs[2] + xs[3])
    cy = 0.25 * (ys[0] + ys[1] + ys[2] + ys[3])
    tx, ty = cx - c[TARGET_X], cy - c[TARGET_Y]
    row = rows[ROW_CLF_TARGET]
    for k in range(4):
        A[row, 2 * k] = tx
        A[row, 2 * k + 1] = ty
    upper[row] = -c[BETA_T] * (tx * tx + ty * ty)
    qx, qy = xs[0] - cx, ys[0] - cy
    r1c = math.sqrt(qx * qx + qy * qy)
    err = r1c - c[STANDOFF]
    s_c = err / (c[NORM_EPS] if c[NORM_EPS] > r1c else r1c)
    vx, vy = s_c * qx, s_c * qy
    row = rows[ROW_CLF_CIRCLE]
    A[row, 0] = 0.75 * vx
    A[row, 1] = 0.75 * vy
    for k in range(1, 4):
        A[row, 2 * k] = -0.25 * vx
        A[row, 2 * k + 1] = -0.25 * vy
    upper[row] = -c[BETA_C] * err * err

    # DiscObstacleRows, eq. (18) at the lambda*-point.
    gamma, kappa, u_max = c[GAMMA], c[KAPPA], c[U_MAX]
    first = rows[ROW_DISCS]
    for m in range(discs.shape[0]):
        ox, oy, radius = discs[m, 0], discs[m, 1], discs[m, 2]
        best, best_r, best_t, best_x, best_y = math.inf, 0, 0.0, xs[0], ys[0]
        for r in range(4):
            t = ((ox - xs[r]) * ex[r] + (oy - ys[r]) * ey[r]) / -en2[r]
            if t < 0.0:
                t = 0.0
            elif 1.0 < t:
                t = 1.0
            px, py = xs[r] - t * ex[r], ys[r] - t * ey[r]
            dist2 = (px - ox) * (px - ox) + (py - oy) * (py - oy)
            if dist2 < best:
                best, best_r, best_t, best_x, best_y = dist2, r, t, px, py
        for k in range(4):
            block[m, k] = 0.0
        block[m, best_r] = 1.0 - best_t
        block[m, (best_r + 1) % 4] += best_t
        dist = math.sqrt(best)
        h = dist - radius
        block[m, 4] = best_x
        block[m, 5] = best_y
        block[m, 6] = h
        nx, ny = (best_x - ox) / dist, (best_y - oy) / dist
        row = first + m
        for k in range(4):
            A[row, 2 * k] = -block[m, k] * nx
            A[row, 2 * k + 1] = -block[m, k] * ny
        bound = gamma * h ** 3.0 + kappa * h
        cap = ((nx if nx >= 0.0 else -nx) + (ny if ny >= 0.0 else -ny)) * u_max + 1.0
        if cap < bound:
            bound = cap
        if period > 0.0:
            margin = c[ROT_TT] * (c[ROT_WW] * (dist + c[ROT_TV]) * 0.5 + c[ROT_WV])
            sampled = ((0.0 if 0.0 > h else h) - margin - e_p) / period
            floor = 0.0 if 0.0 > sampled else sampled
            relaxed[row] = floor if floor < bound else bound
            if sampled < bound:
                bound = sampled
        upper[row] = bound

    # VehicleDiscRows: one row per (obstacle, UAV), obstacle-major.
    first = rows[ROW_VEHICLES]
    if first >= 0:
        for m in range(vehicle_discs.shape[0]):
            ox, oy, clear = vehicle_discs[m, 0], vehicle_discs[m, 1], vehicle_discs[m, 2]
            for k in range(4):
                dx, dy = xs[k] - ox, ys[k] - oy
                dist = math.sqrt(dx * dx + dy * dy)
                nx, ny = dx / dist, dy / dist
                row = first + 4 * m + k
                A[row, 2 * k] = -nx
                A[row, 2 * k + 1] = -ny
                h = dist - clear
                vehicle_h[4 * m + k] = h
                bound = gamma * h ** 3.0 + kappa * h
                cap = ((nx if nx >= 0.0 else -nx) + (ny if ny >= 0.0 else -ny)) * u_max + 1.0
                if cap < bound:
                    bound = cap
                if period > 0.0:
                    sampled = ((0.0 if 0.0 > h else h) - e_p) / period
                    floor = 0.0 if 0.0 > sampled else sampled
                    relaxed[row] = floor if floor < bound else bound
                    if sampled < bound:
                        bound = sampled
                upper[row] = bound
    nearest = math.inf
    for m in range(discs.shape[0]):
        nearest = _smaller(nearest, block[m, 6])
    if rows[ROW_VEHICLES] >= 0:
        for r in range(vehicle_h.shape[0]):
            nearest = _smaller(nearest, vehicle_h[r])
    finite = (math.isfinite(h_s) and _rows_finite(A, upper, 0, rows[ROW_CLF_CIRCLE] + 1)
              and _rows_finite(A, upper, rows[ROW_DISCS], rows[ROW_DISCS] + discs.shape[0]))
    if rows[ROW_VEHICLES] >= 0:
        finite = finite and _rows_finite(A, upper, rows[ROW_VEHICLES],
                                         rows[ROW_VEHICLES] + 4 * vehicle_discs.shape[0])
    return h_s, changed or nonzero, finite, nearest


def _smaller(a: float, b: float) -> float:
    """min(a, b), NaN if either is NaN (as numpy's min)."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return b if b < a else a


def _rows_finite(A: np.ndarray, upper: np.ndarray, start: int, stop: int) -> bool:
    """Rows start..stop-1 of A and upper are finite."""
    for r in range(start, stop):
        if not math.isfinite(upper[r]):
            return False
        for col in range(A.shape[1]):
            if not math.isfinite(A[r, col]):
                return False
    return True


if COMPILED_AVAILABLE:
    _rows_finite = jit(_rows_finite)
    _smaller = jit(_smaller)
    compiled_fill_ring_rows = jit(fill_ring_rows)
    """:func:`fill_ring_rows` compiled (same signature)."""
else:
    compiled_fill_ring_rows = None
