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

The call takes its buffers by address (:func:`qp_step`): numba's dispatch
costs about 0.2 us per argument, a third of the step with the 25 arrays
and scalars the two calls read. :func:`step_context` records CbfQp's row
buffers once, ``DaqpWorkspace.step_context`` the workspace's at each
set-up; the step writes its scalars, DAQP's answer and the disc block into
one fresh array (:class:`StepOut`), of which the QpResult keeps views.

It applies when every row family is filled by the compiled kernel (no
convex-obstacle families) and the DAQP workspace is set up; otherwise
CbfQp takes the two-call path.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit
from controllers.daqp_c import EXIT_OPTIMAL, update_and_solve_at
from controllers.qp_solvers import FEASIBILITY_TOL
from controllers.rows_compiled import NUM_CONSTANTS, compiled_fill_ring_rows

# Entries of ``out`` (float64, STEP_OUT_SIZE).
OUT_H_S, OUT_LOWER_CHANGED, OUT_ROWS_FINITE, OUT_NEAREST = range(4)
OUT_STAGE = 4
"""0: the state is not finite, 1: a row is not finite (nothing solved), 2: solved."""
OUT_EXITFLAG, OUT_ITERATIONS, OUT_VIOLATION, OUT_UPDATE_FLAG = range(5, 9)
OUT_CLEAR = 9
"""1 when every barrier h at the state is at least T max_k |u_k| + e_p for DAQP's
u: the sampled-data certificate's skip test (CbfQp._certify), 0 otherwise."""
OUT_ACCEPTED = 10
"""1 when DAQP's answer is taken as it is (:func:`accepted`), 0 otherwise."""
STEP_OUT_SIZE = 11
"""The scalars at the head of a step's output; x, y and the block follow (:class:`StepOut`)."""

STAGE_BAD_STATE, STAGE_BAD_ROWS, STAGE_SOLVED = 0, 1, 2

# Entries of a CbfQp's step context (int64, Q_SIZE): its buffers by address
# (C-contiguous); [m] rows, [M] disc obstacles, [V] vehicle-disc rows.
Q_CONSTANTS = 0  # (NUM_CONSTANTS,) float64, rows_compiled's layout
Q_ROWS = 1  # (5,) int64, the first row of each family
Q_DISCS, Q_NUM_DISCS = 2, 3  # (M, 3) float64
Q_VEHICLE_DISCS, Q_NUM_VEHICLE_DISCS = 4, 5  # (M', 3) float64
Q_A, Q_NUM_ROWS = 6, 7  # (m, 10) float64
Q_LOWER, Q_UPPER, Q_RELAXED = 8, 9, 10  # (m,) float64 each
Q_BLOCK = 11  # (M, 7) float64
Q_VEHICLE_H, Q_NUM_VEHICLE_H = 12, 13  # (V,) float64
Q_SKIP = 14  # (2,) float64: T [s] and e_p [m] of the certificate's skip test
Q_SAMPLED = 15  # 1: the QP has sampled-data bounds (its answers need the certificate)
Q_BARRIER_START, Q_BARRIER_STOP = 16, 17  # the barrier rows, a range of rows (or -1, -1)
Q_SIZE = 18

NUM_VARIABLES = 10
"""x = (vec(u) (8), zeta_1, zeta_2)."""


class StepOut:
    """Where a fused step writes, in one float64 array of ``size``: the
    STEP_OUT_SIZE scalars (OUT_*), then x (10,) and y (m,) of DAQP's answer
    (when solved), then the disc block (M, 7) (always).

    Args:
        num_rows: m. num_discs: M.

    Attributes:
        x, y, block: their slices of the array; u and slack, x's parts.
        size: its length.
    """

    __slots__ = ("block", "size", "slack", "u", "x", "y")

    def __init__(self, num_rows: int, num_discs: int) -> None:
        start = STEP_OUT_SIZE + NUM_VARIABLES
        self.x = slice(STEP_OUT_SIZE, start)
        self.u, self.slack = slice(STEP_OUT_SIZE, STEP_OUT_SIZE + 8), slice(start - 2, start)
        self.y = slice(start, start + num_rows)
        self.block = slice(start + num_rows, start + num_rows + 7 * num_discs)
        self.size = start + num_rows + 7 * num_discs


def step_context(constants: np.ndarray, rows: np.ndarray, discs: np.ndarray,
                 vehicle_discs: np.ndarray, A: np.ndarray, lower: np.ndarray,
                 upper: np.ndarray, relaxed: np.ndarray, block: np.ndarray,
                 vehicle_h: np.ndarray, skip: np.ndarray, sampled: bool = False,
                 barrier_rows: slice | None = None) -> np.ndarray:
    """The Q_* context of these buffers (:func:`rows_and_solve`'s first
    eleven arguments, ``skip`` = (T, e_p)), with whether the QP has
    sampled-data bounds and its barrier rows (a slice, or None when they are
    not one range), after checking each one's dtype,
    shape and layout (the compiled step checks none). The caller keeps the
    arrays alive as long as the context is used.

    Raises:
        ValueError: an array the step could not read at its address.
    """
    m, M = A.shape[0], discs.shape[0]
    expected = (("constants", constants, np.float64, (NUM_CONSTANTS,)),
                ("rows", rows, np.int64, (5,)),
                ("discs", discs, np.float64, (M, 3)),
                ("vehicle_discs", vehicle_discs, np.float64, (vehicle_discs.shape[0], 3)),
                ("A", A, np.float64, (m, NUM_VARIABLES)),
                ("lower", lower, np.float64, (m,)), ("upper", upper, np.float64, (m,)),
                ("relaxed", relaxed, np.float64, (m,)),
                ("block", block, np.float64, (M, 7)),
                ("vehicle_h", vehicle_h, np.float64, (vehicle_h.shape[0],)),
                ("skip", skip, np.float64, (2,)))
    for name, array, dtype, shape in expected:
        if array.dtype != dtype or array.shape != shape or not array.flags.c_contiguous:
            raise ValueError(f"step context: {name} must be C-contiguous {np.dtype(dtype)} "
                             f"{shape}, got {array.dtype} {array.shape}")
    context = np.zeros(Q_SIZE, dtype=np.int64)
    for entry, array in ((Q_CONSTANTS, constants), (Q_ROWS, rows), (Q_DISCS, discs),
                         (Q_VEHICLE_DISCS, vehicle_discs), (Q_A, A), (Q_LOWER, lower),
                         (Q_UPPER, upper), (Q_RELAXED, relaxed), (Q_BLOCK, block),
                         (Q_VEHICLE_H, vehicle_h), (Q_SKIP, skip)):
        context[entry] = array.ctypes.data
    context[Q_NUM_DISCS], context[Q_NUM_VEHICLE_DISCS] = M, vehicle_discs.shape[0]
    context[Q_NUM_ROWS], context[Q_NUM_VEHICLE_H] = m, vehicle_h.shape[0]
    context[Q_SAMPLED] = int(sampled)
    context[Q_BARRIER_START], context[Q_BARRIER_STOP] = (
        (-1, -1) if barrier_rows is None else barrier_rows.indices(m)[:2])
    return context


def rows_and_solve(p: np.ndarray, constants: np.ndarray, rows: np.ndarray,
                   discs: np.ndarray, vehicle_discs: np.ndarray, A: np.ndarray,
                   lower: np.ndarray, upper: np.ndarray, relaxed: np.ndarray,
                   block: np.ndarray, vehicle_h: np.ndarray, first: bool, out: np.ndarray,
                   period: float, allowance: float, daqp: np.ndarray, x: np.ndarray) -> None:
    """Fill the rows at p (4, 2) [m] (the first eleven arguments are
    ``fill_ring_rows``'s) and, when the state and every row are finite, take
    one DAQP step on them (``first`` and the workspace ``daqp``, its
    ``step_context``, whose answer is ``x``); ``out[:STEP_OUT_SIZE]``
    receives the results at the OUT_* entries. ``period`` T [s] and
    ``allowance`` e_p [m] are the certificate's skip test's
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
    exitflag, iterations, violation, update_flag = update_and_solve_at(daqp, A, lower, upper,
                                                                       first)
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


def accepted(out: np.ndarray, sampled: bool) -> bool:
    """Whether the step that wrote ``out`` (:class:`StepOut`) gave an answer
    CbfQp takes as it is: DAQP solved the rows (stage solved, update taken,
    exit flag optimal), its x meets every row to FEASIBILITY_TOL (as
    ``DaqpSolver.finish_c`` accepts it), and it needs no sampled-data
    certificate (the QP has no sampled-data bounds, ``sampled`` False, or the
    skip test passed, :data:`OUT_CLEAR`). Any other answer goes on to the rest
    of ``CbfQp.solve`` (OSQP, the relaxation, the certificate, the fallback)."""
    return (out[OUT_STAGE] == STAGE_SOLVED and out[OUT_UPDATE_FLAG] == 0.0
            and out[OUT_EXITFLAG] == EXIT_OPTIMAL and out[OUT_VIOLATION] <= FEASIBILITY_TOL
            and (out[OUT_CLEAR] == 1.0 or not sampled))


def qp_step(p: np.ndarray, context: np.ndarray, daqp: np.ndarray, first: bool,
            out: np.ndarray) -> None:
    """:func:`rows_and_solve` on CbfQp's buffers ``context`` (:func:`step_context`)
    and the DAQP workspace ``daqp`` (``DaqpWorkspace.step_context``), at p
    (4, 2) [m]; then DAQP's x and y (when solved) and the disc block are
    copied into ``out`` (:class:`StepOut`), and :data:`OUT_ACCEPTED` is
    written (:func:`accepted`). Compiled only."""
    m, M = context[Q_NUM_ROWS], context[Q_NUM_DISCS]
    block = carray(float64_at(context[Q_BLOCK]), (M, 7))
    skip = carray(float64_at(context[Q_SKIP]), 2)
    x = carray(float64_at(daqp[W_X]), NUM_VARIABLES)
    rows_and_solve(
        p, carray(float64_at(context[Q_CONSTANTS]), NUM_CONSTANTS),
        carray(int64_at(context[Q_ROWS]), 5), carray(float64_at(context[Q_DISCS]), (M, 3)),
        carray(float64_at(context[Q_VEHICLE_DISCS]), (context[Q_NUM_VEHICLE_DISCS], 3)),
        carray(float64_at(context[Q_A]), (m, NUM_VARIABLES)),
        carray(float64_at(context[Q_LOWER]), m), carray(float64_at(context[Q_UPPER]), m),
        carray(float64_at(context[Q_RELAXED]), m), block,
        carray(float64_at(context[Q_VEHICLE_H]), context[Q_NUM_VEHICLE_H]), first, out,
        skip[0], skip[1], daqp, x)
    at = STEP_OUT_SIZE
    if out[OUT_STAGE] == STAGE_SOLVED:
        for i in range(NUM_VARIABLES):
            out[at + i] = x[i]
        lam = carray(float64_at(daqp[W_LAM]), m)
        for r in range(m):
            out[at + NUM_VARIABLES + r] = lam[r]
    at += NUM_VARIABLES + m
    for i in range(M):
        for j in range(7):
            out[at + 7 * i + j] = block[i, j]
    out[OUT_ACCEPTED] = 1.0 if compiled_accepted(out, context[Q_SAMPLED] != 0) else 0.0


if COMPILED_AVAILABLE and update_and_solve_at is not None and compiled_fill_ring_rows is not None:
    from numba import carray

    from controllers.compiled import float64_at, int64_at
    from controllers.daqp_c import W_LAM, W_X

    rows_and_solve = jit(rows_and_solve)
    compiled_accepted = jit(accepted)
    compiled_qp_step = jit(qp_step)
else:
    compiled_accepted = compiled_qp_step = None
""":func:`qp_step` compiled, or None without numba or DAQP's C API."""
