"""A control sample that needs no Python, and its period's first step, as one compiled call.

With the period loop ``"fused"`` (:data:`mjsim.control_period.PERIOD_LOOPS`),
most control samples of a measured-input physics run need no Python at all:
the state is sound, every guidance layer takes the sample in compiled code
(:func:`controllers.guidance_compiled.sample`), and its code is clean (0 or
MOVED: DAQP's answer accepted as it is, no stall candidate, the command not
near a barrier row). For such a sample, :func:`fused_sample` does in one
compiled call what :func:`mjsim.physics.run_physics` does in Python, in the
same order and on the same floats:

1. reads the hardpoints' state into the log (:class:`mjsim.sample_reader.SampleReader`);
2. runs the compiled sample on it, writing the command into the log's row;
3. logs the sample's time, QP input, slack, CLF target and qpos, and keeps
   its flown point for the escape layer;
4. holds the command as the flight law's reference (``hold_reference``);
5. starts the period: the callback's context points at the log's per-step
   xy row, the period's first law step runs (as
   :meth:`mjsim.step_callback.PeriodCallback.run` does before ``mj_step2``)
   and the callback is made active.

:class:`FusedSamples` then finishes the period with ``mj_step2``, the other
substeps as one ``mj_step(m, d, nstep)`` and the next period's ``mj_step1``
(with the callback inactive, as the Python period loop has it), and goes on
until a sample is not clean, the state is not sound, or the run's last
sample. What the layers' Python would have recorded for the samples taken so
(the QP's counters, the flown path, the goal, the held input) is handed to
them in sum when the run of samples ends (``CompiledSample.took``), before any
layer's Python runs again. A sample whose code is not clean goes back to
Python where :func:`~controllers.guidance_compiled.sample` returned
(``GuidanceInput.finish_compiled``); one whose state is not sound, or that a
layer cannot take, is the Python loop's from the start.

The run is bit for bit the ``"callback"`` and ``"python"`` loops' (the log,
the counts, the events; tests/test_fused_sample.py).
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from controllers.flight_compiled import CompiledFlightKernel
from controllers.guidance_compiled import COMMAND_PENDING, MOVED, QP_PENDING, STALL
from controllers.guidance_input import GuidanceInput
from controllers.qp_result import QpResult
from controllers.qp_step_compiled import OUT_LOWER_CHANGED, OUT_NEAREST
from mjsim import step_callback
from mjsim.physics_log import PhysicsSamples
from mjsim.sample_reader import SampleReader
from mjsim.step_callback import PeriodCallback, c_array_address, mjdata_layout

UNSOUND = 16
""":func:`fused_sample`'s code for a state that is not sound (the sample was not taken)."""
PENDING = QP_PENDING | STALL | COMMAND_PENDING
"""The codes whose sample the layers' Python finishes."""

# Entries of the context (int64, F_SIZE): addresses of C-contiguous arrays
# (shapes in brackets: P hardpoints, S substeps, K samples) and sizes.
F_DATA, F_TIME, F_ACTIVE, F_PERIOD = 0, 1, 2, 3  # mjData*, &d->time, step_callback._ACTIVE, callback context
F_SITE_XPOS, F_NSITE = 4, 5     # data.site_xpos (nsite, 3)
F_CVEL, F_SUBTREE_COM, F_NBODY = 6, 7, 8  # data.cvel (nbody, 6), data.subtree_com (nbody, 3)
F_READ_INDEX, F_POINTS = 9, 10  # the reader's (3, P) int64 index
F_WARNING_NUMBER, F_NWARNING = 11, 12  # &data.warning[0].number (int32, stride 8), count
F_WATCHED, F_NWATCHED = 13, 14  # watched warnings (W,) int64
F_QPOS, F_NQ = 15, 16           # data.qpos (nq,)
F_HARDPOINTS, F_VELOCITY = 17, 18  # log (K, P, 3) each
F_T, F_U, F_V_CMD, F_SLACK, F_GOAL = 19, 20, 21, 22, 23  # log (K,), (K, 4, 2) x 2, (K, 2) x 2
F_QPOS_LOG = 24                 # log (K, nq), or 0 (not recorded)
F_STEP_XY, F_SUBSTEPS = 25, 26  # log (K - 1, S, P, 2)
F_FLOWN, F_MOVED = 27, 28       # (K, 2) float64: a MOVED sample's flown point; (K,) int64 flags
F_ESCAPE, F_ESCAPE_SIZE = 29, 30  # EscapeGuidance.step_context
F_QP, F_QP_SIZE = 31, 32        # CbfQp.step_context
F_DAQP, F_DAQP_SIZE = 33, 34    # DaqpWorkspace.step_context
F_OUT, F_OUT_SIZE = 35, 36      # the step's output (StepOut.size,)
F_U_AT, F_SLACK_AT = 37, 38     # offsets of u (8) and the slacks (2) in it
F_QP_STATE = 39                 # p + tau v (4, 2), when tau != 0
F_VALUE, F_INTEGRAL = 40, 41    # the velocity integral z (4, 2) and its constants (3,)
F_U_HELD = 42                   # the input held over the period that ended (4, 2)
F_Z_REF = 43                    # z_ref (N,)
F_LOWER_CHANGED = 44            # out: 1 when a taken step changed the lower bounds
F_SIZE = 45

FL_LAG, FL_WEIGHT, FL_NEAREST = 0, 1, 2  # floats: tau [s], m_ff g [N], out: the last nearest h
FL_SIZE = 3


if step_callback.CALLBACK_AVAILABLE:
    from numba import carray

    from controllers.compiled import float64_at, int32_at, int64_at, jit
    from controllers.flight_compiled import (
        CONSTANTS_SIZE,
        REFERENCE_COLUMNS,
        compiled_hold_reference,
    )
    from controllers.guidance_compiled import compiled_sample
    from controllers.pursuit import (
        E_STATE,
        S_FLOWN_X,
        S_FLOWN_Y,
        S_GOAL_X,
        S_GOAL_Y,
        STATE_SIZE,
    )
    from mjsim.sample_reader import _read_compiled
    from mjsim.step_callback import (
        CONTEXT_SIZE,
        X_CONSTANTS,
        X_N,
        X_PERIOD_XY,
        X_REFERENCE,
        X_STEP_IN_PERIOD,
        control_step,
    )

    def fused_sample(ctx: np.ndarray, floats: np.ndarray, k: int) -> int:
        """Sample k (module docstring, 1.-5.) on the context ``ctx`` (F_*) and
        ``floats`` (FL_*); returns 0 when it was taken and its period started,
        :data:`UNSOUND` (nothing taken: the Python loop reads again), or a
        code with :data:`PENDING` bits (the compiled sample ran; the output,
        the QP state and the command's log row hold what Python finishes)."""
        points = ctx[F_POINTS]
        hard = carray(float64_at(ctx[F_HARDPOINTS] + 24 * points * k), (points, 3))
        velocity = carray(float64_at(ctx[F_VELOCITY] + 24 * points * k), (points, 3))
        qpos = carray(float64_at(ctx[F_QPOS]), ctx[F_NQ])
        warnings = carray(int32_at(ctx[F_WARNING_NUMBER]), 2 * ctx[F_NWARNING] - 1)[::2]
        if not _read_compiled(carray(float64_at(ctx[F_SITE_XPOS]), (ctx[F_NSITE], 3)),
                              carray(float64_at(ctx[F_CVEL]), (ctx[F_NBODY], 6)),
                              carray(float64_at(ctx[F_SUBTREE_COM]), (ctx[F_NBODY], 3)),
                              carray(int64_at(ctx[F_READ_INDEX]), (3, points)), warnings,
                              carray(int64_at(ctx[F_WATCHED]), ctx[F_NWATCHED]), qpos,
                              hard, velocity):
            return UNSOUND
        measured = hard[:, :2]
        escape = carray(int64_at(ctx[F_ESCAPE]), ctx[F_ESCAPE_SIZE])
        qp = carray(int64_at(ctx[F_QP]), ctx[F_QP_SIZE])
        daqp = carray(int64_at(ctx[F_DAQP]), ctx[F_DAQP_SIZE])
        out = carray(float64_at(ctx[F_OUT]), ctx[F_OUT_SIZE])
        value = carray(float64_at(ctx[F_VALUE]), (4, 2))
        integral = carray(float64_at(ctx[F_INTEGRAL]), 3)
        u_held = carray(float64_at(ctx[F_U_HELD]), (4, 2))
        command = carray(float64_at(ctx[F_V_CMD] + 64 * k), (4, 2))
        lag = floats[FL_LAG]
        if lag != 0.0:
            code = compiled_sample(measured, velocity, lag,
                                   carray(float64_at(ctx[F_QP_STATE]), (4, 2)), escape, qp,
                                   daqp, False, out, value, integral, u_held, command)
        else:
            code = compiled_sample(measured, velocity, lag, measured, escape, qp, daqp, False,
                                   out, value, integral, u_held, command)
        if code & PENDING:
            return code
        # The log's entries of the sample (PhysicsSamples.record's, as of the result).
        float64_at(ctx[F_T] + 8 * k)[0] = float64_at(ctx[F_TIME])[0]
        state = carray(float64_at(escape[E_STATE]), STATE_SIZE)
        goal = float64_at(ctx[F_GOAL] + 16 * k)
        goal[0], goal[1] = state[S_GOAL_X], state[S_GOAL_Y]
        if code & MOVED:
            flown = float64_at(ctx[F_FLOWN] + 16 * k)
            flown[0], flown[1] = state[S_FLOWN_X], state[S_FLOWN_Y]
            int64_at(ctx[F_MOVED] + 8 * k)[0] = 1
        u_log, held = float64_at(ctx[F_U] + 64 * k), float64_at(ctx[F_U_HELD])
        u_at = ctx[F_U_AT]
        for i in range(8):
            u_log[i] = out[u_at + i]
            held[i] = out[u_at + i]
        slack = float64_at(ctx[F_SLACK] + 16 * k)
        slack[0], slack[1] = out[ctx[F_SLACK_AT]], out[ctx[F_SLACK_AT] + 1]
        if out[OUT_LOWER_CHANGED] != 0.0:  # CbfQp.finish_fused's truth test of the float
            ctx[F_LOWER_CHANGED] = 1
        floats[FL_NEAREST] = out[OUT_NEAREST]
        if ctx[F_QPOS_LOG] != 0:
            row = float64_at(ctx[F_QPOS_LOG] + 8 * ctx[F_NQ] * k)
            for i in range(ctx[F_NQ]):
                row[i] = qpos[i]
        # The period: the reference held, then its first law step (before mj_step2).
        period = carray(int64_at(ctx[F_PERIOD]), CONTEXT_SIZE)
        n = period[X_N]
        compiled_hold_reference(command, carray(float64_at(ctx[F_Z_REF]), n),
                                carray(float64_at(period[X_CONSTANTS]), CONSTANTS_SIZE),
                                floats[FL_WEIGHT],
                                carray(float64_at(period[X_REFERENCE]), (n, REFERENCE_COLUMNS)))
        period[X_STEP_IN_PERIOD] = 0
        period[X_PERIOD_XY] = ctx[F_STEP_XY] + 16 * ctx[F_SUBSTEPS] * points * k
        int64_at(ctx[F_ACTIVE])[0] = ctx[F_PERIOD]
        control_step(ctx[F_PERIOD], ctx[F_DATA])
        return 0

    compiled_fused_sample = jit(fused_sample)
else:
    compiled_fused_sample = None
""":func:`fused_sample` compiled, or None where the control callback cannot be."""


def compile_fused_sample() -> None:
    """Compile :func:`fused_sample` for its one signature now (or load it from
    numba's cache under __pycache__), so that no run times a compilation."""
    if compiled_fused_sample is not None:
        from numba import types

        compiled_fused_sample.compile((types.int64[::1], types.float64[::1], types.int64))


def _address(array: np.ndarray, name: str, shape: tuple[int, ...], dtype: type = np.float64
             ) -> int:
    """``array``'s checked address (:func:`mjsim.step_callback.c_array_address`)."""
    return c_array_address(array, name, shape, dtype, owner="FusedSamples")


class FusedSamples:
    """The physics loop's clean samples as :func:`fused_sample` calls (module docstring).

    Args:
        model, data: the plant.
        reader: the run's sample reader (its arrays are read in compiled code).
        log: the run's per-sample buffers.
        period: the run's period callback (installed for the run).
        command: the run's guidance input; its compiled sample must exist.
        flight: the compiled flight law behind ``period``.
        z_ref: the held altitude reference (N,) [m] (kept, not copied).
        record_state: log qpos at every sample.

    Raises:
        ValueError: for an array that does not fit (the compiled code checks none).
        RuntimeError: where the compiled code is not available.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, reader: SampleReader,
                 log: PhysicsSamples, period: PeriodCallback, command: GuidanceInput,
                 flight: CompiledFlightKernel, z_ref: np.ndarray, record_state: bool) -> None:
        sample = command.compiled_sample
        if compiled_fused_sample is None or sample is None:
            raise RuntimeError("FusedSamples: needs numba and a compiled guidance sample")
        self.model, self.data, self.log = model, data, log
        self.period, self.command, self.sample = period, command, sample
        samples, points = log.t.shape[0], reader.sites.size
        substeps = log.step_xy.shape[1]
        qp = sample.qp
        step_out = qp.step_out
        self._out = np.zeros(step_out.size)
        self._qp_state = np.zeros((4, 2))
        self._u_held = np.zeros((4, 2))
        self._flown = np.zeros((samples, 2))
        self._moved = np.zeros(samples, dtype=np.int64)
        self._floats = np.array([sample.lag, flight.weight, 0.0])
        site_xpos, cvel, subtree_com, index, warnings, watched, qpos = reader.kernel_arrays
        ctx = np.zeros(F_SIZE, dtype=np.int64)
        ctx[F_DATA] = data._address
        ctx[F_TIME] = data._address + mjdata_layout().time_offset
        ctx[F_ACTIVE] = step_callback.active_slot().ctypes.data
        ctx[F_PERIOD] = period.context.ctypes.data
        ctx[F_SITE_XPOS] = _address(site_xpos, "site_xpos", (model.nsite, 3))
        ctx[F_NSITE], ctx[F_NBODY] = model.nsite, model.nbody
        ctx[F_CVEL] = _address(cvel, "cvel", (model.nbody, 6))
        ctx[F_SUBTREE_COM] = _address(subtree_com, "subtree_com", (model.nbody, 3))
        ctx[F_READ_INDEX] = _address(index, "reader index", (3, points), np.int64)
        ctx[F_POINTS] = points
        if warnings.dtype != np.int32 or warnings.strides != (8,) or warnings.ndim != 1:
            raise ValueError("FusedSamples: data.warning.number must be int32 with stride 8")
        ctx[F_WARNING_NUMBER], ctx[F_NWARNING] = warnings.ctypes.data, warnings.size
        ctx[F_WATCHED] = _address(watched, "watched", watched.shape, np.int64)
        ctx[F_NWATCHED] = watched.size
        ctx[F_QPOS], ctx[F_NQ] = _address(qpos, "qpos", (model.nq,)), model.nq
        ctx[F_HARDPOINTS] = _address(log.hardpoints, "hardpoints", (samples, points, 3))
        ctx[F_VELOCITY] = _address(log.velocity, "velocity", (samples, points, 3))
        ctx[F_T] = _address(log.t, "t", (samples,))
        ctx[F_U] = _address(log.u, "u", (samples, 4, 2))
        ctx[F_V_CMD] = _address(log.v_cmd, "v_cmd", (samples, 4, 2))
        ctx[F_SLACK] = _address(log.slack, "slack", (samples, 2))
        ctx[F_GOAL] = _address(log.goal, "goal", (samples, 2))
        if record_state:
            ctx[F_QPOS_LOG] = _address(log.qpos, "qpos log", (samples, model.nq))
        ctx[F_STEP_XY] = _address(log.step_xy, "step_xy", (samples - 1, substeps, points, 2))
        ctx[F_SUBSTEPS] = substeps
        ctx[F_FLOWN], ctx[F_MOVED] = self._flown.ctypes.data, self._moved.ctypes.data
        ctx[F_OUT], ctx[F_OUT_SIZE] = self._out.ctypes.data, self._out.size
        ctx[F_U_AT], ctx[F_SLACK_AT] = step_out.u.start, step_out.slack.start
        ctx[F_QP_STATE], ctx[F_U_HELD] = self._qp_state.ctypes.data, self._u_held.ctypes.data
        ctx[F_INTEGRAL] = _address(sample.integral.constants, "integral constants", (3,))
        ctx[F_Z_REF] = _address(z_ref, "z_ref", (period.context[step_callback.X_N],))
        self._kept = (reader, z_ref)  # their arrays' addresses stay valid while self lives
        self._context = ctx
        self._workspace = None

    def run(self, k: int, stop: int, after_period: Callable[[int], None] | None
            ) -> tuple[int, int]:
        """Take samples k, k + 1, ... (each with its period, ``after_period(j)``
        called after period j) while they are clean and before ``stop``.

        Returns:
            (the first sample not taken, its code: a :data:`PENDING` code,
            for :meth:`finish`; else 0, and the Python loop takes it whole).
        """
        sample, period, ctx = self.sample, self.period, self._context
        workspace = sample.ready()
        if (workspace is None or k >= stop or step_callback.active_slot()[0]
                or mujoco.get_mjcb_control() is not period.callback):
            return k, 0
        self._workspace = workspace
        # The layers' contexts now (a replan or a set-up rebuilds them).
        for entry, size, context in ((F_ESCAPE, F_ESCAPE_SIZE, sample.guide.step_context),
                                     (F_QP, F_QP_SIZE, sample.qp.step_context),
                                     (F_DAQP, F_DAQP_SIZE, workspace.step_context)):
            ctx[entry] = _address(context, "step context", context.shape, np.int64)
            ctx[size] = context.size
        ctx[F_VALUE] = _address(sample.integral.value, "integral value", (4, 2))
        ctx[F_LOWER_CHANGED] = 0
        self._u_held[:] = self.command.held
        kernel, floats, model, data = compiled_fused_sample, self._floats, self.model, self.data
        step2, step, step1 = mujoco.mj_step2, mujoco.mj_step, mujoco.mj_step1
        rest = self.log.step_xy.shape[1] - 1
        active = step_callback.active_slot()
        start, code = k, 0
        try:
            while k < stop:
                code = kernel(ctx, floats, k)
                if code:
                    break
                step2(model, data)  # the first substep, whose law step ran in the call
                if rest:
                    step(model, data, nstep=rest)
                active[0] = 0  # the next period's first half, without the callback
                step1(model, data)
                k += 1
                if after_period is not None:
                    after_period(k - 1)
        finally:
            active[0] = 0
            self._took(start, k)
        return k, code if code & PENDING else 0

    def finish(self, k: int, code: int, time: float) -> tuple[QpResult, np.ndarray]:
        """Sample k, whose :func:`fused_sample` call returned the :data:`PENDING`
        ``code``, finished by the layers' Python: (the QP's result, the command)."""
        hard = self.log.hardpoints[k]
        qp_state = self._qp_state.copy() if self._floats[FL_LAG] != 0.0 else hard[:, :2]
        return self.command.finish_compiled(code, qp_state, self._out.copy(), self._workspace,
                                            self.log.v_cmd[k], self.log.velocity[k], time)

    def _took(self, start: int, stop: int) -> None:
        """Hand the layers what samples start .. stop - 1 recorded in sum."""
        count = stop - start
        if not count:
            return
        moved = self._moved[start:stop].nonzero()[0] + start
        self.sample.took(count, bool(self._context[F_LOWER_CHANGED]),
                         self._floats[FL_NEAREST], self._flown[moved])
        self.command.took_compiled(self._u_held.copy())
