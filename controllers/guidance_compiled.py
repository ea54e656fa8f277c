"""One control sample's guidance as one compiled call.

In the physics runner's measured realization a control sample runs four
layers, each with a compiled kernel of its own:

1. the lag compensation, p + tau v (:func:`lagged`, which
   :mod:`controllers.guidance_input` calls too);
2. the escape layer's pursuit: the centroid, the flown path and the carrot,
   which becomes the CLF row's target (:func:`controllers.pursuit.pursue`);
3. the QP step of eq. (19): the rows, their checks and the warm-started DAQP
   step (:func:`controllers.qp_step_compiled.qp_step`);
4. after an accepted answer, the escape layer's stall watch
   (:func:`controllers.pursuit.watch`) and the velocity integral's common
   case (:func:`controllers.velocity_integral._command_inside`).

Called one by one from Python they cost about four times what they cost in
one call: each call, and the Python between them, runs on caches MuJoCo's
physics steps have just evicted. :func:`sample` makes the four calls from
compiled code and reports, in a code of bits, what is left for Python:

- :data:`QP_PENDING`: DAQP's answer is not accepted as it is (OSQP, the
  relaxation, the certificate or the fallback follow,
  ``CbfQp.finish_fused``); the watch and the integral were not run;
- :data:`STALL`: the step is a stall candidate (the escape layer looks for
  the rows that hold the formation, ``EscapeGuidance.stalled``);
- :data:`COMMAND_PENDING`: the command is within rounding of a barrier row,
  or not finite (the integral's numpy method decides);
- :data:`MOVED`: the centroid is a new point of the flown path.

Every float is the one the layers compute one by one, in the same order
(tests/test_guidance_compiled.py runs both on the same plant states and
compares every result, command and layer state bit for bit).

:class:`CompiledSample` is the Python side: it takes a sample only when
every layer can (the escape layer has started and is not backing out, the
QP's DAQP workspace is set up), and hands the pending parts to the layers'
own Python.
"""

from __future__ import annotations

import numpy as np

from controllers import rows_compiled as layout
from controllers.cbf_qp import CbfQp
from controllers.compiled import COMPILED_AVAILABLE
from controllers.daqp_c import DaqpWorkspace
from controllers.escape import EscapeGuidance
from controllers.qp_result import QpResult
from controllers.velocity_integral import VelocityIntegral

QP_PENDING, STALL, COMMAND_PENDING, MOVED = 1, 2, 4, 8
"""The bits of :func:`sample`'s code (module docstring)."""


def lagged(measured: np.ndarray, velocity: np.ndarray, lag: float, out: np.ndarray) -> None:
    """out = measured + lag * velocity[:, :2], (N, 2) [m], as numpy computes it
    (the product, then the sum): the lag compensation's state p + tau v."""
    for i in range(out.shape[0]):
        for j in range(2):
            out[i, j] = measured[i, j] + lag * velocity[i, j]


def sample(measured: np.ndarray, velocity: np.ndarray, lag: float, qp_state: np.ndarray,
           escape: np.ndarray, qp: np.ndarray, daqp: np.ndarray, first: bool,
           out: np.ndarray, value: np.ndarray, integral: np.ndarray, u_held: np.ndarray,
           command: np.ndarray) -> int:
    """One control sample's guidance (module docstring); returns the code.

    Args:
        measured: the hardpoints' xy, (4, 2) [m]; velocity: theirs, (4, 2+) [m/s].
        lag: tau [s]; with tau = 0 ``qp_state`` is ``measured`` and is not written.
        qp_state: out, p + tau v (4, 2) [m], the state the QP solves at.
        escape: the escape layer's step context (``EscapeGuidance.step_context``).
        qp, daqp: the QP's and its DAQP workspace's step contexts; ``first``:
            the workspace's first step since set-up; ``out``: the step's
            output (:class:`~controllers.qp_step_compiled.StepOut`).
        value: the integral z (4, 2) [m/s], updated when the command is
            written; integral: its (k_I T, z_max, u_max); u_held: the input
            held over the period that just ended, (4, 2) [m/s].
        command: out, v_ref (4, 2) [m/s] (when COMMAND_PENDING is not set).
    """
    if lag != 0.0:
        compiled_lagged(measured, velocity, lag, qp_state)
    state = carray(float64_at(escape[E_STATE]), STATE_SIZE)
    points = escape[E_POINTS]
    segments = points - 1 if points > 0 else 0
    moved = compiled_pursue(qp_state, state, carray(float64_at(escape[E_ROUTE]), (points, 2)),
                            carray(float64_at(escape[E_LENGTHS]), segments),
                            carray(float64_at(escape[E_TAIL]), segments))
    code = MOVED if moved else 0
    constants = carray(float64_at(qp[Q_CONSTANTS]), NUM_CONSTANTS)
    constants[layout.TARGET_X], constants[layout.TARGET_Y] = state[S_GOAL_X], state[S_GOAL_Y]
    compiled_qp_step(qp_state, qp, daqp, first, out)
    if out[OUT_ACCEPTED] != 1.0:  # the QP's Python decides what follows
        return code | QP_PENDING
    x = STEP_OUT_SIZE
    ring = carray(float64_at(escape[E_RING]), escape[E_RING_SIZE])
    if compiled_watch(state, ring, state[S_REMAINING], out[x + 8]):
        code |= STALL
    m = qp[Q_NUM_ROWS]
    start, stop = qp[Q_BARRIER_START], qp[Q_BARRIER_STOP]
    A = carray(float64_at(qp[Q_A]), (m, 10))[start:stop, :8]
    upper = carray(float64_at(qp[Q_UPPER]), m)[start:stop]
    u = out[x:x + 8].reshape((4, 2))
    if not _command_inside_compiled(value, u, u_held, velocity[:, :2], True, integral[0],
                                    integral[1], integral[2], A, upper, command):
        code |= COMMAND_PENDING
    return code


if COMPILED_AVAILABLE:
    from numba import carray

    from controllers.compiled import float64_at, jit
    from controllers.pursuit import (
        E_LENGTHS,
        E_POINTS,
        E_RING,
        E_RING_SIZE,
        E_ROUTE,
        E_STATE,
        E_TAIL,
        S_GOAL_X,
        S_GOAL_Y,
        S_REMAINING,
        STATE_SIZE,
        compiled_pursue,
        compiled_watch,
    )
    from controllers.qp_step_compiled import (
        OUT_ACCEPTED,
        Q_A,
        Q_BARRIER_START,
        Q_BARRIER_STOP,
        Q_CONSTANTS,
        Q_NUM_ROWS,
        Q_UPPER,
        STEP_OUT_SIZE,
        compiled_qp_step,
    )
    from controllers.rows_compiled import NUM_CONSTANTS
    from controllers.velocity_integral import _command_inside_compiled

    compiled_lagged = jit(lagged)
    compiled_sample = jit(sample) if compiled_qp_step is not None else None
else:
    compiled_lagged = compiled_sample = None
""":func:`sample` compiled, or None without numba or DAQP's C API."""


class CompiledSample:
    """:class:`~controllers.guidance_input.GuidanceInput`'s measured step as
    one compiled call, for an escape layer, its QP and a velocity integral.

    Build it with :meth:`create`, which returns None when a layer can never
    take part (no numba, a QP whose rows are not all compiled, no integral).
    """

    def __init__(self, guide: EscapeGuidance, integral: VelocityIntegral, lag: float) -> None:
        self.guide, self.integral, self.lag = guide, integral, lag
        self.qp: CbfQp = guide.qp

    @classmethod
    def create(cls, guide: object, integral: VelocityIntegral, lag: float
               ) -> CompiledSample | None:
        """The compiled sample for these layers, or None when one of them
        cannot take part (then the layers run one by one)."""
        if compiled_sample is None or not isinstance(guide, EscapeGuidance):
            return None
        context = guide.qp.step_context
        if (context is None or context[Q_BARRIER_START] < 0 or not integral.constants[0]
                or not integral.compiled):
            return None
        return cls(guide, integral, lag)

    def step(self, measured: np.ndarray, velocity: np.ndarray, time: float,
             u_held: np.ndarray) -> tuple[QpResult, np.ndarray | None] | None:
        """The sample at the hardpoints' xy ``measured`` (4, 2) [m] and
        velocities ``velocity`` (4, 2+) [m/s], time [s], after a period that
        held ``u_held`` (4, 2) [m/s]: (the QP's result, the command (4, 2)
        [m/s], or None when the integral's Python is to give it: the QP did
        not accept DAQP's answer as it is, or the command is near a barrier
        row). None, having done nothing, when a layer cannot take it."""
        guide, qp = self.guide, self.qp
        if not guide.compiled_ready():
            return None
        fused = qp.fused_step()
        if fused is None:
            return None
        workspace, first, out = fused
        qp_state = np.empty((4, 2)) if self.lag else measured
        command = np.empty((4, 2))
        code = compiled_sample(measured, velocity, self.lag, qp_state, guide.step_context,
                               qp.step_context, workspace.step_context, first, out,
                               self.integral.value, self.integral.constants, u_held, command)
        return self.finish(code, qp_state, out, first, workspace, time, command)

    def finish(self, code: int, qp_state: np.ndarray, out: np.ndarray, first: bool,
               workspace: DaqpWorkspace, time: float, command: np.ndarray
               ) -> tuple[QpResult, np.ndarray | None]:
        """What follows :func:`sample`'s call that returned ``code``, in the
        layers' Python (arguments as that call's; ``out`` is kept by the
        result): :meth:`step`'s answer."""
        guide, qp = self.guide, self.qp
        if code & MOVED:
            guide.flown_to()
        guide.set_goal()
        result = qp.finish_fused(qp_state, out, first, workspace)
        if code & QP_PENDING:
            guide.observe(qp_state, time, result)
            return result, None
        if code & STALL:
            guide.stalled(qp_state, time, result)
        return result, None if code & COMMAND_PENDING else command

    def ready(self) -> DaqpWorkspace | None:
        """The QP's DAQP workspace when a compiled caller may take the next
        samples as :func:`sample` calls with ``first`` = False (every layer
        can, and the workspace has had its first step), else None."""
        return self.qp.fused_ready() if self.guide.compiled_ready() else None

    def took(self, count: int, lower_changed: bool, nearest_h: float,
             flown: np.ndarray) -> None:
        """Bring the layers up to date after ``count`` >= 1 samples that a
        compiled caller took in a row, each with a clean code (0 or MOVED),
        and logged itself (:mod:`mjsim.fused_sample`): the QP's accounting
        (:meth:`CbfQp.took_fused_steps`), the flown points (K, 2) [m] of the
        samples that MOVED, in order, and the goal of the last one."""
        self.qp.took_fused_steps(count, lower_changed, nearest_h)
        self.guide.flown_through(flown)
        self.guide.set_goal()
