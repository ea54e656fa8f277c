"""The compiled flight law (controllers/flight_compiled.py) against independent numbers.

Its agreement with ``FlightController.compute`` on random states and in
closed loop is in tests/test_flight.py (parametrized over both kernels);
here: the scalar saturation against ``Mixer.saturate``, the compiled code
against its own plain-Python source, the non-finite path, the interface,
and what happens without numba (in a subprocess that hides it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from kernel_params import needs_numba

from controllers import flight_compiled
from controllers.flight import FastFlightKernel, FlightController, FlightGains
from controllers.flight_compiled import (
    COMPILED_AVAILABLE,
    CONSTANTS_SIZE,
    CompiledFlightKernel,
    flight_kernel_build,
    make_flight_kernel,
    resolve_flight_kernel,
)
from controllers.mixer import Mixer
from controllers.vehicle import QuadrotorParams

PARAMS = QuadrotorParams()
GAINS = FlightGains(compensation="feedforward", velocity_gain=8.0, altitude_kp=25.0,
                    altitude_kd=10.0, attitude_kp=900.0, attitude_kd=60.0, yaw_kp=25.0,
                    yaw_kd=10.0, max_tilt=0.5)
ROOT = Path(__file__).resolve().parents[1]


def _controller(n: int = 4) -> FlightController:
    return FlightController(PARAMS, GAINS, payload_share=0.25, n_vehicles=n)


def _random_state(rng: np.random.Generator, n: int, scale: float):
    """Freejoint rows (N, 7), (N, 6) with unit quaternions; ``scale`` sets how far
    from hover (1: tilts, rates and speeds that saturate the mixer often)."""
    q = rng.normal(size=(n, 4)) * [1.0 / max(scale, 1e-3), 1.0, 1.0, 1.0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    qpos = np.hstack([rng.normal(size=(n, 3)), q])
    qvel = np.hstack([scale * rng.normal(size=(n, 3)), 5 * scale * rng.normal(size=(n, 3))])
    return qpos, qvel


@needs_numba
def test_scalar_saturation_matches_the_mixer() -> None:
    """saturate_vehicle (compiled, and as plain Python) against Mixer.saturate on
    wrenches whose exact allocation leaves [0, T_max] in every direction: full
    throttle, negative collective, large roll/pitch/yaw requests. Both are the
    same piecewise-linear map evaluated in a different order: 1e-12 N."""
    mixer = Mixer.from_params(PARAMS)
    constants = np.zeros(CONSTANTS_SIZE)
    constants[flight_compiled.C_TMAX] = mixer.rotor_max_thrust
    constants[flight_compiled.C_BINV:flight_compiled.C_BINV + 16] = mixer.allocation_inverse.ravel()
    rng = np.random.default_rng(3)
    wrenches = np.column_stack([rng.uniform(-10, 60, 2000), rng.normal(scale=0.4, size=2000),
                                rng.normal(scale=0.4, size=2000), rng.normal(scale=0.3, size=2000)])
    exact = wrenches @ mixer.allocation_inverse.T
    clipped = (exact < 0) | (exact > mixer.rotor_max_thrust)
    assert clipped.any(axis=1).mean() > 0.9
    expected = mixer.saturate(exact, clipped, wrenches)
    python_law = flight_compiled.saturate_vehicle.py_func
    for saturate in (flight_compiled.saturate_vehicle, python_law):
        out = np.zeros((len(wrenches), 4))
        for row, w in zip(out, wrenches):
            saturate(*w, constants, row)
        rows = clipped.any(axis=1)
        np.testing.assert_allclose(out[rows], expected[rows], rtol=0, atol=1e-12)
        # The re-allocation delivers what it promises: inside the box, and the
        # roll/pitch request kept in direction (B out = w on those axes, scaled).
        assert out.min() >= 0 and out.max() <= mixer.rotor_max_thrust
        delivered = out @ mixer.allocation.T
        cross = delivered[rows, 1] * wrenches[rows, 2] - delivered[rows, 2] * wrenches[rows, 1]
        assert np.abs(cross).max() < 1e-12


@needs_numba
def test_compiled_code_matches_its_python_source(monkeypatch: pytest.MonkeyPatch) -> None:
    """The numba build of flight_law against the same source run by CPython
    (saturate_vehicle too: flight_law calls it by its global name, which is
    swapped back to the Python function here): same IEEE operations, so they
    differ only where libm and CPython round differently (hypot), ~1 ulp:
    1e-13 relative. This checks the compilation (types, error model, no
    fastmath), not the law, which tests/test_flight.py holds to compute().
    Far from hover, so that the saturation branch runs too."""
    n = 4
    kernel = CompiledFlightKernel(_controller(n), np.array([0.0, 1.0, -2.0, 3.0]))
    kernel.set_reference(np.array([[0.5, -0.2], [0.0, 0.3], [-0.4, 0.1], [1.0, 1.0]]),
                         np.full(n, 1.0))
    index = np.vstack([(7 * np.arange(n))[None] + np.arange(7)[:, None],
                       (6 * np.arange(n))[None] + np.arange(6)[:, None]]).astype(np.int64)
    rng = np.random.default_rng(8)
    counts = 0
    for scale in (0.05, 0.5, 2.0):
        for _ in range(100):
            qpos, qvel = _random_state(rng, n, scale)
            qpos, qvel = qpos.ravel().copy(), qvel.ravel().copy()
            compiled, python = np.zeros((n, 4)), np.zeros((n, 4))
            c1 = flight_compiled.compiled_flight_law(qpos, qvel, index, kernel._reference,
                                                     kernel._constants, compiled)
            with monkeypatch.context() as patch:
                patch.setattr(flight_compiled, "saturate_vehicle",
                              flight_compiled.saturate_vehicle.py_func)
                c2 = flight_compiled.flight_law(qpos, qvel, index, kernel._reference,
                                                kernel._constants, python)
            assert c1 == c2
            counts += c1
            np.testing.assert_allclose(compiled, python, rtol=1e-13, atol=1e-13)
    assert counts > 0


@needs_numba
def test_non_finite_state_gives_non_finite_thrusts_like_the_numpy_kernel() -> None:
    """A NaN in the state is not an exception inside the loop: both kernels
    return NaN thrusts for that vehicle and count no clipping, and the runner
    reports the state. The compiled law is vehicle by vehicle, so the other
    vehicle keeps its hover thrusts (the numpy kernel's block-diagonal product
    has 0 * NaN = NaN, so there every vehicle's thrusts turn NaN)."""
    ctrl = _controller(2)
    qpos = np.array([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, np.nan, 1.0, 0.0, 0.0, 0.0]])
    qvel = np.zeros((2, 6))
    thrusts = {}
    for name, kernel in (("numpy", ctrl.fast_kernel(0.0)),
                         ("compiled", CompiledFlightKernel(ctrl, 0.0))):
        kernel.set_reference(np.zeros((2, 2)), np.ones(2))
        thrusts[name], count = kernel.thrusts_from_state(qpos, qvel)
        assert count == 0
        assert np.all(np.isnan(thrusts[name][1]))
    np.testing.assert_allclose(thrusts["compiled"][0], ctrl.feedforward_mass * 9.81 / 4,
                               rtol=1e-12)
    assert np.all(np.isnan(thrusts["numpy"][0]))


@needs_numba
def test_compiled_kernel_interface() -> None:
    ctrl = _controller(2)
    kernel = CompiledFlightKernel(ctrl, 0.0)
    with pytest.raises(RuntimeError, match="set_reference"):
        kernel.thrusts_from_state(np.zeros((2, 7)), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="yaw_ref"):
        CompiledFlightKernel(ctrl, np.array([0.0, np.inf]))
    kernel.set_reference(np.zeros((2, 2)), np.full(2, 1.5))
    level = np.array([[0.0, 0.0, 1.5, 1.0, 0.0, 0.0, 0.0]] * 2)
    thrusts, count = kernel.thrusts_from_state(level, np.zeros((2, 6)))
    np.testing.assert_allclose(thrusts, ctrl.feedforward_mass * 9.81 / 4, rtol=1e-12)
    assert count == 0
    with pytest.raises(ValueError, match="thrusts_out"):
        kernel.bind(np.zeros(14), np.zeros(12), np.zeros((7, 2), int), np.zeros((6, 2), int),
                    np.zeros((2, 3)))
    with pytest.raises(ValueError, match="shapes"):
        kernel.thrusts_from_state(level.T, np.zeros((2, 6)))
    # The compiled code does not check bounds, so bind() does: one past the end,
    # a negative address and float addresses are refused.
    good_qpos, good_qvel = np.arange(14).reshape(2, 7).T, np.arange(12).reshape(2, 6).T
    for qpos_index, qvel_index, fragment in ((good_qpos, good_qvel + 1, "qvel_index"),
                                             (good_qpos - 1, good_qvel, "qpos_index"),
                                             (good_qpos * 1.0, good_qvel, "qpos_index")):
        with pytest.raises(ValueError, match=fragment):
            kernel.bind(np.zeros(14), np.zeros(12), qpos_index, qvel_index, np.zeros((2, 4)))


@needs_numba
def test_bind_reads_scattered_addresses_and_writes_only_its_output() -> None:
    """Vehicles stored in reverse order with their qpos entries interleaved and
    their qvel rows permuted among junk (1e6), written into a strided view
    with sentinels around it: the same thrusts and count as thrusts_from_state
    on the gathered rows (bit for bit: the same compiled code and inputs)."""
    n = 3
    ctrl = _controller(n)
    kernel = CompiledFlightKernel(ctrl, np.array([0.3, -1.0, 2.0]))
    kernel.set_reference(np.array([[0.4, 0.1], [-0.2, 0.0], [0.0, 0.6]]), np.full(n, 1.2))
    rng = np.random.default_rng(17)
    qpos_rows, qvel_rows = _random_state(rng, n, 1.0)
    qpos, qvel = np.full(40, 1e6), np.full(33, 1e6)
    qpos_index = (3 + n * np.arange(7)[:, None] + np.arange(n)[None, ::-1])  # interleaved
    qvel_index = rng.permutation(33)[:6 * n].reshape(6, n)
    qpos[qpos_index] = qpos_rows.T
    qvel[qvel_index] = qvel_rows.T
    buffer = np.full((n, 9), -7.0)
    out = buffer[:, 1:9:2]  # strided (n, 4) view
    count = kernel.bind(qpos, qvel, qpos_index, qvel_index, out)()
    expected, expected_count = kernel.thrusts_from_state(qpos_rows, qvel_rows)
    np.testing.assert_array_equal(out, expected)
    assert count == expected_count
    assert np.all(buffer[:, 0:9:2] == -7.0)


def test_kernel_names_resolve(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="flight_kernel: .*'jit'"):
        resolve_flight_kernel("jit")
    assert resolve_flight_kernel("numpy") == "numpy"
    assert isinstance(make_flight_kernel(_controller(), "numpy"), FastFlightKernel)
    expected = "compiled" if COMPILED_AVAILABLE else "numpy"
    assert resolve_flight_kernel("auto") == expected
    assert flight_kernel_build("numpy") == "numpy"
    if COMPILED_AVAILABLE:
        import numba

        assert flight_kernel_build() == f"compiled (numba {numba.__version__})"
    monkeypatch.setattr(flight_compiled, "COMPILED_AVAILABLE", False)
    assert resolve_flight_kernel("auto") == "numpy"
    with pytest.raises(ValueError, match="needs numba"):
        resolve_flight_kernel("compiled")


def test_without_numba_everything_falls_back_to_numpy(tmp_path: Path) -> None:
    """A process where numba cannot be imported (what `pip install -e .` without
    the [fast] extra gives): the module imports, "auto" is the numpy kernel, a
    short physics run flies and records it, and asking for the compiled law is
    one line on stderr with exit 2."""
    script = (
        "import sys; sys.modules['numba'] = None\n"  # import numba -> ImportError
        "from controllers import flight_compiled as fc\n"
        "assert not fc.COMPILED_AVAILABLE and fc.compiled_flight_law is None\n"
        "assert fc.flight_kernel_build() == 'numpy'\n"
        "from controllers.flight import FlightController, FlightGains\n"
        "from controllers.vehicle import QuadrotorParams\n"
        "gains = FlightGains('none', 8, 25, 10, 900, 60, 25, 10, 0.5)\n"
        "try:\n"
        "    fc.CompiledFlightKernel(FlightController(QuadrotorParams(), gains))\n"
        "    raise AssertionError('no error')\n"
        "except RuntimeError as err:\n"
        "    assert 'needs numba' in str(err)\n"
        "from mjsim.physics import PhysicsOptions, run_physics\n"
        "from mjsim.scenario import load_scenario\n"
        "try:\n"
        "    PhysicsOptions(flight_kernel='compiled')\n"
        "    raise AssertionError('no error')\n"
        "except ValueError as err:\n"
        "    assert str(err).startswith('flight_kernel:') and 'needs numba' in str(err)\n"
        "log = run_physics(load_scenario(), PhysicsOptions(duration=0.2, record_state=False))\n"
        "assert str(log.extra['flight_kernel']) == 'numpy', log.extra['flight_kernel']\n"
        "from mjsim.cli import main\n"
        f"sys.exit(main(['fly', '--flight-kernel', 'compiled', '--out', r'{tmp_path / 'o'}']))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "--flight-kernel" in done.stderr, done.stderr
    assert "needs numba" in done.stderr
    assert not (tmp_path / "o").exists()


@needs_numba
def test_disabled_jit_is_not_reported_as_compiled() -> None:
    """NUMBA_DISABLE_JIT=1 makes numba run the plain Python law (~40 us a call);
    "auto" must then pick the numpy kernel instead of recording "compiled"."""
    script = ("from controllers import flight_compiled as fc\n"
              "assert not fc.COMPILED_AVAILABLE\n"
              "assert fc.resolve_flight_kernel('auto') == 'numpy'\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, check=False,
                          env={**os.environ, "NUMBA_DISABLE_JIT": "1"})
    assert done.returncode == 0, done.stderr


@needs_numba
def test_held_reference_is_the_numpy_products_bit_for_bit() -> None:
    """set_reference's one compiled call (hold_reference) writes the floats of
    the numpy expressions it replaces, m_ff k_v v_ref and m_ff k_pz z_ref +
    m_ff g, for random references (strided views included: the runner passes
    slices of its log), and the other columns stay as they were."""
    n = 4
    kernel = CompiledFlightKernel(_controller(n), np.array([0.0, 1.0, -2.0, 3.0]))
    rng = np.random.default_rng(21)
    constant_columns = kernel._reference[:, 3:].copy()
    for _ in range(50):
        v_ref = rng.normal(size=(n, 3))[:, :2] * rng.choice([1e-3, 1.0, 1e3])
        z_ref = rng.normal(size=n) * 5.0
        kernel.set_reference(v_ref, z_ref)
        c = kernel._constants
        np.testing.assert_array_equal(kernel._reference[:, :2], v_ref * c[flight_compiled.C_KV])
        np.testing.assert_array_equal(kernel._reference[:, 2],
                                      z_ref * c[flight_compiled.C_KPZ] + kernel._weight)
        np.testing.assert_array_equal(kernel._reference[:, 3:], constant_columns)
