"""One QP step of eq. (19) as one compiled call: the rows, then DAQP.

:meth:`controllers.cbf_qp.CbfQp.solve` with the compiled rows
(:mod:`controllers.rows_compiled`) and DAQP's C API
(:mod:`controllers.daqp_c`) makes two compiled calls a step, with Python
between them (the checks of the state and the rows, the hand-over of the
buffers through three frames). In the physics loop every Python operation
runs on caches MuJoCo's step has just evicted, so their count matters more
than their isolated cost. :func:`rows_and_solve` makes the same two calls
from compiled code, with the same checks between them, and reports what
the Python path would have seen; CbfQp then builds the same QpSolution and
QpResult from it, so the two paths give the same answers bit for bit
(tests/test_cbf_qp.py).

It applies when every row family is filled by the compiled kernel (no
convex-obstacle families) and the DAQP workspace is set up; otherwise
CbfQp takes the two-call path.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit
from controllers.daqp_c import compiled_update_and_solve
from controllers.rows_compiled import compiled_fill_ring_rows

# Entries of ``out`` (float64, STEP_OUT_SIZE).
OUT_H_S, OUT_LOWER_CHANGED, OUT_ROWS_FINITE, OUT_NEAREST = range(4)
OUT_STAGE = 4
"""0: the state is not finite, 1: a row is not finite (nothing solved), 2: solved."""
OUT_EXITFLAG, OUT_ITERATIONS, OUT_VIOLATION, OUT_UPDATE_FLAG = range(5, 9)
OUT_CLEAR = 9
"""1 when every barrier h at the state is at least T max_k |u_k| + e_p for DAQP's
u: the sampled-data certificate's skip test (CbfQp._certify), 0 otherwise."""
STEP_OUT_SIZE = 10

STAGE_BAD_STATE, STAGE_BAD_ROWS, STAGE_SOLVED = 0, 1, 2


def rows_and_solve(p: np.ndarray, constants: np.ndarray, rows: np.ndarray,
                   discs: np.ndarray, vehicle_discs: np.ndarray, A: np.ndarray,
                   lower: np.ndarray, upper: np.ndarray, relaxed: np.ndarray,
                   block: np.ndarray, vehicle_h: np.ndarray, first: bool, out: np.ndarray,
                   period: float, allowance: float, update_at: int, solve_at: int, work: int, problem: int, result: int,
                   result_ints: np.ndarray, A_in: np.ndarray, lower_in: np.ndarray,
                   upper_in: np.ndarray, x: np.ndarray) -> None:
    """Fill the rows at p (4, 2) [m] (the first eleven arguments are
    ``fill_ring_rows``'s) and, when the state and every row are finite, take
    one DAQP step on them (``update_and_solve``'s arguments: ``first`` and
    the workspace's, ``DaqpWorkspace.c_arguments``, last); ``out``
    (STEP_OUT_SIZE,) receives the results at the OUT_* entries. ``period``
    T [s] and ``allowance`` e_p [m] are the certificate's skip test's
    (:data:`OUT_CLEAR`), written as ``CbfQp._certify`` computes it."""
    h_s, lower_changed, finite, nearest = compiled_fill_ring_rows(
        p, constants, rows, discs, vehicle_discs, A, lower, upper, relaxed, block, vehicle_h)
    out[OUT_H_S], out[OUT_NEAREST] = h_s, nearest
    out[OUT_LOWER_CHANGED] = 1.0 if lower_changed else 0.0
    out[OUT_ROWS_FINITE] = 1.0 if finite else 0.0
    for i in range(p.shape[0]):
        for j in range(p.shape[1]):
            if not math.isfinite(p[i, j]):
                out[OUT_STAGE] = STAGE_BAD_STATE
                return
    if not finite:
        out[OUT_STAGE] = STAGE_BAD_ROWS
        return
    exitflag, iterations, violation, update_flag = compiled_update_and_solve(
        update_at, solve_at, work, problem, result, result_ints, A, lower, upper, A_in,
        lower_in, upper_in, x, first)
    out[OUT_STAGE] = STAGE_SOLVED
    out[OUT_EXITFLAG], out[OUT_ITERATIONS] = exitflag, iterations
    out[OUT_VIOLATION], out[OUT_UPDATE_FLAG] = violation, update_flag
    # max(|u_0|^2, ..., |u_3|^2) as Python's max compares (a later one only when greater).
    speed2 = x[0] * x[0] + x[1] * x[1]
    for k in range(1, 4):
        s2 = x[2 * k] * x[2 * k] + x[2 * k + 1] * x[2 * k + 1]
        if s2 > speed2:
            speed2 = s2
    out[OUT_CLEAR] = 1.0 if nearest >= period * math.sqrt(speed2) + allowance else 0.0


compiled_rows_and_solve = (jit(rows_and_solve) if COMPILED_AVAILABLE
                           and compiled_update_and_solve is not None
                           and compiled_fill_ring_rows is not None else None)
""":func:`rows_and_solve` compiled, or None without numba or DAQP's C API."""
