"""What the QP sees and what the vehicles are told, once per control sample.

On a plant the QP's state and its output are not the plant's (the paper's
Assumption 1 makes them so). :class:`GuidanceInput` is the physics runner's
answer, one call per control sample, in the two realizations of
``safety.guidance_input`` (README, "Physics plant"):

- ``"measured"`` (the default, and ``--paper-exact``): the QP runs on the
  measured hardpoints p [m], or with ``lag`` = tau > 0 on where they will
  be when the command acts, p + tau v (lag compensation); the velocity
  command is the QP output u plus the integral action on u - v of
  :class:`~controllers.velocity_integral.VelocityIntegral` (hover, v = 0,
  when the QP fell back).
- ``"reference"``: the QP runs on a kinematic reference formation r,
  started on the hardpoints and advanced as r <- Pi(r + T u + a (p - r))
  (the paper's p_dot = u, pulled toward the plant with gain a = ``anchor``
  = anchor_bandwidth T, and projected back onto the ring's edge lengths by
  one Gauss-Newton step Pi); the command is the reference's mean velocity
  over the last :data:`FEEDFORWARD_WINDOW` periods plus ``tracking``
  (r - p).

No MuJoCo here: the runner passes the measured state in and the command out.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np

from controllers.daqp_c import DaqpWorkspace
from controllers.geometry import project_edges
from controllers.guidance_compiled import CompiledSample, compiled_lagged
from controllers.qp_result import QpResult
from controllers.velocity_integral import VelocityIntegral

FEEDFORWARD_WINDOW = 5
"""Control periods over which the reference velocity is averaged (50 ms at 100 Hz)."""


class Guide(Protocol):
    """The QP layer (:class:`~controllers.escape.EscapeGuidance` or ``PlainGuidance``)."""

    goal: tuple[float, float]

    def solve(self, p: np.ndarray, time: float) -> QpResult: ...


class GuidanceInput:
    """The QP's state and the velocity command at each control sample.

    Args:
        guide: the QP layer; ``guide.solve(p, time)`` gives u, (4, 2) [m/s].
        period: control period T [s].
        edge_length: d [m], for the reference's projection.
        start: the hardpoints' xy at t = 0, (4, 2) [m] (the reference starts there).
        use_reference: the ``"reference"`` realization (else ``"measured"``).
        lag: tau [s] of the lag compensation (measured only; 0: none).
        anchor: a = anchor_bandwidth T [-], the reference's pull toward the plant.
        tracking: position gain of the reference realization [1/s].
        integral: the velocity integral (measured only).
        barrier_rows: the QP's barrier rows after a solve, for the integral's
            barrier check, or None (no check).
    """

    def __init__(self, guide: Guide, period: float, edge_length: float, start: np.ndarray, *,
                 use_reference: bool, lag: float, anchor: float, tracking: float,
                 integral: VelocityIntegral,
                 barrier_rows: Callable[[], tuple[np.ndarray, np.ndarray]] | None) -> None:
        self.guide, self.period, self.edge_length = guide, period, edge_length
        self.use_reference, self.lag, self.anchor, self.tracking = (use_reference, lag, anchor,
                                                                    tracking)
        self.integral, self.barrier_rows = integral, barrier_rows
        self._compiled = None if use_reference or barrier_rows is None else \
            CompiledSample.create(guide, integral, lag)
        """The measured step as one compiled call, where every layer takes part."""
        self.reference = np.array(start, dtype=float)
        """The reference formation r, (4, 2) [m] (the reference realization)."""
        self._u = np.zeros((4, 2))  # the input held over the period that just ended
        self._history: deque[np.ndarray] = deque(maxlen=FEEDFORWARD_WINDOW + 1)
        self._first = True

    def step(self, measured: np.ndarray, velocity: np.ndarray, time: float
             ) -> tuple[QpResult, np.ndarray]:
        """One control sample.

        Args:
            measured: the hardpoints' xy as the controllers see them, (4, 2) [m].
            velocity: their velocities, (4, 3) or (4, 2) [m/s] (xy used).
            time: [s].
        Returns:
            (the QP's result, the velocity command (4, 2) [m/s]).
        """
        first, u_held = self._first, self._u
        self._first = False
        if self._compiled is not None and not first:
            taken = self._compiled.step(measured, velocity, time, u_held)
            if taken is not None:
                return self._taken(taken, u_held, velocity)
        if self.use_reference:
            if not first:  # p_dot = u for the reference, pulled toward the plant
                self.reference = project_edges(
                    self.reference + u_held * self.period
                    + self.anchor * (measured - self.reference), self.edge_length, iterations=1)
            qp_state = self.reference
        elif self.lag:  # where the hardpoints will be when this command acts
            if compiled_lagged is not None:  # one call, not three, in the physics loop
                qp_state = np.empty((measured.shape[0], 2))
                compiled_lagged(measured, velocity, self.lag, qp_state)
            else:
                qp_state = measured + self.lag * velocity[:, :2]
        else:
            qp_state = measured
        result = self.guide.solve(qp_state, time)
        u = self._u = result.u
        if self.use_reference:
            # Feedforward: the reference's mean velocity over the last
            # FEEDFORWARD_WINDOW periods (the QP output itself can chatter at
            # the control rate, which a vehicle cannot and should not follow).
            history = self._history
            history.append(self.reference.copy())
            window = len(history) - 1
            feedforward = (history[-1] - history[0]) / (window * self.period) if window else u
            return result, feedforward + self.tracking * (self.reference - measured)
        return result, self._command(result, None if first else u_held, velocity)

    @property
    def compiled_sample(self) -> CompiledSample | None:
        """The measured step as one compiled call, or None where a layer cannot take part."""
        return self._compiled

    @property
    def held(self) -> np.ndarray:
        """The input held over the period that just ended, (4, 2) [m/s]."""
        return self._u

    def took_compiled(self, u_last: np.ndarray) -> None:
        """Samples after the first were taken by a compiled caller
        (:mod:`mjsim.fused_sample`); the last one's QP input was ``u_last`` (4, 2) [m/s]."""
        self._first = False
        self._u = u_last

    def finish_compiled(self, code: int, qp_state: np.ndarray, out: np.ndarray,
                        workspace: DaqpWorkspace, command: np.ndarray, velocity: np.ndarray,
                        time: float) -> tuple[QpResult, np.ndarray]:
        """:meth:`step` for a sample whose compiled call (``first`` = False,
        after the input :attr:`held`) a compiled caller made and that returned
        ``code``, with that call's ``qp_state``, ``out`` (kept by the result)
        and ``command`` buffers (:meth:`CompiledSample.finish`)."""
        u_held = self._u
        taken = self._compiled.finish(code, qp_state, out, False, workspace, time, command)
        return self._taken(taken, u_held, velocity)

    def _taken(self, taken: tuple[QpResult, np.ndarray | None], u_held: np.ndarray,
               velocity: np.ndarray) -> tuple[QpResult, np.ndarray]:
        """The compiled step's (result, command or None) as :meth:`step` returns it."""
        result, command = taken
        self._u = result.u
        return result, (command if command is not None
                        else self._command(result, u_held, velocity))

    def _command(self, result: QpResult, u_held: np.ndarray | None,
                 velocity: np.ndarray) -> np.ndarray:
        """The measured realization's command for the QP's result: hover
        after a fallback (the integral holds), else u plus the integral."""
        if result.fallback:  # hover; the integral holds
            return np.zeros((4, 2))
        # u was held over the period that just ended: integrate its error.
        rows = self.barrier_rows() if self.barrier_rows is not None else None
        return self.integral.command(result.u, u_held, velocity[:, :2], rows)
