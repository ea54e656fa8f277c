"""Cascaded flight controller for N quadrotors, vectorized over the vehicles.

One call maps the measured state and the references to rotor thrusts:

1. desired acceleration [m/s^2]: a_xy = k_v (v_ref - v_xy) + a_ref,
   a_z = k_pz (z_ref - z) - k_dz v_z;
2. desired thrust vector [N]: f = m_ff (a + g e_z), with its tilt from the
   vertical limited to max_tilt by shortening the horizontal part (the
   vertical part, i.e. altitude, has priority);
3. desired attitude R_d = [b1_d, b2_d, b3_d] with b3_d = f / |f| and the
   heading yaw_ref (Lee, Leok and McClamroch, CDC 2010, eq. (13)-(14));
4. geometric attitude PD on SO(3), scaled by the inertia:
   e_R = 1/2 vee(R_d^T R - R^T R_d), e_w = w (the desired rate is taken as 0),
   tau = J (-K_R e_R - K_w e_w) + w x J w, with K_R = diag(kp, kp, yaw_kp)
   and K_w = diag(kd, kd, yaw_kd) [1/s^2], [1/s];
5. collective thrust T = f . R e_z [N]; the wrench [T, tau] goes through the
   :class:`~controllers.mixer.Mixer`.

Payload compensation. m_ff is the mass the controller believes it carries:
``"none"`` uses the vehicle mass alone, so the payload's weight is an
unmodelled disturbance that the altitude PD meets with a steady sag of
m_share g / (m k_pz) [m]; ``"feedforward"`` adds the static weight share of
the payload, m_ff = m + m_share (m_share = payload mass / 4 for the ring).
m_ff multiplies the whole of a + g e_z: in a rigid translation of the
formation the payload share is accelerated with the vehicle, so the loop
gains keep their meaning in every axis.

Reference-acceleration feedforward ``a_ref`` is optional (default 0); the QP
delivers only velocities, see :meth:`FlightController.compute`.

The controller is stateless: the output depends only on the call's inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from controllers.mixer import Mixer, MixerOutput
from controllers.vehicle import GRAVITY, QuadrotorParams

COMPENSATION_MODES = ("none", "feedforward")

MIN_LIFT_FRACTION = 0.1
"""Floor of the vertical thrust command as a fraction of m_ff g [-]. It keeps
b3_d pointing up (and the tilt limit defined) when the altitude loop asks for
more than free fall downwards."""


@dataclass(frozen=True)
class FlightGains:
    """Gains of the cascade; the field names match the Scenario's Flight table.

    Attributes:
        compensation: "none" or "feedforward" (module docstring).
        velocity_gain: k_v, xy velocity loop [1/s].
        altitude_kp: k_pz [1/s^2]; altitude_kd: k_dz [1/s].
        attitude_kp: roll/pitch stiffness [1/s^2]; attitude_kd: [1/s].
        yaw_kp: [1/s^2]; yaw_kd: [1/s].
        max_tilt: Largest angle between f and the vertical [rad], in (0, pi/2).
    """

    compensation: Literal["none", "feedforward"]
    velocity_gain: float
    altitude_kp: float
    altitude_kd: float
    attitude_kp: float
    attitude_kd: float
    yaw_kp: float
    yaw_kd: float
    max_tilt: float

    def __post_init__(self) -> None:
        if self.compensation not in COMPENSATION_MODES:
            raise ValueError(f"FlightGains.compensation: must be one of {COMPENSATION_MODES}, "
                             f"got {self.compensation!r}")
        for name in ("velocity_gain", "altitude_kp", "altitude_kd", "attitude_kp",
                     "attitude_kd", "yaw_kp", "yaw_kd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"FlightGains.{name}: must be positive, got {value!r}")
        if not 0 < self.max_tilt < math.pi / 2:
            raise ValueError(f"FlightGains.max_tilt: must be in (0, pi/2) rad, "
                             f"got {self.max_tilt!r}")


class FlightOutput(NamedTuple):
    """One control step for N vehicles.

    Attributes:
        thrusts: Rotor thrusts, shape (N, 4) [N]; send these to the motors.
        clipped: Mixer clip flags, shape (N, 4) (:class:`MixerOutput`).
        wrench: Requested [T, tau_x, tau_y, tau_z] before saturation,
            shape (N, 4) [N, N m, N m, N m].
        thrust_vector: Desired f after the tilt limit, world frame,
            shape (N, 3) [N].
        rotation_desired: R_d, body -> world, shape (N, 3, 3).
        attitude_error: e_R, shape (N, 3) [-] (sin of the angle for small errors).
    """

    thrusts: np.ndarray
    clipped: np.ndarray
    wrench: np.ndarray
    thrust_vector: np.ndarray
    rotation_desired: np.ndarray
    attitude_error: np.ndarray

    @property
    def mixer(self) -> MixerOutput:
        """Thrusts and clip flags as a :class:`MixerOutput`."""
        return MixerOutput(self.thrusts, self.clipped)


class FlightController:
    """Velocity/altitude/heading references -> rotor thrusts for N vehicles.

    Args:
        params: Nominal vehicle (mass, inertia, rotor layout).
        gains: Loop gains and compensation mode.
        payload_share: m_share, the payload mass each vehicle carries
            statically [kg]; used only with compensation "feedforward".
    """

    def __init__(self, params: QuadrotorParams, gains: FlightGains,
                 payload_share: float = 0.0, n_vehicles: int = 4) -> None:
        if not (math.isfinite(payload_share) and payload_share >= 0):
            raise ValueError(f"FlightController: payload_share must be >= 0 kg, "
                             f"got {payload_share!r}")
        if n_vehicles < 1:
            raise ValueError(f"FlightController: n_vehicles must be >= 1, got {n_vehicles!r}")
        self.params = params
        self.gains = gains
        self.n_vehicles = n_vehicles
        self.mixer = Mixer.from_params(params)
        m = params.mass + (payload_share if gains.compensation == "feedforward" else 0.0)
        self.feedforward_mass = m
        """m_ff [kg]."""
        J = np.array(params.inertia, dtype=float)
        # m_ff folded into the outer gains: f = G_v (v_ref - v) + G_p (p_ref - p) + m_ff g e_z.
        self._gain_v = m * np.array([gains.velocity_gain, gains.velocity_gain, gains.altitude_kd])
        self._gain_p = m * np.array([0.0, 0.0, gains.altitude_kp])
        self._weight = np.array([0.0, 0.0, m * GRAVITY])
        self._mass = m
        self._min_lift = MIN_LIFT_FRACTION * m * GRAVITY
        self._tan_tilt = math.tan(gains.max_tilt)
        # Inertia-scaled attitude gains; the 1/2 of e_R lives in _VEE.
        self._kp = J * np.array([gains.attitude_kp, gains.attitude_kp, gains.yaw_kp])
        self._kd = J * np.array([gains.attitude_kd, gains.attitude_kd, gains.yaw_kd])
        # w x J w = (w outer w).flat @ gyro, one non-zero entry per column.
        gyro = np.zeros((9, 3))
        gyro[1 * 3 + 2, 0] = J[2] - J[1]
        gyro[2 * 3 + 0, 1] = J[0] - J[2]
        gyro[0 * 3 + 1, 2] = J[1] - J[0]
        self._gyro = gyro
        # References laid out as 3-vectors: [v_ref, 0] and [0, 0, z_ref].
        self._v_ref = np.zeros((n_vehicles, 3))
        self._p_ref = np.zeros((n_vehicles, 3))
        self._heading = np.zeros((n_vehicles, 3))

    def compute(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        rotation: np.ndarray,
        angular_velocity: np.ndarray,
        v_ref: np.ndarray,
        z_ref: np.ndarray,
        yaw_ref: np.ndarray,
        a_ref: np.ndarray | None = None,
    ) -> FlightOutput:
        """One control step for the N = ``n_vehicles`` vehicles.

        Args:
            position: Controlled point in the world frame, shape (N, 3) [m].
            velocity: Its velocity, world frame, shape (N, 3) [m/s].
            rotation: Body -> world rotation matrices, shape (N, 3, 3)
                (MuJoCo: ``data.xmat[body_ids].reshape(-1, 3, 3)``).
            angular_velocity: Body angular velocity in the body frame,
                shape (N, 3) [rad/s] (MuJoCo freejoint ``qvel[3:6]``).
            v_ref: Horizontal velocity reference, shape (N, 2) [m/s].
            z_ref: Altitude reference, shape (N,) [m].
            yaw_ref: Heading reference, shape (N,) [rad].
            a_ref: Horizontal acceleration feedforward, shape (N, 2) [m/s^2],
                or None for zero. With a zero-order-held QP output a backward
                difference of v_ref is one control period late and spikes
                at a jump; pass a smoothed, bounded value or nothing.

        Returns:
            The rotor thrusts and the intermediate quantities, all freshly
            allocated (the caller may keep them).
        """
        n = self.n_vehicles
        self._v_ref[:, :2] = v_ref
        self._p_ref[:, 2] = z_ref
        # 1.-2. desired thrust vector f = m_ff (a + g e_z) [N].
        f = self._gain_v * (self._v_ref - velocity)
        f += self._gain_p * (self._p_ref - position)
        f += self._weight
        if a_ref is not None:
            f[:, :2] += self._mass * a_ref
        fz = f[:, 2]
        np.maximum(fz, self._min_lift, out=fz)
        # Tilt limit: shorten the horizontal part; min(1, x) is exactly 1 inside.
        horizontal = np.hypot(f[:, 0], f[:, 1])
        scale = np.minimum(1.0, self._tan_tilt * fz / np.maximum(horizontal, _TINY_FORCE))
        f[:, :2] *= scale[:, None]

        # 3. desired attitude, rows of R_d^T: b1, b2, b3.
        f_norm = np.sqrt(np.einsum("ij,ij->i", f, f))
        b3 = f / f_norm[:, None]
        np.cos(yaw_ref, out=self._heading[:, 0])
        np.sin(yaw_ref, out=self._heading[:, 1])
        b2 = _cross(b3, self._heading)
        b2 /= np.sqrt(np.einsum("ij,ij->i", b2, b2))[:, None]
        b1 = _cross(b2, b3)
        rotation_desired_t = np.concatenate((b1, b2, b3), axis=1).reshape(n, 3, 3)

        # 4. attitude PD on SO(3); M = R_d^T R.
        error_matrix = np.matmul(rotation_desired_t, rotation)
        attitude_error = error_matrix.reshape(n, 9) @ _VEE
        w = angular_velocity
        torque = (w[:, :, None] * w[:, None, :]).reshape(n, 9) @ self._gyro
        torque -= self._kp * attitude_error
        torque -= self._kd * w

        # 5. collective thrust f . R e_z = |f| (b3 . R e_z) = |f| M_33 [N].
        collective = f_norm * error_matrix[:, 2, 2]
        wrench = np.concatenate((collective[:, None], torque), axis=1)
        out = self.mixer.thrusts(wrench)
        return FlightOutput(out.thrusts, out.clipped, wrench, f,
                            rotation_desired_t.transpose(0, 2, 1), attitude_error)


_TINY_FORCE = 1e-9
"""Floor of |f_xy| in the tilt-limit division [N]; below it no limit applies."""

_EPSILON = np.zeros((9, 3))
"""Levi-Civita tensor: (a outer b).flat @ _EPSILON = a x b."""
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPSILON[_j * 3 + _k, _i] = 1.0
    _EPSILON[_k * 3 + _j, _i] = -1.0

_VEE = np.zeros((9, 3))
"""M.flat @ _VEE = 1/2 vee(M - M^T) for a 3x3 matrix M."""
for _i, _j, _k in ((0, 2, 1), (1, 0, 2), (2, 1, 0)):
    _VEE[_j * 3 + _k, _i] = 0.5
    _VEE[_k * 3 + _j, _i] = -0.5


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b for (N, 3) arrays. The matrix entries are 0 and +-1, so
    the result is exact up to the rounding of the two products, whatever the
    summation order (np.cross is several times slower on tiny arrays)."""
    return (a[:, :, None] * b[:, None, :]).reshape(a.shape[0], 9) @ _EPSILON


def rotation_from_quaternion(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrices from unit quaternions [w, x, y, z] (MuJoCo's order).

    Args:
        quaternion: Shape (N, 4), unit norm (MuJoCo keeps ``qpos`` and
            ``xquat`` normalized); the homogeneous form used here scales a
            non-unit q's matrix by |q|^2.

    Returns:
        Body -> world rotation matrices, shape (N, 3, 3).
    """
    q = quaternion
    outer = (q[:, :, None] * q[:, None, :]).reshape(q.shape[0], 16)
    return (outer @ _QUAT_TO_MATRIX).reshape(q.shape[0], 3, 3)


def _quaternion_matrix_table() -> np.ndarray:
    """(q outer q).flat @ table = R(q).flat for unit q = [w, x, y, z]."""
    w, x, y, z = range(4)
    terms = {  # R_rc as sum of coefficient * q_a q_b
        (0, 0): [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)],
        (0, 1): [(2, x, y), (-2, w, z)],
        (0, 2): [(2, x, z), (2, w, y)],
        (1, 0): [(2, x, y), (2, w, z)],
        (1, 1): [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)],
        (1, 2): [(2, y, z), (-2, w, x)],
        (2, 0): [(2, x, z), (-2, w, y)],
        (2, 1): [(2, y, z), (2, w, x)],
        (2, 2): [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)],
    }
    table = np.zeros((16, 9))
    for (r, c), entries in terms.items():
        for coefficient, a, b in entries:
            table[a * 4 + b, r * 3 + c] += coefficient
    return table


_QUAT_TO_MATRIX = _quaternion_matrix_table()
