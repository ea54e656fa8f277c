"""Integral action on the velocity-tracking error, at the QP's control rate.

The QP of eq. (19) is memoryless and assumes p_dot = u (Assumption 1). The
flight controller's velocity loop is proportional (controllers/flight.py,
step 1), so a steady force F from the plant that the controller does not
model leaves a steady error v - u = -F / (m_ff k_v). On the paper scenario
the compliant 2-4 diagonal (2 N/m, compressed 1.40 m when the ring shears
to |p13| = 3.74 m) pushes vehicles 2 and 4 apart with 2.8 N. That is 0.19
m/s at k_v = 12 1/s, m_ff = 1.25 kg, exactly the shape-changing u the QP
asks for in front of obstacle 2; the vehicles stand still while u stays
non-zero, and the closed loop has a fixed point the kinematic model does
not have (README, "Why the measured realization needs integral action").

:class:`VelocityIntegral` turns the QP output into the velocity reference
sent to the flight controller, v_ref = clip(u + z, -u_max, u_max), with

    z <- clip(z + k_I T (u_held - v), -z_max, z_max),  then  z <- v_ref - u

per vehicle and axis: u_held is the input held over the control period T
that just ended, v the velocity measured at its end (the hardpoint's, in
xy), u the new QP output. In steady state v = u. Two anti-windup measures:
the clamp z_max, and the back-calculation z <- v_ref - u, which keeps z at
what the command can actually carry when u + z would leave the box of
eq. (2). The integral then only trims a steady offset inside the box the
guidance designed for; in the QP's relay phase (u at +-u_max every other
period) it cannot build up and push a vehicle past u_max (at 6 kg of
payload an unclipped z drove vehicle 4 to 1.6 m/s toward O1 and the
rotors touched it).

When the QP falls back to u = 0 the runner sends v_ref = 0 itself and does
not call :meth:`VelocityIntegral.command`, so the documented fallback is
hover and z holds its value over that period.
"""

from __future__ import annotations

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit

DOT_ROUNDING = 1e-14
"""Relative bound used by the compiled fast path on how far a sequential
8-term dot product can differ from numpy's (BLAS) one: both are within
gamma_8 sum |a_i v_i| (gamma_8 = 8 eps / (1 - 8 eps) = 1.8e-15) of the exact
value (Higham, "Accuracy and Stability of Numerical Algorithms", 2nd ed.,
eq. (3.5)), so the difference is below 2 gamma_8 sum |a_i v_i| < 1e-14 sum."""


def _command_inside(value: np.ndarray, u: np.ndarray, u_held: np.ndarray,
                    velocity: np.ndarray, integrate: bool, step: float, limit: float,
                    command_limit: float, A: np.ndarray, upper: np.ndarray,
                    command: np.ndarray) -> bool:
    """:meth:`VelocityIntegral.command`'s common case in scalar code.

    Writes v_ref into ``command`` (N, 2) and z into ``value`` (N, 2) and
    returns True when the command meets every barrier row A vec(v) <= upper
    by more than the rounding of the dot product (:data:`DOT_ROUNDING`), so
    that numpy's ``A @ v - upper > 0`` is False for every row as well and the
    numpy method would return this command unchanged. Returns False, having
    written nothing, otherwise (a row is met too closely or left, or a value
    is NaN); the caller then runs the numpy method. Each float is the
    numpy method's: the same IEEE operations in the same order, and clip
    as ``np.minimum(np.maximum(x, -c), c)`` (NaN kept).
    """
    n = u.shape[0]
    for i in range(n):
        for j in range(2):
            z = value[i, j]
            if integrate:
                z = z + step * (u_held[i, j] - velocity[i, j])
                if z < -limit:
                    z = -limit
                if z > limit:
                    z = limit
            c = u[i, j] + z
            if c < -command_limit:
                c = -command_limit
            if c > command_limit:
                c = command_limit
            command[i, j] = c
    for r in range(A.shape[0]):
        dot = 0.0
        size = 0.0
        for i in range(n):
            for j in range(2):
                term = A[r, 2 * i + j] * command[i, j]
                dot += term
                size += abs(term)
        if not dot + DOT_ROUNDING * size < upper[r]:  # NaN lands here too
            return False
    for i in range(n):
        for j in range(2):
            value[i, j] = command[i, j] - u[i, j]
    return True


_command_inside_compiled = jit(_command_inside) if COMPILED_AVAILABLE else None
_NO_ROWS = (np.zeros((0, 8)), np.zeros(0))


class VelocityIntegral:
    """Clamped, back-calculated integral of u - v, one per vehicle and axis.

    Args:
        gain: k_I [1/s]; 0 disables (z stays 0, v_ref = u).
        limit: z_max [m/s], per component.
        period: Control period T [s].
        command_limit: u_max [m/s], the box of eq. (2) applied to v_ref.
        n_vehicles: N.
        compiled: Run the common case (the command meets every barrier row
            with room) as one compiled call, :func:`_command_inside`, when
            numba is installed; the floats are those of the numpy method.
    """

    def __init__(self, gain: float, limit: float, period: float, command_limit: float,
                 n_vehicles: int = 4, compiled: bool = True) -> None:
        if gain < 0 or limit < 0 or period <= 0 or command_limit <= 0:
            raise ValueError(f"VelocityIntegral: need gain >= 0, limit >= 0, period > 0, "
                             f"command_limit > 0; got gain={gain!r}, limit={limit!r}, "
                             f"period={period!r}, command_limit={command_limit!r}")
        self._step = gain * period
        self._limit = limit
        self._command_limit = command_limit
        self.value = np.zeros((n_vehicles, 2))
        """z, shape (N, 2) [m/s]."""
        self._inside = _command_inside_compiled if compiled else None
        self.compiled = self._inside is not None
        """The common case runs compiled (:func:`_command_inside`)."""
        self.constants = np.array([self._step, self._limit, self._command_limit])
        """(k_I T, z_max [m/s], u_max [m/s]), for a compiled caller of
        :func:`_command_inside` (:mod:`controllers.guidance_compiled`): the
        three floats above, read-only, as they are (an integral's constants
        never change)."""
        self.constants.flags.writeable = False

    def command(self, u: np.ndarray, u_held: np.ndarray | None,
                velocity: np.ndarray | None,
                barriers: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Integrate one control period and return v_ref (N, 2) [m/s].

        Args:
            u: The new QP output, (N, 2) [m/s].
            u_held: The input applied over the period that just ended, (N, 2)
                [m/s]; None on the first period (nothing to integrate yet).
            velocity: Measured horizontal velocity at its end, (N, 2) [m/s].
            barriers: The QP's barrier rows at this state, (A (R, 2N), upper
                (R,)), which u meets: A vec(u) <= upper. The integral is then
                kept out of them as well (:meth:`_respect_barriers`): z is a
                trim for forces the guidance does not model, and must not
                carry the vehicles where the barrier rows forbid u to go.
        """
        if not self._step:
            return u
        inside = self._inside
        if inside is not None:
            command = np.empty_like(u)
            integrate = u_held is not None
            A, upper = _NO_ROWS if barriers is None else barriers
            if inside(self.value, u, u_held if integrate else u, velocity if integrate else u,
                      integrate, self._step, self._limit, self._command_limit, A, upper,
                      command):
                return command
        return self.command_numpy(u, u_held, velocity, barriers)

    def command_numpy(self, u: np.ndarray, u_held: np.ndarray | None,
                      velocity: np.ndarray | None,
                      barriers: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """:meth:`command` by numpy alone (what it runs when the compiled
        common case does not apply; the same arguments)."""
        # np.minimum(np.maximum(.)) is np.clip (NaN included) at a third of its
        # call overhead; this runs once per control period in the physics loop.
        z = self.value
        if u_held is not None:
            z = z + self._step * (u_held - velocity)
            np.minimum(np.maximum(z, -self._limit, out=z), self._limit, out=z)
        command = u + z
        np.minimum(np.maximum(command, -self._command_limit, out=command),
                   self._command_limit, out=command)
        if barriers is not None:
            command = self._respect_barriers(u, command, *barriers)
        self.value = command - u
        return command

    def _respect_barriers(self, u: np.ndarray, command: np.ndarray, A: np.ndarray,
                          upper: np.ndarray) -> np.ndarray:
        """The command with its integral part moved back into the barrier rows.

        Each row r that the command leaves, a_r . v > b_r, is restored by
        the smallest change along a_r (cyclic projections onto the violated
        half-spaces, then the box again; a few passes, since u itself meets
        every row and lies in the box, the projection of the integral part
        toward u always finds a point that does). The rows are linear in the
        command, so this is exact for each row in turn; after the passes,
        any row still left is met by falling back toward u along the
        segment command -> u, on which every row is met at u.
        """
        flat_u = u.reshape(-1)
        v = command.reshape(-1).copy()
        excess = A @ v - upper
        if not (excess > 0.0).any():
            return command
        norms = (A * A).sum(axis=1)
        for _ in range(3):
            for r in np.flatnonzero(excess > 0.0):
                if norms[r] > 0.0:
                    v -= (excess[r] / norms[r]) * A[r]
                    excess = A @ v - upper
            np.minimum(np.maximum(v, -self._command_limit), self._command_limit, out=v)
            excess = A @ v - upper
            if not (excess > 1e-12).any():
                return v.reshape(command.shape)
        # Fall back along the segment toward u (u meets every row).
        slack_u = upper - A @ flat_u
        step = A @ (v - flat_u)
        with np.errstate(divide="ignore", invalid="ignore"):
            limits = np.where(step > 0.0, np.maximum(slack_u, 0.0) / step, np.inf)
        t = min(1.0, float(limits.min()))
        return (flat_u + t * (v - flat_u)).reshape(command.shape)
