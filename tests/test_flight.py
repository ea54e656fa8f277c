"""Mixer and flight controller against independent computations (numpy only).

The closed-loop tests integrate a single rigid quadrotor written here from
Newton-Euler (RK4, quaternion attitude), with thrust and torque summed rotor
by rotor, so that none of them reuses the controller's or the mixer's maths.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from kernel_params import KERNELS

from controllers.flight import (
    MIN_LIFT_FRACTION,
    FlightController,
    FlightGains,
    rotation_from_quaternion,
)
from controllers.flight_compiled import make_flight_kernel
from controllers.mixer import Mixer
from controllers.vehicle import GRAVITY, QuadrotorParams

PARAMS = QuadrotorParams()
# Reference gains of these tests: velocity loop 8 1/s, attitude at 30 rad/s, zeta = 1.
GAINS = FlightGains(compensation="feedforward", velocity_gain=8.0, altitude_kp=25.0,
                    altitude_kd=10.0, attitude_kp=900.0, attitude_kd=60.0, yaw_kp=25.0,
                    yaw_kd=10.0, max_tilt=0.5, acceleration_feedforward=1.0)
GAINS_NONE = replace(GAINS, compensation="none")
# A faster velocity loop (12 1/s, tilt 0.6 rad) needs the attitude loop at
# 40 rad/s (about 3.3 k_v) to keep the step overshoot near 5 %.
GAINS_FAST = replace(GAINS, velocity_gain=12.0, attitude_kp=1600.0, attitude_kd=80.0,
                     max_tilt=0.6)
PAYLOAD_SHARE = 0.25  # [kg], a 1 kg ring over four vehicles
EPS = np.finfo(float).eps
DT = 1e-3  # [s], the physics step of the MuJoCo runs; the controller runs every step


# ---------------------------------------------------------------- helpers


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotor_wrench(params: QuadrotorParams, thrusts: np.ndarray) -> np.ndarray:
    """[T, tau] from r_k x F_k plus each rotor's reaction torque, rotor by rotor."""
    total = np.zeros(4)
    for k in range(4):
        r = np.array([*params.rotor_positions[k], 0.0])
        force = np.array([0.0, 0.0, thrusts[k]])
        torque = np.cross(r, force)
        torque[2] += -params.spin_directions[k] * params.yaw_moment_coefficient * thrusts[k]
        total += np.r_[force[2], torque]
    return total


def controller(gains: FlightGains = GAINS, n: int = 1, share: float = PAYLOAD_SHARE
               ) -> FlightController:
    return FlightController(PARAMS, gains, payload_share=share, n_vehicles=n)


def hover_call(ctrl: FlightController, rotation: np.ndarray | None = None,
               omega: np.ndarray | None = None, v_ref: np.ndarray | None = None,
               yaw_ref: float = 0.0, z: float = 1.5):
    """One N = 1 call at rest at z (z_ref = 1.5 m), level unless ``rotation``."""
    rotation = np.eye(3) if rotation is None else rotation
    omega = np.zeros(3) if omega is None else omega
    v_ref = np.zeros(2) if v_ref is None else v_ref
    return ctrl.compute(np.array([[0.3, -0.2, z]]), np.zeros((1, 3)), rotation[None],
                        omega[None], v_ref[None], np.array([1.5]), np.array([yaw_ref]))


# ---------------------------------------------------------------- boundary


def test_controllers_do_not_import_mujoco():
    code = ("import pkgutil, importlib, sys, controllers\n"
            "for m in pkgutil.iter_modules(controllers.__path__):\n"
            "    importlib.import_module('controllers.' + m.name)\n"
            "assert 'mujoco' not in sys.modules, 'controllers imported mujoco'\n")
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- mixer


def test_allocation_matrix_from_rotor_geometry():
    mixer = Mixer.from_params(PARAMS)
    for k in range(4):
        unit = np.zeros(4)
        unit[k] = 1.0
        # Products of exact inputs with 0 and 1: equal to the last bit.
        np.testing.assert_array_equal(mixer.allocation[:, k], rotor_wrench(PARAMS, unit))
        np.testing.assert_array_equal(mixer.wrench(unit[None])[0], rotor_wrench(PARAMS, unit))


def test_mixer_inverts_exactly():
    mixer = Mixer.from_params(PARAMS)
    cond = np.linalg.cond(mixer.allocation)
    # Round-off of B^-1 w is about cond(B) eps relative; 1e-12 leaves a factor
    # of >= 10 over that bound.
    assert 10 * cond * EPS < 1e-12
    rng = np.random.default_rng(0)
    thrusts = rng.uniform(0.05, 0.95, size=(200, 4)) * PARAMS.rotor_max_thrust
    wrench = np.array([rotor_wrench(PARAMS, t) for t in thrusts])
    out = mixer.thrusts(wrench)
    assert not out.clipped.any()
    scale = np.abs(wrench).max(axis=0)
    np.testing.assert_allclose(out.thrusts, thrusts, rtol=0, atol=1e-12 * PARAMS.rotor_max_thrust)
    np.testing.assert_allclose(mixer.wrench(out.thrusts) / scale, wrench / scale, rtol=0, atol=1e-12)


def test_yaw_row_sign():
    """A counter-clockwise rotor's drag turns the body clockwise: tau_z < 0."""
    mixer = Mixer.from_params(PARAMS)
    hover = np.full((1, 4), 3.0)
    ccw = np.array(PARAMS.spin_directions) == 1
    delta = 0.5
    more_ccw = hover + delta * ccw
    tau_z = mixer.wrench(more_ccw)[0, 3] - mixer.wrench(hover)[0, 3]
    assert tau_z < 0
    assert tau_z == pytest.approx(-ccw.sum() * PARAMS.yaw_moment_coefficient * delta, rel=1e-12)
    # ... and the inverse asks spin +1 rotors for more thrust for a negative yaw torque.
    thrusts = mixer.thrusts(np.array([[4 * 3.0, 0.0, 0.0, -0.01]])).thrusts[0]
    assert np.all(thrusts[ccw] > 3.0) and np.all(thrusts[~ccw] < 3.0)


def test_clipping_stays_in_range_and_flags_match():
    mixer = Mixer.from_params(PARAMS)
    t_max = PARAMS.rotor_max_thrust
    rng = np.random.default_rng(1)
    wrench = np.column_stack([rng.uniform(-10, 70, 500), rng.uniform(-3, 3, 500),
                              rng.uniform(-3, 3, 500), rng.uniform(-0.5, 0.5, 500)])
    exact = np.linalg.solve(mixer.allocation, wrench.T).T  # independent inverse
    expected = (exact < 0) | (exact > t_max)
    out = mixer.thrusts(wrench)
    assert np.all(out.thrusts >= 0.0) and np.all(out.thrusts <= t_max)
    assert expected.any() and not expected.all()
    np.testing.assert_array_equal(out.clipped, expected)
    assert int(out.clipped.sum()) == int(expected.sum())
    np.testing.assert_array_equal(out.saturated, expected.any(axis=1))
    # Feasible rows are untouched by their saturated neighbours (tolerance:
    # the two inverses differ by cond(B) eps).
    feasible = ~expected.any(axis=1)
    np.testing.assert_allclose(out.thrusts[feasible], exact[feasible], rtol=0, atol=1e-12 * t_max)


def test_saturation_drops_yaw_first():
    mixer = Mixer.from_params(PARAMS)
    request = np.array([[14.0, 0.2, -0.1, 0.6]])  # T, roll, pitch fit; yaw does not
    out = mixer.thrusts(request)
    assert out.saturated[0]
    got = mixer.wrench(out.thrusts)[0]
    np.testing.assert_allclose(got[:3], request[0, :3], rtol=1e-12, atol=1e-12)
    assert 0 < got[3] < request[0, 3]
    # The largest yaw fraction: some rotor sits on a limit (to round-off).
    t = out.thrusts[0]
    assert min(t.min(), PARAMS.rotor_max_thrust - t.max()) < 1e-12


def test_saturation_keeps_roll_pitch_direction_and_never_adds_collective():
    mixer = Mixer.from_params(PARAMS)
    t_max = PARAMS.rotor_max_thrust
    # Low collective, large roll/pitch: attitude is scaled, thrust kept.
    low = np.array([[12.0, 1.5, -1.0, 0.0]])
    got = mixer.wrench(mixer.thrusts(low).thrusts)[0]
    assert got[0] == pytest.approx(low[0, 0], rel=1e-12)
    assert 0 < got[1] / low[0, 1] < 1
    assert got[2] / low[0, 2] == pytest.approx(got[1] / low[0, 1], rel=1e-12)
    # Near full throttle: collective lowered so the full roll fits.
    high = np.array([[48.0, 0.5, 0.0, 0.0]])
    thrusts = mixer.thrusts(high).thrusts[0]
    got = mixer.wrench(thrusts[None])[0]
    assert got[0] < high[0, 0]
    assert got[1] == pytest.approx(high[0, 1], rel=1e-12)
    assert thrusts.max() == pytest.approx(t_max, rel=1e-12)
    # Over the top on every rotor: clipped to the ceiling, roll kept.
    over = np.array([[60.0, 0.1, 0.0, 0.0]])
    got = mixer.wrench(mixer.thrusts(over).thrusts)[0]
    assert got[0] < 4 * t_max and got[1] == pytest.approx(0.1, rel=1e-12)


def test_mixer_rejects_bad_layouts():
    with pytest.raises(ValueError, match="balanced"):
        Mixer(PARAMS.rotor_positions + 0.01, PARAMS.spin_directions, 0.016, 12.5)
    with pytest.raises(ValueError, match="spin_directions"):
        Mixer(PARAMS.rotor_positions, (1, 1, 1, 0), 0.016, 12.5)


# ---------------------------------------------------------------- controller, open loop


@pytest.mark.parametrize("gains, share", [(GAINS_NONE, 0.0), (GAINS, PAYLOAD_SHARE)])
@pytest.mark.parametrize("yaw", [0.0, 2.5])
def test_hover_thrusts_exact(gains, share, yaw):
    ctrl = controller(gains, share=PAYLOAD_SHARE)
    out = hover_call(ctrl, rotation=rot_z(yaw), yaw_ref=yaw)
    expected = (PARAMS.mass + share) * GRAVITY / 4
    # A handful of roundings of O(1) quantities: 1e-12 relative is ~5000 eps.
    np.testing.assert_allclose(out.thrusts[0], np.full(4, expected), rtol=1e-12, atol=0)
    assert not out.clipped.any()


@pytest.mark.parametrize("axis, rot", [(0, rot_x), (1, rot_y), (2, rot_z)])
def test_attitude_error_gives_restoring_torque(axis, rot):
    ctrl = controller()
    angle = 0.02  # [rad]
    out = hover_call(ctrl, rotation=rot(angle))
    J = PARAMS.inertia[axis]
    kp = GAINS.yaw_kp if axis == 2 else GAINS.attitude_kp
    torque = out.wrench[0, 1:]
    # Geometric error of a rotation about one axis: e_R = sin(angle) e_axis.
    expected = -J * kp * np.sin(angle)
    assert torque[axis] < 0
    assert torque[axis] == pytest.approx(expected, rel=1e-12)
    others = np.delete(torque, axis)
    np.testing.assert_allclose(others, 0.0, atol=1e-15)
    # Small-angle value -J kp angle, within the next series term angle^2 / 6.
    assert torque[axis] == pytest.approx(-J * kp * angle, rel=angle**2 / 6 * 1.01)
    # The delivered wrench is the requested one (no saturation).
    np.testing.assert_allclose(ctrl.mixer.wrench(out.thrusts)[0], out.wrench[0],
                               rtol=1e-12, atol=1e-15)


def test_rate_damping_and_gyroscopic_term():
    ctrl = controller()
    omega = np.array([0.3, -0.5, 0.7])
    out = hover_call(ctrl, omega=omega)
    J = np.array(PARAMS.inertia)
    kd = np.array([GAINS.attitude_kd, GAINS.attitude_kd, GAINS.yaw_kd])
    expected = -J * kd * omega + np.cross(omega, J * omega)
    np.testing.assert_allclose(out.wrench[0, 1:], expected, rtol=1e-12, atol=1e-15)


def test_velocity_error_tilts_forward():
    ctrl = controller()
    dv = 0.05  # [m/s], v_ref - v in +x
    out = hover_call(ctrl, v_ref=np.array([dv, 0.0]))
    a = GAINS.velocity_gain * dv
    theta = np.arctan2(a, GRAVITY)  # exact: f = m_ff (a e_x + g e_z)
    m_ff = PARAMS.mass + PAYLOAD_SHARE
    np.testing.assert_allclose(out.thrust_vector[0], m_ff * np.array([a, 0.0, GRAVITY]),
                               rtol=1e-14)
    np.testing.assert_allclose(out.rotation_desired[0], rot_y(theta), rtol=0, atol=1e-15)
    assert theta > 0
    assert theta == pytest.approx(a / GRAVITY, rel=theta**2 / 3 * 1.01)  # atan x ~ x - x^3/3
    # From level, the attitude loop pitches toward +x: tau_y = +J kp sin(theta),
    # the rear rotors (x < 0) push harder.
    assert out.wrench[0, 2] == pytest.approx(PARAMS.inertia[1] * GAINS.attitude_kp
                                             * np.sin(theta), rel=1e-12)
    rear = PARAMS.rotor_positions[:, 0] < 0
    assert out.thrusts[0, rear].min() > out.thrusts[0, ~rear].max()


def test_acceleration_feedforward_weight():
    a_ref = np.array([[0.4, -0.3]])
    m_ff = PARAMS.mass + PAYLOAD_SHARE
    for weight in (0.0, 1.0, 0.5):
        ctrl = controller(replace(GAINS, acceleration_feedforward=weight))
        out = ctrl.compute(np.array([[0.0, 0.0, 1.5]]), np.zeros((1, 3)), np.eye(3)[None],
                           np.zeros((1, 3)), np.zeros((1, 2)), np.array([1.5]), np.zeros(1),
                           a_ref)
        expected = m_ff * np.r_[weight * a_ref[0], GRAVITY]
        np.testing.assert_allclose(out.thrust_vector[0], expected, rtol=1e-14, atol=1e-15)


def test_tilt_limit_keeps_vertical_thrust():
    ctrl = controller()
    out = hover_call(ctrl, v_ref=np.array([3.0, -4.0]))
    f = out.thrust_vector[0]
    m_ff = PARAMS.mass + PAYLOAD_SHARE
    assert f[2] == pytest.approx(m_ff * GRAVITY, rel=1e-14)
    assert np.arctan2(np.hypot(f[0], f[1]), f[2]) == pytest.approx(GAINS.max_tilt, rel=1e-12)
    assert f[0] / f[1] == pytest.approx(3.0 / -4.0, rel=1e-12)  # direction kept


def test_vertical_thrust_floor():
    ctrl = controller()
    out = hover_call(ctrl, z=5.0)  # 3.5 m above z_ref: the PD asks for more than free fall
    m_ff = PARAMS.mass + PAYLOAD_SHARE
    assert out.thrust_vector[0, 2] == pytest.approx(MIN_LIFT_FRACTION * m_ff * GRAVITY, rel=1e-14)


def test_four_vehicles_equal_four_single_calls_bit_for_bit():
    rng = np.random.default_rng(2)
    n = 4
    position = rng.normal(size=(n, 3))
    velocity = rng.normal(scale=0.5, size=(n, 3))
    q = np.column_stack([np.ones(n), rng.normal(scale=0.2, size=(n, 3))])
    rotation = rotation_from_quaternion(q / np.linalg.norm(q, axis=1, keepdims=True))
    omega = rng.normal(scale=0.5, size=(n, 3))
    v_ref = rng.normal(scale=0.5, size=(n, 2))
    z_ref = position[:, 2] + rng.normal(scale=0.1, size=n)
    yaw_ref = rng.uniform(-np.pi, np.pi, n)
    omega[0] = [20.0, 0.0, 5.0]  # vehicle 0 saturates the mixer, the others must not care
    batch = controller(n=4).compute(position, velocity, rotation, omega, v_ref, z_ref, yaw_ref)
    assert batch.clipped[0].any()
    single = controller(n=1)
    for i in range(n):
        one = single.compute(position[i:i + 1], velocity[i:i + 1], rotation[i:i + 1],
                             omega[i:i + 1], v_ref[i:i + 1], z_ref[i:i + 1], yaw_ref[i:i + 1])
        for name, value in one._asdict().items():
            np.testing.assert_array_equal(getattr(batch, name)[i], value[0], err_msg=name)


def test_rotation_from_quaternion_matches_rodrigues():
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(10, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(-np.pi, np.pi, 10)
    q = np.column_stack([np.cos(angle / 2), np.sin(angle / 2)[:, None] * axis])
    R = rotation_from_quaternion(q)
    for i in range(10):
        K = np.cross(np.eye(3), axis[i])  # skew(axis)
        expected = np.eye(3) + np.sin(angle[i]) * K + (1 - np.cos(angle[i])) * K @ K
        np.testing.assert_allclose(R[i], expected, rtol=0, atol=1e-15 * 10)


def test_gains_are_validated():
    with pytest.raises(ValueError, match="compensation"):
        replace(GAINS, compensation="integral")
    with pytest.raises(ValueError, match="max_tilt"):
        replace(GAINS, max_tilt=2.0)


# ---------------------------------------------------------------- fast kernel


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of rows [w, x, y, z]."""
    aw, av = a[:, :1], a[:, 1:]
    bw, bv = b[:, :1], b[:, 1:]
    return np.hstack([aw * bw - (av * bv).sum(axis=1, keepdims=True),
                      aw * bv + bw * av + np.cross(av, bv)])


REGIMES = {  # scales: tilt [rad], rate [rad/s], velocity and v_ref [m/s], a_ref [m/s^2],
    # z_ref [m], yaw_ref [rad]
    "near": (0.03, 0.2, 0.05, 0.1, 0.02, 0.02),     # the mixer rarely saturates
    "tilted": (GAINS.max_tilt, 1.0, 0.5, 1.0, 0.2, 0.2),
    "large": (2.5, 15.0, 3.0, 3.0, 2.0, 3.0),       # saturates most calls
}


def random_case(rng: np.random.Generator, n: int, regime: str) -> dict[str, np.ndarray]:
    """States (any heading) and references of n vehicles, scaled by REGIMES[regime]."""
    tilt_max, rate, speed, accel, dz, dyaw = REGIMES[regime]
    tilt = rng.uniform(0.0, tilt_max, n)
    axis = rng.normal(size=(n, 2))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    heading = rng.uniform(-np.pi, np.pi, n)
    q_tilt = np.column_stack([np.cos(tilt / 2), np.sin(tilt / 2)[:, None] * axis, np.zeros(n)])
    q_yaw = np.column_stack([np.cos(heading / 2), np.zeros((n, 2)), np.sin(heading / 2)])
    position = rng.normal(size=(n, 3))
    return {
        "position": position,
        "velocity": rng.normal(scale=speed, size=(n, 3)),
        "quaternion": quat_multiply(q_yaw, q_tilt),
        "omega": rng.normal(scale=rate, size=(n, 3)),
        "v_ref": rng.uniform(-speed, speed, size=(n, 2)),
        "z_ref": position[:, 2] + rng.normal(scale=dz, size=n),
        "yaw_ref": heading + rng.normal(scale=dyaw, size=n),
        "a_ref": rng.normal(scale=accel, size=(n, 2)),
    }


@pytest.mark.parametrize("kernel_name", KERNELS)
@pytest.mark.parametrize("gains", [GAINS, GAINS_NONE])
@pytest.mark.parametrize("regime", list(REGIMES))
def test_fast_kernel_matches_compute(gains, regime, kernel_name):
    """Same law: same thrusts, clip flags and count as compute() on random
    states, with and without mixer saturation, for the numpy kernel and the
    compiled scalar law (controllers/flight_compiled.py).

    Tolerance: the two evaluate the law in different orders (hypot against
    the root of a dot product, the homogeneous tilt limit, B^-1 folded into
    the kernel's table). A thrust is a sum of at most ~60 terms, each below
    ~max|B^-1 w| of the call; rounding differences are then below
    60 * 2 eps * max|B^-1 w| ~ 3e-14 * max|B^-1 w|. The bound 1e-12 * max(T_max,
    max|B^-1 w|) leaves a factor 30 over that (measured over 6000 calls:
    1.5e-15 of it, 3e-14 N).
    The saturated re-allocation is a Lipschitz function of B^-1 w away from
    its measure-zero branch switches, so the same bound holds there. The
    compiled law sums fewer terms per thrust (measured: 1.1e-15 of max(T_max,
    max|B^-1 w|) over 1800 calls).
    """
    rng = np.random.default_rng(20 + list(REGIMES).index(regime))
    n = 4
    ctrl = controller(gains, n=n)
    t_max = PARAMS.rotor_max_thrust
    saturated = 0
    for _ in range(150):
        c = random_case(rng, n, regime)
        ref = ctrl.compute(c["position"], c["velocity"],
                           np.array([_quat_to_matrix(q) for q in c["quaternion"]]),
                           c["omega"], c["v_ref"], c["z_ref"], c["yaw_ref"], c["a_ref"])
        kernel = make_flight_kernel(ctrl, kernel_name, c["yaw_ref"])
        kernel.set_reference(c["v_ref"], c["z_ref"], c["a_ref"])
        thrusts, count = kernel.thrusts_from_state(
            np.hstack([c["position"], c["quaternion"]]), np.hstack([c["velocity"], c["omega"]]))
        exact = np.abs(ctrl.mixer.allocation_inverse @ ref.wrench.T).max()
        np.testing.assert_allclose(thrusts, ref.thrusts, rtol=0,
                                   atol=1e-12 * max(t_max, exact))
        # bind(): the same numbers, gathered in place from flat state vectors.
        thrusts = thrusts.copy()
        qpos = np.concatenate([rng.normal(size=3), np.hstack([c["position"],
                                                              c["quaternion"]]).ravel()])
        qvel = np.concatenate([rng.normal(size=5), np.hstack([c["velocity"],
                                                              c["omega"]]).ravel()])
        ctrl_buffer = np.full(2 + 4 * n + 3, -1.0)  # like data.ctrl: other actuators around
        bound = kernel.bind(qpos, qvel, (3 + 7 * np.arange(n)[:, None] + np.arange(7)).T,
                            (5 + 6 * np.arange(n)[:, None] + np.arange(6)).T,
                            ctrl_buffer[2:2 + 4 * n].reshape(n, 4))
        bound_count = bound()
        np.testing.assert_array_equal(ctrl_buffer[2:2 + 4 * n].reshape(n, 4), thrusts)
        assert np.all(ctrl_buffer[:2] == -1.0) and np.all(ctrl_buffer[2 + 4 * n:] == -1.0)
        assert bound_count == count
        assert count == int(ref.clipped.sum())
        if kernel_name == "numpy":
            np.testing.assert_array_equal(kernel.clipped(), ref.clipped)
        assert thrusts.min() >= 0.0 and thrusts.max() <= t_max
        saturated += bool(count)
    # Both branches are exercised.
    if regime == "near":
        assert saturated < 30
    if regime == "large":
        assert saturated > 120


def test_fast_kernel_hover_and_reference_updates():
    ctrl = controller(n=2)
    kernel = ctrl.fast_kernel(np.array([0.0, 2.5]))
    with pytest.raises(RuntimeError, match="set_reference"):
        kernel.thrusts_from_state(np.zeros((2, 7)), np.zeros((2, 6)))
    level = np.array([[0.3, -0.2, 1.5, 1.0, 0.0, 0.0, 0.0],
                      [1.0, 2.0, 1.5, np.cos(1.25), 0.0, 0.0, np.sin(1.25)]])  # yawed 2.5 rad
    kernel.set_reference(np.zeros((2, 2)), np.full(2, 1.5))
    thrusts, count = kernel.thrusts_from_state(level, np.zeros((2, 6)))
    hover = (PARAMS.mass + PAYLOAD_SHARE) * GRAVITY / 4
    # As test_hover_thrusts_exact: 1e-12 relative.
    np.testing.assert_allclose(thrusts, hover, rtol=1e-12, atol=0)
    assert count == 0
    # A new reference replaces the old one (it is not accumulated) ...
    kernel.set_reference(np.array([[0.05, 0.0], [0.0, 0.0]]), np.full(2, 1.5))
    kernel.set_reference(np.zeros((2, 2)), np.full(2, 1.5))
    np.testing.assert_allclose(kernel.thrusts_from_state(level, np.zeros((2, 6)))[0], hover,
                               rtol=1e-12, atol=0)
    # ... and the returned array is the kernel's buffer, rewritten by every call.
    assert np.shares_memory(kernel.thrusts_from_state(level, np.zeros((2, 6)))[0], thrusts)
    with pytest.raises(ValueError, match="yaw_ref"):
        ctrl.fast_kernel(np.array([0.0, np.nan]))


# ---------------------------------------------------------------- closed loop


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """R = (w^2 - v.v) I + 2 v v^T + 2 w skew(v), a different formula from the one tested."""
    w, v = q[0], q[1:]
    skew = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return (w * w - v @ v) * np.eye(3) + 2 * np.outer(v, v) + 2 * w * skew


class RigidQuadrotor:
    """One rigid body: m dv/dt = R F_b - m g e_z, J dw/dt = tau - w x J w,
    dq/dt = 1/2 q (0, w); RK4 with rotor thrusts held over each step.
    Written in scalar Python for speed and independence from numpy kernels."""

    def __init__(self, params: QuadrotorParams, mass: float, z: float = 1.5) -> None:
        self.params = params
        self.mass = mass
        self.J = tuple(float(j) for j in params.inertia)
        # Wrench of 1 N on each rotor, column k from rotor k alone (rotor_wrench is linear).
        self.unit_wrench = np.column_stack([rotor_wrench(params, np.eye(4)[k]) for k in range(4)])
        self.state = np.zeros(13)
        self.state[2] = z
        self.state[6] = 1.0

    def _derivative(self, s: list[float], wrench: list[float]) -> list[float]:
        _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = s
        thrust, tx, ty, tz = wrench
        jx, jy, jz = self.J
        # Body z in the world, R e_z, from the formula of _quat_to_matrix.
        a = thrust / self.mass
        bx = 2 * qz * qx + 2 * qw * qy
        by = 2 * qz * qy - 2 * qw * qx
        bz = qw * qw - qx * qx - qy * qy + qz * qz
        return [
            vx, vy, vz,
            a * bx, a * by, a * bz - GRAVITY,
            0.5 * (-qx * wx - qy * wy - qz * wz),
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy + qz * wx - qx * wz),
            0.5 * (qw * wz + qx * wy - qy * wx),
            (tx - (wy * jz * wz - wz * jy * wy)) / jx,
            (ty - (wz * jx * wx - wx * jz * wz)) / jy,
            (tz - (wx * jy * wy - wy * jx * wx)) / jz,
        ]

    def step(self, thrusts: np.ndarray, dt: float) -> None:
        wrench = (self.unit_wrench @ thrusts).tolist()
        s = self.state.tolist()
        k1 = self._derivative(s, wrench)
        k2 = self._derivative([x + dt / 2 * k for x, k in zip(s, k1)], wrench)
        k3 = self._derivative([x + dt / 2 * k for x, k in zip(s, k2)], wrench)
        k4 = self._derivative([x + dt * k for x, k in zip(s, k3)], wrench)
        new = np.array([x + dt / 6 * (a + 2 * b + 2 * c + d)
                        for x, a, b, c, d in zip(s, k1, k2, k3, k4)])
        new[6:10] /= np.linalg.norm(new[6:10])
        self.state = new


def fly(ctrl: FlightController, body: RigidQuadrotor, v_ref, duration: float,
        z_ref: float = 1.5, a_ref=None, fast: bool | str = False) -> np.ndarray:
    """Closed loop at the physics rate DT; returns the state log (steps + 1, 13).
    ``v_ref`` and ``a_ref`` are (2,) arrays or functions of time. ``fast``
    (True or a kernel name of ``make_flight_kernel``; True is "numpy") flies
    that kernel (heading 0) instead of ``compute``, fed the freejoint rows
    [p, q] and [v, w] as the physics runner gathers them."""
    steps = round(duration / DT)
    log = np.empty((steps + 1, 13))
    log[0] = body.state
    kernel = make_flight_kernel(ctrl, "numpy" if fast is True else fast) if fast else None
    for i in range(steps):
        s = body.state
        vr = v_ref(i * DT) if callable(v_ref) else v_ref
        ar = a_ref(i * DT) if callable(a_ref) else a_ref
        ar = None if ar is None else np.asarray(ar)[None]
        if kernel is not None:
            kernel.set_reference(np.asarray(vr)[None], np.array([z_ref]), ar)
            qpos_rows = np.r_[s[:3], s[6:10]][None]  # state is [p, v, q, w]
            qvel_rows = np.r_[s[3:6], s[10:]][None]
            thrusts = kernel.thrusts_from_state(qpos_rows, qvel_rows)[0][0]
        else:
            thrusts = ctrl.compute(s[None, :3], s[None, 3:6], _quat_to_matrix(s[6:10])[None],
                                   s[None, 10:], np.asarray(vr)[None], np.array([z_ref]),
                                   np.zeros(1), ar).thrusts[0]
        body.step(thrusts, DT)
        log[i + 1] = body.state
    return log


def linear_velocity_step(t: np.ndarray) -> np.ndarray:
    """Unit step of the linearized cascade v/v_ref = k_v k_p / (s^3 + k_d s^2 + k_p s + k_v k_p)
    (pitch loop theta'' = -k_p (theta - theta_d) - k_d theta', theta_d = k_v e / g,
    dv/dt = g theta), evaluated by eigen-decomposition."""
    kv, kp, kd = GAINS.velocity_gain, GAINS.attitude_kp, GAINS.attitude_kd
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-kv * kp, -kp, -kd]])
    b = np.array([0.0, 0.0, kv * kp])
    lam, V = np.linalg.eig(A)
    x_inf = -np.linalg.solve(A, b)  # steady state of x' = A x + b, x(0) = 0
    c = np.linalg.solve(V, -x_inf)
    x = (V[None] * (c * np.exp(np.outer(t, lam)))[:, None, :]).sum(axis=2) + x_inf
    return x[:, 0].real


def test_hover_holds_altitude():
    body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
    log = fly(controller(), body, np.zeros(2), 2.0)
    # The exact hover thrust of RK4 on a level body: drift is round-off only.
    assert np.abs(log[:, 2] - 1.5).max() < 1e-9
    assert np.abs(log[:, :2] - log[0, :2]).max() < 1e-9


def test_hover_recovers_from_offset_and_tilt():
    body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE, z=1.3)
    tilt = 0.2  # [rad] about a diagonal
    body.state[6:10] = [np.cos(tilt / 2), np.sin(tilt / 2) / np.sqrt(2),
                        np.sin(tilt / 2) / np.sqrt(2), 0.0]
    body.state[10:] = [1.0, -1.0, 0.5]
    log = fly(controller(), body, np.zeros(2), 3.0)
    # Altitude loop: double pole at -5 1/s; after 3 s a 0.2 m error has
    # decayed to 0.2 (1 + 5 t) e^(-5 t) = 1.0e-6 m (measured 1.06e-6 m).
    # 10x that covers the coupling from the tilt transient.
    assert abs(log[-1, 2] - 1.5) < 1e-5
    assert np.abs(log[-1, 3:6]).max() < 1e-4
    assert _quat_to_matrix(log[-1, 6:10])[2, 2] > np.cos(1e-5)


@pytest.mark.parametrize("gains, expected_sag", [
    (GAINS_NONE, PAYLOAD_SHARE * GRAVITY / (PARAMS.mass * GAINS.altitude_kp)),
    (GAINS, 0.0),
])
def test_payload_compensation_static_sag(gains, expected_sag):
    """The plant carries the payload share; "none" sags by m_s g / (m k_pz)."""
    body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
    log = fly(controller(gains), body, np.zeros(2), 2.5)
    sag = 1.5 - log[-1, 2]
    # For "none" the altitude loop is s^2 + m/(m + m_s) (k_d s + k_p), poles
    # -4.1 +- 1.9j 1/s: after 2.5 s the transient is ~e^-10 ~ 4e-5 of the sag.
    assert sag == pytest.approx(expected_sag, rel=1e-3, abs=1e-9)


def test_small_velocity_step_matches_linear_model():
    body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
    dv = 0.02  # [m/s]: tilt ~ k_v dv / g = 0.016 rad, no saturation
    log = fly(controller(), body, np.array([dv, 0.0]), 1.5)
    t = np.arange(len(log)) * DT
    v = log[:, 3] / dv
    v_lin = linear_velocity_step(t)
    # Differences: the 1 ms zero-order hold (a delay of DT/2 = 0.5 ms against
    # a peak slope of ~8 1/s: ~4e-3 of the step) and the O(theta^2) ~ 3e-4
    # nonlinearity. Measured 3.3e-3; 1e-2 covers both.
    assert np.abs(v - v_lin).max() < 1e-2
    # The linear model's own rise time and overshoot (0.221 s, 6.0 %).
    t90 = t[np.argmax(v >= 0.9)]
    assert t90 == pytest.approx(t[np.argmax(v_lin >= 0.9)], abs=5 * DT)


# gains, bounds: 90 % rise time [s], overshoot [-], altitude excursion [m], cross-track [m/s]
STEP_CASES = {
    "kv8-att30": (GAINS, (0.30, 0.06, 5e-3, 1e-2)),
    "kv12-att40": (GAINS_FAST, (0.24, 0.07, 6e-3, 1.5e-2)),
}


@pytest.mark.parametrize("fast", [False, True], ids=["compute", "kernel"])
@pytest.mark.parametrize("case", list(STEP_CASES))
def test_velocity_step_rise_time_and_overshoot(case, fast):
    """1 m/s step from hover, along x and along the diagonal.

    Measured with GAINS (compute and kernel alike): 90 % after 0.270 s (x) /
    0.273 s (diagonal), overshoot 4.5 %, within 2 % after 0.53 s, altitude
    excursion 3.5 mm, cross-track 7.1e-3 m/s on the diagonal (the transient
    yaw of the geometric error, yaw loop at 5 rad/s). The initial
    acceleration is capped by max_tilt at g tan(0.5) = 5.4 m/s^2 while the
    loop asks for k_v = 8 m/s^2, so the rise is slower than the linear
    model's 0.221 s. Bounds: 0.30 s, 6 %, 5 mm, 1e-2 m/s.

    With GAINS_FAST: 0.214 s / 0.220 s, 5.3 %, 2 % after 0.41 s, 4.2 mm,
    1.0e-2 m/s (with attitude at 30 rad/s, 900/60, the same loop overshoots
    11.0 %). Bounds: 0.24 s, 7 %, 6 mm, 1.5e-2 m/s.
    """
    gains, (rise_bound, overshoot_bound, dz_bound, across_bound) = STEP_CASES[case]
    for direction in (np.array([1.0, 0.0]), np.array([1.0, 1.0]) / np.sqrt(2)):
        body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
        log = fly(controller(gains), body, direction, 2.0, fast=fast)
        t = np.arange(len(log)) * DT
        along = log[:, 3:5] @ direction
        across = log[:, 3:5] @ np.array([-direction[1], direction[0]])
        rise = t[np.argmax(along >= 0.9)]
        assert rise < rise_bound
        assert along.max() - 1.0 < overshoot_bound
        assert abs(along[-1] - 1.0) < 1e-3
        assert np.abs(across).max() < across_bound
        assert np.abs(log[:, 2] - 1.5).max() < dz_bound


def test_ramp_lag_and_acceleration_feedforward():
    """A type-1 loop follows a ramp of slope a with velocity error a / k_v;
    feeding a_ref = a forward removes it."""
    slope = 0.5  # [m/s^2]

    def ramp(t: float) -> np.ndarray:
        return np.array([slope * t, 0.0])

    lagged = fly(controller(), RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE), ramp, 2.0)
    fed = fly(controller(), RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE), ramp, 2.0,
              a_ref=np.array([slope, 0.0]))
    t_end = 2.0
    lag = slope * t_end - lagged[-1, 3]
    # The slowest closed-loop poles are -8.5 +- 9.7j 1/s, so after 2 s the
    # transient is e^-17 ~ 4e-8 of its initial 0.06 m/s; the hold samples
    # reference and state at the same instants and adds no steady lag.
    # Measured: 0.0625000 (error 4e-9) and 6e-12 m/s.
    assert lag == pytest.approx(slope / GAINS.velocity_gain, abs=1e-6)
    assert abs(slope * t_end - fed[-1, 3]) < 1e-6


@pytest.mark.parametrize("kernel_name", KERNELS)
def test_fast_kernel_flies_like_compute(kernel_name):
    """From a 0.8 rad tilt spinning at 3 rad/s, a 1 m/s diagonal step: the
    mixer saturates (93 of the 1000 steps) and the tilt limit is active. The
    kernel's closed loop follows compute's to rounding: the per-step thrust
    differences (<= 3e-14 N, test above) enter a contracting loop, measured
    8e-15 at most in any state component (an angular rate); the bound
    1e-11 sits well above that and far below what a law difference gives
    (a relative change of 1e-6 in attitude_kp or velocity_gain moves it by
    8e-6 or 4e-6)."""
    direction = np.array([1.0, 1.0]) / np.sqrt(2)
    logs = []
    for fast in (False, kernel_name):
        body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
        tilt = 0.8
        body.state[6:10] = [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]
        body.state[10:] = [3.0, -2.0, 1.0]
        logs.append(fly(controller(), body, direction, 1.0, fast=fast))
    np.testing.assert_allclose(logs[1], logs[0], rtol=0, atol=1e-11)


# ---------------------------------------------------------------- velocity integral


def test_velocity_integral_ramps_clamps_and_stays_in_the_box() -> None:
    from controllers.velocity_integral import VelocityIntegral

    gain, limit, period, u_max = 2.0, 0.5, 0.01, 1.0
    integral = VelocityIntegral(gain, limit, period, command_limit=u_max)
    u = np.array([[0.3, -0.2], [0.0, 0.0], [0.05, 0.1], [-0.1, 0.05]])
    v = np.zeros((4, 2))
    np.testing.assert_array_equal(integral.command(u, None, None), u)  # first period
    for k in range(1, 11):  # constant error u - v = u: a ramp of k_I T u per period
        command = integral.command(u, u, v)
        np.testing.assert_allclose(command, u + k * gain * period * u, rtol=1e-12)
    for _ in range(2000):  # clamp: |z| <= z_max, and the command inside +-u_max
        command = integral.command(u, u, v)
    np.testing.assert_allclose(command, np.clip(u + np.sign(u) * limit, -u_max, u_max),
                               rtol=1e-12)
    assert np.abs(command).max() <= u_max
    # Back-calculation: near the box, z is what the command can carry, u_max - u = 0.1,
    # however long the error lasts (no windup), and a reversal acts at once.
    near_box = np.full((4, 2), 0.9)
    fresh = VelocityIntegral(gain, limit, period, command_limit=u_max)
    for _ in range(500):
        command = fresh.command(near_box, near_box, v)
    np.testing.assert_allclose(command, u_max)
    np.testing.assert_allclose(fresh.value, u_max - near_box, rtol=1e-12)
    command = fresh.command(-near_box, near_box, near_box + 0.5)  # error -0.5
    np.testing.assert_allclose(command, -near_box + (u_max - 0.9) - gain * period * 0.5,
                               rtol=1e-12)
    off = VelocityIntegral(0.0, limit, period, command_limit=u_max)
    np.testing.assert_array_equal(off.command(u, u, v), u)
    with pytest.raises(ValueError, match="gain"):
        VelocityIntegral(-1.0, limit, period, command_limit=u_max)


def test_velocity_integral_removes_a_steady_force_offset() -> None:
    """A proportional velocity loop with a steady force F settles at v = u_ref - F / (m k_v)
    (the measured-mode deadlock's mechanism); with the integral, v -> u_ref and
    z -> F / (m k_v), the analytic offset."""
    from controllers.velocity_integral import VelocityIntegral

    m, k_v, force = 1.25, 12.0, 2.8  # kg, 1/s, N (the 2-4 tendon at the deadlock)
    period, dt = 0.01, 0.001
    u_ref = np.tile([0.1, 0.0], (4, 1))
    integral = VelocityIntegral(2.0, 0.5, period, command_limit=1.0)
    v = np.zeros((4, 2))
    command = integral.command(u_ref, None, None)
    for _ in range(3000):  # 30 s
        for _ in range(10):  # m v_dot = m k_v (v_ref - v) - F, explicit Euler at 1 ms
            v = v + dt * (k_v * (command - v) - np.array([force, 0.0]) / m)
        command = integral.command(u_ref, u_ref, v)
    np.testing.assert_allclose(integral.value[:, 0], force / (m * k_v), rtol=1e-6)
    np.testing.assert_allclose(v, u_ref, atol=1e-6)
