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

:class:`VelocityIntegral` adds z to the velocity reference sent to the
flight controller, v_ref = u + z, with

    z_k+1 = clip(z_k + k_I T (u_k - v_k+1), -z_max, z_max)

per vehicle and axis: u_k is the input held over the last control period
T, v_k+1 the velocity measured at its end (the hardpoint's, in xy). In
steady state v = u. The clamp is the anti-windup (the state stops growing
at the limit); size it above the largest steady force / (m_ff k_v).
"""

from __future__ import annotations

import numpy as np


class VelocityIntegral:
    """Clamped integral of u - v, one per vehicle and horizontal axis.

    Args:
        gain: k_I [1/s]; 0 disables (z stays 0).
        limit: z_max [m/s], per component.
        period: Control period T [s].
        n_vehicles: N.
    """

    def __init__(self, gain: float, limit: float, period: float, n_vehicles: int = 4) -> None:
        if gain < 0 or limit < 0 or period <= 0:
            raise ValueError(f"VelocityIntegral: need gain >= 0, limit >= 0, period > 0; got "
                             f"gain={gain!r}, limit={limit!r}, period={period!r}")
        self._step = gain * period
        self._limit = limit
        self.value = np.zeros((n_vehicles, 2))
        """z, shape (N, 2) [m/s]."""

    def update(self, u_held: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Integrate one control period and return the new z (N, 2) [m/s].

        Args:
            u_held: The input applied over the period that just ended, (N, 2) [m/s].
            velocity: Measured horizontal velocity at its end, (N, 2) [m/s].
        """
        if self._step:
            z = self.value + self._step * (u_held - velocity)
            np.clip(z, -self._limit, self._limit, out=z)
            self.value = z
        return self.value
