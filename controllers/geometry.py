"""Planar geometry of the four-UAV ring: edges, convexity, lambda*-points.

All functions take positions as a (4, 2) array of UAVs 1..4 in ring order [m].
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit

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
    batch = lambda_points_batch(p[None], np.asarray(centers, dtype=float).reshape(-1, 2))
    return LambdaPoints(batch.weights[0], batch.points[0], batch.distances[0])


def _closest_on_edges(p: np.ndarray, centers: np.ndarray):
    """Clamped projection of every centre on every edge of every sample.

    Args:
        p: (T, 4, 2) [m]. centers: (M, 2) [m].
    Returns:
        t (T, M, 4) edge parameters in [0, 1], offset (T, M, 4, 2) closest
        point minus centre [m], ab (T, 4, 2) edge vectors, ac (T, M, 4, 2)
        centre minus edge start [m].
    """
    a = p[:, EDGES[:, 0], :]  # (T, 4, 2)
    ab = p[:, EDGES[:, 1], :] - a
    ac = centers[None, :, None, :] - a[:, None, :, :]  # (T, M, 4, 2)
    t = np.clip((ac * ab[:, None]).sum(-1) / (ab * ab).sum(-1)[:, None, :], 0.0, 1.0)
    offset = t[..., None] * ab[:, None] - ac
    return t, offset, ab, ac


def lambda_points_batch(p: np.ndarray, centers: np.ndarray) -> LambdaPoints:
    """:func:`lambda_points` for every sample of a trajectory at once.

    Args:
        p: (T, 4, 2) [m]. centers: (M, 2) [m].
    Returns:
        weights (T, M, 4), points (T, M, 2), distances (T, M).
    """
    t, offset, _, _ = _closest_on_edges(p, centers)
    dist2 = (offset * offset).sum(-1)  # (T, M, 4)
    best = dist2.argmin(axis=2)  # (T, M)
    tt, mm = np.meshgrid(np.arange(p.shape[0]), np.arange(centers.shape[0]), indexing="ij")
    t_best = t[tt, mm, best]
    weights = np.zeros((p.shape[0], centers.shape[0], 4))
    weights[tt, mm, EDGES[best, 0]] = 1.0 - t_best
    weights[tt, mm, EDGES[best, 1]] += t_best
    points = centers[None] + offset[tt, mm, best]
    return LambdaPoints(weights, points, np.sqrt(dist2[tt, mm, best]))


def signed_distances(p: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Signed distance from each centre to the filled polygon at every sample.

    Outside, the distance to the boundary; inside, minus it. The obstacle
    clearance is this value minus the obstacle radius.

    Args:
        p: (T, 4, 2) [m]. centers: (M, 2) [m].
    Returns:
        (T, M) [m]; negative when the centre lies inside the polygon.
    """
    centers = np.asarray(centers, dtype=float).reshape(-1, 2)
    if _signed_distances_compiled is not None:
        out = np.empty((p.shape[0], centers.shape[0]))
        _signed_distances_compiled(np.ascontiguousarray(p, dtype=float), centers, out)
        return out
    _, offset, ab, ac = _closest_on_edges(p, centers)
    boundary = np.sqrt((offset * offset).sum(-1)).min(axis=2)  # (T, M)
    cross = ab[:, None, :, 0] * ac[..., 1] - ab[:, None, :, 1] * ac[..., 0]  # (T, M, 4)
    inside = np.all(cross > 0, axis=2) | np.all(cross < 0, axis=2)
    return np.where(inside, -boundary, boundary)


def _signed_distances_loop(p: np.ndarray, centers: np.ndarray, out: np.ndarray) -> None:
    """:func:`signed_distances`' numpy expressions one scalar at a time, into
    ``out`` (T, M): the same IEEE operations (each length-2 sum is one
    addition, clip and min as numpy's, NaN propagated), so the same floats;
    compiled by numba when installed (the metrics run it on every physics
    step of a run)."""
    for k in range(p.shape[0]):
        for m in range(centers.shape[0]):
            cx, cy = centers[m, 0], centers[m, 1]
            boundary = 0.0
            positive = negative = True
            for r in range(4):
                i, j = r, (r + 1) % 4  # EDGES
                ax, ay = p[k, i, 0], p[k, i, 1]
                abx, aby = p[k, j, 0] - ax, p[k, j, 1] - ay
                acx, acy = cx - ax, cy - ay
                t = (acx * abx + acy * aby) / (abx * abx + aby * aby)
                t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)  # noqa: FURB136 (np.clip, NaN kept)
                ox, oy = t * abx - acx, t * aby - acy
                d = math.sqrt(ox * ox + oy * oy)
                if r == 0 or (not math.isnan(boundary)
                               and (math.isnan(d) or d < boundary)):  # np.min: NaN stays
                    boundary = d
                cross = abx * acy - aby * acx
                positive = positive and cross > 0.0
                negative = negative and cross < 0.0
            out[k, m] = -boundary if positive or negative else boundary


_signed_distances_compiled = jit(_signed_distances_loop) if COMPILED_AVAILABLE else None


def signed_distance_to_polygon(p: np.ndarray, centers: np.ndarray) -> np.ndarray | float:
    """:func:`signed_distances` at one state p (4, 2): (M,) for centres
    (M, 2), a float for one centre (2,) [m]."""
    centers_2d = np.atleast_2d(np.asarray(centers, dtype=float))
    signed = signed_distances(p[None], centers_2d)[0]
    return float(signed[0]) if np.ndim(centers) == 1 else signed


def closest_boundary_point(edges: list[tuple[float, float, float, float, float]],
                           ox: float, oy: float) -> tuple[float, int, float, float, float]:
    """The lambda*-point of one obstacle centre, in Python floats.

    The same clamped projection as :func:`lambda_points` (ties to the first
    edge), written one scalar at a time for the QP's per-step assembly: for
    four points a float operation costs ~50 ns and a numpy call ~1-2 us.

    Args:
        edges: per ring edge (x_i, y_i, dx, dy, |p_ij|^2) with (dx, dy) =
            p_i - p_j, in :data:`EDGES` order [m, m^2].
        ox, oy: the obstacle centre [m].
    Returns:
        (squared distance [m^2], edge index, t, x, y): the point is
        p_i + t (p_j - p_i), t in [0, 1]; a NaN input gives an infinite
        distance and the first vertex.
    """
    best, best_r, best_t, best_x, best_y = math.inf, 0, 0.0, edges[0][0], edges[0][1]
    for r, (xi, yi, ex, ey, n2) in enumerate(edges):
        t = ((ox - xi) * ex + (oy - yi) * ey) / -n2
        t = 0.0 if t < 0.0 else (min(t, 1.0))
        px, py = xi - t * ex, yi - t * ey
        dist2 = (px - ox) * (px - ox) + (py - oy) * (py - oy)
        if dist2 < best:
            best, best_r, best_t, best_x, best_y = dist2, r, t, px, py
    return best, best_r, best_t, best_x, best_y


def shape_barrier(d13, delta_min: float, delta_max: float):
    """h_s of eq. (6): (|p_13| - delta_min)(delta_max - |p_13|) [m^2].

    ``d13`` is |p_13| [m], a float or an array of any shape."""
    return (d13 - delta_min) * (delta_max - d13)


def project_edges(p: np.ndarray, d: float, iterations: int = 2) -> np.ndarray:
    """Nearest (to first order) positions with all four edge lengths d.

    Gauss-Newton on c(p) = |p_i - p_j| - d with the minimum-norm step
    dp = -J^T (J J^T)^-1 c; it converges quadratically, so from a drift of
    1e-5 m one iteration leaves ~1e-10 m. Holding u for a period dt stretches
    an edge by |(u_i - u_j) perpendicular|^2 dt^2 / (2 d) even when eq. (4)
    holds exactly; the runners use this to put the ring back on the
    edge-length manifold.

    Written in scalar floats (the runners call it once per control step, and
    at this size a numpy call costs more than the arithmetic), compiled by
    numba when it is installed (:func:`_project`): row r of J
    is the edge r = (r, r + 1) with unit vector n_r = unit(p_r - p_(r+1)),
    +n_r on UAV r and -n_r on UAV r + 1 (indices mod 4), so
    J J^T = 2 I - C, C_(r, r+1) = C_(r+1, r) = <n_r, n_(r+1)> (cyclic), and
    J^T lam moves UAV v by n_v lam_v - n_(v-1) lam_(v-1). The 4 x 4 system
    is solved by Gaussian elimination without pivoting (J J^T is symmetric
    positive definite for a non-degenerate ring; diagonal 2), unrolled
    over its zero pattern.

    Args:
        p: (4, 2) [m]. d: edge length [m]. iterations: Gauss-Newton steps.
    Returns:
        Projected positions, (4, 2) [m]; all NaN for a degenerate ring (a
        zero-length edge, or an exactly zero pivot of J J^T), as for a
        non-finite input.
    """
    x0, y0, x1, y1, x2, y2, x3, y3 = (_project_compiled if _project_compiled is not None
                                      else _project)(*p.ravel().tolist(), d, iterations)
    return np.array([[x0, y0], [x1, y1], [x2, y2], [x3, y3]])


_DEGENERATE = (math.nan,) * 8
"""What :func:`_project` returns for a degenerate ring (every coordinate NaN)."""


def _project(x0: float, y0: float, x1: float, y1: float, x2: float, y2: float, x3: float,
             y3: float, d: float, iterations: int) -> tuple[float, ...]:
    """:func:`project_edges` on the UAVs' coordinates [m]: the projected ones,
    (x0, y0, ..., y3), or :data:`_DEGENERATE` where a divisor is exactly 0
    (a zero-length edge, or a zero pivot of J J^T). Scalar code, compiled
    by numba when installed (the same IEEE operations: bit for bit)."""
    for _ in range(iterations):
        # Edges r = (r, r + 1): unit vectors n_r and residuals c_r = |p_r,r+1| - d.
        ex, ey = x0 - x1, y0 - y1
        n = math.sqrt(ex * ex + ey * ey)
        if n == 0.0:
            return _DEGENERATE
        ax0, ay0, c0 = ex / n, ey / n, n - d
        ex, ey = x1 - x2, y1 - y2
        n = math.sqrt(ex * ex + ey * ey)
        if n == 0.0:
            return _DEGENERATE
        ax1, ay1, c1 = ex / n, ey / n, n - d
        ex, ey = x2 - x3, y2 - y3
        n = math.sqrt(ex * ex + ey * ey)
        if n == 0.0:
            return _DEGENERATE
        ax2, ay2, c2 = ex / n, ey / n, n - d
        ex, ey = x3 - x0, y3 - y0
        n = math.sqrt(ex * ex + ey * ey)
        if n == 0.0:
            return _DEGENERATE
        ax3, ay3, c3 = ex / n, ey / n, n - d
        # J J^T = [[2, m01, 0, m30], [m01, 2, m12, 0], [0, m12, 2, m23], [m30, 0, m23, 2]].
        m01 = -(ax0 * ax1 + ay0 * ay1)
        m12 = -(ax1 * ax2 + ay1 * ay2)
        m23 = -(ax2 * ax3 + ay2 * ay3)
        m30 = -(ax3 * ax0 + ay3 * ay0)
        # Elimination of column 0 (rows 1 and 3; row 2 has a zero there).
        f1, f3 = 0.5 * m01, 0.5 * m30
        a11, a13, b1 = 2.0 - f1 * m01, -f1 * m30, c1 - f1 * c0
        a31, a33, b3 = -f3 * m01, 2.0 - f3 * m30, c3 - f3 * c0
        if a11 == 0.0:
            return _DEGENERATE
        # Column 1 (rows 2 and 3).
        f2, g3 = m12 / a11, a31 / a11
        a22, a23, b2 = 2.0 - f2 * m12, m23 - f2 * a13, c2 - f2 * b1
        a32, a33, b3 = m23 - g3 * m12, a33 - g3 * a13, b3 - g3 * b1
        # Column 2 (row 3), then back substitution: lam = (J J^T)^-1 c.
        if a22 == 0.0:
            return _DEGENERATE
        h3 = a32 / a22
        a33, b3 = a33 - h3 * a23, b3 - h3 * b2
        if a33 == 0.0:
            return _DEGENERATE
        l3 = b3 / a33
        l2 = (b2 - a23 * l3) / a22
        l1 = (b1 - m12 * l2 - a13 * l3) / a11
        l0 = (c0 - m01 * l1 - m30 * l3) * 0.5
        # p -= J^T lam: UAV v moves by n_v lam_v - n_(v-1) lam_(v-1).
        x0 -= ax0 * l0 - ax3 * l3
        y0 -= ay0 * l0 - ay3 * l3
        x1 -= ax1 * l1 - ax0 * l0
        y1 -= ay1 * l1 - ay0 * l0
        x2 -= ax2 * l2 - ax1 * l1
        y2 -= ay2 * l2 - ay1 * l1
        x3 -= ax3 * l3 - ax2 * l2
        y3 -= ay3 * l3 - ay2 * l2
    return x0, y0, x1, y1, x2, y2, x3, y3


_project_compiled = jit(_project) if COMPILED_AVAILABLE else None
