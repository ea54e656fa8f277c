"""Closest points between the payload polygon and the box and polygon
obstacles, for the figures and the video (the logs carry the disc
obstacles' lambda*-points only)."""

from __future__ import annotations

import numpy as np

from controllers.convex import ring_contact
from mjsim.scenario import Scenario


def polygon_closest_points(p: np.ndarray, scenario: Scenario) -> tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """Per sample and box/polygon obstacle: the lambda*-point, the nearest point
    of the obstacle, and the signed distance between them.

    On parallel edges the contact is a segment; its first end is returned.

    Args:
        p: UAV positions, (N, 4, 2) or (4, 2) [m].
        scenario: Its ``polygon_obstacles`` (P of them) are used.

    Returns:
        (lam (N, P, 2) [m], surface (N, P, 2) [m], h (N, P) [m]); N is
        dropped when ``p`` is (4, 2).
    """
    p = np.asarray(p, dtype=float)
    single = p.ndim == 2
    rings = p.reshape(-1, 4, 2)
    count = len(scenario.polygon_obstacles)
    lam = np.zeros((rings.shape[0], count, 2))
    surface = np.zeros_like(lam)
    h = np.zeros((rings.shape[0], count))
    convex = [o.convex for o in scenario.polygon_obstacles]
    for i, ring in enumerate(rings):
        for m, obstacle in enumerate(convex):
            contact = ring_contact(ring, obstacle)
            first = contact.witnesses[0]
            lam[i, m], surface[i, m], h[i, m] = first.point, first.obstacle_point, contact.distance
    if single:
        return lam[0], surface[0], h[0]
    return lam, surface, h
