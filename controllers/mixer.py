"""Control allocation: rotor thrusts <-> body wrench, vectorized over vehicles.

Conventions (shared with ``models/quadrotor/quadrotor.xml``): body frame x
forward, y left, z up. Rotor k sits at (x_k, y_k) in the rotor plane and
pushes with thrust T_k >= 0 [N] along body +z, so it contributes

    total thrust  T_k
    tau_x =  y_k T_k,   tau_y = -x_k T_k          (r_k x T_k e_z)
    tau_z = -s_k c T_k                            (reaction torque)

where s_k = +1 for a counter-clockwise rotor seen from above and c is the
yaw moment coefficient [N m / N]. The wrench is [T, tau_x, tau_y, tau_z]
[N, N m, N m, N m]; the allocation matrix B maps thrusts to wrench, w = B T.

Saturation. A request whose exact allocation B^-1 w leaves [0, T_max] on
some rotor is re-allocated in the manner of PX4's multicopter mixer without
"airmode": yaw is given up first; between roll/pitch and collective, attitude
wins at the top and thrust at the bottom:

1. the collective share T / 4 is clipped to [0, T_max];
2. the roll/pitch part is scaled by the largest s in [0, 1] that fits
   around it; the collective may be *lowered* to make room at the top
   (attitude beats thrust near full throttle) but is never raised at the
   bottom, so a saturated tilt manoeuvre does not make the vehicle climb
   (altitude differences fold the boom ring out of plane);
3. the largest fraction in [0, 1] of the yaw request that still fits is kept.

Each step moves along one column of B^-1, so it changes only the wrench
component it names and keeps the direction of (tau_x, tau_y). Requests that
are feasible are returned exactly as B^-1 w (bit for bit), whatever the
other vehicles in the batch request.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from controllers.vehicle import QuadrotorParams

_BALANCE_TOLERANCE = 1e-9
"""Largest |sum x_k|, |sum y_k| [m] for a balanced rotor layout."""

_TINY_THRUST = 1e-12
"""Denominator floor in the saturation ratios [N]."""


class MixerOutput(NamedTuple):
    """Rotor commands for N vehicles.

    Attributes:
        thrusts: Rotor thrusts in [0, rotor_max_thrust], shape (N, 4) [N].
        clipped: True where the exact allocation B^-1 w of the request lay
            outside [0, rotor_max_thrust], shape (N, 4). The runner counts
            these for the saturation fraction.
    """

    thrusts: np.ndarray
    clipped: np.ndarray

    @property
    def saturated(self) -> np.ndarray:
        """True for a vehicle whose wrench was not delivered exactly, (N,)."""
        return self.clipped.any(axis=1)


class Mixer:
    """Allocation matrix of one rotor layout and its inverse, with saturation.

    Args:
        rotor_positions: Rotor centres (x_k, y_k) in the body frame,
            shape (4, 2) [m].
        spin_directions: s_k, +1 counter-clockwise seen from above, -1
            clockwise, shape (4,).
        yaw_moment_coefficient: c, reaction torque per unit thrust [N m / N].
        rotor_max_thrust: Upper thrust limit of every rotor [N].

    Raises:
        ValueError: for a layout that is not 4 rotors, spins not +-1, a
            singular B, or an unbalanced layout (centroid off the origin or
            spins not summing to 0; the saturation handling relies on
            B^-1 e_T = [1, 1, 1, 1] / 4).
    """

    def __init__(
        self,
        rotor_positions: np.ndarray,
        spin_directions: np.ndarray,
        yaw_moment_coefficient: float,
        rotor_max_thrust: float,
    ) -> None:
        positions = np.asarray(rotor_positions, dtype=float)
        spins = np.asarray(spin_directions, dtype=float)
        if positions.shape != (4, 2):
            raise ValueError(f"Mixer: rotor_positions must have shape (4, 2), got {positions.shape}")
        if spins.shape != (4,) or not np.all(np.abs(spins) == 1.0):
            raise ValueError(f"Mixer: spin_directions must be four values of +1 or -1, got {spins}")
        if not yaw_moment_coefficient > 0:
            raise ValueError(
                f"Mixer: yaw_moment_coefficient must be positive, got {yaw_moment_coefficient!r}")
        if not rotor_max_thrust > 0:
            raise ValueError(f"Mixer: rotor_max_thrust must be positive, got {rotor_max_thrust!r}")
        centroid = positions.sum(axis=0)
        if np.any(np.abs(centroid) > _BALANCE_TOLERANCE) or spins.sum() != 0.0:
            raise ValueError(
                "Mixer: rotor layout must be balanced (sum of rotor positions 0, spins summing "
                f"to 0), got position sum {centroid.tolist()} and spins {spins.tolist()}")

        B = np.empty((4, 4))
        B[0] = 1.0
        B[1] = positions[:, 1]
        B[2] = -positions[:, 0]
        B[3] = -spins * yaw_moment_coefficient
        if np.linalg.cond(B) > 1e8:
            raise ValueError(f"Mixer: allocation matrix is singular for rotor_positions {positions}")

        self.allocation = B
        """B, thrusts [N] -> wrench [N, N m], shape (4, 4)."""
        self.allocation_inverse = np.linalg.inv(B)
        """B^-1, wrench -> thrusts, shape (4, 4)."""
        self.rotor_max_thrust = float(rotor_max_thrust)
        # Columns of B^-1 as rows, so that column j times w_j is a (N, 4) broadcast.
        self._columns = np.ascontiguousarray(self.allocation_inverse.T)

    @classmethod
    def from_params(cls, params: QuadrotorParams) -> Mixer:
        """The mixer of a :class:`QuadrotorParams` vehicle."""
        return cls(params.rotor_positions, np.array(params.spin_directions),
                   params.yaw_moment_coefficient, params.rotor_max_thrust)

    def wrench(self, thrusts: np.ndarray) -> np.ndarray:
        """w = B T: rotor thrusts (N, 4) [N] -> wrench (N, 4) [N, N m, N m, N m]."""
        return np.einsum("ij,kj->ik", thrusts, self.allocation)

    def thrusts(self, wrench: np.ndarray) -> MixerOutput:
        """Rotor thrusts for a requested wrench, with priority saturation.

        Args:
            wrench: [T, tau_x, tau_y, tau_z] per vehicle, shape (N, 4)
                [N, N m, N m, N m].

        Returns:
            Thrusts within [0, rotor_max_thrust] and the clip flags; see the
            module docstring for the saturation order.
        """
        exact = np.einsum("ij,kj->ik", wrench, self.allocation_inverse)
        clipped = (exact < 0.0) | (exact > self.rotor_max_thrust)
        if not np.count_nonzero(clipped):
            return MixerOutput(exact, clipped)
        return MixerOutput(self.saturate(exact, clipped, wrench), clipped)

    def saturate(self, exact: np.ndarray, clipped: np.ndarray,
                 wrench: np.ndarray) -> np.ndarray:
        """The priority re-allocation of :meth:`thrusts` for given exact thrusts.

        For callers that computed B^-1 w themselves (the flight controller's
        fast kernel folds B^-1 into its own tables).

        Args:
            exact: B^-1 w, shape (N, 4) [N].
            clipped: Rotors of ``exact`` outside [0, rotor_max_thrust], (N, 4).
            wrench: The requested w, shape (N, 4) [N, N m, N m, N m].

        Returns:
            New (N, 4) thrusts [N]: ``exact`` on rows without a clipped rotor,
            the saturated allocation (module docstring) on the others.
        """
        t_max = self.rotor_max_thrust
        col = self._columns
        # B^-1 e_T = 1/4 (balanced layout); the other columns sum to zero.
        share = np.minimum(np.maximum(0.25 * wrench[:, 0:1], 0.0), t_max)
        roll_pitch = wrench[:, 1:2] * col[1] + wrench[:, 2:3] * col[2]
        yaw = wrench[:, 3:4] * col[3]
        up = roll_pitch.max(axis=1, keepdims=True)
        down = -roll_pitch.min(axis=1, keepdims=True)
        # share + s rp must fit in [0, T_max] with share only lowered:
        # s down <= share and s (up + down) <= T_max.
        scale = np.minimum(np.minimum(share / np.maximum(down, _TINY_THRUST),
                                      t_max / np.maximum(up + down, _TINY_THRUST)), 1.0)
        share = np.minimum(share, t_max - scale * up)
        base = share + scale * roll_pitch
        # Yaw fraction each rotor allows: headroom in the direction yaw pushes it.
        room = np.where(yaw > 0.0, t_max - base, base) / np.maximum(np.abs(yaw), _TINY_THRUST)
        fraction = np.minimum(np.maximum(room.min(axis=1, keepdims=True), 0.0), 1.0)
        saturated = np.minimum(np.maximum(base + fraction * yaw, 0.0), t_max)
        return np.where(clipped.any(axis=1, keepdims=True), saturated, exact)
