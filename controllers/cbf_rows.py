"""Row families of the eq. (19) QP: one class per group of constraint rows.

Each family knows its row count, the columns each row fills (the sparsity
pattern, fixed for the life of the QP), its row names, how to fill its rows
at a state, and the function of the positions whose time derivative along
p_dot = u its rows' u-part is (:meth:`RowFamily.differentiated`, the finite
-difference test's hook). :class:`~controllers.cbf_qp.CbfQp` lays the
families out in the order of :func:`row_families` and owns the solvers.

Filling runs at the control rate, so it is written in Python floats (a
float operation costs ~50 ns here, a numpy call ~1-2 us): each family
appends its values to shared lists, in the order of its ``columns``, and
:class:`~controllers.cbf_qp.CbfQp` writes them with one call per buffer.
With numba installed, the ring's and the discs' families are filled by
the compiled kernel of :mod:`controllers.rows_compiled` instead, written
term for term as the ``fill`` methods here (the same floats); these
methods stay the reference, the path without numba, and the convex
families' fill.

Barrier families (``barrier = True``) carry the sampled-data bound of
:mod:`controllers.sampled_data` when the QP has a zero-order-hold period,
and the relaxed bound (u = 0 feasible) the QP falls back to when the rows
have no solution.

Every row without a slack has its bound capped at |A_r|_1 u_max + 1, the
largest value A_r u can take inside the box (so the feasible set is
unchanged); the cap keeps far-away barriers (gamma h^3 ~ 1e3) from
inflating OSQP's relative tolerance for the rows that matter.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from controllers.convex import (
    PARALLEL_TOL,
    ConvexObstacle,
    ring_rows_floats,
    vehicle_contact_floats,
)
from controllers.convex_compiled import ROW_SIZE, compiled_ring_rows, core_arguments
from controllers.geometry import EDGES, shape_barrier
from controllers.sampled_data import ZohBounds

EDGE_RHS_FLUSH = 1e-12
"""Edge right-hand sides -k (|p_ij| - d) below this [m/s] are set to 0.

They are round-off once the runner's projection has made the ring exact;
flushing them keeps OSQP's lower bounds unchanged from step to step (so
they need no update) and changes each row by < 1e-12, far below the 1e-7
solver tolerance."""

NORM_EPS = 1e-12
_EDGE_PAIRS = tuple((int(i), int(j)) for i, j in EDGES)
_U_COLUMNS = tuple(range(8))


class RingFloats:
    """The ring's geometry at one state, in Python floats, shared by the families.

    Attributes:
        xs, ys: UAV coordinates, 4 each [m].
        edges: per ring edge (x_i, y_i, dx, dy, |p_ij|^2) with (dx, dy) =
            p_i - p_j, in EDGES order [m, m^2]
            (:func:`controllers.geometry.closest_boundary_point`'s input).
        dx13, dy13, d13: p_1 - p_3 and |p_13| [m].
        projection_allowance: e_p of the sampled-data bound at this state [m]
            (0 without it).
    """

    __slots__ = ("xs", "ys", "edges", "dx13", "dy13", "d13", "projection_allowance")

    def __init__(self) -> None:
        self.xs: tuple[float, ...] = ()
        self.ys: tuple[float, ...] = ()
        self.edges: list[tuple[float, float, float, float, float]] = []
        self.dx13 = self.dy13 = self.d13 = 0.0
        self.projection_allowance = 0.0

    def update(self, p: np.ndarray) -> None:
        """Refresh from positions p (4, 2) [m]."""
        (x1, y1), (x2, y2), (x3, y3), (x4, y4) = p.tolist()
        xs, ys = (x1, x2, x3, x4), (y1, y2, y3, y4)
        self.xs, self.ys = xs, ys
        edges = []
        for i, j in _EDGE_PAIRS:
            dx, dy = xs[i] - xs[j], ys[i] - ys[j]
            edges.append((xs[i], ys[i], dx, dy, dx * dx + dy * dy))
        self.edges = edges
        dx, dy = x1 - x3, y1 - y3
        self.dx13, self.dy13 = dx, dy
        self.d13 = math.sqrt(dx * dx + dy * dy)


class RowFamily:
    """A group of rows lower <= A x <= upper of eq. (19), x = [u (8), zeta (2)].

    Attributes:
        num_rows: rows in the family.
        names: one label per row.
        columns: per row, the columns ``fill`` writes at every state.
        constants: (row, column, value) entries that never change (the
            slacks' -1, the box's identity); part of the sparsity pattern.
        equality: rows are equalities (lower = upper, written by ``fill``).
        fixed_bounds: (lower, upper) of rows whose bounds never change
            (``fill`` is not called), or None.
        barrier: rows are obstacle barriers: ``fill`` appends the bounds
            with u = 0 feasible to ``relaxed`` (sampled-data QPs only) and
            records h per row in ``h``.
    """

    num_rows: int = 0
    names: tuple[str, ...] = ()
    columns: tuple[tuple[int, ...], ...] = ()
    constants: tuple[tuple[int, int, float], ...] = ()
    equality = False
    fixed_bounds: tuple[float, float] | None = None
    barrier = False

    def fill(self, ring: RingFloats, vals: list[float], upper: list[float],
             relaxed: list[float]) -> None:
        """Append this state's matrix values (row by row, in ``columns``
        order) to ``vals`` and each row's upper bound to ``upper``."""
        raise NotImplementedError

    def differentiated(self, p: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """f with A_r[:8] u = d/dt f(p + t u)_r at t = 0 for every row r,
        witnesses (lambda*, vertex, ...) frozen at the state p (4, 2) [m];
        f maps (4, 2) to (num_rows,)."""
        raise NotImplementedError


def _sampled(bound: float, clearance: float, period: float, relaxed: list[float]) -> float:
    """min(bound, clearance / T) with clearance = max(h, 0) - c (inside a
    barrier: never deeper), recording the relaxed bound
    min(bound, max(clearance / T, 0)) (u = 0 feasible)."""
    sampled = clearance / period
    relaxed.append(min(bound, max(sampled, 0.0)))
    return min(bound, sampled)


class EdgeRows(RowFamily):
    """Eq. (4) with stabilization: <u_i - u_j, e_ij> = -k (|p_ij| - d), 4 rows.

    Right-hand sides below EDGE_RHS_FLUSH are round-off of an exact ring and
    are set to 0, so that an unchanged ring leaves OSQP's lower bounds
    untouched. Differentiates |p_ij|."""

    num_rows = 4
    equality = True

    def __init__(self, edge_length: float, edge_stabilization: float) -> None:
        self.edge_length, self.gain = edge_length, edge_stabilization
        self.names = tuple(f"edge({i + 1},{j + 1})" for i, j in _EDGE_PAIRS)
        self.columns = tuple((2 * i, 2 * i + 1, 2 * j, 2 * j + 1) for i, j in _EDGE_PAIRS)

    def fill(self, ring, vals, upper, relaxed):
        k_edge, d, sqrt = self.gain, self.edge_length, math.sqrt
        for _, _, dx, dy, n2 in ring.edges:
            n = sqrt(n2)
            ux, uy = dx / n, dy / n
            vals += (ux, uy, -ux, -uy)
            r = -k_edge * (n - d)
            upper.append(r if abs(r) >= EDGE_RHS_FLUSH else 0.0)

    def differentiated(self, p):
        pairs = np.array(_EDGE_PAIRS)
        return lambda q: np.linalg.norm(q[pairs[:, 0]] - q[pairs[:, 1]], axis=1)


class ShapeRows(RowFamily):
    """Eq. (7): -<u_1 - u_3, e_13> (dmin + dmax - 2|p_13|) <= eta h_s^3, 1 row.

    Differentiates -h_s; ``h_s`` holds eq. (6) at the last state [m^2]."""

    num_rows = 1
    names = ("shape",)
    columns = ((0, 1, 4, 5),)

    def __init__(self, eta: float, delta_min: float, delta_max: float, u_max: float) -> None:
        self.eta, self.delta_min, self.delta_max, self.u_max = eta, delta_min, delta_max, u_max
        self.h_s = 0.0

    def fill(self, ring, vals, upper, relaxed):
        dx, dy, d13 = ring.dx13, ring.dy13, ring.d13
        h_s = shape_barrier(d13, self.delta_min, self.delta_max)
        self.h_s = h_s
        g = -(self.delta_min + self.delta_max - 2.0 * d13) / d13
        vals += (g * dx, g * dy, -g * dx, -g * dy)
        upper.append(min(self.eta * h_s ** 3,
                         2.0 * abs(g) * (abs(dx) + abs(dy)) * self.u_max + 1.0))

    def differentiated(self, p):
        def minus_h_s(q):
            r = np.linalg.norm(q[0] - q[2])
            return np.array([-(r - self.delta_min) * (self.delta_max - r)])
        return minus_h_s


class ClfTargetRows(RowFamily):
    """Eq. (19)'s first CLF row, mean centroid:
    <sum_k u_k, p_cT> + beta_T |p_cT|^2 <= zeta_1, 1 row.
    Differentiates 4 U_1 = 2 |p_cT|^2."""

    num_rows = 1
    names = ("clf_target",)
    columns = (_U_COLUMNS,)
    constants = ((0, 8, -1.0),)

    def __init__(self, target: tuple[float, float], beta_T: float) -> None:
        self.target = (float(target[0]), float(target[1]))
        self.beta_T = beta_T

    def fill(self, ring, vals, upper, relaxed):
        (x1, x2, x3, x4), (y1, y2, y3, y4) = ring.xs, ring.ys
        cx, cy = 0.25 * (x1 + x2 + x3 + x4), 0.25 * (y1 + y2 + y3 + y4)
        tx, ty = cx - self.target[0], cy - self.target[1]
        vals += (tx, ty) * 4
        upper.append(-self.beta_T * (tx * tx + ty * ty))

    def differentiated(self, p):
        target = np.array(self.target)
        return lambda q: np.array([2.0 * float(np.sum((q.mean(axis=0) - target) ** 2))])


class ClfCircleRows(RowFamily):
    """Eq. (19)'s second CLF row, mean centroid:
    (|p_1c| - R) <u_1 - u_c, e_1c> + beta_c (|p_1c| - R)^2 <= zeta_2, 1 row.
    Differentiates U_2 = (|p_1c| - R)^2 / 2."""

    num_rows = 1
    names = ("clf_circle",)
    columns = (_U_COLUMNS,)
    constants = ((0, 9, -1.0),)

    def __init__(self, standoff_radius: float, beta_c: float) -> None:
        self.standoff_radius, self.beta_c = standoff_radius, beta_c

    def fill(self, ring, vals, upper, relaxed):
        (x1, x2, x3, x4), (y1, y2, y3, y4) = ring.xs, ring.ys
        cx, cy = 0.25 * (x1 + x2 + x3 + x4), 0.25 * (y1 + y2 + y3 + y4)
        qx, qy = x1 - cx, y1 - cy
        r1c = math.sqrt(qx * qx + qy * qy)
        err = r1c - self.standoff_radius
        s_c = err / max(r1c, NORM_EPS)
        vx, vy = s_c * qx, s_c * qy
        vals += (0.75 * vx, 0.75 * vy) + (-0.25 * vx, -0.25 * vy) * 3
        upper.append(-self.beta_c * err * err)

    def differentiated(self, p):
        return lambda q: np.array(
            [0.5 * (np.linalg.norm(q[0] - q.mean(axis=0)) - self.standoff_radius) ** 2])


class DiscObstacleRows(RowFamily):
    """Eq. (18), one row per disc obstacle at its lambda*-point:
    -<u_lambda*_m, n_m> <= gamma h_m^3 + kappa h_m, n_m = unit(p_lambda*_m,o),
    h_m = |p_lambda*_m,o| - R_o. Eq. (18) divided by |p_lambda*_m,o| > 0,
    which leaves the half-space unchanged and keeps the rows unit-scaled.
    With a hold period T the bound is also <= (h_m - c(r)) / T,
    c(r) = rotation_margin(r) + e_p at r = |p_lambda*_m,o|
    (:mod:`controllers.sampled_data`).

    Differentiates -h_m with lambda* frozen. ``block`` holds, per obstacle,
    [lambda* weights (4), p_lambda* (2), h_m] at the last state (7 M floats)."""

    barrier = True

    def __init__(self, centers: np.ndarray, radii: np.ndarray, gamma: float, kappa: float,
                 u_max: float, zoh: ZohBounds | None) -> None:
        self.centers, self.radii = centers, radii
        self.obstacles = [(float(c[0]), float(c[1]), float(r)) for c, r in zip(centers, radii)]
        self.gamma, self.kappa, self.u_max, self.zoh = gamma, kappa, u_max, zoh
        self.num_rows = len(self.obstacles)
        self.names = tuple(f"obstacle{m + 1}" for m in range(self.num_rows))
        self.columns = (_U_COLUMNS,) * self.num_rows
        self.block: list[float] = []
        self.h: list[float] = []

    def fill(self, ring, vals, upper, relaxed):
        # closest_boundary_point and ZohBounds.rotation_margin inlined, min/max
        # as comparisons (same operands in the same order, so bit for bit the
        # same floats, NaN included): this loop is most of the assembly's cost.
        gamma, kappa, u_max, zoh, edges = self.gamma, self.kappa, self.u_max, self.zoh, ring.edges
        e_p = ring.projection_allowance
        sqrt, inf = math.sqrt, math.inf
        if zoh is not None:
            period = zoh.period
            tt, ww = period * period, zoh.edge_rate * zoh.edge_rate
            tv, wv = period * zoh.vertex_speed, zoh.edge_rate * zoh.vertex_speed
        lam: list[float] = []
        hs: list[float] = []
        first_x, first_y = edges[0][0], edges[0][1]
        for ox, oy, radius in self.obstacles:
            best, best_r, best_t, best_x, best_y = inf, 0, 0.0, first_x, first_y
            r = 0
            for xi, yi, ex, ey, n2 in edges:
                t = ((ox - xi) * ex + (oy - yi) * ey) / -n2
                if t < 0.0:
                    t = 0.0
                elif 1.0 < t:
                    t = 1.0
                px, py = xi - t * ex, yi - t * ey
                dist2 = (px - ox) * (px - ox) + (py - oy) * (py - oy)
                if dist2 < best:
                    best, best_r, best_t, best_x, best_y = dist2, r, t, px, py
                r += 1
            w = [0.0, 0.0, 0.0, 0.0]
            i, j = _EDGE_PAIRS[best_r]
            w[i] = 1.0 - best_t
            w[j] += best_t
            dist = sqrt(best)
            h = dist - radius
            lam += w
            lam += (best_x, best_y, h)
            hs.append(h)
            nx, ny = (best_x - ox) / dist, (best_y - oy) / dist
            w0, w1, w2, w3 = w
            vals += (-w0 * nx, -w0 * ny, -w1 * nx, -w1 * ny,
                     -w2 * nx, -w2 * ny, -w3 * nx, -w3 * ny)
            # The weights sum to 1, so |A_r|_1 = |nx| + |ny|.
            bound = gamma * h ** 3 + kappa * h
            cap = ((nx if nx >= 0.0 else -nx) + (ny if ny >= 0.0 else -ny)) * u_max + 1.0
            if cap < bound:
                bound = cap
            if zoh is not None:  # _sampled, inlined (the paper's hot loop)
                margin = tt * (ww * (dist + tv) * 0.5 + wv)
                sampled = ((0.0 if 0.0 > h else h) - margin - e_p) / period
                floor = 0.0 if 0.0 > sampled else sampled
                relaxed.append(floor if floor < bound else bound)
                if sampled < bound:
                    bound = sampled
            upper.append(bound)
        self.block, self.h = lam, hs

    def differentiated(self, p):
        weights = np.array(self.block_at(p)).reshape(-1, 7)[:, :4]
        centers, radii = self.centers, self.radii
        return lambda q: -(np.linalg.norm(weights @ q - centers, axis=1) - radii)

    def block_at(self, p: np.ndarray) -> list[float]:
        """``block`` at the state p (4, 2) [m], without touching any QP buffer."""
        ring = RingFloats()
        ring.update(p)
        saved = self.block, self.h
        self.fill(ring, [], [], [])
        block = self.block
        self.block, self.h = saved
        return block


class VehicleDiscRows(RowFamily):
    """Per-vehicle footprint barriers against disc obstacles (safety extension):
    -<u_k, unit(p_k,o)> <= gamma h + kappa h, h = |p_k,o| - R_o - r_v, one row
    per (obstacle, UAV), obstacle-major. With a hold period T the bound is
    also <= (h - e_p) / T, exact between samples (|p + t u - o| is convex in t).
    Differentiates -|p_k,o|; ``h`` holds the rows' h at the last state (4 M) [m]."""

    barrier = True

    def __init__(self, centers: np.ndarray, radii: np.ndarray, vehicle_radius: float,
                 gamma: float, kappa: float, u_max: float, zoh: ZohBounds | None) -> None:
        self.centers = centers
        self.obstacles = [(float(c[0]), float(c[1]), float(r) + vehicle_radius)
                          for c, r in zip(centers, radii)]
        self.gamma, self.kappa, self.u_max, self.zoh = gamma, kappa, u_max, zoh
        m_obs = len(self.obstacles)
        self.num_rows = 4 * m_obs
        self.names = tuple(f"vehicle{k + 1}_obstacle{m + 1}" for m in range(m_obs)
                           for k in range(4))
        self.columns = tuple((2 * k, 2 * k + 1) for _ in range(m_obs) for k in range(4))
        self.h: list[float] = [math.inf] * self.num_rows

    def fill(self, ring, vals, upper, relaxed):
        # min/max/abs as comparisons on the same operands (bit for bit the
        # same floats, NaN included), as in DiscObstacleRows.fill.
        gamma, kappa, u_max, zoh = self.gamma, self.kappa, self.u_max, self.zoh
        xs, ys, sqrt = ring.xs, ring.ys, math.sqrt
        e_p = ring.projection_allowance
        period = zoh.period if zoh is not None else 0.0
        hs = []
        for ox, oy, clear in self.obstacles:
            for k in range(4):
                dx, dy = xs[k] - ox, ys[k] - oy
                dist = sqrt(dx * dx + dy * dy)
                nx, ny = dx / dist, dy / dist
                vals += (-nx, -ny)
                h = dist - clear
                hs.append(h)
                bound = gamma * h ** 3 + kappa * h
                cap = ((nx if nx >= 0.0 else -nx) + (ny if ny >= 0.0 else -ny)) * u_max + 1.0
                if cap < bound:
                    bound = cap
                if zoh is not None:  # _sampled, inlined
                    sampled = ((0.0 if 0.0 > h else h) - e_p) / period
                    floor = 0.0 if 0.0 > sampled else sampled
                    relaxed.append(floor if floor < bound else bound)
                    if sampled < bound:
                        bound = sampled
                upper.append(bound)
        self.h = hs

    def differentiated(self, p):
        centers = self.centers
        return lambda q: -np.linalg.norm(q[None] - centers[:, None], axis=2).ravel()


class PolygonObstacleRows(RowFamily):
    """Eq. (18) for convex obstacles (:mod:`controllers.convex`), two rows each.

    Each row i holds one barrier h_i of a feature of the contact,
    -<u_lambda_i, n_i> <= gamma h_i^3 + kappa h_i, with (lambda_i, n_i) its
    witness (convex weights over the UAVs, unit normal from the obstacle to
    the payload), from :func:`controllers.convex.ring_rows_floats`:

    - row 1: the closest pair, h_1 = h, the signed distance between the
      payload ring and the (inflated) obstacle; its witness is the true
      lambda-point, and n . u_lambda is dh/dt (Danskin) whenever the
      contact is a single point.
    - row 2, on parallel edges (contact a segment): the segment's other end,
      also at h; the minimum of the two rows is dh/dt.
    - row 2, at a single-point contact with a polygon core: the
      next-nearest feature, the far end of the edge pair that would become
      parallel first (the module docstring of :mod:`controllers.convex`,
      "The second row"): a payload vertex p_k' against the obstacle,
      h_2 = sd(p_k', core) - r, or a core vertex v' against the ring,
      h_2 = sd(v', ring) - r, with its own witness, alpha(h_2) and sampled
      -data bound. A disc core repeats row 1.

    Why the second row can only add safety and closes the near-parallel
    gap: it is the signed distance of a sub-feature (a point of the ring,
    or of the core), so h_2 >= h and every state with h >= 0 meets it; and
    it is a barrier in its own right (it keeps that point outside the
    obstacle, resp. that core point outside the ring). Without it, a payload
    edge turning through parallel to an obstacle edge swaps the closest
    pair from one end of the would-be contact segment to the other between
    two samples; the new end's distance, within ~|edge| sin(angle) of h and
    never constrained, could fall by ~T |u| in one period (measured: h = 0
    reached in campaign seed 2, scenarios 1, 12, 22, held only by the input
    certificate). With the far end held by row 2, both ends of the edge
    pair are barriers as the pair turns through parallel, the feature that
    becomes nearest has been kept >= its sampled-data bound already, and h,
    the minimum of the two, stays continuous with dh/dt >= min of the two
    rows. Rows are unit-scaled (|n_i| = 1, weights sum to 1).

    Sampled-data bound, as for discs, per row:
    -<u_lambda_i, n_i> <= (h_i - c(r_i)) / T, c(r) = rotation_margin(r) + e_p,
    with the lever r_i = h_i + r_o, the distance from the witness payload
    point to the obstacle's core point. Why the supporting-line argument
    of :mod:`controllers.sampled_data` carries over, by the kind of row:

    - payload edge vs core vertex v (v inflated by r_o; row 1 at an
      edge-vertex contact, or row 2 holding v'): this is the disc case with
      centre v and radius r_o; the payload's supporting line through the
      lambda-point turns by at most t Omega, and the bound with
      r = |p_lambda - v| = h_i + r_o holds for the distance to v.
    - payload vertex p_k vs the obstacle (row 1 at a vertex-edge contact,
      or row 2 holding p_k'): p_k moves on a straight line and sd(., core)
      is convex, so sd(p_k + t u_k) >= h_i + r_o + t <n_i, u_k> exactly: the
      first-order prediction has no rotation term at all, and c(r) >= e_p
      is conservative.
    - parallel edges: both ends of the contact segment are rows; the
      payload edge is the affine interpolation of its ends, so against the
      fixed obstacle line the whole segment is held when both ends are (the
      edge case).

    Every other feature is >= its row's feature at the sample and is
    covered by the input certificate
    (:func:`controllers.sampled_data.safe_input_scale`: every obstacle
    vertex by the disc bound, every payload vertex against the obstacle's
    faces by the exact linear bound), which is what makes h >= 0 between
    samples rigorous; the rows make the certificate's scaling rare.

    ``h`` holds h_i per row at the last state [m], shape (2 M,) (``h[::2]``
    is h per obstacle); ``witnesses`` holds per obstacle the two rows'
    FloatWitness tuples; :meth:`differentiated` returns
    -(h_i + <n_i, lambda_i q - lambda_i p>) per row, witnesses frozen.
    """

    barrier = True

    def __init__(self, obstacles: tuple[ConvexObstacle, ...], gamma: float, kappa: float,
                 u_max: float, zoh: ZohBounds | None) -> None:
        self.obstacles = tuple(obstacles)
        self.gamma, self.kappa, self.u_max, self.zoh = gamma, kappa, u_max, zoh
        m_obs = len(self.obstacles)
        self.num_rows = 2 * m_obs
        self.names = tuple(f"polygon{m + 1}_witness{w + 1}" for m in range(m_obs) for w in range(2))
        self.columns = (_U_COLUMNS,) * self.num_rows
        self.h: list[float] = [math.inf] * self.num_rows
        self.witnesses: list[tuple[tuple[float, ...], ...]] = []
        # The compiled rows' inputs (controllers.convex_compiled), built once.
        self._cores = [core_arguments(o) for o in self.obstacles]
        self._points = np.zeros((4, 2))
        self._rows = np.zeros((2, ROW_SIZE))

    def _ring_rows(self, ring) -> list[tuple[float, tuple[float, ...]]]:
        """Per obstacle, :func:`~controllers.convex.ring_rows_floats` of the
        ring: compiled when numba is installed (the same floats)."""
        if compiled_ring_rows is None:
            points = tuple(zip(ring.xs, ring.ys))
            return [ring_rows_floats(points, obstacle) for obstacle in self.obstacles]
        points, out = self._points, self._rows
        points[:, 0], points[:, 1] = ring.xs, ring.ys
        rows = []
        for core in self._cores:
            compiled_ring_rows(points, *core, PARALLEL_TOL, out)
            (h1, *w1), (h2, *w2) = out.tolist()
            rows.append(((h1, tuple(w1)), (h2, tuple(w2))))
        return rows

    def fill(self, ring, vals, upper, relaxed):
        gamma, kappa, u_max, zoh = self.gamma, self.kappa, self.u_max, self.zoh
        e_p = ring.projection_allowance
        hs: list[float] = []
        witnesses = []
        for obstacle, rows in zip(self.obstacles, self._ring_rows(ring)):
            witnesses.append((rows[0][1], rows[1][1]))
            for h, (l1, l2, l3, l4, _, _, nx, ny) in rows:
                vals += (-l1 * nx, -l1 * ny, -l2 * nx, -l2 * ny,
                         -l3 * nx, -l3 * ny, -l4 * nx, -l4 * ny)
                bound = min(gamma * h ** 3 + kappa * h, (abs(nx) + abs(ny)) * u_max + 1.0)
                if zoh is not None:
                    lever = max(h + obstacle.radius, 0.0)
                    bound = _sampled(bound, max(h, 0.0) - zoh.rotation_margin(lever) - e_p,
                                     zoh.period, relaxed)
                upper.append(bound)
                hs.append(h)
        self.h, self.witnesses = hs, witnesses

    def differentiated(self, p):
        saved = self.h, self.witnesses
        ring = RingFloats()
        ring.update(p)
        self.fill(ring, [], [], [])
        frozen = [(np.array(w[:4]), np.array(w[6:8]), np.array(w[4:6]))
                  for pair in self.witnesses for w in pair]
        h0 = list(self.h)
        self.h, self.witnesses = saved

        def minus_h(q):  # -(h_i + <n_i, lambda_i q - lambda_i p>): h_i with its witness frozen
            return np.array([-(h + n @ (lam @ q - point))
                             for h, (lam, n, point) in zip(h0, frozen)])
        return minus_h


class VehiclePolygonRows(RowFamily):
    """Per-vehicle footprint barriers against convex obstacles: the disc of
    radius r_v at each hardpoint, h = sd(p_k, obstacle) - r_v, one row
    -<u_k, n_k> <= gamma h^3 + kappa h per (obstacle, UAV), obstacle-major.

    With a hold period T the bound is also <= (h - e_p) / T. A point moving
    on a straight line against a convex set: the signed distance is convex
    along the line (a point-to-convex-set distance outside it, the maximum
    of affine face distances inside), so sd(p_k + t u_k) >= h + t <n_k, u_k>
    with n_k a (sub)gradient at t = 0, exact between samples as for discs.
    Differentiates -(h + <n_k, q_k - p_k>) with n_k frozen; ``h`` holds the
    rows' h at the last state (4 M) [m]."""

    barrier = True

    def __init__(self, obstacles: tuple[ConvexObstacle, ...], vehicle_radius: float,
                 gamma: float, kappa: float, u_max: float, zoh: ZohBounds | None) -> None:
        self.obstacles = tuple(obstacles)
        self.vehicle_radius = vehicle_radius
        self.gamma, self.kappa, self.u_max, self.zoh = gamma, kappa, u_max, zoh
        m_obs = len(self.obstacles)
        self.num_rows = 4 * m_obs
        self.names = tuple(f"vehicle{k + 1}_polygon{m + 1}" for m in range(m_obs)
                           for k in range(4))
        self.columns = tuple((2 * k, 2 * k + 1) for _ in range(m_obs) for k in range(4))
        self.h: list[float] = [math.inf] * self.num_rows
        self.normals: list[tuple[float, float]] = []

    def fill(self, ring, vals, upper, relaxed):
        gamma, kappa, u_max, zoh, r_v = (self.gamma, self.kappa, self.u_max, self.zoh,
                                         self.vehicle_radius)
        xs, ys = ring.xs, ring.ys
        e_p = ring.projection_allowance
        hs: list[float] = []
        normals = []
        for obstacle in self.obstacles:
            for k in range(4):
                h, nx, ny = vehicle_contact_floats(xs[k], ys[k], obstacle, r_v)
                vals += (-nx, -ny)
                hs.append(h)
                normals.append((nx, ny))
                bound = min(gamma * h ** 3 + kappa * h, (abs(nx) + abs(ny)) * u_max + 1.0)
                if zoh is not None:
                    bound = _sampled(bound, max(h, 0.0) - e_p, zoh.period, relaxed)
                upper.append(bound)
        self.h, self.normals = hs, normals

    def differentiated(self, p):
        saved = self.h, self.normals
        ring = RingFloats()
        ring.update(p)
        self.fill(ring, [], [], [])
        h0, normals = np.array(self.h), np.array(self.normals).reshape(-1, 2)
        self.h, self.normals = saved
        p0 = np.tile(p, (len(self.obstacles), 1))
        return lambda q: -(h0 + ((np.tile(q, (len(self.obstacles), 1)) - p0) * normals).sum(1))



class BoxRows(RowFamily):
    """Eq. (2): -u_max <= u_k^x, u_k^y <= u_max, 8 constant rows."""

    num_rows = 8
    names = tuple(f"box_u{k // 2 + 1}{'xy'[k % 2]}" for k in range(8))
    columns = ((),) * 8
    constants = tuple((k, k, 1.0) for k in range(8))

    def __init__(self, u_max: float) -> None:
        self.fixed_bounds = (-u_max, u_max)

    def fill(self, ring, vals, upper, relaxed):
        pass

    def differentiated(self, p):
        return lambda q: q.reshape(-1).copy()
