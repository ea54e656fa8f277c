"""safety.lag_compensation: the QP is solved on p + tau v.

- the claim behind it, for a first-order velocity loop, against an
  independent fine-step integration;
- the physics runner's plumbing: every state the QP was given equals the
  logged hardpoints plus tau times their logged velocity.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers.cbf_qp import CbfQp
from controllers.qp_result import QpResult
from mjsim.guidance import qp_params
from mjsim.physics import PhysicsOptions, run_physics
from mjsim.scenario import load_scenario


def test_predicted_point_of_a_first_order_loop_moves_with_the_command():
    """v_dot = (u - v) / tau, u held for T: p + tau v advances by exactly u T
    (d/dt (p + tau v) = v + (u - v) = u), whatever v was. Checked by a
    1e-6 s Euler integration, to its first-order error."""
    rng = np.random.default_rng(3)
    tau, period, fine = 0.08, 0.01, 1e-6
    p, v = np.zeros(2), rng.normal(size=2)
    for _ in range(20):
        u = rng.uniform(-1.0, 1.0, 2)
        before = p + tau * v
        for _ in range(int(round(period / fine))):
            a = (u - v) / tau
            p = p + fine * v
            v = v + fine * a
        np.testing.assert_allclose(p + tau * v - before, u * period, atol=1e-6)


class RecordingQp(CbfQp):
    """The QP, keeping every state it was solved on: through :meth:`solve`, or
    through the compiled control sample (controllers/guidance_compiled.py),
    whose step ends in :meth:`finish_fused`."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.states: list[np.ndarray] = []
        self._solving = False

    def solve(self, p: np.ndarray) -> QpResult:
        self.states.append(np.array(p))
        self._solving = True
        try:
            return super().solve(p)
        finally:
            self._solving = False

    def finish_fused(self, p: np.ndarray, *args) -> QpResult:
        if not self._solving:  # the compiled sample's step
            self.states.append(np.array(p))
        return super().finish_fused(p, *args)


@pytest.mark.parametrize("tau", [0.0, 0.08])
def test_physics_qp_sees_the_predicted_hardpoints(tau):
    scenario = load_scenario().with_overrides(**{"safety.lag_compensation": tau,
                                                 "escape.mode": "off"})
    qp = RecordingQp(qp_params(scenario, True, sampled_data=True, projection_allowance=False))
    # The samples in Python, where the QP's calls can be recorded (the "fused"
    # loop's compiled calls give the same run: tests/test_fused_sample.py).
    log = run_physics(scenario, PhysicsOptions(duration=0.5, record_state=False,
                                               period_loop="callback"), qp=qp)
    expected = log.extra["hardpoints"][:, :, :2] + tau * log.extra["velocity"][:, :, :2]
    assert len(qp.states) == len(log.t)  # one solve per control period
    seen = np.array(qp.states)
    np.testing.assert_array_equal(seen, expected)
    if tau:
        assert np.abs(seen - log.extra["hardpoints"][:, :, :2]).max() > 1e-3  # it moved
