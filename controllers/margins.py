"""Safety margins of the physics realization, from stated bounds.

The kinematic barriers protect the payload polygon of the hardpoints. On the
plant three things stick out beyond it, each with a bound:

1. The booms are cylinders of radius r_b around the polygon's edges.
2. A vehicle's rotor ducts reach rho = arm length + rotor radius from its
   body axis, in a plane z_r above the hardpoint (the ball-joint pivot).
   Tilted by theta, a rim point is rho cos(theta) + z_r sin(theta) from the
   pivot's vertical, whose largest value over every tilt is
   sqrt(rho^2 + z_r^2): the footprint bound, whatever the tilt limit.
3. The vehicles lag their velocity reference. The flight law's xy loop is
   first order with gain k_v (controllers/flight.py), so a reference that
   jumps by up to u_max (the QP's box, eq. (2)) leaves the vehicle at most
   u_max / k_v behind the path the reference describes: the tracking
   allowance.

The polygon barrier (18) therefore needs obstacle_margin = r_b + u_max / k_v,
and each hardpoint's disc barrier a total clearance of
sqrt(rho^2 + z_r^2) + u_max / k_v, i.e. vehicle_radius = that total minus
obstacle_margin (the vehicle rows use R_o + obstacle_margin + vehicle_radius).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SafetyMargins:
    """Margins for ``[safety]`` and the bounds they come from [m].

    Attributes:
        obstacle_margin: Added to every obstacle radius in the polygon row.
        vehicle_radius: Radius of the disc around each hardpoint beyond
            ``obstacle_margin``.
        footprint: sqrt(rho^2 + z_r^2), the rotor rims' reach at any tilt.
        tracking: u_max / k_v, the velocity loop's largest lag.
        boom_radius: r_b.
    """

    obstacle_margin: float
    vehicle_radius: float
    footprint: float
    tracking: float
    boom_radius: float


def derived_margins(footprint_radius: float, rotor_height: float, boom_radius: float,
                    u_max: float, velocity_gain: float) -> SafetyMargins:
    """The margins of the module docstring.

    Args:
        footprint_radius: rho, arm length + rotor radius [m].
        rotor_height: z_r, height of the rotor ducts' top rim above the
            hardpoint [m].
        boom_radius: r_b [m].
        u_max: the QP's input bound [m/s].
        velocity_gain: k_v of the xy velocity loop [1/s].
    """
    footprint = math.hypot(footprint_radius, rotor_height)
    tracking = u_max / velocity_gain
    margin = boom_radius + tracking
    return SafetyMargins(obstacle_margin=margin, vehicle_radius=footprint + tracking - margin,
                         footprint=footprint, tracking=tracking, boom_radius=boom_radius)
