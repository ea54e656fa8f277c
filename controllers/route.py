"""A route for the formation's centroid through the obstacle field (Section V).

The QP of eq. (19) is a local law: its CLF rows pull the centroid straight
at the target and the barrier rows push it off obstacles, so the centroid
can come to rest where the two balance (Section V's undesired equilibria).
This module answers the global question the QP cannot: is there a way
around, and which one.

**The centroid's free space.** Whatever shape the ring takes inside the
safe set of eqs. (5)-(7), it is a rhombus with side d whose diagonals are
|p_13| in [delta_min, delta_max] and |p_24| = sqrt(4 d^2 - |p_13|^2). A
rhombus is centrally symmetric about its centroid, so the distance from the
centroid to its boundary is its inradius

    r_in = |p_13| |p_24| / (4 d)         (half its altitude, area / (2 d)).

The product of the diagonals is concave in |p_13| on the interval, so its
least value, and hence the least inradius any admissible shape has, is at
an end of the interval (:func:`min_inradius`). Every obstacle must stay
outside the ring, so at every instant of every run the centroid is at least
that far from every obstacle (with the obstacles inflated by whatever the
QP inflates them by). A centroid path with that clearance is therefore
*necessary* for arrival: when none exists the target is unreachable for
this formation, whatever a controller does.

**The grid.** The clearance c(x) (signed distance from x to the nearest
obstacle) is 1-Lipschitz. Every point of a continuous path with clearance
>= c_min lies in a grid cell whose centre has clearance >= c_min - s/sqrt(2)
(s: the cell side), and consecutive cells along the path are 8-neighbours.
So when no 8-connected chain of such cells joins the start's cell to the
target's, no continuous path with clearance c_min exists either: the
:func:`plan_route` verdict "no route" is a proof, never a grid artefact.
The converse does not hold (a found route may need a squeeze the QP does not
find); the escape layer (:mod:`controllers.escape`) handles that by
blocking what it tried.

**Which route.** Among the routes with the hard clearance, Dijkstra's
algorithm picks the one of least cost, where a cell of clearance c costs
its length times 1 + w max(0, c_pref - c) / (c_pref - c_hard). c_pref is
the clearance at which the square formation passes in any orientation (its
circumradius d / sqrt(2) plus the margin), so wide detours are preferred
to gaps the formation has to shear through, by up to a factor 1 + w in
length. The chain of cell centres is then shortened by line of sight,
never onto a segment narrower than the chain it replaces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from controllers.convex import ConvexObstacle, point_distances

SQRT2 = math.sqrt(2.0)
_NEIGHBOURS = ((1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
               (1, 1, SQRT2), (1, -1, SQRT2), (-1, 1, SQRT2), (-1, -1, SQRT2))


def min_inradius(edge_length: float, delta_min: float, delta_max: float) -> float:
    """Least inradius of a ring in the safe set of eqs. (5)-(7) [m].

    The ring is a rhombus of side d with |p_13| in [delta_min, delta_max];
    r_in = |p_13| sqrt(4 d^2 - |p_13|^2) / (4 d), least at an end of the
    interval (the product of the diagonals is concave in |p_13|).
    """
    d = edge_length

    def inradius(diag13: float) -> float:
        return diag13 * math.sqrt(max(4.0 * d * d - diag13 * diag13, 0.0)) / (4.0 * d)

    return min(inradius(delta_min), inradius(delta_max))


def obstacle_clearance(points: np.ndarray, obstacles: Sequence[ConvexObstacle]) -> np.ndarray:
    """Signed distance from each point to the nearest obstacle [m].

    Args:
        points: (..., 2) [m].
        obstacles: convex obstacles (discs are points with a radius).
    Returns:
        (...) [m]; +inf without obstacles, negative inside one.
    """
    points = np.asarray(points, dtype=float)
    clearance = np.full(points.shape[:-1], np.inf)
    for obstacle in obstacles:
        lower_clearance(clearance, points, obstacle)
    return clearance


BOUND_MARGIN = 1e-6
"""[m] taken off :func:`lower_clearance`'s lower bound before it skips a
point: many times the rounding of the bound and of the distance at the
tens of metres of a scenario (it would stop covering them near 1e9 m), so a
skipped point's distance is never below its clearance."""


def lower_clearance(clearance: np.ndarray, points: np.ndarray,
                    obstacle: ConvexObstacle) -> None:
    """clearance = min(clearance, point_distances(points, obstacle)) in place,
    bit for bit, with the distance computed only at the points where it can
    be the smaller.

    Every point of the obstacle lies within R + r of the core's vertex
    centroid c (R: the core's largest vertex distance from c, r: the
    radius), so |q - c| - R - r is a lower bound on q's distance: a point
    whose bound (less BOUND_MARGIN) is not below its clearance keeps it.
    Near an obstacle added to a grid of others (a gap wall) that is a small
    part of the grid.

    Args:
        clearance: (...) [m], updated.
        points: (..., 2) [m], the same leading shape.
    """
    core = obstacle.array
    centre = core.mean(axis=0)
    reach = float(np.sqrt(((core - centre) ** 2).sum(axis=1)).max()) + obstacle.radius
    offset = points - centre
    bound = np.sqrt((offset * offset).sum(axis=-1)) - (reach + BOUND_MARGIN)
    near = ~(bound >= clearance)  # a NaN point is computed (and gets NaN, as in full)
    if near.all():
        np.minimum(clearance, point_distances(points, obstacle), out=clearance)
    elif near.any():
        clearance[near] = np.minimum(clearance[near], point_distances(points[near], obstacle))


def gap_obstacle(a: ConvexObstacle, b: ConvexObstacle) -> ConvexObstacle | None:
    """A wall across the gap between two obstacles: the segment joining the
    centroids of their cores, as a thin obstacle (the part of it inside the
    obstacles changes nothing), so a route may not pass between them.
    None when the cores' centroids coincide."""
    ca = np.mean(a.array, axis=0)
    cb = np.mean(b.array, axis=0)
    if float(np.linalg.norm(cb - ca)) < 1e-9:
        return None
    # A thin rectangle along the segment (the obstacle type needs area).
    direction = (cb - ca) / np.linalg.norm(cb - ca)
    normal = np.array([-direction[1], direction[0]]) * 1e-3
    corners = np.array([ca - normal, cb - normal, cb + normal, ca + normal])
    return ConvexObstacle(tuple(map(tuple, corners.tolist())), 0.0)


@dataclass(frozen=True)
class Route:
    """A centroid route, start to target.

    Attributes:
        points: polyline vertices, (K, 2) [m], from the start to the target.
        clearance: least obstacle clearance along the polyline [m].
    """

    points: np.ndarray
    clearance: float

    @property
    def length(self) -> float:
        """Polyline length [m]."""
        return float(np.sum(np.linalg.norm(np.diff(self.points, axis=0), axis=1)))


class ClearanceGrid:
    """The obstacle clearance at the centres of a square grid.

    Args:
        obstacles: convex obstacles, already inflated by the QP's margins.
        points: positions the grid must cover (start, target, ...), (N, 2) [m].
        resolution: cell side s [m].
        padding: extra space around the points and obstacles [m].
    """

    def __init__(self, obstacles: Sequence[ConvexObstacle], points: np.ndarray,
                 resolution: float, padding: float) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution!r}")
        self.obstacles = tuple(obstacles)
        self.resolution = float(resolution)
        extent = [np.asarray(points, dtype=float).reshape(-1, 2)]
        for obstacle in self.obstacles:
            extent.append(obstacle.array - obstacle.radius)
            extent.append(obstacle.array + obstacle.radius)
        extent = np.concatenate(extent)
        self.origin = extent.min(axis=0) - padding
        top = extent.max(axis=0) + padding
        self.shape = tuple(int(n) for n in np.ceil((top - self.origin) / resolution) + 1)
        ix, iy = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        self.centres = self.origin + resolution * np.stack([ix, iy], axis=-1)
        """(nx, ny, 2) [m]."""
        self.clearance = obstacle_clearance(self.centres, self.obstacles)
        """(nx, ny) [m]."""

    def adding(self, obstacle: ConvexObstacle) -> ClearanceGrid:
        """A copy of this grid with one more obstacle (inside its extent)."""
        grid = object.__new__(ClearanceGrid)
        grid.__dict__.update(self.__dict__)
        grid.obstacles = self.obstacles + (obstacle,)
        grid.clearance = self.clearance.copy()
        lower_clearance(grid.clearance, self.centres, obstacle)
        return grid

    def cell(self, point: np.ndarray) -> tuple[int, int]:
        """Index of the cell whose centre is nearest ``point`` (clipped to the grid)."""
        i, j = np.rint((np.asarray(point, dtype=float) - self.origin) / self.resolution)
        return (int(np.clip(i, 0, self.shape[0] - 1)), int(np.clip(j, 0, self.shape[1] - 1)))

    def free(self, hard_clearance: float) -> np.ndarray:
        """Cells that may hold a point of clearance >= hard_clearance:
        centre clearance >= hard_clearance - s / sqrt(2) (module docstring), (nx, ny) bool."""
        return self.clearance >= hard_clearance - self.resolution / SQRT2


def reachable(grid: ClearanceGrid, start: np.ndarray, goal: np.ndarray,
              hard_clearance: float) -> bool:
    """Whether an 8-connected chain of free cells (:meth:`ClearanceGrid.free`)
    joins the cells of ``start`` and ``goal`` (2,) [m]; False proves that no
    continuous centroid path with clearance ``hard_clearance`` exists."""
    free = grid.free(hard_clearance)
    source, sink = grid.cell(start), grid.cell(goal)
    free[source] = True
    if not free[sink]:
        return False
    labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=int))
    return bool(labels[source] == labels[sink])


def plan_route(grid: ClearanceGrid, start: np.ndarray, goal: np.ndarray,
               hard_clearance: float, preferred_clearance: float,
               detour_weight: float = 4.0) -> Route | None:
    """The least-cost centroid route from ``start`` to ``goal`` (module docstring).

    Args:
        grid: the clearance grid.
        start, goal: (2,) [m]. The start's cell counts as free (a state the
            QP keeps safe can sit on the grid's conservative boundary).
        hard_clearance: c_hard [m]; no route passes closer to an obstacle
            (up to the grid's s / sqrt(2)).
        preferred_clearance: c_pref > c_hard [m]; narrower passages cost more.
        detour_weight: w >= 0; 0 gives the shortest route.
    Returns:
        The route, or None when none exists: then no continuous path with
        clearance hard_clearance exists either.
    """
    free = grid.free(hard_clearance)
    source, sink = grid.cell(start), grid.cell(goal)
    free[source] = True
    if not free[sink]:
        return None
    span = max(preferred_clearance - hard_clearance, 1e-9)
    excess = np.clip(preferred_clearance - grid.clearance, 0.0, span) / span
    weight = (1.0 + detour_weight * excess).ravel()  # per unit length, per cell
    nx, ny = grid.shape
    index = np.arange(nx * ny).reshape(nx, ny)
    tails, heads, costs = [], [], []
    for di, dj, length in _NEIGHBOURS:
        # Moves from (i, j) to (i + di, j + dj) with both cells free.
        a = index[max(0, -di): nx - max(0, di), max(0, -dj): ny - max(0, dj)]
        b = index[max(0, di): nx - max(0, -di) or None, max(0, dj): ny - max(0, -dj) or None]
        ok = free.ravel()[a] & free.ravel()[b]
        a, b = a[ok], b[ok]
        tails.append(a)
        heads.append(b)
        # Trapezoidal: half the move in each cell, times the grid side.
        costs.append(0.5 * length * grid.resolution * (weight[a] + weight[b]))
    graph = sparse.csr_matrix((np.concatenate(costs), (np.concatenate(tails),
                                                      np.concatenate(heads))),
                              shape=(nx * ny, nx * ny))
    src, dst = int(index[source]), int(index[sink])
    distance, predecessors = csgraph.dijkstra(graph, indices=src, return_predecessors=True)
    if not np.isfinite(distance[dst]):
        return None
    chain = [dst]
    while chain[-1] != src:
        chain.append(int(predecessors[chain[-1]]))
    chain.reverse()
    flat = np.array(chain)
    cells = grid.centres.reshape(-1, 2)[flat].copy()
    cells[0], cells[-1] = start, goal
    return _shortcut(grid, cells, preferred_clearance)


def _clearance_bound(grid: ClearanceGrid, points: np.ndarray) -> np.ndarray:
    """A lower bound on the obstacle clearance at ``points`` (N, 2) [m]: the
    nearest cell centre's clearance minus the distance to that centre (the
    clearance is 1-Lipschitz)."""
    ij = np.rint((points - grid.origin) / grid.resolution).astype(int)
    ij[:, 0] = np.clip(ij[:, 0], 0, grid.shape[0] - 1)
    ij[:, 1] = np.clip(ij[:, 1], 0, grid.shape[1] - 1)
    centres = grid.centres[ij[:, 0], ij[:, 1]]
    return grid.clearance[ij[:, 0], ij[:, 1]] - np.linalg.norm(points - centres, axis=1)


SHORTCUT_CHUNK = 16
"""Candidate segments :func:`_shortcut` checks in one pass (the greedy's
decisions are those of checking them one by one)."""


def _segment_clearances(grid: ClearanceGrid, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """A lower bound on the least obstacle clearance along each segment
    starts[k]-ends[k] ((K, 2) each) [m]: :func:`_clearance_bound` at samples
    s / 4 apart (n = ceil(length / (s / 4)) + 1 of them, at least 2), minus
    s / 8. The samples of every segment go through one call; each one's
    floats are those of taking the segment alone."""
    deltas = ends - starts
    spacing = 0.25 * grid.resolution
    counts = [max(2, int(math.ceil(float(np.linalg.norm(d)) / spacing)) + 1) for d in deltas]
    fractions = np.concatenate([np.linspace(0.0, 1.0, n) for n in counts])
    segment = np.repeat(np.arange(len(counts)), counts)
    samples = starts[segment] + fractions[:, None] * deltas[segment]
    offsets = np.cumsum([0] + counts[:-1])
    return np.minimum.reduceat(_clearance_bound(grid, samples), offsets) - 0.125 * grid.resolution


def _shortcut(grid: ClearanceGrid, cells: np.ndarray, preferred_clearance: float) -> Route:
    """Line-of-sight shortening of a chain of points: from each kept point,
    go to the last later point up to which every straight segment is at
    least as wide as the chain it replaces (capped at c_pref), to within one
    cell side (both widths are grid bounds, each up to s / sqrt(2) low).
    The candidates from a kept point are checked SHORTCUT_CHUNK at a time."""
    chain_clearance = _clearance_bound(grid, cells).tolist()
    count = len(cells)
    kept, i = [0], 0
    while i < count - 1:
        j = i + 1
        narrowest = min(chain_clearance[i], chain_clearance[i + 1])
        blocked = False
        while j + 1 < count and not blocked:
            stop = min(count, j + 1 + SHORTCUT_CHUNK)
            widths = _segment_clearances(grid, np.broadcast_to(cells[i], (stop - j - 1, 2)),
                                         cells[j + 1:stop]).tolist()
            for width in widths:  # the segment i -> j + 1, replacing the chain i .. j + 1
                narrowest = min(narrowest, chain_clearance[j + 1])
                if width < min(narrowest, preferred_clearance) - grid.resolution:
                    blocked = True
                    break
                j += 1
        kept.append(j)
        i = j
    points = cells[kept]
    clearance = (float(np.min(_segment_clearances(grid, points[:-1], points[1:])))
                 if len(points) > 1 else math.inf)
    return Route(points=points, clearance=clearance)
