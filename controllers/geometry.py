"""Planar geometry of the four-UAV ring: edges, convexity, lambda*-points.

All functions take positions as a (4, 2) array of UAVs 1..4 in ring order [m].
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
"""Ring edges (1,2), (2,3), (3,4), (4,1) as zero-based index pairs, shape (4, 2)."""


class LambdaPoints(NamedTuple):
    """Closest points of the polygon boundary to each obstacle centre (Def. 3).

    Attributes:
        weights: lambda*_m, convex weights over the four UAVs, shape (M, 4);
            two non-zero entries on an edge, one at a vertex.
        points: p_lambda*_m = sum_k lambda_k p_k, shape (M, 2) [m].
        distances: |p_lambda*_m - p_o_m|, shape (M,) [m].
    """

    weights: np.ndarray
    points: np.ndarray
    distances: np.ndarray


def edge_lengths(p: np.ndarray) -> np.ndarray:
    """|p_i - p_j| for the ring edges, shape (4,) [m]. Works on (..., 4, D)."""
    return np.linalg.norm(p[..., EDGES[:, 0], :] - p[..., EDGES[:, 1], :], axis=-1)


def is_convex_ring(p: np.ndarray) -> bool:
    """True when 1-2-3-4 is a strictly convex quadrilateral, either orientation."""
    e = np.roll(p, -1, axis=0) - p
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def point_in_convex_polygon(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Whether points q (M, 2) lie strictly inside the convex ring p, shape (M,)."""
    q = np.atleast_2d(q)
    e = np.roll(p, -1, axis=0) - p  # (4, 2)
    r = q[:, None, :] - p[None, :, :]  # (M, 4, 2)
    cross = e[None, :, 0] * r[..., 1] - e[None, :, 1] * r[..., 0]
    return np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)


def lambda_points(p: np.ndarray, centers: np.ndarray) -> LambdaPoints:
    """lambda*_m for every obstacle: the polygon-boundary point closest to its centre.

    Each edge (i, j) is the segment p_i + t (p_j - p_i), t in [0, 1]; the
    closest point is the clamped projection, and lambda* puts weight 1 - t on
    UAV i and t on UAV j (Lemma 3, Definition 3). Ties go to the first edge.

    Args:
        p: UAV positions, shape (4, 2) [m].
        centers: Obstacle centres, shape (M, 2) [m].
    """
    a = p[EDGES[:, 0]]
    ab = p[EDGES[:, 1]] - a
    return _closest_boundary_points(a, ab, (ab * ab).sum(axis=1), centers)


def _closest_boundary_points(a: np.ndarray, ab: np.ndarray, ab2: np.ndarray,
                             centers: np.ndarray) -> LambdaPoints:
    """Core of :func:`lambda_points` for edges a + t ab with |ab|^2 = ab2, (4,)."""
    ac = centers[:, None, :] - a[None, :, :]  # (M, 4, 2)
    t = np.clip((ac * ab).sum(axis=2) / ab2, 0.0, 1.0)  # (M, 4)
    offset = t[..., None] * ab - ac  # closest point minus centre, (M, 4, 2)
    dist2 = (offset * offset).sum(axis=2)
    best = dist2.argmin(axis=1)
    rows = np.arange(centers.shape[0])
    t_best = t[rows, best]
    weights = np.zeros((centers.shape[0], 4))
    weights[rows, EDGES[best, 0]] = 1.0 - t_best
    weights[rows, EDGES[best, 1]] += t_best
    points = centers + offset[rows, best]
    return LambdaPoints(weights, points, np.sqrt(dist2[rows, best]))


def lambda_points_batch(p: np.ndarray, centers: np.ndarray) -> LambdaPoints:
    """:func:`lambda_points` for every sample of a trajectory at once.

    Args:
        p: (T, 4, 2) [m]. centers: (M, 2) [m].
    Returns:
        weights (T, M, 4), points (T, M, 2), distances (T, M).
    """
    a = p[:, EDGES[:, 0], :]  # (T, 4, 2)
    ab = p[:, EDGES[:, 1], :] - a
    ac = centers[None, :, None, :] - a[:, None, :, :]  # (T, M, 4, 2)
    t = np.clip((ac * ab[:, None]).sum(-1) / (ab * ab).sum(-1)[:, None, :], 0.0, 1.0)
    offset = t[..., None] * ab[:, None] - ac  # closest point minus centre
    dist2 = (offset * offset).sum(-1)  # (T, M, 4)
    best = dist2.argmin(axis=2)  # (T, M)
    tt, mm = np.meshgrid(np.arange(p.shape[0]), np.arange(centers.shape[0]), indexing="ij")
    t_best = t[tt, mm, best]
    weights = np.zeros((p.shape[0], centers.shape[0], 4))
    weights[tt, mm, EDGES[best, 0]] = 1.0 - t_best
    weights[tt, mm, EDGES[best, 1]] += t_best
    points = centers[None] + offset[tt, mm, best]
    return LambdaPoints(weights, points, np.sqrt(dist2[tt, mm, best]))


def signed_distance_to_polygon(p: np.ndarray, centers: np.ndarray) -> np.ndarray | float:
    """Distance from each centre to the filled polygon, negative inside [m].

    Outside, this is the distance to the boundary; inside, minus it. The
    obstacle clearance metric is this value minus the obstacle radius.
    """
    centers_2d = np.atleast_2d(np.asarray(centers, dtype=float))
    boundary = lambda_points(p, centers_2d).distances
    signed = np.where(point_in_convex_polygon(p, centers_2d), -boundary, boundary)
    return float(signed[0]) if np.ndim(centers) == 1 else signed
