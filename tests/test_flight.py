"""Mixer and flight controller against independent computations (numpy only).

The closed-loop tests integrate a single rigid quadrotor written here from
Newton-Euler (RK4, quaternion attitude), with thrust and torque summed rotor
by rotor, so that none of them reuses the controller's or the mixer's maths.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from controllers.flight import (
    MIN_LIFT_FRACTION,
    FlightController,
    FlightGains,
    rotation_from_quaternion,
)
from controllers.mixer import Mixer
from controllers.vehicle import GRAVITY, QuadrotorParams

PARAMS = QuadrotorParams()
GAINS = FlightGains(compensation="feedforward", velocity_gain=8.0, altitude_kp=25.0,
                    altitude_kd=10.0, attitude_kp=900.0, attitude_kd=60.0, yaw_kp=25.0,
                    yaw_kd=10.0, max_tilt=0.5)
GAINS_NONE = FlightGains(**{**GAINS.__dict__, "compensation": "none"})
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


def hover_call(ctrl: FlightController, rotation: np.ndarray = np.eye(3),
               omega: np.ndarray = np.zeros(3), velocity: np.ndarray = np.zeros(3),
               v_ref: np.ndarray = np.zeros(2), yaw_ref: float = 0.0, z: float = 1.5):
    return ctrl.compute(np.array([[0.3, -0.2, z]]), velocity[None], rotation[None],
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
        FlightGains(**{**GAINS.__dict__, "compensation": "integral"})
    with pytest.raises(ValueError, match="max_tilt"):
        FlightGains(**{**GAINS.__dict__, "max_tilt": 2.0})


# ---------------------------------------------------------------- closed loop


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, pv = p[0], p[1:]
    qw, qv = q[0], q[1:]
    return np.r_[pw * qw - pv @ qv, pw * qv + qw * pv + np.cross(pv, qv)]


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """R = (w^2 - v.v) I + 2 v v^T + 2 w skew(v), a different formula from the one tested."""
    w, v = q[0], q[1:]
    return (w * w - v @ v) * np.eye(3) + 2 * np.outer(v, v) + 2 * w * np.cross(np.eye(3), v)


class RigidQuadrotor:
    """One rigid body: m dv/dt = R F_b - m g e_z, J dw/dt = tau - w x J w,
    dq/dt = 1/2 q (0, w); RK4 with rotor thrusts held over each step."""

    def __init__(self, params: QuadrotorParams, mass: float, z: float = 1.5) -> None:
        self.params = params
        self.mass = mass
        self.J = np.array(params.inertia)
        self.state = np.zeros(13)
        self.state[2] = z
        self.state[6] = 1.0

    def _derivative(self, s: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        v, q, w = s[3:6], s[6:10], s[10:]
        accel = _quat_to_matrix(q)[:, 2] * wrench[0] / self.mass - np.array([0, 0, GRAVITY])
        wdot = (wrench[1:] - np.cross(w, self.J * w)) / self.J
        return np.r_[v, accel, 0.5 * _quat_mul(q, np.r_[0.0, w]), wdot]

    def step(self, thrusts: np.ndarray, dt: float) -> None:
        wrench = rotor_wrench(self.params, thrusts)
        s = self.state
        k1 = self._derivative(s, wrench)
        k2 = self._derivative(s + dt / 2 * k1, wrench)
        k3 = self._derivative(s + dt / 2 * k2, wrench)
        k4 = self._derivative(s + dt * k3, wrench)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        s[6:10] /= np.linalg.norm(s[6:10])
        self.state = s


def fly(ctrl: FlightController, body: RigidQuadrotor, v_ref, duration: float,
        z_ref: float = 1.5, a_ref=None) -> np.ndarray:
    """Closed loop at the physics rate DT; returns the state log (steps + 1, 13).
    ``v_ref`` and ``a_ref`` are (2,) arrays or functions of time."""
    steps = int(round(duration / DT))
    log = np.empty((steps + 1, 13))
    log[0] = body.state
    for i in range(steps):
        s = body.state
        vr = v_ref(i * DT) if callable(v_ref) else v_ref
        ar = a_ref(i * DT) if callable(a_ref) else a_ref
        out = ctrl.compute(s[None, :3], s[None, 3:6], _quat_to_matrix(s[6:10])[None],
                           s[None, 10:], np.asarray(vr)[None], np.array([z_ref]), np.zeros(1),
                           None if ar is None else np.asarray(ar)[None])
        body.step(out.thrusts[0], DT)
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
    # Altitude loop: double pole at -5 1/s; after 3 s a 0.2 m error is
    # 0.2 (1 + 15) e^-15 ~ 1e-6 m, plus the coupling from the tilt transient.
    assert abs(log[-1, 2] - 1.5) < 1e-3
    assert np.abs(log[-1, 3:6]).max() < 1e-3
    assert _quat_to_matrix(log[-1, 6:10])[2, 2] > np.cos(1e-3)


@pytest.mark.parametrize("gains, expected_sag", [
    (GAINS_NONE, PAYLOAD_SHARE * GRAVITY / (PARAMS.mass * GAINS.altitude_kp)),
    (GAINS, 0.0),
])
def test_payload_compensation_static_sag(gains, expected_sag):
    """The plant carries the payload share; "none" sags by m_s g / (m k_pz)."""
    body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
    log = fly(controller(gains), body, np.zeros(2), 4.0)
    sag = 1.5 - log[-1, 2]
    # After 4 s the altitude transient (slowest pole of s^2 + (m/(m+m_s)) (k_d s + k_p)
    # for "none", about -3.1 1/s) has decayed below 1e-4 of the sag.
    assert sag == pytest.approx(expected_sag, rel=1e-3, abs=1e-9)


def test_small_velocity_step_matches_linear_model():
    body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
    dv = 0.02  # [m/s]: tilt ~ k_v dv / g = 0.016 rad, no saturation
    log = fly(controller(), body, np.array([dv, 0.0]), 1.5)
    t = np.arange(len(log)) * DT
    v = log[:, 3] / dv
    v_lin = linear_velocity_step(t)
    # Differences: the 1 ms zero-order hold (a delay of DT/2 in a loop with
    # ~10 rad/s crossover shifts the response by ~1e-2 of its peak slope
    # times DT) and O(theta^2) ~ 3e-4 nonlinearity; 1e-2 of the step covers both.
    assert np.abs(v - v_lin).max() < 1e-2


def test_velocity_step_rise_time_and_overshoot():
    """1 m/s step from hover, along x and along the diagonal.

    Measured with the GAINS above: 90 % after 0.274 s (x) / 0.279 s
    (diagonal), overshoot 4.5 %, altitude dip 3.6 mm. The initial
    acceleration is capped by max_tilt at g tan(0.5) = 5.4 m/s^2 while the
    loop asks for k_v = 8 m/s^2, so the rise is slower than the linear
    model's 0.22 s.
    """
    for direction in (np.array([1.0, 0.0]), np.array([1.0, 1.0]) / np.sqrt(2)):
        body = RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE)
        log = fly(controller(), body, direction, 2.0)
        t = np.arange(len(log)) * DT
        along = log[:, 3:5] @ direction
        across = log[:, 3:5] @ np.array([-direction[1], direction[0]])
        rise = t[np.argmax(along >= 0.9)]
        assert rise < 0.30
        assert along.max() - 1.0 < 0.06
        assert abs(along[-1] - 1.0) < 1e-3
        assert np.abs(across).max() < 1e-2  # yaw/roll coupling of the diagonal tilt: 7e-3
        assert np.abs(log[:, 2] - 1.5).max() < 5e-3


def test_ramp_lag_and_acceleration_feedforward():
    """A type-1 loop follows a ramp of slope a with velocity error a / k_v;
    feeding a_ref = a forward removes it."""
    slope = 0.5  # [m/s^2]
    ramp = lambda t: np.array([slope * t, 0.0])  # noqa: E731
    lagged = fly(controller(), RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE), ramp, 2.0)
    fed = fly(controller(), RigidQuadrotor(PARAMS, PARAMS.mass + PAYLOAD_SHARE), ramp, 2.0,
              a_ref=np.array([slope, 0.0]))
    t_end = 2.0
    lag = slope * t_end - lagged[-1, 3]
    # Slowest closed-loop pole is about -9.5 1/s, so the transient is < 1e-8 at
    # 2 s; the 1 ms hold adds a lag of order slope * DT.
    assert lag == pytest.approx(slope / GAINS.velocity_gain, abs=2 * slope * DT)
    assert abs(slope * t_end - fed[-1, 3]) < 2 * slope * DT
