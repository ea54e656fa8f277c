"""Cascaded flight controller for N quadrotors, vectorized over the vehicles.

One call maps the measured state and the references to rotor thrusts:

1. desired acceleration [m/s^2]: a_xy = k_v (v_ref - v_xy) + k_a a_ref,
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

Reference-acceleration feedforward. The QP delivers velocities only, held
for a control period T_c. On smooth references, their backward difference
(u_k - u_(k-1)) / T_c, held over the next period and passed as ``a_ref`` with
k_a = 1, cut the RMS of v - u 3-5x in a rigid-body test plant (1 m/s^2 ramp:
0.071 -> 0.015 m/s; 0.5 m/s, 0.5 Hz circle: 0.196 -> 0.046 m/s). The paper
QP's output is not smooth: in places it chatters between +-u_max from one
period to the next, where the difference would spike to 2 u_max / T_c
(200 m/s^2) every period and pin the tilt at its limit, alternating in
direction. So nothing
feeds one by default: k_a = 0 (the default) ignores ``a_ref``; a smooth
source (a filtered or model-based a_ref) is the caller's to supply.

The controller is stateless: the output depends only on the call's inputs,
so N stacked vehicles give bit for bit the results of N single calls.

Two implementations. :meth:`FlightController.compute` is the readable
reference: it takes the rotation matrix and returns every intermediate.
:class:`FastFlightKernel` (``FlightController.fast_kernel``) is the same law
for the physics loop, which runs it at every step: it reads the freejoint
rows (position, quaternion, velocity, body rate) straight from MuJoCo's
arrays, holds yaw_ref and the references between QP updates, and returns
the thrusts and a clip count in ~20 numpy calls (6.6 us against compute's
38 us for N = 4 on the development machine; its docstring says how). A
third, :mod:`controllers.flight_compiled`, writes the same law one scalar
at a time and compiles it with numba when the optional ``[fast]`` extra is
installed (~0.6 us a call; the physics runner's default then). The tests
hold all three to rounding on random states, saturated or not, and in
closed loop.

Cost of ``compute``. N = 4 tiny arrays make every numpy call overhead-bound
(~0.3 us), so the step is written as few calls as possible; cross products,
vee and the gyroscopic term are single matmuls with 0/+-1 (or one-entry)
tables, which is also what keeps results independent of the batch size.
About 35-40 us per call for four vehicles (np.cross alone is 15 us);
outputs are fresh arrays.

Note for callers: after ``mj_step``, MuJoCo's ``xmat`` (and ``xpos``) still
describe the state before the step's integration, while ``qpos``/``qvel``
are the new state; a rotation taken from ``xmat`` is one step behind the
rates. The kernel's quaternion input avoids that.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple, get_args

import numpy as np

from controllers.mixer import Mixer, MixerOutput
from controllers.vehicle import GRAVITY, QuadrotorParams

Compensation = Literal["none", "feedforward"]
"""Payload compensation of the flight law (see "Payload compensation" above)."""

COMPENSATION_MODES: tuple[Compensation, ...] = get_args(Compensation)
"""The valid ``FlightGains.compensation`` values; the scenario's
``flight.compensation`` and the sweep's modes are checked against these."""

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
        acceleration_feedforward: k_a, weight of ``a_ref`` [-], >= 0; 0
            ignores it (module docstring).
    """

    compensation: Compensation
    velocity_gain: float
    altitude_kp: float
    altitude_kd: float
    attitude_kp: float
    attitude_kd: float
    yaw_kp: float
    yaw_kd: float
    max_tilt: float
    acceleration_feedforward: float = 0.0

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
        if not (math.isfinite(self.acceleration_feedforward)
                and self.acceleration_feedforward >= 0):
            raise ValueError(f"FlightGains.acceleration_feedforward: must be >= 0, "
                             f"got {self.acceleration_feedforward!r}")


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
            statically [kg] (the ring's mass / 4); used only with
            compensation "feedforward".
        n_vehicles: N, the number of vehicles of every call.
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
        self._gain_a = m * gains.acceleration_feedforward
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
            a_ref: Horizontal reference acceleration, shape (N, 2) [m/s^2],
                or None; fed forward times ``gains.acceleration_feedforward``.
                The backward difference of the held QP output is the intended
                source (module docstring).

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
        if a_ref is not None and self._gain_a:
            f[:, :2] += self._gain_a * a_ref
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

    def fast_kernel(self, yaw_ref: float | np.ndarray = 0.0) -> FastFlightKernel:
        """The same law as :meth:`compute` for the physics loop, heading held
        at ``yaw_ref`` [rad] (scalar or shape (N,)); see :class:`FastFlightKernel`."""
        return FastFlightKernel(self, yaw_ref)


# Rows of FastFlightKernel's work array; each row is one quantity for the N vehicles.
_ONE = 0                                    # constant 1, the affine term of E
_POS, _QUAT, _VEL, _RATE = 1, 4, 8, 11      # freejoint qpos -> rows 1:8, qvel -> rows 8:14
_STATE = slice(0, 14)                       # input of E
_GX, _GY, _QH, _FX, _FY, _FZ = 14, 15, 16, 20, 21, 22
_E = slice(14, 23)                          # E = A S: cot(max_tilt) f_xy, q_h (4), f (3)
_HC, _MZ, _SIG, _NRM = 23, 24, 25, 26       # cot(max_tilt) |f_xy|, g_z, |g_yz|, |g|
_A, _B, _C, _S, _U1, _U2, _XM, _YM = range(27, 35)
_RATIOS = slice(27, 35)                     # a b c = g / |g|, s, u = g_yz / |g_yz|, f_xy / g_z
_AU1, _AU2, _KX, _KY = 35, 36, 37, 38       # a u1, a u2, f_z f_x / g_z, f_z f_y / g_z
_QQ = 39                                    # q_h,i q_h,j for i <= j (10 rows)
_WW = 49                                    # w_y w_z, w_z w_x, w_x w_y
_PRODUCTS = slice(35, 52)
_N_ROWS = 52
_QUAT_PAIRS = tuple((i, j) for i in range(4) for j in range(i, 4))
_RATE_PAIRS = ((1, 2), (2, 0), (0, 1))
_RATIO_NUMERATORS = (_FX, _FY, _MZ, _SIG, _FY, _MZ, _FX, _FY)
_RATIO_DENOMINATORS = (_NRM,) * 4 + (_SIG,) * 2 + (_MZ,) * 2
_PRODUCT_FACTORS = ((_A, _U1), (_A, _U2), (_FZ, _XM), (_FZ, _YM)) + tuple(
    (_QH + i, _QH + j) for i, j in _QUAT_PAIRS) + tuple(
    (_RATE + i, _RATE + j) for i, j in _RATE_PAIRS)


class FastFlightKernel:
    """:meth:`FlightController.compute` for the physics loop: raw freejoint
    state -> rotor thrusts in about 20 numpy calls (6.6 us for N = 4 on the
    development machine, against 38 us for ``compute``).

    Same law as the module docstring, steps 1-5, with the heading held at
    ``yaw_ref``, the references held between :meth:`set_reference` calls
    and no intermediate outputs. It agrees with ``compute`` to rounding
    (tests/test_flight.py); it is written as follows.

    Heading frame. Everything is expressed in the frame turned by yaw_ref
    about z: f_h = R_z(-psi) f and q_h = q_z(-psi) (x) q, so R(q_h) =
    R_z(-psi) R and the heading becomes e_x. Both maps are linear in the
    state, so they enter the matrix E below.

    Tilt limit, homogeneous form. With f_z raised to the lift floor and
    g_z = max(cot(max_tilt) |f_xy|, f_z), the limited vector of step 2 is
    (f_z / g_z) g with g = (f_x, f_y, g_z): its direction is that of g, its
    horizontal part f_xy f_z / g_z, its vertical part f_z. No scaling pass.

    Desired attitude (Lee et al. with heading e_x), with b3 = g / |g| =
    (a, b, c), s = |b3 x e_x| = sqrt(b^2 + c^2) and u = (b, c) / s:
    b2_d = (0, u2, -u1), b1_d = b2_d x b3 = (s, -a u1, -a u2); R_d is
    well defined because c > 0 (f_z >= lift floor, tilt < pi/2).

    Wrench. M = R_d^T R(q_h) has entries that are sums of (one of s, a u1,
    a u2, u1, u2, a, b, c) times (one product q_h,i q_h,j); so have
    e_R = 1/2 vee(M - M^T), the collective f_lim . R(q_h) e_z (with the
    features f_z f_xy / g_z and f_z), and tau = -J K_R e_R - J K_w w +
    w x J w (features 1 x w_i and 1 x w_j w_k). One matrix C, with B^-1
    folded in, maps these products to the rotor thrusts.

    Per step: two row copies of the state; E = A S, one GEMV whose
    block-diagonal A (9N x 14N) carries the gains, the heading and the
    references (the constant column, written by :meth:`set_reference`); five
    row operations (lift floor, |g_xy|, g_z, |g_yz|, |g|); one division for
    the eight ratios; one product pass for the 17 level-1 products; one for
    the ~55 (feature, factor) products; one GEMM [P^T C] -> [t, -t]; one
    comparison and one count for the clip test. Rows hold the N vehicles,
    so every pass is a same-shape operation on contiguous memory; gathers
    use ``take`` into preallocated buffers; nothing is allocated per step
    unless a rotor clips, when the step falls back to
    :meth:`Mixer.saturate` (~27 us more; 0.2-0.6 % of the steps of the
    paper scenario clip).

    Args:
        controller: Supplies params, gains, m_ff and the mixer, read once
            (the kernel's tables are built here).
        yaw_ref: Held heading per vehicle [rad], scalar or shape (N,).

    Attributes:
        thrusts_from_state: ``(qpos_rows, qvel_rows) -> (thrusts, n_clipped)``.
            qpos_rows: freejoint ``qpos[adr + 0..6]`` per vehicle, shape
            (N, 7): position [m] and quaternion [w, x, y, z], any memory
            order (gathered with the transposed index, ``qpos[index.T].T``,
            the kernel's row copy is a plain one).
            qvel_rows: ``qvel[adr + 0..5]``, shape (N, 6): world linear
            velocity [m/s], body angular velocity [rad/s]. Returns the rotor
            thrusts, shape (N, 4) [N] in [0, rotor_max_thrust] -- a view of a
            buffer the next call overwrites -- and the number of rotors whose
            exact allocation was clipped (``compute().clipped.sum()``).
            Raises RuntimeError before the first :meth:`set_reference`.
    """

    thrusts_from_state: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]

    def __init__(self, controller: FlightController, yaw_ref: float | np.ndarray = 0.0) -> None:
        n = controller.n_vehicles
        yaw = np.broadcast_to(np.asarray(yaw_ref, dtype=float), (n,)).copy()
        if not np.all(np.isfinite(yaw)):
            raise ValueError(f"FastFlightKernel: yaw_ref must be finite, got {yaw_ref!r}")
        gains = controller.gains
        m = controller.feedforward_mass
        self.n_vehicles = n
        self.yaw_ref = yaw
        """Held heading per vehicle, shape (N,) [rad]."""
        self._cot_tilt = 1.0 / math.tan(gains.max_tilt)
        self._mass = m
        self._gains = gains
        self._mixer = controller.mixer
        self._allocation_t = np.ascontiguousarray(controller.mixer.allocation.T)

        # A: E = A S per vehicle, rows _E, columns _STATE (module-level indices).
        e0 = _E.start
        a = np.zeros((n, _E.stop - e0, _STATE.stop))
        k_v = m * gains.velocity_gain
        c, s = np.cos(yaw), np.sin(yaw)
        a[:, _FX - e0, _VEL] = -k_v * c
        a[:, _FX - e0, _VEL + 1] = -k_v * s
        a[:, _FY - e0, _VEL] = k_v * s
        a[:, _FY - e0, _VEL + 1] = -k_v * c
        a[:, _FZ - e0, _VEL + 2] = -m * gains.altitude_kd
        a[:, _FZ - e0, _POS + 2] = -m * gains.altitude_kp
        a[:, _GX - e0] = self._cot_tilt * a[:, _FX - e0]
        a[:, _GY - e0] = self._cot_tilt * a[:, _FY - e0]
        # q_h = q_z(-psi) (x) q: (c2 w + s2 z, c2 x + s2 y, c2 y - s2 x, c2 z - s2 w).
        c2, s2 = np.cos(yaw / 2), np.sin(yaw / 2)
        w, x, y, z = (_QUAT + i for i in range(4))
        for row, ((i, ci), (j, sj)) in enumerate((((w, c2), (z, s2)), ((x, c2), (y, s2)),
                                                  ((y, c2), (x, -s2)), ((z, c2), (w, -s2)))):
            a[:, _QH - e0 + row, i] = ci
            a[:, _QH - e0 + row, j] = sj
        blocks = np.zeros((a.shape[1], n, a.shape[2], n))  # C order: A is a view of it
        for v in range(n):
            blocks[:, v, :, v] = a[v]
        self._a = blocks.reshape(a.shape[1] * n, a.shape[2] * n)
        self._a_flat = self._a.reshape(-1)

        # set_reference's map: inputs (v_x, v_y, z, a_x, a_y, 1) per vehicle ->
        # the five constant-column entries it writes, and where they go in A.
        k_v, k_a = m * gains.velocity_gain, m * gains.acceleration_feedforward
        reference_map = np.zeros((n, 5, 6))
        for v in range(n):
            heading = np.array([[c[v], s[v]], [-s[v], c[v]]])  # R_z(-psi)
            reference_map[v, 0:2, 0:2] = k_v * heading
            reference_map[v, 0:2, 3:5] = k_a * heading
            reference_map[v, 2:4] = self._cot_tilt * reference_map[v, 0:2]
            reference_map[v, 4, 2] = m * gains.altitude_kp
            reference_map[v, 4, 5] = m * GRAVITY
        self._reference_map = reference_map
        self._reference_inputs = np.zeros((n, 6))
        self._reference_inputs[:, 5] = 1.0
        rows = np.array([_FX, _FY, _GX, _GY, _FZ]) - e0
        vehicles = np.arange(n)[:, None]
        self._reference_index = np.ravel_multi_index(
            (rows[None, :], vehicles, _ONE, vehicles), blocks.shape).ravel()
        feature, factor, table = _kernel_table(controller)
        t_max = controller.mixer.rotor_max_thrust
        self._feature_rows = np.array(feature)
        self._factor_rows = np.array(factor)
        self._table = np.ascontiguousarray(np.hstack((table, -table)))
        """[t, -t] per (feature, factor) product, shape (n_products, 8)."""
        self._lower = np.tile(np.r_[np.zeros(4), np.full(4, -t_max)], (n, 1))
        self._work = np.zeros((_N_ROWS, n))
        self._work[_ONE] = 1.0
        self._out = np.zeros((n, 8))
        self._below = np.zeros((n, 8), dtype=bool)
        self.thrusts_from_state = self._before_reference
        self._ready = False

    def _before_reference(self, qpos_rows: np.ndarray, qvel_rows: np.ndarray
                          ) -> tuple[np.ndarray, int]:
        raise RuntimeError("FastFlightKernel: call set_reference() before thrusts_from_state()")

    def set_reference(self, v_ref: np.ndarray, z_ref: np.ndarray,
                      a_ref: np.ndarray | None = None) -> None:
        """Hold new references until the next call (the QP's control rate).

        Args:
            v_ref: Horizontal velocity reference, world frame, shape (N, 2) [m/s].
            z_ref: Altitude reference of the controlled point, shape (N,) [m].
            a_ref: Horizontal reference acceleration, shape (N, 2) [m/s^2], or
                None; weighted by ``gains.acceleration_feedforward`` as in
                :meth:`FlightController.compute`. Costs nothing per step (it
                is part of the constant column), but a backward difference of
                a chattering QP output is harmful; nothing passes one by default.
        """
        g = self._gains
        # The constant column of A, per vehicle: (f_x, f_y, cot f_x, cot f_y,
        # f_z) in the heading frame, f_xy = R_z(-psi) m (k_v v_ref + k_a a_ref),
        # f_z = m (k_pz z_ref + g); one product with the precomputed map.
        inputs = self._reference_inputs
        inputs[:, :2] = v_ref
        inputs[:, 2] = z_ref
        if a_ref is not None and g.acceleration_feedforward:
            inputs[:, 3:5] = a_ref
        else:
            inputs[:, 3:5] = 0.0
        self._a_flat[self._reference_index] = np.einsum("nij,nj->ni", self._reference_map,
                                                        inputs).ravel()
        if not self._ready:
            self.thrusts_from_state = self._build_step()
            self._ready = True

    def clipped(self) -> np.ndarray:
        """Clip flags of the last step, shape (N, 4) (as ``compute().clipped``)."""
        return self._below[:, :4] | self._below[:, 4:]

    def _build_step(self) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]:
        # Everything the step touches is bound here once, so that the step is
        # only ufunc calls on prebuilt views (an attribute lookup costs about
        # a tenth of a call).
        work = self._work
        qpos_t, qvel_t = work[_POS:_VEL], work[_VEL:_STATE.stop]
        gemv = self._a.dot
        state, e_out = work[_STATE].reshape(-1), work[_E].reshape(-1)
        fx, fy, fz, gx, gy = work[_FX], work[_FY], work[_FZ], work[_GX], work[_GY]
        hc, mz, sig, nrm = work[_HC], work[_MZ], work[_SIG], work[_NRM]
        lift = np.array(MIN_LIFT_FRACTION * self._mass * GRAVITY)
        take = work.take
        # Each stage gathers both operands with one take into a stacked
        # buffer and combines its two halves.
        n_v = self.n_vehicles
        ratio_rows = np.array(_RATIO_NUMERATORS + _RATIO_DENOMINATORS)
        ratio_operands = np.zeros((len(ratio_rows), n_v))
        num, den = np.split(ratio_operands, 2)
        ratios = work[_RATIOS]
        product_rows = np.array([i for i, _ in _PRODUCT_FACTORS] + [j for _, j in _PRODUCT_FACTORS])
        product_operands = np.zeros((len(product_rows), n_v))
        left, right = np.split(product_operands, 2)
        products = work[_PRODUCTS]
        term_rows = np.concatenate((self._feature_rows, self._factor_rows))
        term_operands = np.zeros((len(term_rows), n_v))
        features, factors = np.split(term_operands, 2)
        terms = np.zeros((len(self._feature_rows), n_v))
        gemm = terms.T.dot
        table, out, below, lower = self._table, self._out, self._below, self._lower
        thrusts = out[:, :4]
        maximum, hypot, divide, multiply = np.maximum, np.hypot, np.divide, np.multiply
        less = np.less
        count_nonzero = np.count_nonzero
        saturate, allocation_t = self._mixer.saturate, self._allocation_t

        def thrusts_from_state(qpos_rows: np.ndarray, qvel_rows: np.ndarray
                               ) -> tuple[np.ndarray, int]:
            qpos_t[...] = qpos_rows.T
            qvel_t[...] = qvel_rows.T
            return thrusts_from_work()

        def thrusts_from_work() -> tuple[np.ndarray, int]:
            gemv(state, e_out)
            maximum(fz, lift, out=fz)
            hypot(gx, gy, out=hc)
            maximum(hc, fz, out=mz)
            hypot(fy, mz, out=sig)
            hypot(fx, sig, out=nrm)
            take(ratio_rows, 0, ratio_operands, "clip")
            divide(num, den, out=ratios)
            take(product_rows, 0, product_operands, "clip")
            multiply(left, right, out=products)
            take(term_rows, 0, term_operands, "clip")
            multiply(features, factors, out=terms)
            gemm(table, out)
            less(out, lower, out=below)
            count = count_nonzero(below)
            if count:
                # The wrench is recovered from B^-1 w; compute() passes w itself
                # (the two differ by rounding).
                exact = thrusts.copy()
                thrusts[...] = saturate(exact, below[:, :4] | below[:, 4:], exact @ allocation_t)
            return thrusts, count

        self._thrusts_from_work = thrusts_from_work
        self._state_rows = (qpos_t, qvel_t)
        return thrusts_from_state

    def bind(self, qpos: np.ndarray, qvel: np.ndarray, qpos_index: np.ndarray,
             qvel_index: np.ndarray, thrusts_out: np.ndarray) -> Callable[[], int]:
        """``thrusts_from_state`` on persistent state arrays, gathered in place.

        Args:
            qpos, qvel: Flat state vectors that are updated in place between
                calls (e.g. MuJoCo's ``data.qpos``, ``data.qvel``).
            qpos_index: (7, N) indices into qpos: rows position xyz and
                quaternion wxyz, one column per vehicle.
            qvel_index: (6, N) indices into qvel: world linear velocity, body
                angular velocity.
            thrusts_out: (N, 4) array (e.g. a view of ``data.ctrl``) that every
                call overwrites with the thrusts [N].

        Returns:
            A no-argument callable that writes into ``thrusts_out`` the thrusts
            ``thrusts_from_state(qpos[qpos_index].T, qvel[qvel_index].T)``
            would return, without the two temporary gathers, and returns the
            clip count. Valid after the first :meth:`set_reference`.
        """
        if not self._ready:
            raise RuntimeError("FastFlightKernel: call set_reference() before bind()")
        qpos_t, qvel_t = self._state_rows
        qpos_index = np.ascontiguousarray(qpos_index, dtype=np.intp)
        qvel_index = np.ascontiguousarray(qvel_index, dtype=np.intp)
        if (qpos_index.shape != qpos_t.shape or qvel_index.shape != qvel_t.shape
                or thrusts_out.shape != (self.n_vehicles, 4)):
            raise ValueError(f"FastFlightKernel.bind: index shapes must be {qpos_t.shape} and "
                             f"{qvel_t.shape} and thrusts_out ({self.n_vehicles}, 4), got "
                             f"{qpos_index.shape}, {qvel_index.shape} and {thrusts_out.shape}")
        take_qpos, take_qvel, finish = qpos.take, qvel.take, self._thrusts_from_work

        def thrusts_into_output() -> int:
            take_qpos(qpos_index, out=qpos_t)
            take_qvel(qvel_index, out=qvel_t)
            thrusts, count = finish()
            thrusts_out[...] = thrusts
            return count

        return thrusts_into_output


def _kernel_table(controller: FlightController) -> tuple[list[int], list[int], np.ndarray]:
    """The products of FastFlightKernel and their thrust coefficients.

    Returns:
        feature rows, factor rows (work-array rows whose product is one term)
        and the table, shape (n_terms, 4) [N per unit term]: thrusts =
        sum over terms of product x row of the table.
    """
    gains, params = controller.gains, controller.params
    J = np.array(params.inertia, dtype=float)
    k_r = J * np.array([gains.attitude_kp, gains.attitude_kp, gains.yaw_kp])
    k_w = J * np.array([gains.attitude_kd, gains.attitude_kd, gains.yaw_kd])
    # R(q)[r, c] = sum over i <= j of q_i q_j rotation_terms[pair][r, c].
    q2m = _QUAT_TO_MATRIX.reshape(4, 4, 3, 3)
    rotation_terms = [q2m[i, j] + (q2m[j, i] if i != j else 0.0) for i, j in _QUAT_PAIRS]
    # R_d = [b1, b2, b3]: (feature row) -> (row r, column c, sign) of R_d.
    desired = {_S: (0, 0, 1.0), _AU1: (1, 0, -1.0), _AU2: (2, 0, -1.0),
               _U2: (1, 1, 1.0), _U1: (2, 1, -1.0), _A: (0, 2, 1.0), _B: (1, 2, 1.0),
               _C: (2, 2, 1.0)}
    collective = {_KX: 0, _KY: 1, _FZ: 2}  # f_lim . R e_z
    terms: dict[tuple[int, int], np.ndarray] = {}
    for pair, rotation in enumerate(rotation_terms):
        for row, (r, c, sign) in desired.items():
            m = np.zeros((3, 3))
            m[c] = sign * rotation[r]  # M = R_d^T R: row c of M gets b_c[r] R[r, :]
            e_r = 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
            if np.any(e_r):
                terms[(row, _QQ + pair)] = np.r_[0.0, -k_r * e_r]
        for row, r in collective.items():
            if rotation[r, 2]:
                terms[(row, _QQ + pair)] = np.r_[rotation[r, 2], 0.0, 0.0, 0.0]
    for i in range(3):
        terms[(_ONE, _RATE + i)] = np.r_[0.0, -k_w[i] * np.eye(3)[i]]
    gyro = (J[2] - J[1], J[0] - J[2], J[1] - J[0])  # (w x J w)_i = gyro_i w_j w_k
    for i in range(3):
        if gyro[i]:
            terms[(_ONE, _WW + i)] = np.r_[0.0, gyro[i] * np.eye(3)[i]]
    keys = list(terms)
    wrench = np.array([terms[key] for key in keys])
    return ([k[0] for k in keys], [k[1] for k in keys],
            wrench @ controller.mixer.allocation_inverse.T)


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
