"""controllers.geometry against brute force: dense boundary sampling and a ray-cast test.

Nothing here reuses the module's projection formula: the reference closest
point is the nearest of SAMPLES points laid along each edge, and "inside" is
decided by an even-odd ray cast written below.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers import geometry
from controllers.geometry import (
    EDGES,
    edge_lengths,
    is_convex_ring,
    lambda_points,
    point_in_convex_polygon,
    signed_distance_to_polygon,
)

SAMPLES = 20_001  # points per edge, both end points included
PAPER_SQUARE = np.array([[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]])
WEIGHT_TOL = 1e-12  # [-] convex weights are formed as 1 - t and t: a few ulps of 1
POINT_TOL = 1e-12  # [m] sum_k lambda_k p_k vs the returned point: rounding at |p| ~ 10 m


# ---------------------------------------------------------------- references


def random_convex_ring(rng: np.random.Generator) -> np.ndarray:
    """Four points on a random ellipse in increasing angle: strictly convex, (4, 2) [m]."""
    gaps = rng.uniform(0.3, 1.0, 4)
    angles = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.cumsum(gaps) / gaps.sum()
    a, b = rng.uniform(0.5, 3.0, 2)
    rot = rng.uniform(0, np.pi)
    c, s = np.cos(rot), np.sin(rot)
    local = np.stack([a * np.cos(angles), b * np.sin(angles)], axis=1)
    ring = local @ np.array([[c, s], [-s, c]]) + rng.uniform(-5, 5, 2)
    return ring if rng.random() < 0.5 else ring[::-1].copy()


def rhombus(side: float, diag13: float, angle: float = 0.0,
            center: tuple[float, float] = (0.0, 0.0), reverse: bool = False) -> np.ndarray:
    """Rhombus 1-2-3-4 of the given side with |p_13| = diag13, (4, 2) [m]."""
    half13 = diag13 / 2
    half24 = np.sqrt(side**2 - half13**2)
    local = np.array([[-half13, 0.0], [0.0, -half24], [half13, 0.0], [0.0, half24]])
    if reverse:
        local = local[::-1]
    c, s = np.cos(angle), np.sin(angle)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)


def sampled_boundary(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Dense samples of the ring's boundary, (4 * SAMPLES, 2) [m], and their spacing bound [m]."""
    t = np.linspace(0.0, 1.0, SAMPLES)[:, None]
    a, b = p[EDGES[:, 0]], p[EDGES[:, 1]]
    pts = np.concatenate([a[e] + t * (b[e] - a[e]) for e in range(4)])
    spacing = float(np.max(np.linalg.norm(b - a, axis=1))) / (SAMPLES - 1)
    return pts, spacing


def brute_distance(p: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the nearest boundary sample, (M,) [m], and that sample, (M, 2) [m]."""
    pts, _ = sampled_boundary(p)
    dist = np.linalg.norm(pts[None, :, :] - centers[:, None, :], axis=2)
    best = dist.argmin(axis=1)
    return dist[np.arange(len(centers)), best], pts[best]


def ray_cast_inside(p: np.ndarray, q: np.ndarray) -> bool:
    """Even-odd rule: a ray from q towards +x crosses the ring an odd number of times."""
    inside = False
    for i in range(4):
        (x1, y1), (x2, y2) = p[i], p[(i + 1) % 4]
        if (y1 > q[1]) != (y2 > q[1]):
            x_cross = x1 + (q[1] - y1) * (x2 - x1) / (y2 - y1)
            if x_cross > q[0]:
                inside = not inside
    return inside


def spacing_tol(p: np.ndarray) -> float:
    """How far the brute-force distance may exceed the exact one [m].

    The true closest point is within half a sample spacing of some sample, so
    the nearest sample is at most spacing / 2 farther (triangle inequality);
    1e-12 covers rounding.
    """
    return sampled_boundary(p)[1] / 2 + 1e-12


# ---------------------------------------------------------------- lambda*-points


def check_lambda_points(p: np.ndarray, centers: np.ndarray) -> None:
    lp = lambda_points(p, centers)
    assert lp.weights.shape == (len(centers), 4)
    # Convex, sparse weights that reproduce the point.
    assert np.all(lp.weights >= 0.0)
    np.testing.assert_allclose(lp.weights.sum(axis=1), 1.0, rtol=0, atol=WEIGHT_TOL)
    assert np.all(np.count_nonzero(lp.weights, axis=1) <= 2)
    np.testing.assert_allclose(lp.weights @ p, lp.points, rtol=0, atol=POINT_TOL)
    np.testing.assert_allclose(np.linalg.norm(lp.points - centers, axis=1), lp.distances,
                               rtol=0, atol=POINT_TOL)
    # Two non-zero weights must sit on a ring edge, never on the diagonal.
    for w in lp.weights:
        nz = tuple(sorted(np.flatnonzero(w)))
        if len(nz) == 2:
            assert nz in {tuple(sorted(e)) for e in EDGES.tolist()}
    # Exact distance <= nearest sample <= exact + spacing / 2.
    brute, _ = brute_distance(p, centers)
    assert np.all(lp.distances <= brute + 1e-12)
    assert np.all(brute - lp.distances <= spacing_tol(p))


def test_lambda_points_random_rings_and_centres() -> None:
    rng = np.random.default_rng(20240601)
    for _ in range(25):
        p = random_convex_ring(rng)
        # Centres inside, near and far from the polygon.
        centers = p.mean(axis=0) + rng.normal(0.0, 3.0, (6, 2))
        check_lambda_points(p, centers)


def test_lambda_points_random_rhombi() -> None:
    rng = np.random.default_rng(7)
    for _ in range(15):
        p = rhombus(2.0, rng.uniform(1.0, 3.87), rng.uniform(0, 2 * np.pi),
                    tuple(rng.uniform(-3, 3, 2)), reverse=bool(rng.random() < 0.5))
        check_lambda_points(p, rng.uniform(-6, 6, (6, 2)))


def test_lambda_point_at_a_vertex() -> None:
    # (5, 7) lies in the normal cone of vertex 4 = (3, 5): both adjacent
    # projections clamp to it, so one weight is 1.
    lp = lambda_points(PAPER_SQUARE, np.array([[5.0, 7.0], [-1.0, 2.0]]))
    np.testing.assert_allclose(lp.points, [[3.0, 5.0], [1.0, 3.0]], atol=POINT_TOL)
    np.testing.assert_allclose(lp.weights, [[0, 0, 0, 1], [0, 1, 0, 0]], atol=WEIGHT_TOL)
    np.testing.assert_allclose(lp.distances, [np.sqrt(8.0), np.sqrt(5.0)], atol=POINT_TOL)
    _, sample = brute_distance(PAPER_SQUARE, np.array([[5.0, 7.0], [-1.0, 2.0]]))
    np.testing.assert_allclose(sample, lp.points, atol=1e-12)  # vertices are samples


def test_lambda_point_inside_an_edge() -> None:
    # (2.5, 7) projects onto edge (4, 1) at (2.5, 5): weight 3/4 on UAV 4, 1/4 on UAV 1.
    # (6, 4.5) projects onto edge (3, 4) at (3, 4.5): 1/4 on UAV 3, 3/4 on UAV 4.
    centers = np.array([[2.5, 7.0], [6.0, 4.5]])
    lp = lambda_points(PAPER_SQUARE, centers)
    np.testing.assert_allclose(lp.points, [[2.5, 5.0], [3.0, 4.5]], atol=POINT_TOL)
    np.testing.assert_allclose(lp.weights, [[0.25, 0, 0, 0.75], [0, 0, 0.25, 0.75]],
                               atol=WEIGHT_TOL)
    np.testing.assert_allclose(lp.distances, [2.0, 3.0], atol=POINT_TOL)
    _, sample = brute_distance(PAPER_SQUARE, centers)
    np.testing.assert_allclose(sample, lp.points, atol=spacing_tol(PAPER_SQUARE))


def test_lambda_point_of_a_centre_inside_the_polygon() -> None:
    # Inside, the closest boundary point is on the nearest edge: (1.5, 4) -> (1, 4) on (1, 2).
    lp = lambda_points(PAPER_SQUARE, np.array([[1.5, 4.0]]))
    np.testing.assert_allclose(lp.points, [[1.0, 4.0]], atol=POINT_TOL)
    np.testing.assert_allclose(lp.weights, [[0.5, 0.5, 0, 0]], atol=WEIGHT_TOL)
    np.testing.assert_allclose(lp.distances, [0.5], atol=POINT_TOL)


def test_paper_obstacles_initial_lambda_points() -> None:
    # Section IV: O1 (6, 5.6) is nearest vertex 4 (3, 5); O2 (7.5, 4) projects to
    # the middle of edge (3, 4); O3 (6, 1.5) is nearest vertex 3 (3, 3).
    centers = np.array([[6.0, 5.6], [7.5, 4.0], [6.0, 1.5]])
    lp = lambda_points(PAPER_SQUARE, centers)
    np.testing.assert_allclose(lp.points, [[3.0, 5.0], [3.0, 4.0], [3.0, 3.0]], atol=POINT_TOL)
    np.testing.assert_allclose(lp.distances, [np.hypot(3, 0.6), 4.5, np.hypot(3, 1.5)],
                               atol=POINT_TOL)


# ---------------------------------------------------------------- signed distance


def test_signed_distance_against_brute_force_and_ray_cast() -> None:
    rng = np.random.default_rng(11)
    inside_seen = outside_seen = 0
    for _ in range(20):
        p = random_convex_ring(rng)
        centers = p.mean(axis=0) + rng.normal(0.0, 2.0, (8, 2))
        signed = signed_distance_to_polygon(p, centers)
        brute, _ = brute_distance(p, centers)
        inside = np.array([ray_cast_inside(p, q) for q in centers])
        inside_seen += int(inside.sum())
        outside_seen += int((~inside).sum())
        np.testing.assert_array_equal(signed < 0, inside)
        np.testing.assert_array_equal(point_in_convex_polygon(p, centers), inside)
        assert np.all(np.abs(signed) <= brute + 1e-12)
        assert np.all(brute - np.abs(signed) <= spacing_tol(p))
    assert inside_seen > 10 and outside_seen > 10  # both branches exercised


def test_signed_distance_scalar_and_known_values() -> None:
    assert signed_distance_to_polygon(PAPER_SQUARE, np.array([2.0, 4.0])) == pytest.approx(-1.0)
    assert signed_distance_to_polygon(PAPER_SQUARE, np.array([7.5, 4.0])) == pytest.approx(4.5)
    assert signed_distance_to_polygon(PAPER_SQUARE, np.array([4.0, 6.0])) == pytest.approx(
        np.sqrt(2.0))
    assert isinstance(signed_distance_to_polygon(PAPER_SQUARE, np.array([2.0, 4.0])), float)


# ---------------------------------------------------------------- convexity


@pytest.mark.parametrize("ring, expected", [
    (PAPER_SQUARE, True),
    (PAPER_SQUARE[::-1], True),  # counter-clockwise
    (rhombus(2.0, 1.2), True),
    (rhombus(2.0, 3.8, angle=0.7, reverse=True), True),
    (rhombus(2.0, 2.5, angle=-2.0)[::-1], True),
    (PAPER_SQUARE[[0, 2, 1, 3]], False),  # bow-tie: diagonals taken as edges
    (PAPER_SQUARE[[0, 1, 3, 2]], False),  # the other bow-tie
    (np.array([[0.0, 0.0], [2.0, 1.0], [4.0, 0.0], [2.0, 3.0]]), False),  # dart (reflex at 2)
    (np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 2.0]]), False),  # collinear: not strict
])
def test_is_convex_ring(ring: np.ndarray, expected: bool) -> None:
    assert is_convex_ring(np.asarray(ring, dtype=float)) is expected


def test_is_convex_ring_random() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        ring = random_convex_ring(rng)
        assert is_convex_ring(ring)
        assert not is_convex_ring(ring[[0, 2, 1, 3]])


# ---------------------------------------------------------------- edge lengths


def test_edge_lengths_batched() -> None:
    rng = np.random.default_rng(5)
    p = rng.normal(size=(3, 5, 4, 2))
    expected = np.empty((3, 5, 4))
    for e, (i, j) in enumerate([(0, 1), (1, 2), (2, 3), (3, 0)]):
        expected[..., e] = np.sqrt(((p[..., i, :] - p[..., j, :]) ** 2).sum(axis=-1))
    # rtol: np.linalg.norm and the explicit sqrt may round differently by a few ulps.
    np.testing.assert_allclose(edge_lengths(p), expected, rtol=1e-15, atol=0)
    np.testing.assert_allclose(edge_lengths(rhombus(2.0, 3.0, 0.3)), 2.0, rtol=1e-15)


@pytest.mark.skipif(geometry._signed_distances_compiled is None, reason="numba is not installed")
def test_compiled_signed_distances_are_numpys_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """signed_distances' compiled loop against its numpy expressions on 20 000
    random quadrilaterals (crossed ones included) and 5 centres, with
    zero-length edges, NaN and infinite coordinates among them: equal, NaN
    where numpy gives NaN."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20000, 4, 2)) * 2.0
    p[::97, 1] = p[::97, 0]
    p[::101, 2, 0] = np.nan
    p[::103, 3, 1] = np.inf
    centers = rng.normal(size=(5, 2)) * 2.0
    compiled = geometry.signed_distances(p, centers)
    monkeypatch.setattr(geometry, "_signed_distances_compiled", None)
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = geometry.signed_distances(p, centers)
    np.testing.assert_array_equal(compiled, expected)
    assert np.isnan(expected).sum() > 1000 and (expected < 0).sum() > 1000
