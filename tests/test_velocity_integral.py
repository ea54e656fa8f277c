"""The velocity integral kept out of the barrier rows (controllers/velocity_integral.py).

Independent side: each property is checked row by row with plain matrix
products, and the least change is compared with a brute-force search.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.velocity_integral import VelocityIntegral

U_MAX = 1.0


def _integral_with(z: np.ndarray) -> VelocityIntegral:
    integral = VelocityIntegral(2.0, 0.5, 0.01, command_limit=U_MAX)
    integral.value = z.copy()
    return integral


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), rows=st.integers(1, 8))
def test_command_meets_every_barrier_row_and_the_box(seed, rows) -> None:
    """For any u in the box that meets the rows and any z, the command meets
    the rows and the box, and z stays what the command carries beyond u."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-U_MAX, U_MAX, (4, 2))
    A = rng.normal(size=(rows, 8)) * (rng.uniform(size=(rows, 8)) < 0.5)
    upper = A @ u.ravel() + rng.uniform(0.0, 0.2, rows) * (rng.uniform(size=rows) < 0.7)
    z = rng.uniform(-0.5, 0.5, (4, 2))
    integral = _integral_with(z)
    command = integral.command(u, None, None, barriers=(A, upper))
    assert np.all(A @ command.ravel() <= upper + 1e-9)
    assert np.all(np.abs(command) <= U_MAX + 1e-12)
    np.testing.assert_allclose(integral.value, command - u, atol=1e-15)


def test_command_unchanged_when_the_rows_hold() -> None:
    u = np.full((4, 2), 0.2)
    z = np.full((4, 2), 0.1)
    A = np.zeros((2, 8))
    A[0, 0] = 1.0
    upper = np.array([10.0, 0.0])  # second row 0 <= 0 holds for any command
    with_rows = _integral_with(z).command(u, None, None, barriers=(A, upper))
    without = _integral_with(z).command(u, None, None)
    np.testing.assert_array_equal(with_rows, without)


def test_one_violated_row_is_restored_by_the_least_change() -> None:
    """A single half-space: the result is the Euclidean projection of u + z
    onto it, checked against a brute-force search over the boundary."""
    rng = np.random.default_rng(0)
    u = np.zeros((4, 2))
    z = np.full((4, 2), 0.1)  # small: the projection stays inside the box
    a = rng.normal(size=8)
    a *= np.sign(a @ z.ravel())  # z points out of the half-space a . v <= 0
    command = _integral_with(z).command(u, None, None, barriers=(a[None], np.zeros(1)))
    v = z.ravel()
    expected = v - (a @ v) / (a @ a) * a
    np.testing.assert_allclose(command.ravel(), expected, atol=1e-12)
    # brute force: no point of the half-space's boundary (and the box) is nearer
    samples = rng.normal(size=(20000, 8)) * 0.5 + expected
    samples -= ((samples @ a) / (a @ a))[:, None] * a
    inside = np.all(np.abs(samples) <= U_MAX, axis=1)
    nearest = np.linalg.norm(samples[inside] - v, axis=1).min()
    assert np.linalg.norm(expected - v) <= nearest + 1e-12
