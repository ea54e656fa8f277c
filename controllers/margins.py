"""The budget behind the physics realization's safety margins.

The kinematic barriers protect the payload polygon of the hardpoints. On the
plant three things reach beyond it:

1. The booms are cylinders of radius r_b around the polygon's edges.
2. A vehicle's rotor ducts reach rho = arm length + rotor radius from its
   body axis, their top rim z_r above the hardpoint (the ball-joint pivot).
   Tilted by theta, a rim point is rho cos(theta) + z_r sin(theta) from the
   pivot's vertical; over every tilt that is at most sqrt(rho^2 + z_r^2),
   the footprint bound.
3. The vehicles lag their velocity reference; whatever is left of a margin
   after 1 and 2 is the allowance for that tracking error.

``[safety]`` puts obstacle_margin on every obstacle radius in the polygon
row and gives each hardpoint a disc row of radius R_o + obstacle_margin +
vehicle_radius. :func:`margin_budget` splits those two numbers into the
bounds above and the tracking allowance each leaves. A run kept its budget
when its payload clearance stayed >= r_b (no boom can touch) and its
hardpoint clearance >= the footprint bound (no rotor rim can touch): a
geometric certificate, independent of the contact detection.

A first-order velocity loop of gain k_v lags a reference step of u_max by
u_max / k_v (0.083 m at the defaults): that matches the polygon's allowance
of the defaults (0.085 m), but on the vehicle rows it would need
vehicle_radius 0.127 m, which deadlocks the paper's scenario in front of the
O2-O3 gap (measured, README); the vehicle rows' allowance is the 0.04 m the
gap leaves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def footprint_bound(footprint_radius: float, rotor_height: float) -> float:
    """sqrt(rho^2 + z_r^2): the largest horizontal reach of a rotor rim from
    the hardpoint's vertical over every tilt [m]."""
    return math.hypot(footprint_radius, rotor_height)


@dataclass(frozen=True)
class MarginBudget:
    """How ``[safety]``'s margins are spent [m].

    Attributes:
        boom_radius: r_b.
        footprint: :func:`footprint_bound`.
        polygon_tracking: obstacle_margin - r_b, left for tracking error on
            the polygon row.
        vehicle_tracking: obstacle_margin + vehicle_radius - footprint, left
            for tracking error on the vehicle rows.
    """

    boom_radius: float
    footprint: float
    polygon_tracking: float
    vehicle_tracking: float

    def kept(self, payload_clearance: float, hardpoint_clearance: float) -> bool:
        """Whether a run's smallest payload and hardpoint clearances [m] stayed
        inside the bounds: no boom and no rotor rim can have touched."""
        return payload_clearance >= self.boom_radius and hardpoint_clearance >= self.footprint


def margin_budget(obstacle_margin: float, vehicle_radius: float, boom_radius: float,
                  footprint_radius: float, rotor_height: float) -> MarginBudget:
    """The budget of the module docstring for the given margins and vehicle."""
    footprint = footprint_bound(footprint_radius, rotor_height)
    return MarginBudget(boom_radius=boom_radius, footprint=footprint,
                        polygon_tracking=obstacle_margin - boom_radius,
                        vehicle_tracking=obstacle_margin + vehicle_radius - footprint)
