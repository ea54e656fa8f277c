"""Nominal physical parameters of one quadrotor, as the controllers assume them.

The MJCF model in ``models/quadrotor/quadrotor.xml`` is the plant; these are
the numbers the flight controller and mixer are designed with. Model assembly
reads the compiled model back and refuses to run if the two disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81
"""Gravitational acceleration [m/s^2], matching MuJoCo's default ``gravity``."""


@dataclass(frozen=True)
class QuadrotorParams:
    """One compact X-configuration quadrotor of the 1.0 kg class (3.5-inch ducted rotors).

    Attributes:
        mass: Vehicle mass without payload [kg].
        inertia: Principal moments of inertia (Ixx, Iyy, Izz) [kg m^2].
        arm_length: Distance from the body centre to each rotor axis [m].
        rotor_max_thrust: Thrust of one rotor at full throttle [N].
        yaw_moment_coefficient: Reaction torque per unit thrust [N m / N].
        spin_directions: +1 for a counter-clockwise rotor (seen from above),
            -1 for clockwise, for rotors 0..3 at azimuths 45, 135, 225, 315 deg.
        rotor_radius: Radius of the rotor (duct) collision disc [m], used for
            the vehicle footprint.
        hardpoint_offset: Depth of the payload hardpoint below the body
            centre [m]; the boom ball joint sits there.
        rotor_top_height: Height of the rotor ducts' top rim above the
            hardpoint [m] (rotor plane 0.015 m above the centre, ducts 0.02 m
            tall), for the footprint bound of controllers/margins.py.
    """

    mass: float = 1.0
    inertia: tuple[float, float, float] = (0.002, 0.002, 0.0025)  # models/quadrotor/README.md
    arm_length: float = 0.075
    rotor_max_thrust: float = 10.5
    yaw_moment_coefficient: float = 0.012
    spin_directions: tuple[int, int, int, int] = (1, -1, 1, -1)
    rotor_radius: float = 0.045
    hardpoint_offset: float = 0.05
    rotor_top_height: float = 0.075

    @property
    def rotor_positions(self) -> np.ndarray:
        """Rotor centres in the body frame, shape (4, 2) [m]."""
        azimuth = np.deg2rad([45.0, 135.0, 225.0, 315.0])
        return self.arm_length * np.stack([np.cos(azimuth), np.sin(azimuth)], axis=1)

    @property
    def footprint_radius(self) -> float:
        """Radius of the disc that contains the rotor tips [m]."""
        return self.arm_length + self.rotor_radius

    @property
    def max_total_thrust(self) -> float:
        """Sum of the four rotors' maximum thrust [N]."""
        return 4.0 * self.rotor_max_thrust
