"""controllers.convex against references written here.

The references do not reuse the module's formulas:

- ``segment_distance``: the exact distance from a point to a segment;
  ``disjoint_gap``: the least vertex-to-segment distance both ways (the
  closest pair of two disjoint convex polygons has a vertex on one side);
- ``sampled_gap``: the least distance between dense samples of both
  boundaries (a KD-tree), within half a sample spacing of the truth;
- ``sampled_signed``: the separation of the projections, maximised over a
  dense fan of directions; for convex sets this is the distance when they are
  disjoint and minus the penetration depth when they overlap (duality of
  the minimum-norm problem), so it bounds the signed distance from below;
- ``intersect``: edge-crossing and ray-cast containment tests;
- penetration depth is checked by moving the payload by it along the normal:
  just short of it the polygons still intersect, just past it they do not.

Derivatives are one-sided finite differences of these references along
random velocities, compared with the witness rows n . sum_k lambda_k u_k.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from controllers.convex import (
    PARALLEL_TOL,
    ConvexObstacle,
    PolygonError,
    _pairs,
    convex_polygon,
    disc,
    point_distances,
    ring_contact,
    ring_contact_floats,
    ring_distances,
    ring_rows_floats,
    vehicle_contact_floats,
    vehicle_contacts,
    vehicle_distances,
)
from controllers.geometry import lambda_points

PAPER_SQUARE = np.array([[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]])  # UAVs 1..4, CCW
RING_EDGES = {(0, 1), (1, 2), (2, 3), (0, 3)}
SAMPLES = 2000  # per polygon boundary, for the KD-tree reference
COARSE_DIRECTIONS = 2048  # fan of projection directions, refined near its maximum
FINE_DIRECTIONS = 2001  # per refined neighbourhood
FD_STEP = 1e-7  # [s] one-sided finite-difference step along u (|u| ~ 1 m/s)
FD_TOL = 2e-6  # [m/s]: second-order term ~ FD_STEP |u|^2 / h plus rounding 1e-15 m / FD_STEP
EXACT_TOL = 1e-11  # [m]: two exact formulas on ~10 m coordinates


# ---------------------------------------------------------------- references


def segment_distance(q: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> float:
    """Exact distance from point q to segment s0-s1 [m]."""
    e = s1 - s0
    length2 = float(e @ e)
    t = 0.0 if length2 == 0 else min(max(float((q - s0) @ e) / length2, 0.0), 1.0)
    return float(np.linalg.norm(s0 + t * e - q))


def disjoint_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two disjoint convex polygons (or points) [m]."""
    best = math.inf
    for first, second in ((a, b), (b, a)):
        n = len(second)
        for q in first:
            for j in range(n):
                best = min(best, segment_distance(q, second[j], second[(j + 1) % n]))
    return best


def boundary_samples(v: np.ndarray, count: int = SAMPLES) -> tuple[np.ndarray, float]:
    """count points along the closed boundary of v (N, 2), and the largest spacing [m]."""
    n = len(v)
    per_edge = max(count // n, 2)
    t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    pts = np.concatenate([v[i] + t * (v[(i + 1) % n] - v[i]) for i in range(n)])
    spacing = max(float(np.linalg.norm(v[(i + 1) % n] - v[i])) for i in range(n)) / per_edge
    return pts, spacing


def sampled_gap(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Least distance between boundary samples, and how much it may exceed the truth [m]."""
    pa, sa = boundary_samples(a)
    pb, sb = boundary_samples(b)
    dist, _ = cKDTree(pb).query(pa)
    return float(dist.min()), (sa + sb) / 2 + 1e-12


def sampled_signed(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """max over unit directions d of (min_A d.x - max_B d.y), sampled, and its error bound [m].

    The exact maximum is the signed distance. Each projection gap is
    Lipschitz in the angle with constant L = twice the largest radius about
    the pair's midpoint, so a coarse fan with step c can hide a larger value
    only within c of a coarse sample above (best - L c); those neighbourhoods
    are sampled again with a fine step f, and the result lies below the truth
    by at most L f.
    """
    def gaps(theta: np.ndarray) -> np.ndarray:
        d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        return (a @ d.T).min(axis=0) - (b @ d.T).max(axis=0)

    origin = (a.mean(axis=0) + b.mean(axis=0)) / 2
    lipschitz = 2 * max(np.linalg.norm(a - origin, axis=1).max(),
                        np.linalg.norm(b - origin, axis=1).max())
    coarse = 2 * np.pi / COARSE_DIRECTIONS
    theta = np.arange(COARSE_DIRECTIONS) * coarse
    values = gaps(theta)
    candidates = theta[values >= values.max() - lipschitz * coarse]
    fine = np.concatenate([np.linspace(t - coarse, t + coarse, FINE_DIRECTIONS)
                           for t in candidates])
    step = 2 * coarse / (FINE_DIRECTIONS - 1)
    return float(max(values.max(), gaps(fine).max())), lipschitz * step


def _orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
    return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))


def _inside(v: np.ndarray, q: np.ndarray) -> bool:
    """Even-odd ray cast towards +x."""
    inside = False
    n = len(v)
    for i in range(n):
        (x1, y1), (x2, y2) = v[i], v[(i + 1) % n]
        if (y1 > q[1]) != (y2 > q[1]) and x1 + (q[1] - y1) * (x2 - x1) / (y2 - y1) > q[0]:
            inside = not inside
    return inside


def intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two filled convex polygons (K >= 3) share a point (generic position)."""
    for i in range(len(a)):
        p, q = a[i], a[(i + 1) % len(a)]
        for j in range(len(b)):
            r, s = b[j], b[(j + 1) % len(b)]
            crosses_pq = _orient(p, q, r) * _orient(p, q, s) < 0
            if crosses_pq and _orient(r, s, p) * _orient(r, s, q) < 0:
                return True
    return _inside(a, b[0]) or _inside(b, a[0])


def point_signed_distance(v: np.ndarray, q: np.ndarray) -> float:
    """Signed distance from q to the filled polygon v: boundary distance, negative inside."""
    n = len(v)
    dist = min(segment_distance(q, v[i], v[(i + 1) % n]) for i in range(n))
    return -dist if _inside(v, q) else dist


def reference_signed(a: np.ndarray, b: np.ndarray) -> float:
    """Signed core distance: the gap when disjoint; when they overlap, the
    largest separation over the edge normals of both (the deepest-axis depth)."""
    if not intersect(a, b):
        return disjoint_gap(a, b)
    best = -math.inf
    for first, second, sign in ((a, b, 1.0), (b, a, -1.0)):
        n = len(first)
        area = sum(_orient(first[0], first[i], first[i + 1]) for i in range(1, n - 1))
        for i in range(n):
            e = first[(i + 1) % n] - first[i]
            outward = np.array([e[1], -e[0]]) * (1 if area > 0 else -1) / np.linalg.norm(e)
            # Separation along the outward normal of `first` with `second` beyond it.
            best = max(best, float((second @ outward).min() - first[i] @ outward))
    return best


# ---------------------------------------------------------------- random shapes


def convex_points(rng: np.random.Generator, k: int, center: np.ndarray, size: float) -> np.ndarray:
    """k points on a random ellipse in increasing angle: a strictly convex polygon, CCW."""
    gaps = rng.uniform(0.4, 1.0, k)
    angles = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.cumsum(gaps) / gaps.sum()
    a, b = size * rng.uniform(0.4, 1.0, 2)
    rot = rng.uniform(0, np.pi)
    c, s = np.cos(rot), np.sin(rot)
    local = np.stack([a * np.cos(angles), b * np.sin(angles)], axis=1)
    return local @ np.array([[c, s], [-s, c]]) + center


def random_ring(rng: np.random.Generator) -> np.ndarray:
    """A convex payload ring (4, 2) about the origin, either orientation."""
    ring = convex_points(rng, 4, rng.uniform(-1, 1, 2), rng.uniform(1.0, 2.5))
    return ring if rng.random() < 0.5 else ring[::-1].copy()


def check_witnesses(p: np.ndarray, obstacle: ConvexObstacle, h: float, witnesses) -> None:
    """Convex sparse weights on a ring edge, consistent points, a shared unit normal."""
    assert 1 <= len(witnesses) <= 2
    core = obstacle.array
    for w in witnesses:
        assert np.all(w.weights >= 0) and abs(w.weights.sum() - 1) < 1e-12
        nz = tuple(np.flatnonzero(w.weights))
        assert len(nz) == 1 or (len(nz) == 2 and nz in RING_EDGES)
        np.testing.assert_allclose(w.weights @ p, w.point, atol=1e-12)
        assert abs(np.linalg.norm(w.normal) - 1) < 1e-12
        np.testing.assert_allclose(w.normal, witnesses[0].normal, atol=1e-15)
        # point - obstacle_point = (h + r) n, and obstacle_point lies on the core.
        np.testing.assert_allclose(w.point - w.obstacle_point, (h + obstacle.radius) * w.normal,
                                   atol=1e-11)
        if len(core) >= 3:
            assert abs(point_signed_distance(core, w.obstacle_point)) < 1e-11
        else:
            np.testing.assert_allclose(w.obstacle_point, core[0], atol=1e-11)
        # The payload point lies on the ring boundary.
        assert abs(point_signed_distance(p, w.point)) < 1e-11


def fd_rate(p: np.ndarray, core: np.ndarray, u: np.ndarray, step: float = FD_STEP) -> float:
    """One-sided finite difference of the reference signed distance along p_dot = u [m/s]."""
    if len(core) == 1:
        return (point_signed_distance(p + step * u, core[0])
                - point_signed_distance(p, core[0])) / step
    return (reference_signed(p + step * u, core) - reference_signed(p, core)) / step


def witness_rate(witnesses, u: np.ndarray) -> float:
    """min over witnesses of n . sum_k lambda_k u_k [m/s]."""
    return min(float(w.normal @ (w.weights @ u)) for w in witnesses)


def assert_float_path_matches(p: np.ndarray, obstacle: ConvexObstacle) -> None:
    """ring_contact_floats agrees with the numpy path: h, weights, points, normal
    (witnesses in either order)."""
    contact = ring_contact(p, obstacle)
    h, witnesses = ring_contact_floats(p.tolist(), obstacle)
    assert h == pytest.approx(contact.distance, abs=EXACT_TOL)
    assert len(witnesses) == len(contact.witnesses)
    for fw, w in zip(sorted(witnesses, key=lambda fw: fw[4:6]),
                     sorted(contact.witnesses, key=lambda w: tuple(w.point))):
        np.testing.assert_allclose(fw[:4], w.weights, atol=1e-9)
        np.testing.assert_allclose(fw[4:6], w.point, atol=1e-9)
        np.testing.assert_allclose(fw[6:], w.normal, atol=1e-9)
    # The two QP rows: the same (h_i, witness_i) from both paths (a contact
    # segment's two ends in either order).
    rows, float_rows = contact.rows, ring_rows_floats(p.tolist(), obstacle)
    if len(contact.witnesses) == 2:
        rows = sorted(rows, key=lambda r: tuple(r[1].point))
        float_rows = sorted(float_rows, key=lambda r: r[1][4:6])
    for (h_i, w), (fh, fw) in zip(rows, float_rows):
        assert fh == pytest.approx(h_i, abs=EXACT_TOL)
        np.testing.assert_allclose(fw[:4], w.weights, atol=1e-9)
        np.testing.assert_allclose(fw[4:6], w.point, atol=1e-9)
        np.testing.assert_allclose(fw[6:], w.normal, atol=1e-9)


# ---------------------------------------------------------------- random pairs


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(3, 8),
       distance=st.floats(0.0, 6.0), angle=st.floats(0.0, 2 * np.pi),
       radius=st.sampled_from([0.0, 0.05, 0.4]))
def test_random_pairs_against_brute_force(seed: int, k: int, distance: float, angle: float,
                                          radius: float) -> None:
    """h for disjoint and overlapping pairs, both paths, against the references."""
    rng = np.random.default_rng(seed)
    p = random_ring(rng)
    center = p.mean(axis=0) + distance * np.array([np.cos(angle), np.sin(angle)])
    core = convex_points(rng, k, center, rng.uniform(0.3, 2.0))
    obstacle = convex_polygon(core, radius)
    contact = ring_contact(p, obstacle)
    h = contact.distance
    assert ring_distances(p[None], obstacle)[0] == pytest.approx(h, abs=EXACT_TOL)
    assert_float_path_matches(p, obstacle)
    check_witnesses(p, obstacle, h, contact.witnesses)

    signed, fan_error = sampled_signed(p, core)
    assert signed - 1e-12 <= h + radius <= signed + fan_error
    if not intersect(p, core):
        assert h + radius == pytest.approx(disjoint_gap(p, core), abs=EXACT_TOL)
        gap, spacing_error = sampled_gap(p, core)
        assert h + radius <= gap + 1e-12 and gap - (h + radius) <= spacing_error
        w = contact.witnesses[0]
        assert np.linalg.norm(w.point - w.obstacle_point) == pytest.approx(h + radius, abs=1e-11)
    else:
        depth = -(h + radius)
        assert depth >= 0
        n = contact.witnesses[0].normal
        assert intersect(p + (depth - 1e-6) * n, core)
        assert not intersect(p + (depth + 1e-6) * n, core)
        assert disjoint_gap(p + (depth + 1e-6) * n, core) == pytest.approx(1e-6, abs=1e-9)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), distance=st.floats(0.0, 6.0),
       angle=st.floats(0.0, 2 * np.pi), radius=st.floats(0.0, 1.5))
def test_random_discs_against_point_distance(seed: int, distance: float, angle: float,
                                             radius: float) -> None:
    """A disc (a point core) gives sd(centre, ring) - R, and outside it the
    paper's lambda*-point and row of eq. (18)."""
    rng = np.random.default_rng(seed)
    p = random_ring(rng)
    center = p.mean(axis=0) + distance * np.array([np.cos(angle), np.sin(angle)])
    obstacle = disc(center, radius)
    contact = ring_contact(p, obstacle)
    assert contact.distance == pytest.approx(point_signed_distance(p, center) - radius,
                                             abs=EXACT_TOL)
    assert ring_distances(p[None], obstacle)[0] == pytest.approx(contact.distance, abs=EXACT_TOL)
    assert_float_path_matches(p, obstacle)
    check_witnesses(p, obstacle, contact.distance, contact.witnesses)
    (w,) = contact.witnesses
    if not _inside(p, center):
        # The closest boundary point and n = unit(p_lambda - p_o), as in eq. (18).
        paper = lambda_points(p, center[None])
        np.testing.assert_allclose(w.point, paper.points[0], atol=1e-12)
        np.testing.assert_allclose(w.weights, paper.weights[0], atol=1e-12)
        np.testing.assert_allclose(w.normal, (w.point - center) / np.linalg.norm(w.point - center),
                                   atol=1e-12)
    else:  # inside, n points the way the ring must move to release the centre
        assert float(w.normal @ (w.point - center)) < 0


def test_finite_differences_on_random_pairs() -> None:
    """dh/dt along random u equals min over witnesses of n . u_lambda (disjoint and overlapping)."""
    rng = np.random.default_rng(20261217)
    checked = {"disjoint": 0, "overlap": 0, "disc": 0}
    for trial in range(240):
        p = random_ring(rng)
        if trial % 4 == 0:
            center = p.mean(axis=0) + rng.uniform(0, 4) * np.array([1.0, 0.0])
            obstacle = disc(center, rng.uniform(0.0, 0.5))
            kind = "disc"
        else:
            center = p.mean(axis=0) + rng.uniform(0.5, 6) * rng.normal(size=2) / math.sqrt(2)
            obstacle = convex_polygon(convex_points(rng, int(rng.integers(3, 7)), center,
                                                    rng.uniform(0.3, 2.0)))
            kind = "overlap" if intersect(p, obstacle.array) else "disjoint"
        contact = ring_contact(p, obstacle)
        for _ in range(3):
            u = rng.normal(size=(4, 2))
            assert witness_rate(contact.witnesses, u) == pytest.approx(
                fd_rate(p, obstacle.array, u), abs=FD_TOL)
        checked[kind] += 1
    assert min(checked.values()) >= 30, checked


# ---------------------------------------------------------------- batches and vehicles


def test_batch_matches_single_contacts() -> None:
    rng = np.random.default_rng(3)
    base = PAPER_SQUARE - PAPER_SQUARE.mean(axis=0)
    angles = rng.uniform(0, 2 * np.pi, 60)
    rot = np.stack([np.stack([np.cos(angles), np.sin(angles)], -1),
                    np.stack([-np.sin(angles), np.cos(angles)], -1)], -2)  # (T, 2, 2)
    p = base @ rot + rng.uniform(-3, 3, (60, 1, 2))
    for obstacle in (convex_polygon([[0.0, 0.0], [1.5, -0.5], [2.0, 1.0], [0.2, 1.4]], 0.1),
                     disc((0.5, 0.5), 0.7)):
        batch = ring_distances(p, obstacle)
        assert batch.shape == (60,)
        single = np.array([ring_contact(q, obstacle).distance for q in p])
        floats = np.array([ring_contact_floats(q.tolist(), obstacle)[0] for q in p])
        np.testing.assert_allclose(batch, single, atol=EXACT_TOL)
        np.testing.assert_allclose(batch, floats, atol=EXACT_TOL)
        assert (batch < 0).any() and (batch > 0).any()  # both branches in the batch


def test_vehicle_discs_against_point_distance() -> None:
    rng = np.random.default_rng(4)
    r_v = 0.08
    obstacles = (convex_polygon(convex_points(rng, 5, np.array([0.0, 0.0]), 1.5), 0.1),
                 disc((0.3, -0.2), 0.6))
    for _ in range(40):
        p = random_ring(rng) * 1.5
        for obstacle in obstacles:
            batch = vehicle_distances(p[None], obstacle, r_v)[0]
            contacts = vehicle_contacts(p, obstacle, r_v)
            core = obstacle.array
            for k in range(4):
                if len(core) >= 3:
                    expected = point_signed_distance(core, p[k])
                else:
                    expected = float(np.linalg.norm(p[k] - core[0]))
                expected -= obstacle.radius + r_v
                assert batch[k] == pytest.approx(expected, abs=EXACT_TOL)
                assert contacts[k].distance == pytest.approx(expected, abs=EXACT_TOL)
                h, nx, ny = vehicle_contact_floats(p[k, 0], p[k, 1], obstacle, r_v)
                assert h == pytest.approx(expected, abs=EXACT_TOL)
                (w,) = contacts[k].witnesses
                np.testing.assert_array_equal(w.weights, np.eye(4)[k])
                np.testing.assert_allclose((nx, ny), w.normal, atol=1e-9)
                # d h_k / dt = n . u_k (one-sided FD of the reference).
                u = rng.normal(size=2)
                step = FD_STEP
                if len(core) >= 3:
                    rate = (point_signed_distance(core, p[k] + step * u)
                            - point_signed_distance(core, p[k])) / step
                else:
                    rate = (np.linalg.norm(p[k] + step * u - core[0])
                            - np.linalg.norm(p[k] - core[0])) / step
                assert float(w.normal @ u) == pytest.approx(rate, abs=FD_TOL)


# ---------------------------------------------------------------- degenerate contacts


def box(cx: float, cy: float, lx: float, ly: float, yaw: float = 0.0) -> np.ndarray:
    """Box corners (4, 2), CCW, rotated by yaw about its centre [m]."""
    local = np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + (cx, cy)


def rotate_about(points: np.ndarray, pivot: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return (points - pivot) @ np.array([[c, s], [-s, c]]) + pivot


def test_vertex_vertex_contact() -> None:
    # Corner (3, 5) of the square (UAV 4) against corner (4, 6) of a box:
    # h = sqrt(2), n = -(1, 1)/sqrt(2), one witness at UAV 4.
    obstacle = convex_polygon(box(4.5, 6.5, 1.0, 1.0))
    contact = ring_contact(PAPER_SQUARE, obstacle)
    assert contact.distance == pytest.approx(math.sqrt(2), abs=1e-15)
    (w,) = contact.witnesses
    np.testing.assert_array_equal(w.weights, [0, 0, 0, 1])
    np.testing.assert_allclose(w.normal, [-1 / math.sqrt(2), -1 / math.sqrt(2)], atol=1e-15)
    np.testing.assert_allclose(w.obstacle_point, [4.0, 6.0], atol=1e-15)
    assert_float_path_matches(PAPER_SQUARE, obstacle)
    rng = np.random.default_rng(5)
    for _ in range(10):
        u = rng.normal(size=(4, 2))
        assert witness_rate(contact.witnesses, u) == pytest.approx(
            fd_rate(PAPER_SQUARE, obstacle.array, u), abs=FD_TOL)


def parallel_case() -> tuple[ConvexObstacle, np.ndarray]:
    """Box facing edge 3-4 (x = 3, y in [3, 5]) at x = 4 with y in [3.5, 6]: the
    contact is the segment y in [3.5, 5] of that edge, h = 1."""
    return convex_polygon(box(4.5, 4.75, 1.0, 2.5)), np.array([[0, 0, 0.75, 0.25],
                                                                 [0, 0, 0, 1.0]])


def test_parallel_edges_give_two_witnesses_and_the_min_rule() -> None:
    obstacle, expected_weights = parallel_case()
    contact = ring_contact(PAPER_SQUARE, obstacle)
    assert contact.distance == pytest.approx(1.0, abs=1e-15)
    assert len(contact.witnesses) == 2
    got = sorted((tuple(w.weights) for w in contact.witnesses), key=lambda w: w[3])
    np.testing.assert_allclose(got, expected_weights, atol=1e-15)
    for w in contact.witnesses:
        np.testing.assert_allclose(w.normal, [-1.0, 0.0], atol=1e-15)
    assert_float_path_matches(PAPER_SQUARE, obstacle)
    # The rate along u is the minimum over the two ends; u turns the edge so
    # that each end in turn is the nearer one.
    for u3x, u4x in ((1.0, 0.0), (0.0, 1.0), (0.3, -0.2), (-0.5, 0.8)):
        u = np.zeros((4, 2))
        u[2, 0], u[3, 0] = u3x, u4x
        rates = [float(w.normal @ (w.weights @ u)) for w in contact.witnesses]
        fd = fd_rate(PAPER_SQUARE, obstacle.array, u)
        assert min(rates) == pytest.approx(fd, abs=FD_TOL)
        if abs(u3x - u4x) > 0.1:  # the ends disagree: one witness alone would be wrong
            assert abs(max(rates) - fd) > 0.05
    rng = np.random.default_rng(6)
    for _ in range(20):
        u = rng.normal(size=(4, 2))
        assert witness_rate(contact.witnesses, u) == pytest.approx(
            fd_rate(PAPER_SQUARE, obstacle.array, u), abs=FD_TOL)


@pytest.mark.parametrize("angle", [1e-4, -1e-4, 1e-6, -1e-6])
def test_nearly_parallel_edges_give_the_nearer_end(angle: float) -> None:
    """Rotating the box by a small angle about its centre: one witness, at the
    end of the contact segment that the rotation brings nearer."""
    obstacle0, _ = parallel_case()
    core = rotate_about(obstacle0.array, np.array([4.5, 4.75]), angle)
    obstacle = convex_polygon(core)
    contact = ring_contact(PAPER_SQUARE, obstacle)
    assert len(contact.witnesses) == 1
    # The two candidate ends: UAV 4's vertex (3, 5) against the box's left
    # edge, and the box's lower-left corner against edge 3-4.
    left = (core[0], core[3])
    end_vertex = segment_distance(PAPER_SQUARE[3], *left)
    end_corner = segment_distance(core[0], PAPER_SQUARE[2], PAPER_SQUARE[3])
    assert contact.distance == pytest.approx(min(end_vertex, end_corner), abs=1e-14)
    assert abs(contact.distance - 1.0) <= 2.5 * abs(angle)  # continuous in the angle
    w = contact.witnesses[0].weights
    if end_vertex < end_corner:
        np.testing.assert_allclose(w, [0, 0, 0, 1], atol=1e-12)
    else:
        assert w[2] > 0 and w[3] > 0
    assert_float_path_matches(PAPER_SQUARE, obstacle)
    # The kink (where the other end takes over) is ~|angle| / |rotation rate|
    # away; steps well below it see the single witness.
    rng = np.random.default_rng(7)
    step = abs(angle) * 1e-3
    for _ in range(10):
        u = rng.normal(size=(4, 2))
        assert witness_rate(contact.witnesses, u) == pytest.approx(
            fd_rate(PAPER_SQUARE, core, u, step=step), abs=max(FD_TOL, 1e-15 * 10 / step))


def test_parallel_within_tolerance_keeps_both_ends() -> None:
    obstacle0, _ = parallel_case()
    angle = 0.1 * PARALLEL_TOL
    obstacle = convex_polygon(rotate_about(obstacle0.array, np.array([4.5, 4.75]), angle))
    contact = ring_contact(PAPER_SQUARE, obstacle)
    assert len(contact.witnesses) == 2
    assert contact.distance == pytest.approx(1.0, abs=3 * angle)
    assert_float_path_matches(PAPER_SQUARE, obstacle)
    # A finite step already turns the edge by more than `angle`: it sees the
    # segment, so the min over both ends is the rate. The step's error: the
    # ends' distances differ by ~angle x 2.5 m, i.e. 2.5e-5 m/s at 1e-5 s,
    # plus the second-order term ~step |u|^2 / 1 m.
    rng = np.random.default_rng(8)
    for _ in range(10):
        u = rng.normal(size=(4, 2))
        assert witness_rate(contact.witnesses, u) == pytest.approx(
            fd_rate(PAPER_SQUARE, obstacle.array, u, step=1e-5), abs=2e-4)


def test_touching_vertex_on_edge_and_edge_on_edge() -> None:
    rng = np.random.default_rng(9)
    # A triangle whose apex (3, 4) touches edge 3-4 of the square: h = 0.
    apex = convex_polygon([[3.0, 4.0], [4.0, 3.5], [4.0, 4.5]])
    # A box sharing the segment y in [3.5, 5] of the line x = 3: h = 0, two witnesses.
    flush = convex_polygon(box(3.5, 4.75, 1.0, 2.5))
    for obstacle, count in ((apex, 1), (flush, 2)):
        contact = ring_contact(PAPER_SQUARE, obstacle)
        assert contact.distance == 0.0
        assert len(contact.witnesses) == count
        np.testing.assert_allclose(contact.witnesses[0].normal, [-1.0, 0.0], atol=1e-15)
        h, _ = ring_contact_floats(PAPER_SQUARE.tolist(), obstacle)
        assert h == 0.0
        assert_float_path_matches(PAPER_SQUARE, obstacle)
        for _ in range(20):  # into the obstacle and away from it
            u = rng.normal(size=(4, 2))
            assert witness_rate(contact.witnesses, u) == pytest.approx(
                fd_rate(PAPER_SQUARE, obstacle.array, u), abs=FD_TOL)


def test_touching_vertex_to_vertex_gives_a_conservative_row() -> None:
    """At h = 0 with corner on corner, n is any direction of a normal cone;
    the row then under-estimates dh/dt (safe), never over-estimates it."""
    obstacle = convex_polygon(box(3.5, 5.5, 1.0, 1.0))  # its corner (3, 5) on UAV 4
    contact = ring_contact(PAPER_SQUARE, obstacle)
    assert contact.distance == 0.0
    (w,) = contact.witnesses
    np.testing.assert_array_equal(w.weights, [0, 0, 0, 1])
    # n lies in the cone spanned by -x and -y (the separating directions).
    assert w.normal[0] <= 1e-15 and w.normal[1] <= 1e-15
    rng = np.random.default_rng(10)
    for _ in range(30):
        u = rng.normal(size=(4, 2))
        fd = fd_rate(PAPER_SQUARE, obstacle.array, u)
        assert witness_rate(contact.witnesses, u) <= fd + FD_TOL


def test_overlap_depths() -> None:
    # A box entering edge 3-4 by 0.3 m: h = -0.3, n = -x, the deepest ring
    # points are the edge's ends inside the box: y in [3.5, 5].
    box_in = convex_polygon(box(3.2, 4.75, 1.0, 2.5))
    contact = ring_contact(PAPER_SQUARE, box_in)
    assert contact.distance == pytest.approx(-0.3, abs=1e-15)
    np.testing.assert_allclose(contact.witnesses[0].normal, [-1.0, 0.0], atol=1e-15)
    assert len(contact.witnesses) == 2
    assert_float_path_matches(PAPER_SQUARE, box_in)
    # A disc centred inside the ring, 0.4 m from edge 1-2 (x = 1): h = -0.4 - R.
    inner = disc((1.4, 4.2), 0.25)
    contact = ring_contact(PAPER_SQUARE, inner)
    assert contact.distance == pytest.approx(-0.65, abs=1e-15)
    (w,) = contact.witnesses
    np.testing.assert_allclose(w.point, [1.0, 4.2], atol=1e-15)
    np.testing.assert_allclose(w.normal, [1.0, 0.0], atol=1e-15)  # edge 1-2 must pass the centre
    assert_float_path_matches(PAPER_SQUARE, inner)
    # A triangle poking 0.2 m through edge 3-4 at (2.8, 4): its vertex's foot
    # on that edge has weights 1/2, 1/2 on UAVs 3, 4.
    poke = convex_polygon([[2.8, 4.0], [4.0, 3.0], [4.0, 5.0]])
    contact = ring_contact(PAPER_SQUARE, poke)
    assert contact.distance == pytest.approx(-0.2, abs=1e-15)
    (w,) = contact.witnesses
    np.testing.assert_allclose(w.weights, [0, 0, 0.5, 0.5], atol=1e-15)
    assert_float_path_matches(PAPER_SQUARE, poke)
    rng = np.random.default_rng(11)
    for obstacle in (box_in, poke):
        c = ring_contact(PAPER_SQUARE, obstacle)
        for _ in range(20):
            u = rng.normal(size=(4, 2))
            assert witness_rate(c.witnesses, u) == pytest.approx(
                fd_rate(PAPER_SQUARE, obstacle.array, u), abs=FD_TOL)


# ---------------------------------------------------------------- the second row


def identify_second_feature(p: np.ndarray, obstacle: ConvexObstacle, h2: float, w) -> tuple:
    """Which sub-feature a second row measures, from brute-force distances alone:
    ("payload", k) when h2 is sd(p_k, core) - r and the witness sits on p_k, or
    ("core", j) when h2 is sd(core_j, ring) - r and the witness's obstacle point is
    core_j. Returns (kind, index, the brute-force distance)."""
    core, r = obstacle.array, obstacle.radius
    for j, v in enumerate(core):
        if np.linalg.norm(w.obstacle_point - v) < 1e-9:
            brute = point_signed_distance(p, v) - r
            if abs(brute - h2) < 1e-9:
                return "core", j, brute
    for k in range(4):
        if w.weights[k] == 1.0 and np.linalg.norm(w.point - p[k]) < 1e-12:
            brute = point_signed_distance(core, p[k]) - r
            if abs(brute - h2) < 1e-9:
                return "payload", k, brute
    raise AssertionError(f"h2 = {h2} is no payload vertex's or core vertex's distance")


def first_features(p: np.ndarray, obstacle: ConvexObstacle, w) -> tuple[set, set]:
    """The first witness's features: its UAVs (one: a vertex, two: an edge) and its
    core vertices (one: a vertex, two: the ends of the edge it lies on)."""
    core = obstacle.array
    uavs = set(np.flatnonzero(w.weights).tolist())
    for j, v in enumerate(core):
        if np.linalg.norm(w.obstacle_point - v) < 1e-12:
            return uavs, {j}
    k = len(core)
    for j in range(k):
        if segment_distance(w.obstacle_point, core[j], core[(j + 1) % k]) < 1e-9:
            return uavs, {j, (j + 1) % k}
    raise AssertionError("the obstacle point is not on the core's boundary")


def neighbours(index_set: set, count: int) -> set:
    """A vertex's two neighbours; an edge's two ends (the set itself)."""
    if len(index_set) == 2:
        return set(index_set)
    (i,) = index_set
    return {(i - 1) % count, (i + 1) % count}


def check_second_row(p: np.ndarray, obstacle: ConvexObstacle, contact) -> tuple[str, int]:
    """The next feature of a single-point contact: h2 >= h, a brute-force
    sub-feature distance, adjacent to the first witness's features, a
    consistent witness; returns its (kind, index)."""
    assert len(contact.witnesses) == 1 and contact.next_feature is not None
    h, r = contact.distance, obstacle.radius
    nf = contact.next_feature
    (w2,) = nf.witnesses
    h2 = nf.distance
    assert h2 >= h - 1e-12
    kind, index, _ = identify_second_feature(p, obstacle, h2, w2)
    uavs, vertices = first_features(p, obstacle, contact.witnesses[0])
    if kind == "payload":
        assert index in neighbours(uavs, 4), (uavs, index)
    else:
        assert index in neighbours(vertices, len(obstacle.vertices)), (vertices, index)
    # A witness of its own: convex weights on a ring vertex or edge, unit normal,
    # point - obstacle_point = (h2 + r) n2.
    assert np.all(w2.weights >= 0) and abs(w2.weights.sum() - 1) < 1e-12
    np.testing.assert_allclose(w2.weights @ p, w2.point, atol=1e-12)
    assert abs(np.linalg.norm(w2.normal) - 1) < 1e-12
    np.testing.assert_allclose(w2.point - w2.obstacle_point, (h2 + r) * w2.normal, atol=1e-11)
    rows = contact.rows
    assert rows[0] == (h, contact.witnesses[0]) and rows[1] == (h2, w2)
    return kind, index


def feature_fd_rate(p: np.ndarray, obstacle: ConvexObstacle, kind: str, index: int,
                    u: np.ndarray, step: float = FD_STEP) -> float:
    """One-sided finite difference of the brute-force distance of one sub-feature
    along p_dot = u [m/s]: a payload vertex against the core, or a core vertex
    against the moving ring."""
    core = obstacle.array
    if kind == "payload":
        return (point_signed_distance(core, p[index] + step * u[index])
                - point_signed_distance(core, p[index])) / step
    return (point_signed_distance(p + step * u, core[index])
            - point_signed_distance(p, core[index])) / step


def test_second_row_is_a_sub_feature_on_random_pairs() -> None:
    """Random convex pairs, disjoint and overlapping, with and without a radius: the
    second row is the exact distance of a payload vertex or a core vertex adjacent
    to the first witness's features (brute force), >= h, with both paths agreeing,
    and its row n2 . u_lambda2 is that distance's derivative (finite differences)."""
    rng = np.random.default_rng(20261218)
    seen = {("payload", False): 0, ("core", False): 0, ("payload", True): 0, ("core", True): 0}
    for _ in range(400):
        p = random_ring(rng)
        center = p.mean(axis=0) + rng.uniform(0.3, 5.0) * rng.normal(size=2) / math.sqrt(2)
        core = convex_points(rng, int(rng.integers(3, 8)), center, rng.uniform(0.3, 2.0))
        obstacle = convex_polygon(core, float(rng.choice([0.0, 0.05, 0.4])))
        contact = ring_contact(p, obstacle)
        assert_float_path_matches(p, obstacle)
        if len(contact.witnesses) != 1:
            continue
        kind, index = check_second_row(p, obstacle, contact)
        seen[kind, bool(intersect(p, core))] += 1
        (w2,) = contact.next_feature.witnesses
        for _ in range(2):
            u = rng.normal(size=(4, 2))
            assert float(w2.normal @ (w2.weights @ u)) == pytest.approx(
                feature_fd_rate(p, obstacle, kind, index, u), abs=FD_TOL)
    assert min(seen.values()) >= 15, seen


def rotated_case(core: np.ndarray, angle: float) -> ConvexObstacle:
    return convex_polygon(rotate_about(core, core.mean(axis=0), angle))


@pytest.mark.parametrize("angle", [1e-3, -1e-3, 1e-5, -1e-5])
def test_nearly_parallel_second_row_is_the_other_end_of_the_segment(angle: float) -> None:
    """Edge 3-4 of the square (x = 3, y in [3, 5]) nearly parallel to a box face at
    x = 4 (h ~ 1). At parallel the contact would be a segment; slightly off it the
    first row is its nearer end and the second row its other end, whichever
    features those are:

    - overhang (face y in [3.5, 6]): UAV 4's vertex (3, 5) and the box corner
      near (4, 3.5) against the edge;
    - contained (face y in [2, 6]): the two vertices of the edge, UAVs 3 and 4;
    - a triangle whose edge from its apex nearly parallels the ring edge: the
      apex and the edge's other vertex, both core vertices.
    """
    overhang = rotated_case(box(4.5, 4.75, 1.0, 2.5), angle)
    contained = rotated_case(box(4.5, 4.0, 1.0, 4.0), angle)
    delta = angle  # the triangle's edge turns by ~ delta / 1.1 from the ring edge
    triangle = convex_polygon([[4.0, 3.5], [5.0, 4.0], [4.0 + delta, 4.6]])
    for obstacle in (overhang, contained, triangle):
        contact = ring_contact(PAPER_SQUARE, obstacle)
        kind, index = check_second_row(PAPER_SQUARE, obstacle, contact)
        assert_float_path_matches(PAPER_SQUARE, obstacle)
        core = obstacle.array
        uavs, vertices = first_features(PAPER_SQUARE, obstacle, contact.witnesses[0])
        first = ("payload", uavs) if len(uavs) == 1 else ("core", vertices)
        if obstacle is overhang:
            corner = int(np.argmin(np.linalg.norm(core - [4.0, 3.5], axis=1)))
            ends = {("payload", 3), ("core", corner)}
        elif obstacle is contained:
            ends = {("payload", 2), ("payload", 3)}
        else:
            ends = {("core", 0), ("core", 2)}
        assert len(first[1]) == 1
        (first_index,) = first[1]
        assert {(first[0], first_index), (kind, index)} == ends
        # Both ends lie within |segment| |angle| of each other, and the
        # second is the farther one.
        assert 0.0 <= contact.next_feature.distance - contact.distance <= 3 * abs(angle) + 1e-12


def test_disc_and_parallel_contacts_have_no_next_feature() -> None:
    """A disc core repeats its one row; a contact segment's rows are its two ends."""
    contact = ring_contact(PAPER_SQUARE, disc((4.5, 4.0), 0.5))
    assert contact.next_feature is None and contact.rows[0] == contact.rows[1]
    assert ring_rows_floats(PAPER_SQUARE.tolist(), disc((4.5, 4.0), 0.5))[1][0] == 1.0
    obstacle, _ = parallel_case()
    contact = ring_contact(PAPER_SQUARE, obstacle)
    assert contact.next_feature is None
    assert [row[1] for row in contact.rows] == list(contact.witnesses)
    assert_float_path_matches(PAPER_SQUARE, obstacle)


def test_ring_orientation_does_not_matter() -> None:
    """A clockwise ring (same UAVs, reversed order of listing) gives the same
    h and the same weights per UAV."""
    rng = np.random.default_rng(12)
    for _ in range(30):
        p = convex_points(rng, 4, np.zeros(2), 2.0)  # CCW
        obstacle = convex_polygon(convex_points(rng, 5, rng.uniform(-5, 5, 2), 1.0))
        perm = [0, 3, 2, 1]  # UAV k of the CW ring is vertex perm[k] of the CCW one
        a, b = ring_contact(p, obstacle), ring_contact(p[perm], obstacle)
        assert a.distance == pytest.approx(b.distance, abs=EXACT_TOL)
        for wa, wb in zip(a.witnesses, b.witnesses):
            np.testing.assert_allclose(wa.weights[perm], wb.weights, atol=1e-12)
        assert_float_path_matches(p[perm], obstacle)


# ---------------------------------------------------------------- the obstacle type


def test_clockwise_polygon_is_reoriented() -> None:
    ccw = box(4.5, 4.75, 1.0, 2.5)
    cw = ccw[::-1]
    a, b = convex_polygon(ccw), convex_polygon(cw)
    assert b.vertices[0] == tuple(cw[0])  # vertex 0 stays first
    assert set(a.vertices) == set(b.vertices)
    np.testing.assert_allclose(b.array, cw[[0, 3, 2, 1]])
    assert ring_contact(PAPER_SQUARE, a).distance == ring_contact(PAPER_SQUARE, b).distance
    with pytest.raises(PolygonError, match="counter-clockwise"):
        ConvexObstacle(tuple(map(tuple, cw)))


def test_inflated_adds_to_the_radius() -> None:
    obstacle, _ = parallel_case()
    rounded = obstacle.inflated(0.25)
    assert rounded.radius == 0.25 and rounded.vertices == obstacle.vertices
    assert ring_contact(PAPER_SQUARE, rounded).distance == pytest.approx(0.75, abs=1e-15)


@pytest.mark.parametrize("vertices, radius, fragment", [
    ([[0, 0], [1, 1], [2, 2]], 0.0, "collinear (zero area)"),
    ([[0, 0], [1, 0], [2, 0], [1, 1]], 0.0, "vertices 0, 1, 2 are collinear"),
    ([[0, 0], [1, 0], [1, 1], [1, 1], [0, 1]], 0.0, "vertices 2 and 3 coincide"),
    ([[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]], 0.0, "not convex"),
    ([[0, 0], [1, 1], [1, 0], [0, 1]], 0.0, "not convex"),  # a bow-tie (zero signed area)
    # A pentagram: every turn the same way, but the boundary winds twice.
    ([[math.cos(a), math.sin(a)] for a in np.pi / 2 + 4 * np.pi / 5 * np.arange(5)], 0.0,
     "self-intersecting: the boundary winds 2 times"),
    ([[0, 0], [1, 0]], 0.0, "expected K >= 3"),
    ([[0, 0], [1, math.nan], [0, 1]], 0.0, "must be finite"),
    ([[0, 0], [1, 0], [0, 1]], -0.1, "radius must be finite and >= 0"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], 0.0, "expected K >= 3 [x, y] vertices"),
])
def test_bad_polygons_are_refused(vertices, radius: float, fragment: str) -> None:
    with pytest.raises(PolygonError) as info:
        convex_polygon(vertices, radius)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_point_distances_against_point_distance() -> None:
    rng = np.random.default_rng(13)
    core = convex_points(rng, 6, np.zeros(2), 2.0)
    obstacle = convex_polygon(core, 0.2)
    q = rng.uniform(-3, 3, (5, 7, 2))
    got = point_distances(q, obstacle)
    assert got.shape == (5, 7)
    expected = [[point_signed_distance(core, x) - 0.2 for x in row] for row in q]
    np.testing.assert_allclose(got, expected, atol=EXACT_TOL)
    assert (got < 0).any() and (got > 0).any()


def test_disc_point_distances_are_the_general_paths_bit_for_bit() -> None:
    """A disc's point_distances takes a short path; its floats must be those
    of the general enumeration (_pairs on a one-vertex core), at every scale
    from 1 mm to tens of metres, centres near and far from the origin."""
    rng = np.random.default_rng(5)
    for trial in range(60):
        centre = rng.normal(scale=10.0, size=2)
        obstacle = disc(tuple(centre), float(abs(rng.normal())))
        q = rng.normal(scale=[1e-3, 1.0, 30.0][trial % 3], size=(400, 2)) + centre * (trial % 2)
        general = _pairs(q.reshape(-1, 1, 2), obstacle.array).core_distance - obstacle.radius
        np.testing.assert_array_equal(point_distances(q, obstacle), general)
    assert point_distances(np.zeros((3, 5, 2)), disc((1.0, 0.0), 0.5)).shape == (3, 5)


def test_disc_is_a_point_core() -> None:
    d = disc((6.0, 5.6), 0.5)
    assert d.is_disc and d.vertices == ((6.0, 5.6),) and d.radius == 0.5
    # The paper's O1 at the start: nearest UAV 4 at (3, 5), h = |(3, 0.6)| - 0.5.
    contact = ring_contact(PAPER_SQUARE, d)
    assert contact.distance == pytest.approx(math.hypot(3.0, 0.6) - 0.5, abs=1e-15)
    np.testing.assert_array_equal(contact.witnesses[0].weights, [0, 0, 0, 1])
    with pytest.raises(PolygonError, match="radius"):
        disc((0.0, 0.0), math.inf)


# ---------------------------------------------------------------- the compiled rows


def test_compiled_rows_equal_the_float_rows_bit_for_bit() -> None:
    """controllers.convex_compiled.ring_rows (compiled when numba is
    installed) against ring_rows_floats: every float equal, on random convex
    pairs (disjoint and overlapping, inflated or not, either ring
    orientation), discs, and rings with an edge parallel to a box face
    (contact segments), all of which occur."""
    from controllers.convex_compiled import (
        ROW_SIZE,
        compiled_ring_rows,
        core_arguments,
        ring_rows,
    )

    rows_of = compiled_ring_rows if compiled_ring_rows is not None else ring_rows
    rng = np.random.default_rng(17)
    out = np.empty((2, ROW_SIZE))
    kinds = {"disc": 0, "segment": 0, "next feature": 0, "overlap": 0}
    for trial in range(3000):
        p = random_ring(rng)
        if trial % 10 == 0:
            obstacle = disc(tuple(rng.uniform(-3, 3, 2)), float(rng.uniform(0.3, 1.0)))
        elif trial % 10 == 1:  # a box whose face is parallel to ring edge 0-1
            edge = p[1] - p[0]
            yaw = math.atan2(edge[1], edge[0])
            normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)
            if normal @ (p[0] - p.mean(axis=0)) < 0:
                normal = -normal
            centre = (p[0] + p[1]) / 2 + normal * (0.5 + rng.uniform(0.01, 0.3)) \
                + edge * rng.uniform(-0.4, 0.4)
            obstacle = convex_polygon(box(*centre, rng.uniform(0.5, 3.0), 1.0, yaw))
        else:
            core = convex_points(rng, int(rng.integers(3, 8)), rng.uniform(-3, 3, 2),
                                 rng.uniform(0.3, 1.5))
            obstacle = convex_polygon(core, float(rng.choice([0.0, 0.1, 0.18])))
        (h1, w1), (h2, w2) = ring_rows_floats(p.tolist(), obstacle)
        rows_of(np.ascontiguousarray(p), *core_arguments(obstacle), PARALLEL_TOL, out)
        assert out.tolist() == [[h1, *w1], [h2, *w2]], trial
        if obstacle.is_disc:
            kinds["disc"] += 1
        elif h1 == h2 and w1 != w2 and w1[6:] == w2[6:]:
            kinds["segment"] += 1
        else:
            kinds["next feature"] += 1
        kinds["overlap"] += h1 + obstacle.radius < 0
    assert min(kinds.values()) >= 50, kinds
