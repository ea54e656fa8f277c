"""controllers/guidance_input.py against the two realizations written out by hand.

A stub guide records the state it is given and returns a fixed input, so
every number below follows from the docstring's formulas alone.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from controllers.guidance_compiled import compiled_lagged
from controllers.guidance_input import FEEDFORWARD_WINDOW, GuidanceInput
from controllers.velocity_integral import VelocityIntegral

T = 0.01
SQUARE = np.array([[0.0, 1.0], [0.0, -1.0], [2.0, -1.0], [2.0, 1.0]])
U = np.tile([0.3, -0.2], (4, 1))  # a translation: the ring stays exact


class StubGuide:
    goal = (0.0, 0.0)

    def __init__(self, fallback: bool = False) -> None:
        self.seen: list[np.ndarray] = []
        self.fallback = fallback

    def solve(self, p, time):
        self.seen.append(np.array(p))
        u = np.zeros((4, 2)) if self.fallback else U.copy()
        return SimpleNamespace(u=u, fallback=self.fallback)


def _input(guide, **kwargs):
    settings = {"use_reference": False, "lag": 0.0, "anchor": 0.0, "tracking": 4.0,
                "integral": VelocityIntegral(0.0, 0.5, T, command_limit=1.0),
                "barrier_rows": None}
    settings.update(kwargs)
    return GuidanceInput(guide, T, 2.0, SQUARE, **settings)


def test_measured_input_with_lag_sees_the_predicted_hardpoints():
    guide = StubGuide()
    command = _input(guide, lag=0.08)
    velocity = np.tile([0.5, 0.25, -1.0], (4, 1))
    _, v_cmd = command.step(SQUARE, velocity, 0.0)
    np.testing.assert_allclose(guide.seen[0], SQUARE + 0.08 * velocity[:, :2], atol=1e-15)
    np.testing.assert_array_equal(v_cmd, U)  # no integral gain: the command is u


def test_measured_input_integrates_u_minus_v_from_the_second_sample():
    guide = StubGuide()
    command = _input(guide, integral=VelocityIntegral(2.0, 0.5, T, command_limit=1.0))
    velocity = np.zeros((4, 3))
    _, first = command.step(SQUARE, velocity, 0.0)
    np.testing.assert_allclose(first, U)  # nothing held yet
    _, second = command.step(SQUARE, velocity, T)
    np.testing.assert_allclose(second, U + 2.0 * T * U, atol=1e-15)  # z = k T (u_held - v)


def test_a_fallback_commands_hover():
    command = _input(StubGuide(fallback=True))
    _, v_cmd = command.step(SQUARE, np.ones((4, 3)), 0.0)
    np.testing.assert_array_equal(v_cmd, np.zeros((4, 2)))


def test_reference_realization_integrates_u_and_tracks_it():
    """With no anchor and a translation input the reference moves by T u a
    sample (the projection leaves an exact ring where it is); the command is
    the reference's mean velocity over the window plus tracking (r - p)."""
    guide = StubGuide()
    command = _input(guide, use_reference=True, tracking=4.0)
    p = SQUARE + 0.01  # the plant, 1 cm off
    commands = [command.step(p, np.zeros((4, 3)), k * T)[1] for k in range(FEEDFORWARD_WINDOW + 3)]
    for k, seen in enumerate(guide.seen):
        np.testing.assert_allclose(seen, SQUARE + k * T * U, atol=1e-12)
    r = SQUARE + (len(guide.seen) - 1) * T * U
    np.testing.assert_allclose(command.reference, r, atol=1e-12)
    np.testing.assert_allclose(commands[-1], U + 4.0 * (r - p), atol=1e-9)
    # the first sample has no history: its feedforward is u itself
    np.testing.assert_allclose(commands[0], U + 4.0 * (SQUARE - p), atol=1e-12)


def test_reference_anchor_pulls_toward_the_plant():
    guide = StubGuide(fallback=True)  # u = 0: only the anchor moves the reference
    command = _input(guide, use_reference=True, anchor=0.1)
    p = SQUARE + np.array([0.05, 0.0])  # the plant, a translated exact ring
    for k in range(3):
        command.step(p, np.zeros((4, 3)), k * T)
    # r_k - p = (1 - a)^k (r_0 - p) along a translation (the projection keeps it)
    np.testing.assert_allclose(command.reference - p, 0.9 ** 2 * (SQUARE - p), atol=1e-12)
    assert guide.seen[-1] == pytest.approx(command.reference)


@pytest.mark.skipif(compiled_lagged is None, reason="numba is not installed")
def test_compiled_lag_compensation_is_numpys_bit_for_bit() -> None:
    """The QP's state p + tau v as one compiled call: the same floats as numpy's
    two operations, on the strided views the physics loop passes."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        hardpoints = rng.normal(scale=rng.choice([1e-3, 1.0, 1e3]), size=(4, 3))
        velocity = rng.normal(size=(4, 3))
        tau = float(rng.uniform(0.0, 0.2))
        out = np.empty((4, 2))
        compiled_lagged(hardpoints[:, :2], velocity, tau, out)
        np.testing.assert_array_equal(out, hardpoints[:, :2] + tau * velocity[:, :2])
