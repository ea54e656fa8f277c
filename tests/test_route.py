"""The centroid route planner (controllers/route.py) against brute force.

- min_inradius against rhombi built vertex by vertex over the whole
  admissible |p_13| interval;
- reachability against a flood fill on a grid four times finer, with exact
  clearances, in both directions of the module's Lipschitz argument;
- routes against a brute-force shortest path on that finer grid;
- the enclosed target and the gap walls.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import route
from controllers.convex import convex_polygon, disc, point_distances
from controllers.route import (
    ClearanceGrid,
    gap_obstacle,
    lower_clearance,
    min_inradius,
    obstacle_clearance,
    plan_route,
    reachable,
)


def rhombus(d: float, diag13: float) -> np.ndarray:
    """Ring 1-2-3-4 with side d and |p_13| = diag13, centred at the origin."""
    half13, half24 = diag13 / 2, math.sqrt(d * d - (diag13 / 2) ** 2)
    return np.array([[half13, 0.0], [0.0, half24], [-half13, 0.0], [0.0, -half24]])


def centroid_to_boundary(ring: np.ndarray) -> float:
    """Least distance from the ring's centroid to its four edges, by sampling them."""
    c = ring.mean(axis=0)
    s = np.linspace(0.0, 1.0, 2001)[:, None]
    best = math.inf
    for k in range(4):
        a, b = ring[k], ring[(k + 1) % 4]
        best = min(best, float(np.min(np.linalg.norm(a + s * (b - a) - c, axis=1))))
    return best


@pytest.mark.parametrize("d, dmin, dmax", [(2.0, 1.0, 3.87), (2.0, 2.0, 3.0), (1.5, 0.5, 2.9)])
def test_min_inradius_is_the_least_over_admissible_rhombi(d, dmin, dmax):
    brute = min(centroid_to_boundary(rhombus(d, x)) for x in np.linspace(dmin, dmax, 101))
    assert min_inradius(d, dmin, dmax) == pytest.approx(brute, abs=2e-4)


def fine_flood(obstacles, origin, top, step, start, goal, clearance_needed):
    """Brute force: BFS over an 8-connected grid of pitch ``step``, each node
    free when its exact clearance is >= clearance_needed. Returns
    (reachable, shortest path length or inf) with Dijkstra-free BFS on steps
    (the length is the 8-connected path's length, via a second pass)."""
    xs = np.arange(origin[0], top[0] + step / 2, step)
    ys = np.arange(origin[1], top[1] + step / 2, step)
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    free = obstacle_clearance(pts, obstacles) >= clearance_needed
    s = tuple(np.rint((np.asarray(start) - origin) / step).astype(int))
    g = tuple(np.rint((np.asarray(goal) - origin) / step).astype(int))
    free[s] = True
    if not free[g]:
        return False, math.inf
    # Dijkstra with 1 / sqrt(2) steps, written out with a bucket-free heap.
    import heapq
    dist = {s: 0.0}
    heap = [(0.0, s)]
    while heap:
        c, (i, j) = heapq.heappop(heap)
        if (i, j) == g:
            return True, c * step
        if c > dist[(i, j)]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < free.shape[0] and 0 <= b < free.shape[1] and free[a, b]:
                    new = c + math.hypot(di, dj)
                    if new < dist.get((a, b), math.inf):
                        dist[(a, b)] = new
                        heapq.heappush(heap, (new, (a, b)))
    return False, math.inf


def random_field(rng, count):
    return [disc(rng.uniform([1.0, -2.0], [5.0, 2.0]), rng.uniform(0.3, 0.9))
            for _ in range(count)]


@pytest.mark.parametrize("seed", range(8))
def test_reachability_agrees_with_a_finer_flood_fill(seed):
    rng = np.random.default_rng(seed)
    obstacles = random_field(rng, int(rng.integers(3, 8)))
    start, goal = np.array([-0.5, 0.0]), np.array([6.5, 0.0])
    hard = 0.45
    grid = ClearanceGrid(obstacles, np.array([start, goal]), resolution=0.1, padding=0.3)
    top = grid.origin + grid.resolution * (np.array(grid.shape) - 1)
    verdict = reachable(grid, start, goal, hard)
    # Soundness: a continuous path with clearance >= hard (found on the fine
    # grid, whose nodes carry exact clearances) means the planner says yes.
    fine_yes, _ = fine_flood(obstacles, grid.origin, top, 0.05, start, goal, hard + 0.02)
    if fine_yes:
        assert verdict
    # Conversely a "yes" is at most one cell side optimistic.
    if verdict:
        coarse_yes, _ = fine_flood(obstacles, grid.origin, top, 0.05, start, goal,
                                   hard - grid.resolution)
        assert coarse_yes
    route = plan_route(grid, start, goal, hard, 1.2, detour_weight=0.0)
    assert (route is not None) == verdict


@pytest.mark.parametrize("seed", range(6))
def test_shortest_route_matches_brute_force_and_keeps_its_clearance(seed):
    rng = np.random.default_rng(100 + seed)
    obstacles = random_field(rng, 4)
    start, goal = np.array([-0.5, 0.3]), np.array([6.5, -0.2])
    hard = 0.3
    grid = ClearanceGrid(obstacles, np.array([start, goal]), resolution=0.1, padding=0.5)
    route = plan_route(grid, start, goal, hard, hard + 1e-6, detour_weight=0.0)
    top = grid.origin + grid.resolution * (np.array(grid.shape) - 1)
    ok, brute = fine_flood(obstacles, grid.origin, top, 0.05, start, goal, hard)
    if not ok:
        return
    assert route is not None
    np.testing.assert_allclose(route.points[0], start)
    np.testing.assert_allclose(route.points[-1], goal)
    # Exact clearance along every segment, sampled at 5 mm.
    for a, b in zip(route.points[:-1], route.points[1:]):
        s = np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / 0.005)))[:, None]
        assert obstacle_clearance(a + s * (b - a), obstacles).min() >= hard - grid.resolution
    # No longer than the brute-force 8-connected path (which is itself at most
    # ~8 % above the true shortest), and no shorter than the straight line.
    assert route.length <= brute * 1.02 + 0.1
    assert route.length >= float(np.linalg.norm(goal - start)) - 1e-9


def test_enclosed_target_is_unreachable_and_an_open_gap_is_not():
    d, dmin, dmax = 2.0, 1.0, 3.87
    r_in = min_inradius(d, dmin, dmax)
    target = np.array([0.0, 0.0])
    start = np.array([-8.0, 0.0])

    def ring_of_discs(gap):
        # 8 discs on a circle of radius 4 around the target, with ``gap``
        # between neighbours' surfaces.
        n, rho = 8, 4.0
        chord = 2 * rho * math.sin(math.pi / n)
        radius = (chord - gap) / 2
        return [disc((rho * math.cos(2 * math.pi * k / n), rho * math.sin(2 * math.pi * k / n)),
                     radius) for k in range(n)]

    narrow = ring_of_discs(gap=2 * r_in - 0.3)  # narrower than any admissible ring
    grid = ClearanceGrid(narrow, np.array([start, target]), 0.1, 1.0)
    assert not reachable(grid, start, target, r_in)
    wide = ring_of_discs(gap=2 * r_in + 0.4)
    grid = ClearanceGrid(wide, np.array([start, target]), 0.1, 1.0)
    assert reachable(grid, start, target, r_in)


def test_gap_wall_sends_the_route_around_the_pair():
    a, b = disc((3.0, 1.5), 0.5), disc((3.0, -1.5), 0.5)
    start, goal = np.array([0.0, 0.0]), np.array([6.0, 0.0])
    grid = ClearanceGrid([a, b], np.array([start, goal]), 0.1, 2.5)
    straight = plan_route(grid, start, goal, 0.5, 0.6, detour_weight=0.0)
    assert straight is not None and straight.length == pytest.approx(6.0, abs=0.05)
    walled = grid.adding(gap_obstacle(a, b))
    around = plan_route(walled, start, goal, 0.5, 0.6, detour_weight=0.0)
    assert around is not None
    # Around a disc pair whose outer surfaces are at |y| = 2: the route must
    # pass |y| >= 2 + 0.5 - one cell at x = 3.
    assert np.abs(around.points[:, 1]).max() >= 2.4
    assert around.length > 6.5


@pytest.mark.parametrize("seed", range(4))
def test_pruned_clearance_is_the_full_minimum_bit_for_bit(seed: int) -> None:
    """obstacle_clearance and ClearanceGrid.adding skip the points an
    obstacle's bounding disc cannot reach (lower_clearance); the result must
    be the minimum over every obstacle's point_distances at every point,
    computed in full, to the last bit: discs and polygons, overlapping,
    touching the grid's edge and far off it."""
    rng = np.random.default_rng(seed)
    obstacles = [disc(tuple(rng.uniform(-5, 5, 2)), float(rng.uniform(0.1, 1.5)))
                 for _ in range(4)]
    for _ in range(3):
        centre = rng.uniform(-6, 6, 2)
        angles = np.sort(rng.uniform(0, 2 * np.pi, 5))
        obstacles.append(convex_polygon(centre + rng.uniform(0.3, 2.0)
                                        * np.c_[np.cos(angles), np.sin(angles)],
                                        float(rng.uniform(0.0, 0.4))))
    points = rng.uniform(-9, 9, (70, 60, 2))
    full = np.full(points.shape[:-1], np.inf)
    for obstacle in obstacles:
        full = np.minimum(full, point_distances(points, obstacle))
    np.testing.assert_array_equal(obstacle_clearance(points, obstacles), full)
    grid = ClearanceGrid(obstacles[:-1], np.array([[-5.0, -5.0], [5.0, 5.0]]), 0.1, padding=1.0)
    walled = grid.adding(obstacles[-1])
    expected = np.minimum(grid.clearance, point_distances(grid.centres, obstacles[-1]))
    np.testing.assert_array_equal(walled.clearance, expected)
    assert not np.array_equal(walled.clearance, grid.clearance)  # the new obstacle counts
    skipped = np.full(points.shape[:-1], -np.inf)  # nothing can be below: nothing is computed
    lower_clearance(skipped, points, obstacles[0])
    assert np.all(skipped == -np.inf)
    odd = np.array([[np.nan, 0.0], [0.0, 0.0]])  # a NaN point is not skipped
    clearance = np.array([1.0, 1.0])
    lower_clearance(clearance, odd, disc((50.0, 50.0), 0.5))
    assert np.isnan(clearance[0]) and clearance[1] == 1.0


def _shortcut_one_by_one(grid: ClearanceGrid, cells: np.ndarray, preferred: float):
    """route._shortcut's specification, checking one candidate segment at a
    time: each segment's bound from its own samples, s / 4 apart."""
    def segment(a, b):
        n = max(2, int(math.ceil(float(np.linalg.norm(b - a)) / (0.25 * grid.resolution))) + 1)
        samples = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        return float(np.min(route._clearance_bound(grid, samples))) - 0.125 * grid.resolution

    chain = route._clearance_bound(grid, cells)
    kept, i = [0], 0
    while i < len(cells) - 1:
        j = i + 1
        while j + 1 < len(cells):
            needed = min(float(np.min(chain[i:j + 2])), preferred) - grid.resolution
            if segment(cells[i], cells[j + 1]) < needed:
                break
            j += 1
        kept.append(j)
        i = j
    points = cells[kept]
    return points, min(segment(points[k], points[k + 1]) for k in range(len(points) - 1))


@pytest.mark.parametrize("seed", range(6))
def test_shortcut_checks_in_chunks_what_one_by_one_would(seed: int) -> None:
    """The line-of-sight shortening checks up to SHORTCUT_CHUNK segments in
    one pass; the kept points and the route's clearance must be those of
    checking each segment alone, bit for bit, on wandering chains through an
    obstacle field (long runs of clear sight and early blocks alike)."""
    rng = np.random.default_rng(100 + seed)
    obstacles = [disc(tuple(rng.uniform(-4, 4, 2)), float(rng.uniform(0.2, 1.0)))
                 for _ in range(5)]
    grid = ClearanceGrid(obstacles, np.array([[-5.0, -5.0], [5.0, 5.0]]), 0.1, padding=1.0)
    steps = rng.normal(scale=0.15, size=(int(rng.integers(20, 90)), 2)) + rng.normal(scale=0.1,
                                                                                   size=2)
    cells = np.cumsum(steps, axis=0) + rng.uniform(-3, 3, 2)
    kept_points, clearance = _shortcut_one_by_one(grid, cells, 0.8)
    got = route._shortcut(grid, cells, 0.8)
    np.testing.assert_array_equal(got.points, kept_points)
    assert got.clearance == clearance
    assert 2 <= len(got.points) <= len(cells)
