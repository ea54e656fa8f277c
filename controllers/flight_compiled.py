"""The flight law as scalar code, compiled by numba when it is installed.

Same law as :meth:`controllers.flight.FlightController.compute` (module
docstring of ``controllers.flight``, steps 1-5, with the mixer's priority
saturation), written one vehicle and one scalar at a time in
:func:`flight_law`. The numpy kernels pay ~0.4 us per array operation on
(rows x 4) arrays, 6.5 us a call; a compiled call costs ~0.6 us for four
vehicles, most of it numba's argument dispatch. In the physics loop, which
runs the law at every MuJoCo step, that is the difference between a
physics overhead ratio of ~1.8 and ~1.4 (README, "Benchmarks").

numba is optional (the ``[fast]`` extra). Without it this module
still imports; :data:`COMPILED_AVAILABLE` is False, and
:func:`make_flight_kernel` with ``"auto"`` returns the numpy
:class:`~controllers.flight.FastFlightKernel`. With it, the law is compiled
on the first :class:`CompiledFlightKernel` of a process (~1 s; numba caches
the machine code under ``__pycache__``, ~0.3 s to load afterwards). The
kernels agree to rounding (tests/test_flight.py, tests/test_flight_compiled.py),
not bit for bit: a closed-loop run's log is bit-identical between repeats
with the same kernel, and the run records which kernel flew it.

The law, per vehicle, heading held at psi (frame choices as in
:class:`~controllers.flight.FastFlightKernel`):

1.-2. f = f_0 - m_ff (k_v v_x, k_v v_y, k_pz z + k_dz v_z), with the
      held f_0 = m_ff (k_v v_ref + k_a a_ref, k_pz z_ref + g) [N]; f_z is
      raised to the lift floor; in the heading frame (f turned by -psi about
      z) the tilt limit is homogeneous: g = (f_x, f_y, max(cot(max_tilt)
      |f_xy|, f_z)) and the limited vector is (f_z / g_z) g.
3.    b3 = g / |g| = (a, b, c); with s = |(b, c)| and u = (b, c) / s:
      b1 = (s, -a u1, -a u2), b2 = (0, u2, -u1) (Lee et al., heading e_x).
4.    q_h = q_z(-psi) (x) q, R = R(q_h) (homogeneous form, as
      ``rotation_from_quaternion``); M = R_d^T R, e_R = 1/2 vee(M - M^T);
      tau = -K_R e_R - K_w w + w x J w (K already scaled by J).
5.    T = |f_lim| M_33; thrusts = B^-1 (T, tau); a vehicle with a rotor
      outside [0, T_max] is re-allocated as ``Mixer.saturate`` does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit, numba
from controllers.flight import MIN_LIFT_FRACTION, FastFlightKernel, FlightController
from controllers.vehicle import GRAVITY

# COMPILED_AVAILABLE: numba importable and compiling (``NUMBA_DISABLE_JIT=1``
# would run the law as plain Python, ~40 us a call), i.e. "compiled" can run.

COMPILED_UNAVAILABLE = ("'compiled' needs numba, which is not installed or is disabled by "
                        "NUMBA_DISABLE_JIT (pip install -e '.[fast]' in the repository); "
                        "'numpy' runs without it")
"""Why ``"compiled"`` cannot run here; the errors that refuse it say this."""

FLIGHT_KERNELS = ("auto", "numpy", "compiled")
"""Accepted kernel names; ``"auto"`` is ``"compiled"`` when available, else ``"numpy"``."""

# Columns of the per-vehicle reference array, shape (N, REFERENCE_COLUMNS).
REF_FX, REF_FY, REF_FZ = 0, 1, 2        # f_0 [N], world frame
REF_COS, REF_SIN = 3, 4                 # cos psi, sin psi
REF_COS_HALF, REF_SIN_HALF = 5, 6       # cos psi/2, sin psi/2
REFERENCE_COLUMNS = 7

# Entries of the shared constants array.
C_KV, C_KPZ, C_KDZ = 0, 1, 2            # m_ff k_v [kg/s], m_ff k_pz [kg/s^2], m_ff k_dz [kg/s]
C_LIFT, C_COT_TILT, C_TMAX = 3, 4, 5    # lift floor [N], cot(max_tilt) [-], T_max [N]
C_KR = 6                                # 6..8: J K_R diagonal [N m]
C_KW = 9                                # 9..11: J K_w diagonal [N m s]
C_GYRO = 12                             # 12..14: J_z - J_y, J_x - J_z, J_y - J_x [kg m^2]
C_BINV = 15                             # 15..30: B^-1, row-major
CONSTANTS_SIZE = 31


class FlightLawArguments(NamedTuple):
    """The arguments of :func:`flight_law` for one bound kernel, checked
    (:meth:`CompiledFlightKernel.law_arguments`); shapes as documented there."""

    qpos: np.ndarray
    qvel: np.ndarray
    index: np.ndarray
    reference: np.ndarray
    constants: np.ndarray
    thrusts: np.ndarray


_TINY_THRUST = 1e-12
"""Denominator floor of the saturation ratios [N] (as controllers.mixer)."""


def flight_law(qpos: np.ndarray, qvel: np.ndarray, index: np.ndarray, reference: np.ndarray,
               constants: np.ndarray, thrusts: np.ndarray) -> int:
    """Rotor thrusts of N vehicles from their freejoint state (module docstring).

    Plain Python on scalars; compiled by numba into :data:`compiled_flight_law`.

    Args:
        qpos, qvel: Flat state vectors (MuJoCo's ``data.qpos``, ``data.qvel``).
        index: Shape (13, N), int64: rows 0-6 the qpos addresses of position
            xyz [m] and quaternion wxyz, rows 7-12 the qvel addresses of the
            world linear velocity [m/s] and the body angular velocity [rad/s].
        reference: Shape (N, REFERENCE_COLUMNS): held f_0 and heading terms.
        constants: Shape (CONSTANTS_SIZE,): gains, limits and B^-1.
        thrusts: Output, shape (N, 4) [N], overwritten with thrusts in
            [0, T_max].

    Returns:
        The number of rotors whose exact allocation B^-1 w left [0, T_max].
    """
    k_v, k_pz, k_dz = constants[C_KV], constants[C_KPZ], constants[C_KDZ]
    lift, cot_tilt, t_max = constants[C_LIFT], constants[C_COT_TILT], constants[C_TMAX]
    clipped = 0
    for n in range(index.shape[1]):
        z = qpos[index[2, n]]
        w, x, y, zq = (qpos[index[3, n]], qpos[index[4, n]], qpos[index[5, n]],
                       qpos[index[6, n]])
        v_x, v_y, v_z = qvel[index[7, n]], qvel[index[8, n]], qvel[index[9, n]]
        w_x, w_y, w_z = qvel[index[10, n]], qvel[index[11, n]], qvel[index[12, n]]
        ref = reference[n]

        # 1.-2. Thrust vector, in the heading frame, with the lift floor and tilt limit.
        f_x = ref[REF_FX] - k_v * v_x
        f_y = ref[REF_FY] - k_v * v_y
        f_z = max(ref[REF_FZ] - k_pz * z - k_dz * v_z, lift)
        cos_psi, sin_psi = ref[REF_COS], ref[REF_SIN]
        h_x = cos_psi * f_x + sin_psi * f_y
        h_y = cos_psi * f_y - sin_psi * f_x
        g_z = max(cot_tilt * math.hypot(h_x, h_y), f_z)
        g_norm = math.sqrt(h_x * h_x + h_y * h_y + g_z * g_z)

        # 3. Desired attitude R_d = [b1, b2, b3] (columns), heading e_x.
        a, b, c = h_x / g_norm, h_y / g_norm, g_z / g_norm
        s = math.hypot(b, c)
        u1, u2 = b / s, c / s
        b1_x, b1_y, b1_z = s, -a * u1, -a * u2
        b2_y, b2_z = u2, -u1  # b2_x = 0

        # 4. Attitude error on SO(3) with R = R(q_z(-psi) (x) q).
        ch, sh = ref[REF_COS_HALF], ref[REF_SIN_HALF]
        qw, qx = ch * w + sh * zq, ch * x + sh * y
        qy, qz = ch * y - sh * x, ch * zq - sh * w
        r00 = qw * qw + qx * qx - qy * qy - qz * qz
        r11 = qw * qw - qx * qx + qy * qy - qz * qz
        r22 = qw * qw - qx * qx - qy * qy + qz * qz
        r01, r10 = 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qy + qw * qz)
        r02, r20 = 2.0 * (qx * qz + qw * qy), 2.0 * (qx * qz - qw * qy)
        r12, r21 = 2.0 * (qy * qz - qw * qx), 2.0 * (qy * qz + qw * qx)
        # M[i, j] = b_i . R[:, j], only the entries e_R and T need.
        m01 = b1_x * r01 + b1_y * r11 + b1_z * r21
        m02 = b1_x * r02 + b1_y * r12 + b1_z * r22
        m10 = b2_y * r10 + b2_z * r20
        m12 = b2_y * r12 + b2_z * r22
        m20 = a * r00 + b * r10 + c * r20
        m21 = a * r01 + b * r11 + c * r21
        m22 = a * r02 + b * r12 + c * r22
        e_x, e_y, e_z = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)

        # 5. Wrench [T, tau] [N, N m] and its exact allocation B^-1 w.
        collective = (f_z / g_z) * g_norm * m22
        tau_x = -constants[C_KR] * e_x - constants[C_KW] * w_x + constants[C_GYRO] * w_y * w_z
        tau_y = (-constants[C_KR + 1] * e_y - constants[C_KW + 1] * w_y
                 + constants[C_GYRO + 1] * w_z * w_x)
        tau_z = (-constants[C_KR + 2] * e_z - constants[C_KW + 2] * w_z
                 + constants[C_GYRO + 2] * w_x * w_y)
        outside = 0
        for k in range(4):
            row = C_BINV + 4 * k
            thrust = (constants[row] * collective + constants[row + 1] * tau_x
                      + constants[row + 2] * tau_y + constants[row + 3] * tau_z)
            thrusts[n, k] = thrust
            if thrust < 0.0 or thrust > t_max:
                outside += 1
        if outside:
            saturate_vehicle(collective, tau_x, tau_y, tau_z, constants, thrusts[n])
            clipped += outside
    return clipped


def saturate_vehicle(collective: float, tau_x: float, tau_y: float, tau_z: float,
                     constants: np.ndarray, out: np.ndarray) -> None:
    """One vehicle's priority re-allocation of the wrench [T, tau] [N, N m]
    (``Mixer.saturate``, see its module docstring): collective share clipped,
    roll/pitch scaled to fit, then the largest fitting fraction of yaw.
    Writes ``out``, shape (4,) [N]."""
    t_max = constants[C_TMAX]
    share = min(max(0.25 * collective, 0.0), t_max)
    up, down = -math.inf, -math.inf
    for k in range(4):
        row = C_BINV + 4 * k
        roll_pitch = tau_x * constants[row + 1] + tau_y * constants[row + 2]
        up, down = max(up, roll_pitch), max(down, -roll_pitch)
    scale = min(share / max(down, _TINY_THRUST), t_max / max(up + down, _TINY_THRUST), 1.0)
    share = min(share, t_max - scale * up)
    fraction = math.inf
    for k in range(4):
        row = C_BINV + 4 * k
        base = share + scale * (tau_x * constants[row + 1] + tau_y * constants[row + 2])
        yaw = tau_z * constants[row + 3]
        room = (t_max - base) if yaw > 0.0 else base
        fraction = min(fraction, room / max(abs(yaw), _TINY_THRUST))
    fraction = min(max(fraction, 0.0), 1.0)
    for k in range(4):
        row = C_BINV + 4 * k
        base = share + scale * (tau_x * constants[row + 1] + tau_y * constants[row + 2])
        out[k] = min(max(base + fraction * tau_z * constants[row + 3], 0.0), t_max)


def hold_reference(v_ref: np.ndarray, z_ref: np.ndarray, constants: np.ndarray,
                   weight: float, reference: np.ndarray) -> None:
    """The held force reference f_0 = (m_ff k_v v_ref, m_ff k_pz z_ref + m_ff g) [N]
    of every vehicle into ``reference``'s REF_FX..REF_FZ columns, from v_ref
    (N, 2) [m/s] and z_ref (N,) [m]: the floats of the numpy
    :meth:`CompiledFlightKernel.set_reference` (product, then the weight added)."""
    k_v, k_pz = constants[C_KV], constants[C_KPZ]
    for i in range(reference.shape[0]):
        reference[i, REF_FX] = v_ref[i, 0] * k_v
        reference[i, REF_FY] = v_ref[i, 1] * k_v
        reference[i, REF_FZ] = z_ref[i] * k_pz + weight


if COMPILED_AVAILABLE:
    compiled_hold_reference = jit(hold_reference)
    # error_model="numpy": a NaN state gives NaN thrusts (the runner reports the
    # non-finite state) instead of a ZeroDivisionError; no fastmath, so the
    # arithmetic is IEEE as written. saturate_vehicle is rebound to its
    # compiled version first, since flight_law calls it by its global name.
    saturate_vehicle = jit(saturate_vehicle)
    compiled_flight_law = jit(flight_law)
    """:func:`flight_law` compiled (same signature)."""
else:
    compiled_flight_law = compiled_hold_reference = None


class CompiledFlightKernel:
    """The compiled law behind ``FastFlightKernel``'s ``set_reference``,
    ``thrusts_from_state`` and ``bind`` (no ``clipped()``: the count is returned).

    Args:
        controller: Supplies params, gains, m_ff and the mixer, read once.
        yaw_ref: Held heading per vehicle [rad], scalar or shape (N,).

    Raises:
        RuntimeError: if numba is not installed (or NUMBA_DISABLE_JIT is set).
        ValueError: for a non-finite yaw_ref.
    """

    def __init__(self, controller: FlightController, yaw_ref: float | np.ndarray = 0.0) -> None:
        if compiled_flight_law is None:
            raise RuntimeError(f"flight_kernel: {COMPILED_UNAVAILABLE}")
        n = controller.n_vehicles
        yaw = np.broadcast_to(np.asarray(yaw_ref, dtype=float), (n,)).copy()
        if not np.all(np.isfinite(yaw)):
            raise ValueError(f"CompiledFlightKernel: yaw_ref must be finite, got {yaw_ref!r}")
        gains, params, m = controller.gains, controller.params, controller.feedforward_mass
        inertia = np.array(params.inertia, dtype=float)
        constants = np.zeros(CONSTANTS_SIZE)
        constants[C_KV] = m * gains.velocity_gain
        constants[C_KPZ] = m * gains.altitude_kp
        constants[C_KDZ] = m * gains.altitude_kd
        constants[C_LIFT] = MIN_LIFT_FRACTION * m * GRAVITY
        constants[C_COT_TILT] = 1.0 / math.tan(gains.max_tilt)
        constants[C_TMAX] = controller.mixer.rotor_max_thrust
        constants[C_KR:C_KR + 3] = inertia * [gains.attitude_kp, gains.attitude_kp, gains.yaw_kp]
        constants[C_KW:C_KW + 3] = inertia * [gains.attitude_kd, gains.attitude_kd, gains.yaw_kd]
        constants[C_GYRO:C_GYRO + 3] = (inertia[2] - inertia[1], inertia[0] - inertia[2],
                                        inertia[1] - inertia[0])
        constants[C_BINV:C_BINV + 16] = controller.mixer.allocation_inverse.ravel()
        self.n_vehicles = n
        self.yaw_ref = yaw
        """Held heading per vehicle, shape (N,) [rad]."""
        self._constants = constants
        self._gain_a = m * gains.acceleration_feedforward
        self._weight = m * GRAVITY
        self._reference = np.zeros((n, REFERENCE_COLUMNS))
        # f_0 = m_ff (k_v v_ref + k_a a_ref, k_pz z_ref + g), written in place.
        self._reference_f_xy = self._reference[:, REF_FX:REF_FY + 1]
        self._reference_f_z = self._reference[:, REF_FZ]
        self._reference[:, REF_COS], self._reference[:, REF_SIN] = np.cos(yaw), np.sin(yaw)
        self._reference[:, REF_COS_HALF] = np.cos(yaw / 2)
        self._reference[:, REF_SIN_HALF] = np.sin(yaw / 2)
        self._thrusts = np.zeros((n, 4))
        self._ready = False
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) for the argument types of the
        physics loop now, so that no run times a compilation."""
        n = self.n_vehicles
        index = np.arange(13 * n, dtype=np.int64).reshape(13, n)
        compiled_flight_law(np.zeros(13 * n), np.zeros(13 * n), index, self._reference,
                            self._constants, np.zeros((n, 4)))

    @property
    def weight(self) -> float:
        """m_ff g [N], the weight term of :func:`hold_reference` (for compiled
        callers that hold references themselves, :mod:`mjsim.fused_sample`)."""
        return self._weight

    def set_reference(self, v_ref: np.ndarray, z_ref: np.ndarray,
                      a_ref: np.ndarray | None = None) -> None:
        """Hold new references until the next call: v_ref (N, 2) [m/s], z_ref
        (N,) [m], a_ref (N, 2) [m/s^2] or None, exactly as
        :meth:`FastFlightKernel.set_reference` takes them."""
        if a_ref is None and compiled_hold_reference is not None:  # one call: the physics loop's
            compiled_hold_reference(v_ref, z_ref, self._constants, self._weight, self._reference)
            self._ready = True
            return
        f_xy, f_z = self._reference_f_xy, self._reference_f_z
        np.multiply(v_ref, self._constants[C_KV], out=f_xy)
        if a_ref is not None and self._gain_a:
            f_xy += self._gain_a * np.asarray(a_ref)
        np.multiply(z_ref, self._constants[C_KPZ], out=f_z)
        f_z += self._weight
        self._ready = True

    def thrusts_from_state(self, qpos_rows: np.ndarray, qvel_rows: np.ndarray
                           ) -> tuple[np.ndarray, int]:
        """Thrusts from (N, 7) qpos rows and (N, 6) qvel rows, as
        ``FastFlightKernel.thrusts_from_state`` (returns a buffer the next call
        overwrites, and the clip count)."""
        self._require_reference()
        n = self.n_vehicles
        if np.shape(qpos_rows) != (n, 7) or np.shape(qvel_rows) != (n, 6):
            raise ValueError(f"CompiledFlightKernel.thrusts_from_state: shapes must be ({n}, 7) "
                             f"and ({n}, 6), got {np.shape(qpos_rows)} and {np.shape(qvel_rows)}")
        qpos = np.ascontiguousarray(qpos_rows, dtype=float).reshape(n * 7)
        qvel = np.ascontiguousarray(qvel_rows, dtype=float).reshape(n * 6)
        index = np.vstack(((7 * np.arange(n))[None] + np.arange(7)[:, None],
                           (6 * np.arange(n))[None] + np.arange(6)[:, None])).astype(np.int64)
        count = compiled_flight_law(qpos, qvel, index, self._reference, self._constants,
                                    self._thrusts)
        return self._thrusts, int(count)

    def law_arguments(self, qpos: np.ndarray, qvel: np.ndarray, qpos_index: np.ndarray,
                      qvel_index: np.ndarray, thrusts_out: np.ndarray) -> FlightLawArguments:
        """The compiled law's arguments on persistent state arrays, checked.

        ``qpos_index`` (7, N) and ``qvel_index`` (6, N) address the
        freejoint rows of ``qpos`` and ``qvel``; ``thrusts_out`` (N, 4) [N]
        (e.g. a view of ``data.ctrl``) is what the law overwrites. The
        reference and constants are this kernel's own arrays, so later
        :meth:`set_reference` calls take effect at once. The compiled code
        does not check bounds, so the addresses are checked here, once:
        integers inside qpos and qvel. Valid after the first
        :meth:`set_reference`.
        """
        self._require_reference()
        n = self.n_vehicles
        if (np.shape(qpos_index) != (7, n) or np.shape(qvel_index) != (6, n)
                or thrusts_out.shape != (n, 4)):
            raise ValueError(f"CompiledFlightKernel: index shapes must be (7, {n}) and "
                             f"(6, {n}) and thrusts_out ({n}, 4), got {np.shape(qpos_index)}, "
                             f"{np.shape(qvel_index)} and {thrusts_out.shape}")
        for name, rows, size in (("qpos_index", qpos_index, qpos.size),
                                 ("qvel_index", qvel_index, qvel.size)):
            rows = np.asarray(rows)
            if rows.dtype.kind not in "iu" or rows.min() < 0 or rows.max() >= size:
                raise ValueError(f"CompiledFlightKernel: {name} must be integers in "
                                 f"[0, {size}), got {rows.dtype} in [{rows.min()}, {rows.max()}]")
        index = np.ascontiguousarray(np.vstack((qpos_index, qvel_index)), dtype=np.int64)
        return FlightLawArguments(qpos, qvel, index, self._reference, self._constants,
                                  thrusts_out)

    def bind(self, qpos: np.ndarray, qvel: np.ndarray, qpos_index: np.ndarray,
             qvel_index: np.ndarray, thrusts_out: np.ndarray) -> Callable[[], int]:
        """The law on persistent state arrays, writing into ``thrusts_out``.

        Same contract as :meth:`FastFlightKernel.bind`, arguments as
        :meth:`law_arguments` (which checks them): every call of the returned
        callable overwrites ``thrusts_out`` and returns the clip count.
        """
        qpos, qvel, index, reference, constants, thrusts_out = self.law_arguments(
            qpos, qvel, qpos_index, qvel_index, thrusts_out)
        law = compiled_flight_law
        # Compile now for these argument types if the warm-up's do not match
        # (e.g. a strided output), so that the first call is not a compilation.
        law.compile(tuple(numba.typeof(a) for a in (qpos, qvel, index, reference, constants,
                                                    thrusts_out)))

        def thrusts_into_output() -> int:
            return law(qpos, qvel, index, reference, constants, thrusts_out)

        return thrusts_into_output

    def _require_reference(self) -> None:
        if not self._ready:
            raise RuntimeError("CompiledFlightKernel: call set_reference() first")


def resolve_flight_kernel(name: str) -> str:
    """``"numpy"`` or ``"compiled"`` for a kernel name of :data:`FLIGHT_KERNELS`.

    Raises:
        ValueError: for an unknown name, or ``"compiled"`` without numba.
    """
    if name not in FLIGHT_KERNELS:
        raise ValueError(f"flight_kernel: must be one of {FLIGHT_KERNELS}, got {name!r}")
    if name == "auto":
        return "compiled" if COMPILED_AVAILABLE else "numpy"
    if name == "compiled" and not COMPILED_AVAILABLE:
        raise ValueError(f"flight_kernel: {COMPILED_UNAVAILABLE}")
    return name


def flight_kernel_build(name: str = "auto") -> str:
    """What ``name`` runs here, with numba's version for the compiled law:
    ``"numpy"`` or e.g. ``"compiled (numba 0.68.1)"``. Sweeps fold it into
    their code fingerprint, since the kernels agree only to rounding."""
    if resolve_flight_kernel(name) == "compiled":
        return f"compiled (numba {numba.__version__})"
    return "numpy"


def make_flight_kernel(controller: FlightController, name: str = "auto",
                       yaw_ref: float | np.ndarray = 0.0
                       ) -> FastFlightKernel | CompiledFlightKernel:
    """The physics loop's kernel for ``controller``: ``FastFlightKernel``
    (``"numpy"``) or :class:`CompiledFlightKernel` (``"compiled"``); see
    :func:`resolve_flight_kernel` for ``"auto"``."""
    if resolve_flight_kernel(name) == "compiled":
        return CompiledFlightKernel(controller, yaw_ref)
    return controller.fast_kernel(yaw_ref)
