"""The velocity integral kept out of the barrier rows (controllers/velocity_integral.py).

Independent side: each property is checked row by row with plain matrix
products, and the least change is compared with a brute-force search.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.compiled import COMPILED_AVAILABLE
from controllers.velocity_integral import DOT_ROUNDING, VelocityIntegral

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


@pytest.mark.skipif(not COMPILED_AVAILABLE, reason="numba is not installed")
def test_velocity_integral_compiled_path_is_the_numpy_method_bit_for_bit() -> None:
    """VelocityIntegral's compiled common case (controllers.velocity_integral.
    _command_inside) against the numpy method, over random sequences of QP
    outputs, measured velocities and barrier rows: commands and z equal bit
    for bit, NaN included. The rows are drawn so that every case occurs: the
    command deep inside every row (the compiled answer), rows u meets with
    no room, which the integral leaves (the numpy projection), and commands
    within the dot product's rounding of a row (the guard hands them to numpy)."""
    rng = np.random.default_rng(11)
    outcomes = {True: 0, False: 0}
    for sequence in range(30):
        gain, limit, u_max = rng.uniform(0.5, 4.0), rng.uniform(0.05, 0.6), 1.0
        fast = VelocityIntegral(gain, limit, 0.01, command_limit=u_max)
        slow = VelocityIntegral(gain, limit, 0.01, command_limit=u_max, compiled=False)
        inside = fast._inside

        def counted(*args, _inside=inside):
            result = _inside(*args)
            outcomes[result] += 1
            return result

        fast._inside = counted
        u_held = None
        for period in range(60):
            u = rng.uniform(-u_max, u_max, size=(4, 2)) * rng.choice([0.2, 1.0])
            velocity = u + rng.normal(scale=0.3, size=(4, 2))
            if period % 29 == 7:
                velocity[1, 0] = np.nan
            rows = rng.integers(0, 14)
            A = rng.normal(size=(rows, 8)) * rng.choice([0.1, 1.0, 5.0], size=(rows, 1))
            room = (np.full(rows, 10.0) if period % 2 else
                    rng.choice([0.0, 1e-3, 10.0], size=rows))  # every other period: room
            upper = A @ u.reshape(-1) + room
            barriers = None if period % 17 == 3 else (A, upper)
            if barriers is not None and period % 11 == 5 and rows:
                # A row the numpy command would meet within the rounding guard:
                # place it on the command the numpy method is about to give.
                probe = VelocityIntegral(gain, limit, 0.01, command_limit=u_max, compiled=False)
                probe.value = slow.value.copy()
                v = probe.command(u, u_held, velocity).reshape(-1)
                if np.isfinite(v).all():
                    upper = upper.copy()
                    upper[0] = A[0] @ v + 0.5 * DOT_ROUNDING * np.abs(A[0] * v).sum()
                    upper[0] = max(upper[0], A[0] @ u.reshape(-1))  # u must meet the row
                    barriers = (A, upper)
            got = fast.command(u, u_held, None if u_held is None else velocity, barriers)
            want = slow.command(u, u_held, None if u_held is None else velocity, barriers)
            np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(fast.value, slow.value)
            u_held = u
    assert outcomes[True] > 300 and outcomes[False] > 100, outcomes
