"""DAQP's C API through ctypes: one warm-started workspace, without the Python wrapper.

``daqp.Model`` (the Cython wrapper) costs ~15 us a step here around a solve
that takes a few microseconds inside C: per call it validates and re-wraps
the arrays, builds a dict and copies the answers. :class:`DaqpWorkspace`
makes the same two C calls the wrapper's ``update`` and ``solve`` make,

    daqp_update_ldp(DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_sense, work, qp)
    daqp_solve(result, work)

on a ``DAQPProblem`` whose ``sense`` points at the workspace's own (so each
step starts from the previous step's active set, as the wrapper's
``update`` does), and with numba both calls run from one compiled function
that also copies A in, clips the bounds and checks the answer
(:func:`update_and_solve`). The answers are the wrapper's bit for bit
(tests/test_daqp_c.py).

The C structs are DAQP 0.11's (``csrc/include/types.h`` and ``api.h`` of
its sdist): ``DAQPProblem`` and ``DAQPResult`` are written here, while the
workspace is an opaque, zeroed block of which three things are read, each
checked before it is trusted (:meth:`DaqpWorkspace.setup`):

* the settings pointer, found as the only word ``allocate_daqp_settings``
  writes into the zeroed block, and holding DAQP's default ``primal_tol``
  (1e-6) as its first field;
* ``work->qp``, ``work->n``, ``work->m``, ``work->ms`` after set-up: they
  must be the problem's address and sizes;
* ``work->sense``, the active set the next update starts from.

Any other version of DAQP makes :func:`workspace_available` False, and a
failed check raises :class:`LayoutError` at set-up; either way the solver
keeps ``daqp.Model`` (:class:`~controllers.qp_solvers.DaqpSolver`).
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit

SUPPORTED_VERSION = "0.11."
"""DAQP versions whose C structs this module knows (a version prefix)."""

UPDATE_MASK = 2 | 8 | 16
"""DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_sense (DAQP's constants.h)."""

EXIT_OPTIMAL = 1
"""DAQP_EXIT_OPTIMAL."""

INFINITY = 1e30
"""DAQP_INF: the bound magnitude DAQP reads as "no bound"."""

DEFAULT_PRIMAL_TOL = 1e-6
"""DAQP's default ``primal_tol``, the first field of DAQPSettings."""

WORKSPACE_BYTES = 4096
"""Size of the zeroed block handed to DAQP as its workspace (DAQPWorkspace
is ~330 bytes in 0.11)."""

_WORK_QP, _WORK_N, _WORK_M, _WORK_MS, _WORK_SENSE = 0, 8, 12, 16, 64
"""Byte offsets in DAQPWorkspace (0.11): qp, n, m, ms, sense."""

_VOID = ctypes.c_void_p


class Problem(ctypes.Structure):
    """DAQPProblem: min 1/2 x'Hx + f'x s.t. blower <= [x; A x] <= bupper."""

    _fields_ = [("n", ctypes.c_int), ("m", ctypes.c_int), ("ms", ctypes.c_int),
                ("H", _VOID), ("f", _VOID), ("A", _VOID), ("bupper", _VOID),
                ("blower", _VOID), ("sense", _VOID), ("break_points", _VOID),
                ("nh", ctypes.c_int), ("problem_type", ctypes.c_int)]


class Result(ctypes.Structure):
    """DAQPResult: the caller's x and lam buffers, and the solve's flags."""

    _fields_ = [("x", _VOID), ("lam", _VOID), ("fval", ctypes.c_double),
                ("soft_slack", ctypes.c_double), ("exitflag", ctypes.c_int),
                ("iter", ctypes.c_int), ("nodes", ctypes.c_int),
                ("solve_time", ctypes.c_double), ("setup_time", ctypes.c_double)]


_RESULT_EXITFLAG = Result.exitflag.offset // 4
_RESULT_ITER = Result.iter.offset // 4
_RESULT_INTS = ctypes.sizeof(Result) // 4
"""The DAQPResult struct read as int32 (its size in them)."""

# Entries of DaqpWorkspace.step_context (int64): a compiled step's view of the
# workspace, by address (:func:`update_and_solve_at`).
W_UPDATE_AT, W_SOLVE_AT = 0, 1  # daqp_update_ldp, daqp_solve
W_WORK, W_PROBLEM, W_RESULT = 2, 3, 4  # DAQPWorkspace, DAQPProblem, DAQPResult (int32 words)
W_A, W_LOWER, W_UPPER = 5, 6, 7  # DAQP's copy of the rows: (m, n), (m,), (m,) float64
W_X, W_LAM = 8, 9  # its answer (n,) and multipliers (m,) float64
W_N, W_M = 10, 11
STEP_CONTEXT_SIZE = 12
"""Indices of DAQPResult's exitflag and iter in its memory read as int32."""


def _library():
    """The C functions of DAQP's extension module, typed; None if unavailable."""
    try:
        import daqp

        if not importlib.metadata.version("daqp").startswith(SUPPORTED_VERSION):
            return None
        lib = ctypes.CDLL(daqp.__file__)
        functions = {}
        for name, argtypes, restype in (
                ("allocate_daqp_settings", [_VOID], None),
                ("setup_daqp", [_VOID, _VOID, _VOID], ctypes.c_int),
                ("daqp_update_ldp", [ctypes.c_int, _VOID, _VOID], ctypes.c_int),
                ("daqp_solve", [_VOID, _VOID], None),
                ("free_daqp_workspace", [_VOID], None),
                ("free_daqp_ldp", [_VOID], None)):
            function = getattr(lib, name)
            function.argtypes, function.restype = argtypes, restype
            functions[name] = function
        return functions
    except (ImportError, OSError, AttributeError, importlib.metadata.PackageNotFoundError):
        return None


_C = _library()


def _address(function) -> int:
    """The address of a ctypes function."""
    return ctypes.cast(function, ctypes.c_void_p).value


_UPDATE_AT = _address(_C["daqp_update_ldp"]) if _C is not None else 0
_SOLVE_AT = _address(_C["daqp_solve"]) if _C is not None else 0


def update_and_solve(update_at: int, solve_at: int, work: int, problem: int, result: int,
                     result_ints: np.ndarray, A: np.ndarray, lower: np.ndarray,
                     upper: np.ndarray, A_in: np.ndarray, lower_in: np.ndarray,
                     upper_in: np.ndarray, x: np.ndarray, first: bool
                     ) -> tuple[int, int, float, int]:
    """One warm-started DAQP step on the workspace at address ``work``, as scalar code.

    Copies A (m, n) into DAQP's buffer ``A_in`` and the bounds, clipped to
    +-INFINITY, into ``lower_in``/``upper_in``; updates the LDP (skipped on
    the ``first`` solve after set-up, as the wrapper does) and solves.
    ``update_at``/``solve_at`` are the addresses of ``daqp_update_ldp`` and
    ``daqp_solve``; ``result_ints`` is the DAQPResult at ``result`` read as
    int32. Compiled only (the C calls are numba intrinsics).

    Returns:
        (exitflag, iterations, violation, update_flag): violation is the
        largest amount by which A x leaves [lower, upper] [row units] (NaN
        when x or a row is not finite); update_flag < 0 when DAQP refused
        the update (then nothing was solved).
    """
    m, n = A.shape
    for r in range(m):
        for col in range(n):
            A_in[r, col] = A[r, col]
        lo, up = lower[r], upper[r]
        lower_in[r] = -INFINITY if lo < -INFINITY else lo
        upper_in[r] = INFINITY if up > INFINITY else up
    if not first:
        flag = _call_update(update_at, UPDATE_MASK, work, problem)
        if flag < 0:
            return 0, 0, math.nan, flag
    _call_solve(solve_at, result, work)
    exitflag, iterations = result_ints[_RESULT_EXITFLAG], result_ints[_RESULT_ITER]
    return exitflag, iterations, row_violation(A, lower, upper, x), 0


def row_violation(A: np.ndarray, lower: np.ndarray, upper: np.ndarray, x: np.ndarray) -> float:
    """Largest amount by which A x leaves [lower, upper] [row units]; NaN if
    any row's A x or bound is NaN (``qp_solvers.violation`` as scalar code)."""
    m, n = A.shape
    worst = -math.inf
    for r in range(m):
        ax = 0.0
        for col in range(n):
            ax += A[r, col] * x[col]
        over, under = ax - upper[r], lower[r] - ax
        if math.isnan(over) or math.isnan(under):
            return math.nan
        worst = max(worst, over, under)
    return worst


if COMPILED_AVAILABLE:
    from llvmlite import ir
    from numba import types as _types
    from numba.extending import intrinsic

    def _function_at(builder, address, return_type, argument_types):
        """The C function at ``address`` (an LLVM intp) as an LLVM callee."""
        function_type = ir.FunctionType(return_type, argument_types)
        return builder.inttoptr(address, function_type.as_pointer())

    @intrinsic
    def _call_update(typingctx, address, mask, work, problem):
        """daqp_update_ldp(int mask, work, qp) at ``address``: C's int.
        Addresses are runtime ints, so the compiled code caches across
        processes."""
        signature = _types.int32(_types.intp, _types.int32, _types.intp, _types.intp)

        def codegen(context, builder, sig, args):
            pointer = ir.IntType(8).as_pointer()
            callee = _function_at(builder, args[0], ir.IntType(32),
                                  [ir.IntType(32), pointer, pointer])
            return builder.call(callee, [args[1], builder.inttoptr(args[2], pointer),
                                         builder.inttoptr(args[3], pointer)])
        return signature, codegen

    @intrinsic
    def _call_solve(typingctx, address, result, work):
        """daqp_solve(result, work) at ``address``."""
        signature = _types.void(_types.intp, _types.intp, _types.intp)

        def codegen(context, builder, sig, args):
            pointer = ir.IntType(8).as_pointer()
            callee = _function_at(builder, args[0], ir.VoidType(), [pointer, pointer])
            builder.call(callee, [builder.inttoptr(args[1], pointer),
                                  builder.inttoptr(args[2], pointer)])
            return context.get_dummy_value()
        return signature, codegen

    row_violation = jit(row_violation)
    compiled_update_and_solve = jit(update_and_solve)
    """:func:`update_and_solve` compiled (same signature)."""

    from numba import carray as _carray

    from controllers.compiled import float64_at, int32_at

    @jit
    def update_and_solve_at(context: np.ndarray, A: np.ndarray, lower: np.ndarray,
                            upper: np.ndarray, first: bool) -> tuple[int, int, float, int]:
        """:func:`update_and_solve` on the workspace ``context``
        (``DaqpWorkspace.step_context``): the same step, the workspace by
        address. Compiled code only."""
        n, m = context[W_N], context[W_M]
        return compiled_update_and_solve(
            context[W_UPDATE_AT], context[W_SOLVE_AT], context[W_WORK], context[W_PROBLEM],
            context[W_RESULT], _carray(int32_at(context[W_RESULT]), _RESULT_INTS), A, lower,
            upper, _carray(float64_at(context[W_A]), (m, n)),
            _carray(float64_at(context[W_LOWER]), m), _carray(float64_at(context[W_UPPER]), m),
            _carray(float64_at(context[W_X]), n), first)
else:
    compiled_update_and_solve = update_and_solve_at = None


def workspace_available() -> bool:
    """DAQP 0.11's C functions were found (the layout is checked per workspace)."""
    return _C is not None


class LayoutError(RuntimeError):
    """The workspace does not look like DAQP 0.11's."""


class DaqpWorkspace:
    """One DAQP problem of fixed size, set up once and warm-started every step.

    Args:
        p_diag: The objective's diagonal Hessian, (n,) positive (f = 0).
        sense: DAQP's sense flag per row, (m,) int32 (5: equality).
        primal_tol: DAQP's ``primal_tol``.

    Raises:
        LayoutError: the C structs are not the ones this module knows.
    """

    def __init__(self, p_diag: np.ndarray, sense: np.ndarray, primal_tol: float) -> None:
        if _C is None:
            raise LayoutError(f"DAQP {SUPPORTED_VERSION}x C functions not found")
        n, m = len(p_diag), len(sense)
        self.n, self.m = n, m
        self._H = np.diag(np.asarray(p_diag, dtype=float))
        self._f = np.zeros(n)
        self._sense = np.asarray(sense, dtype=np.int32).copy()
        self.A = np.zeros((m, n))
        self.lower, self.upper = np.zeros(m), np.zeros(m)
        self.x, self.lam = np.zeros(n), np.zeros(m)
        self._primal_tol = primal_tol
        self._work = None
        self._problem = self._result = None
        self._first = True
        self.step_context = np.zeros(0, dtype=np.int64)

    @property
    def is_set_up(self) -> bool:
        return self._work is not None

    def setup(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> int:
        """Set DAQP up on these rows (A (m, n), bounds (m,)); DAQP's flag (< 0: failed)."""
        self.release()
        self.A[:] = A
        np.maximum(lower, -INFINITY, out=self.lower)
        np.minimum(upper, INFINITY, out=self.upper)
        work = np.zeros(WORKSPACE_BYTES, dtype=np.uint8)
        words = work.view(np.uint64)
        _C["allocate_daqp_settings"](work.ctypes.data)
        written = np.flatnonzero(words)
        if len(written) != 1:
            raise LayoutError(f"allocate_daqp_settings wrote {len(written)} words, not 1")
        settings = ctypes.c_double.from_address(int(words[written[0]]))
        if settings.value != DEFAULT_PRIMAL_TOL:
            raise LayoutError(f"DAQPSettings.primal_tol is {settings.value}, not the default")
        settings.value = self._primal_tol
        self._sense_setup = self._sense.copy()  # DAQP writes the active set into it
        problem = Problem(self.n, self.m, 0, self._H.ctypes.data, self._f.ctypes.data,
                          self.A.ctypes.data, self.upper.ctypes.data, self.lower.ctypes.data,
                          self._sense_setup.ctypes.data, None, 0, 0)
        flag = _C["setup_daqp"](ctypes.addressof(problem), work.ctypes.data, None)
        self._work, self._problem = work, problem
        if flag < 0:
            self.release()
            return flag
        self._check_layout(words, problem)
        problem.sense = int(words[_WORK_SENSE // 8])  # warm start: the workspace's active set
        self._result_ints = np.zeros(ctypes.sizeof(Result) // 4, dtype=np.int32)
        result = Result.from_buffer(self._result_ints)
        result.x, result.lam = self.x.ctypes.data, self.lam.ctypes.data
        self._result = result
        self._work_address = work.ctypes.data
        self._problem_address = ctypes.addressof(problem)
        self._result_address = self._result_ints.ctypes.data
        self._first = True
        context = np.zeros(STEP_CONTEXT_SIZE, dtype=np.int64)
        context[[W_UPDATE_AT, W_SOLVE_AT, W_WORK, W_PROBLEM, W_RESULT]] = (
            _UPDATE_AT, _SOLVE_AT, self._work_address, self._problem_address,
            self._result_address)
        for entry, array in ((W_A, self.A), (W_LOWER, self.lower), (W_UPPER, self.upper),
                             (W_X, self.x), (W_LAM, self.lam)):
            context[entry] = array.ctypes.data  # C-contiguous float64, made here
        context[W_N], context[W_M] = self.n, self.m
        self.step_context = context
        """The workspace by address (the W_* entries), for a compiled step
        (:func:`update_and_solve_at`); valid until :meth:`release`, and the
        arrays it points to live as long as this workspace."""
        return flag

    def _check_layout(self, words: np.ndarray, problem: Problem) -> None:
        ints = words.view(np.int32)
        if (int(words[_WORK_QP // 8]) != ctypes.addressof(problem)
                or (int(ints[_WORK_N // 4]), int(ints[_WORK_M // 4]), int(ints[_WORK_MS // 4]))
                != (self.n, self.m, 0) or int(words[_WORK_SENSE // 8]) == 0):
            self.release()
            raise LayoutError("DAQPWorkspace fields are not where DAQP 0.11 keeps them")

    @property
    def first(self) -> bool:
        """Whether the next step is the first after set-up (not cleared here)."""
        return self._first

    def take_first(self) -> bool:
        """Whether the next step is the first after set-up (it skips the LDP
        update); the flag is then cleared, as :meth:`solve` clears it."""
        first, self._first = self._first, False
        return first

    def restore_first(self, first: bool) -> None:
        """Undo :meth:`take_first` for a step that handed DAQP nothing."""
        self._first = first

    def solve(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray
              ) -> tuple[int, int, float, int]:
        """One step at these rows: (exitflag, iterations, violation, update_flag),
        as :func:`update_and_solve`; x and lam hold the answer."""
        first, self._first = self._first, False
        if compiled_update_and_solve is not None:
            return compiled_update_and_solve(
                _UPDATE_AT, _SOLVE_AT, self._work_address,
                self._problem_address, self._result_address, self._result_ints, A, lower, upper,
                self.A, self.lower, self.upper, self.x, first)
        # Without numba: the same steps with numpy around the two C calls.
        self.A[:] = A
        np.maximum(lower, -INFINITY, out=self.lower)
        np.minimum(upper, INFINITY, out=self.upper)
        if not first:
            flag = _C["daqp_update_ldp"](UPDATE_MASK, self._work_address, self._problem_address)
            if flag < 0:
                return 0, 0, math.nan, flag
        _C["daqp_solve"](self._result_address, self._work_address)
        ax = A @ self.x
        over = ax - upper
        np.maximum(over, lower - ax, out=over)
        return (int(self._result_ints[_RESULT_EXITFLAG]), int(self._result_ints[_RESULT_ITER]),
                float(over.max()), 0)

    def release(self) -> None:
        """Free DAQP's allocations; the next step sets up afresh."""
        if self._work is not None:
            address = self._work.ctypes.data
            _C["free_daqp_workspace"](address)
            _C["free_daqp_ldp"](address)
        self._work = self._problem = self._result = None
        self.step_context = np.zeros(0, dtype=np.int64)

    def __del__(self) -> None:
        if _C is not None:
            try:
                self.release()
            except ImportError:  # the interpreter is shutting down; so is the process
                pass
