"""Sampled-data safety of the obstacle barriers under the zero-order hold.

The QP runs every T seconds and its output u is held in between, so each
UAV moves on the straight segment p_k(t) = p_k + t u_k, t in [0, T]. The
barrier rows of eq. (18) are a continuous-time condition on dh/dt at the
sample; they say nothing about h between samples. When the QP chatters,
the lambda*-edge turns about the lambda*-point every step and the chord it
cuts into the obstacle, about R_o (omega T)^2 / 2, accumulates (the
"leak"; README). This module closes that gap with a bound, not a tuned
margin.

The bound (lambda*-rows). Let P(t) be the payload polygon (convex: an
equilateral quadrilateral is a rhombus, and the shape barrier keeps it away
from degenerate), o an obstacle centre of radius R_o, lambda* the closest
boundary point at t = 0 with distance r = |p_lambda* - o|, n = unit(p_lambda* - o),
s = <n, u_lambda*> the row's derivative. Take the supporting line of P(t)
that carries the lambda*-point (the edge through it; at a vertex, the
direction of the vertex's normal cone nearest n). Its unit normal m(t) has
turned from n by at most psi(t) <= t Omega, where Omega bounds the rotation
rate of a ring edge. P(t) lies behind that line, so

    dist(o, P(t)) >= <m(t), p_lambda*(t) - o>
                  =  cos(psi) (r + t s) + sin(psi) <tau, t u_lambda*>
                  >= r + t s - t^2 [Omega^2 (r + T V) / 2 + Omega V],

with tau the unit tangent, |u_lambda*| <= V, 1 - cos psi <= psi^2 / 2 and
|sin psi| <= psi. The right side is concave in t, so it is >= R_o on all of
[0, T] as soon as it is at t = 0 (h >= 0) and at t = T. With the box
|u_k|_inf <= u_max: V = sqrt(2) u_max, an edge's end points differ in
velocity by at most D = 2 sqrt(2) u_max, and Omega = D / (d - T D). Hence
the sampled-data row

    -<n, u_lambda*> <= (h - c(r)) / T,   c(r) = T^2 [Omega^2 (r + T V) / 2 + Omega V] + e_p,

keeps h >= 0 at the next sample and on the whole segment, for every input
that satisfies the row. A state already inside the barrier (h < 0: a
physics plant that lagged its reference) gets the row with max(h, 0) in
place of h, i.e. h(t) >= h on the segment: never deeper, at the price of
c / T of outward speed. e_p is the projection allowance: the kinematic
runner puts the ring back on the edge-length manifold after each step
(:func:`controllers.geometry.project_edges`), which moves a vertex by at
most e_p (:func:`projection_allowance`); moving every vertex by at most e_p
moves the convex polygon by at most e_p, so h at the projected sample stays
>= 0. At the paper's values (T = 0.01 s, d = 2 m, u_max = 1 m/s, r ~ 1 m)
c ~ 6e-4 m.

The vehicle rows (a disc around each hardpoint) need no second-order term:
|p_k + t u_k - o| is convex in t, so |p_k + t u_k - o| >= |p_k - o| + t <n_k, u_k>
exactly, and the row -<n_k, u_k> <= (h_k - e_p) / T is exact between samples.

Feasibility. With h < c the row asks for a positive outward speed, so
Theorem 4's u = 0 is then not feasible; when the QP has no solution it is
solved again with the bounds of those rows raised to 0, which u = 0 meets
(:meth:`controllers.cbf_qp.CbfQp.solve`). The input is then certified by
:func:`safe_input_scale` with the actual input: its lower bound, evaluated
with the actual V and Omega, scales u by the largest alpha in [0, 1] that
keeps every barrier >= min(h(0), 0) on the segment (alpha = 0, no motion,
always does). So h >= 0 at and between samples holds for every state that
starts with h >= 0, whatever the QP returned.

:func:`swept_clearance` computes the exact minimum of the clearance over a
segment (the metric ``intersample_clearance_min_m``, and the tests' check).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.certificate_compiled import compiled_certificate_discs
from controllers.convex import ConvexObstacle, vehicle_contact_floats
from controllers.geometry import EDGES, signed_distances

PROJECTION_SAFETY_FACTOR = 1.5
"""Factor on the first-order bound of the projection's step, for the
higher-order terms of the two Gauss-Newton iterations."""


@dataclass(frozen=True)
class ZohBounds:
    """Worst-case motion of the ring over one held period.

    Attributes:
        period: T, the control period [s].
        vertex_speed: V, the largest speed of a UAV, sqrt(2) u_max [m/s].
        edge_rate: Omega, the largest rotation rate of a ring edge,
            D / (d - T D) with D = 2 sqrt(2) u_max [rad/s].
        edge_length: d [m].
    """

    period: float
    vertex_speed: float
    edge_rate: float
    edge_length: float

    @classmethod
    def for_box(cls, u_max: float, edge_length: float, period: float) -> ZohBounds:
        """The bounds for inputs in the box |u_k|_inf <= u_max, eq. (2)."""
        relative = 2.0 * math.sqrt(2.0) * u_max
        if period * relative >= edge_length:
            raise ValueError(f"period {period} s too long for edge {edge_length} m at "
                             f"u_max {u_max} m/s: an edge could turn over in one period")
        return cls(period, math.sqrt(2.0) * u_max, relative / (edge_length - period * relative),
                   edge_length)

    def rotation_margin(self, distance: float) -> float:
        """T^2 [Omega^2 (r + T V) / 2 + Omega V]: the largest amount by which
        the clearance can fall below its first-order prediction over the
        period, at lambda*-distance r = ``distance`` [m]."""
        T, V, W = self.period, self.vertex_speed, self.edge_rate
        return T * T * (W * W * (distance + T * V) * 0.5 + W * V)

    def projection_allowance(self, diag13: float) -> float:
        """e_p: the largest step of the edge projection at a ring of diagonal
        |p_13| = ``diag13`` [m]. See :func:`projection_allowance`."""
        return projection_allowance(2.0 * self.vertex_speed, self.edge_length, self.period,
                                    diag13)


def projection_allowance(relative_speed: float, edge_length: float, period: float,
                         diag13: float) -> float:
    """Largest distance the edge projection moves a UAV after one held period [m].

    Holding velocities whose ends differ by at most D = ``relative_speed``
    stretches an edge by at most D^2 T^2 / (2 d) (the rows hold its length's
    first derivative at the ring's exact value). The minimum-norm
    Gauss-Newton step dp = -J^T (J J^T)^-1 c is at most |c| / sigma_min(J)
    long, with |c| <= 2 max stretch for the four edges, and for a rhombus of
    interior angle alpha, J J^T = 2 I + cos(alpha) x (the 4-cycle) has the
    smallest eigenvalue 2 - 2 |cos alpha|, where |p_13|^2 = 2 d^2 (1 - cos alpha).
    :data:`PROJECTION_SAFETY_FACTOR` covers the higher-order terms.
    """
    stretch = relative_speed * relative_speed * period * period / (2.0 * edge_length)
    cos_alpha = 1.0 - diag13 * diag13 / (2.0 * edge_length * edge_length)
    sigma_min = math.sqrt(max(2.0 - 2.0 * abs(cos_alpha), 1e-6))
    return PROJECTION_SAFETY_FACTOR * 2.0 * stretch / sigma_min


def safe_input_scale(p: np.ndarray, u: np.ndarray, period: float, centers: np.ndarray,
                     radii: np.ndarray, vehicle_radius: float = 0.0,
                     projection: bool = True,
                     polygons: tuple[ConvexObstacle, ...] = ()) -> float:
    """Largest alpha in [0, 1] whose held input alpha u provably keeps every barrier.

    For each obstacle the lambda*-bound of the module docstring is evaluated
    with the actual input: V = max_k |u_k|, Omega from the actual relative
    velocities of the edge ends, s = <n, u_lambda*>. Under alpha u they scale
    as alpha (Omega, V, s), the rotation term as alpha^2, and the projection
    allowance as alpha (an edge's length rate, 0 when the edge rows hold)
    plus alpha^2 (its stretch), so the bound at the end of the period is
    f(alpha) = h + alpha b - alpha^2 a, and the
    largest alpha with f >= min(h, 0) is a root of a quadratic. The floor
    min(h, 0) lets a state that is already inside a margin (a physics run)
    move outward but never deeper. The vehicle discs use their exact
    first-order bound |p_k + t u_k - o| >= |p_k - o| + t <n_k, u_k>.

    A convex obstacle (core B inflated by r_o) is covered by its pieces:
    for disjoint convex polygons the closest pair always has a vertex of
    one of them, so dist(P(t), B) is the smaller of min_v dist(v, P(t))
    over B's vertices v and min_k sd(p_k(t), B) over the payload vertices.
    Each vertex v is a disc of radius r_o (the lambda*-bound above); each
    payload vertex moves on a line, and sd(., B) is convex, so
    sd(p_k + t u_k, B) >= sd(p_k, B) + t <n_k, u_k> with n_k its
    (sub)gradient, exact as for the vehicle discs (with r_v added for
    those). Every bound is >= 0 on the period, so no piece, hence not the
    obstacle, is reached.

    Args:
        p: positions (4, 2) [m]; u: held input (4, 2) [m/s]; period: T [s].
        centers: (M, 2) [m]; radii: (M,) [m], as the QP uses them.
        vehicle_radius: r_v of the vehicle discs [m]; 0: none.
        projection: Include the projection allowance (kinematic runner).
        polygons: convex obstacles as the QP uses them (inflated).
    Returns:
        alpha in [0, 1]; 1 when u is certified as it is.
    """
    if centers.shape[0] == 0 and not polygons:
        return 1.0
    if not polygons:
        if compiled_certificate_discs is not None:
            return compiled_certificate_discs(p, u, period, centers, radii, vehicle_radius,
                                              projection, PROJECTION_SAFETY_FACTOR)
        return _safe_input_scale_discs(p, u, period, centers, radii, vehicle_radius, projection)
    return _safe_input_scale_numpy(p, u, period, centers, radii, vehicle_radius, projection,
                                   polygons)


def _safe_input_scale_discs(p: np.ndarray, u: np.ndarray, period: float, centers: np.ndarray,
                            radii: np.ndarray, vehicle_radius: float,
                            projection: bool) -> float:
    """:func:`safe_input_scale` without convex obstacles, in Python floats
    (the kinematic runner calls it on most steps near obstacles, where a
    numpy call costs more than the arithmetic). The same bounds, term for
    term, as :func:`_safe_input_scale_numpy`; equal to it to rounding
    (tests/test_sampled_data.py)."""
    T = period
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = p.tolist()
    (a0, b0), (a1, b1), (a2, b2), (a3, b3) = u.tolist()
    xs, ys, uxs, uys = (x0, x1, x2, x3), (y0, y1, y2, y3), (a0, a1, a2, a3), (b0, b1, b2, b3)
    sqrt = math.sqrt
    V = sqrt(max(a0 * a0 + b0 * b0, a1 * a1 + b1 * b1, a2 * a2 + b2 * b2, a3 * a3 + b3 * b3))
    if V == 0.0:
        return 1.0
    # Edges (i, i + 1): e = p_j - p_i, du = u_j - u_i.
    edges = []
    omega = sigma = rel_max = total = 0.0
    for i in range(4):
        j = (i + 1) % 4
        ex, ey = xs[j] - xs[i], ys[j] - ys[i]
        dux, duy = uxs[j] - uxs[i], uys[j] - uys[i]
        length = sqrt(ex * ex + ey * ey)
        rel = sqrt(dux * dux + duy * duy)
        omega = max(omega, rel / max(length - T * rel, 1e-9))
        sigma = max(sigma, abs(ex * dux + ey * duy) / length)
        rel_max = max(rel_max, rel)
        total += length
        edges.append((xs[i], ys[i], ex, ey, length * length, i, j))
    d = total / 4.0
    if projection:
        gain = projection_allowance(1.0, d, 1.0, sqrt((x0 - x2) ** 2 + (y0 - y2) ** 2)) \
            / (1.0 / (2.0 * d))
        e_lin, e_quad = gain * T * sigma, gain * T * T * rel_max ** 2 / (2.0 * d)
    else:
        e_lin = e_quad = 0.0
    alpha = 1.0
    rotation = omega * omega * 0.5
    obstacles = list(zip(centers.reshape(-1, 2).tolist(), radii.tolist()))
    for (cx, cy), radius in obstacles:  # lambda*-rows
        best, bt, bx, by, bi, bj = math.inf, 0.0, math.nan, math.nan, 0, 1
        for ax, ay, ex, ey, n2, i, j in edges:
            acx, acy = cx - ax, cy - ay
            t = (acx * ex + acy * ey) / n2
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            ox, oy = t * ex - acx, t * ey - acy  # closest point minus centre
            dist2 = ox * ox + oy * oy
            if dist2 < best:
                best, bt, bx, by, bi, bj = dist2, t, ox, oy, i, j
        r = sqrt(best)
        scale = max(r, 1e-12)
        s = (bx * ((1.0 - bt) * uxs[bi] + bt * uxs[bj])
             + by * ((1.0 - bt) * uys[bi] + bt * uys[bj])) / scale
        a = T * T * (rotation * (r + T * V) + omega * V) + e_quad
        alpha = min(alpha, _largest_scale(r - radius, T * s - e_lin, a))
    if vehicle_radius > 0.0:
        for (cx, cy), radius in obstacles:
            clear = radius + vehicle_radius
            for k in range(4):
                ox, oy = xs[k] - cx, ys[k] - cy
                dist = sqrt(ox * ox + oy * oy)
                s_v = (ox * uxs[k] + oy * uys[k]) / max(dist, 1e-12)
                alpha = min(alpha, _largest_scale(dist - clear, T * s_v - e_lin, e_quad))
    return alpha


def _safe_input_scale_numpy(p: np.ndarray, u: np.ndarray, period: float, centers: np.ndarray,
                            radii: np.ndarray, vehicle_radius: float, projection: bool,
                            polygons: tuple[ConvexObstacle, ...]) -> float:
    """:func:`safe_input_scale` in numpy, with or without convex obstacles."""
    if centers.shape[0] == 0 and not polygons:
        return 1.0
    T = period
    speeds = np.sqrt((u * u).sum(axis=1))
    V = float(speeds.max())
    if V == 0.0:
        return 1.0
    e = p[EDGES[:, 1]] - p[EDGES[:, 0]]
    length = np.sqrt((e * e).sum(axis=1))
    du = u[EDGES[:, 1]] - u[EDGES[:, 0]]
    rel = np.sqrt((du * du).sum(axis=1))
    omega = float(np.max(rel / np.maximum(length - T * rel, 1e-9)))
    d = float(length.mean())
    diag13 = float(np.linalg.norm(p[0] - p[2]))
    # Projection allowance under alpha u: K (alpha T |sigma| + alpha^2 T^2 |du|^2 / (2 d)),
    # with sigma the edges' length rates (0 when the edge rows hold) and K the
    # gain of the minimum-norm step (see projection_allowance).
    if projection:
        sigma = float(np.max(np.abs((e * du).sum(axis=1)) / length))
        gain = projection_allowance(1.0, d, 1.0, diag13) / (1.0 / (2.0 * d))
        e_lin, e_quad = gain * T * sigma, gain * T * T * float(rel.max()) ** 2 / (2.0 * d)
    else:
        e_lin = e_quad = 0.0
    alpha = 1.0
    num_discs = centers.shape[0]
    disc_centers, disc_radii = centers, radii
    if polygons:  # every obstacle vertex as a disc of the obstacle's radius
        disc_centers = np.concatenate([centers.reshape(-1, 2)]
                                      + [o.array for o in polygons])
        disc_radii = np.concatenate([radii] + [np.full(len(o.vertices), o.radius)
                                               for o in polygons])
        points = p.tolist()
        for obstacle in polygons:
            for k in range(4):
                for r_v in ((0.0, vehicle_radius) if vehicle_radius > 0.0 else (0.0,)):
                    hk, nx, ny = vehicle_contact_floats(points[k][0], points[k][1], obstacle, r_v)
                    sk = nx * float(u[k, 0]) + ny * float(u[k, 1])
                    alpha = min(alpha, _largest_scale(hk, T * sk - e_lin, e_quad))
    centers, radii = disc_centers, disc_radii
    if centers.shape[0] == 0:
        return alpha
    # lambda*-rows
    a_pt = p[EDGES[:, 0]]
    ac = centers[:, None, :] - a_pt[None]  # (M, 4, 2)
    t = np.clip((ac * e[None]).sum(-1) / (length * length)[None], 0.0, 1.0)  # (M, 4)
    offset = t[..., None] * e[None] - ac  # closest point minus centre
    dist2 = (offset * offset).sum(-1)
    best = dist2.argmin(axis=1)
    rows = np.arange(centers.shape[0])
    t_best = t[rows, best]
    r = np.sqrt(dist2[rows, best])
    n = offset[rows, best] / np.maximum(r, 1e-12)[:, None]
    u_lam = ((1.0 - t_best)[:, None] * u[EDGES[best, 0]] + t_best[:, None] * u[EDGES[best, 1]])
    s = (n * u_lam).sum(axis=1)
    h = r - radii
    a = T * T * (omega * omega * (r + T * V) * 0.5 + omega * V) + e_quad
    for hm, sm, am in zip(h.tolist(), s.tolist(), a.tolist()):
        alpha = min(alpha, _largest_scale(hm, T * sm - e_lin, am))
    if vehicle_radius > 0.0 and num_discs:
        centers, radii = centers[:num_discs], radii[:num_discs]
        off = p[:, None, :] - centers[None]  # (4, M, 2)
        dist = np.sqrt((off * off).sum(-1))
        s_v = (off * u[:, None, :]).sum(-1) / np.maximum(dist, 1e-12)
        h_v = dist - (radii[None] + vehicle_radius)
        for hm, sm in zip(h_v.ravel().tolist(), s_v.ravel().tolist()):
            alpha = min(alpha, _largest_scale(hm, T * sm - e_lin, e_quad))
    return alpha


def _largest_scale(h: float, b: float, a: float) -> float:
    """Largest alpha in [0, 1] with h + b alpha - a alpha^2 >= min(h, 0), a >= 0."""
    floor = min(h, 0.0)
    slack = h - floor  # >= 0
    # h + b x - a x^2 - floor >= 0  <=>  a x^2 - b x - slack <= 0
    if a <= 0.0:
        if b >= 0.0:
            return 1.0
        return 1.0 if slack + b >= 0.0 else slack / -b
    root = (b + math.sqrt(b * b + 4.0 * a * slack)) / (2.0 * a)
    return max(0.0, min(1.0, root))


# ---------------------------------------------------------------- exact sweep


def swept_clearance(p: np.ndarray, u: np.ndarray, period: float, centers: np.ndarray,
                    radii: np.ndarray) -> np.ndarray:
    """Exact minimum over each held period of the polygon-obstacle clearance.

    Each UAV moves on p_k + t u_k, t in [0, T]. For an edge with ends
    a(t), b(t) the distance from the centre o is attained either at an end
    (min over t of |a(t) - o|: a clamped quadratic) or in the interior,
    where it is the line distance |N(t)| / |e(t)| with N(t) = e(t) x (a(t) - o)
    quadratic and |e(t)|^2 quadratic in t; its critical points are the roots
    of N and of 2 N' E - N E' (a cubic). The minimum over t of the segment
    distance is the smallest exact segment distance over these candidate
    times and t = 0, T. With the centre outside the polygon throughout, the
    distance to the polygon is the smallest over the edges, so the result
    is exact. A centre inside the polygon at either end gives the signed
    distance there (negative), and one that passes inside within the period
    is crossed by the boundary, so the result is -R_o or less: a bound for
    a run that is unsafe either way.

    Args:
        p: (S, 4, 2) positions at the start of each period [m].
        u: (S, 4, 2) held inputs [m/s]. period: T [s].
        centers: (M, 2) [m]. radii: (M,) [m].
    Returns:
        (S, M): min over t in [0, T] of dist(o_m, P(t)) - R_m [m].
    """
    S, M = p.shape[0], centers.shape[0]
    if S == 0 or M == 0:
        return np.zeros((S, M))
    a0 = p[:, EDGES[:, 0]][:, None]  # (S, 1, 4, 2)
    ua = u[:, EDGES[:, 0]][:, None]
    e0 = (p[:, EDGES[:, 1]] - p[:, EDGES[:, 0]])[:, None]
    de = (u[:, EDGES[:, 1]] - u[:, EDGES[:, 0]])[:, None]
    w = a0 - centers[None, :, None, :]  # a(0) - o, (S, M, 4, 2)
    ua, e0, de = (np.broadcast_to(x, w.shape) for x in (ua, e0, de))
    T = float(period)

    def cross(x, y):
        return x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]

    def dot(x, y):
        return (x * y).sum(-1)

    # N(t) = (e0 + t de) x (w + t ua) = n0 + n1 t + n2 t^2
    n0, n1, n2 = cross(e0, w), cross(e0, ua) + cross(de, w), cross(de, ua)
    # E(t) = |e0 + t de|^2 = q0 + q1 t + q2 t^2
    q0, q1, q2 = dot(e0, e0), 2.0 * dot(e0, de), dot(de, de)
    # 2 N' E - N E' = c3 t^3 + c2 t^2 + c1 t + c0
    c3 = 4 * n2 * q2 - 2 * n2 * q2
    c2 = 2 * (n1 * q2 + 2 * n2 * q1) - (n1 * 2 * q2 + n2 * q1)
    c1 = 2 * (n1 * q1 + 2 * n2 * q0) - (n0 * 2 * q2 + n1 * q1)
    c0 = 2 * n1 * q0 - n0 * q1
    cands = [np.zeros(w.shape[:-1]), np.full(w.shape[:-1], T)]
    # ends: min over t of |w + t ua| (a) and |w + e0 + t (ua + de)| (b)
    for x0, v in ((w, ua), (w + e0, ua + de)):
        vv = dot(v, v)
        cands.append(np.clip(-dot(x0, v) / np.where(vv > 0, vv, 1.0), 0.0, T))
    cands += _real_roots(np.zeros_like(n2), n2, n1, n0, T)
    cands += _real_roots(c3, c2, c1, c0, T)
    best = np.full(w.shape[:-1], np.inf)
    for tc in cands:
        tc = tc[..., None]
        a_t, e_t = w + tc * ua, e0 + tc * de
        ee = dot(e_t, e_t)
        sp = np.clip(-dot(a_t, e_t) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        q = a_t + sp[..., None] * e_t
        best = np.minimum(best, np.sqrt(dot(q, q)))
    swept = best.min(axis=2) - radii[None, :]
    # A centre inside the polygon at either end: the signed distance there.
    ends = np.minimum(signed_distances(p, centers), signed_distances(p + T * u, centers))
    return np.where(ends < 0.0, np.minimum(swept, ends - radii[None, :]), swept)


def _real_roots(c3, c2, c1, c0, T: float) -> list[np.ndarray]:
    """Real roots in [0, T] of c3 t^3 + c2 t^2 + c1 t + c0, elementwise.

    Three candidate arrays (a missing root is returned as 0, a harmless
    extra candidate): the cubic by the eigenvalues of its companion matrix
    where its leading coefficient is not negligible, else the quadratic or
    linear formula.
    """
    shape = c0.shape
    c3, c2, c1, c0 = (np.asarray(x, dtype=float).ravel() for x in (c3, c2, c1, c0))
    out = np.zeros((3, c0.size))
    scale = np.maximum.reduce([np.abs(c3), np.abs(c2) * T ** -1, np.abs(c1) * T ** -2,
                               np.abs(c0) * T ** -3]) + 1e-300
    cubic = np.abs(c3) > 1e-12 * scale
    if cubic.any():
        k = np.flatnonzero(cubic)
        comp = np.zeros((k.size, 3, 3))
        comp[:, 0, :] = -np.stack([c2[k], c1[k], c0[k]], axis=1) / c3[k, None]
        comp[:, 1, 0] = comp[:, 2, 1] = 1.0
        roots = np.linalg.eigvals(comp)  # (K, 3)
        real = np.abs(roots.imag) <= 1e-9 * (1.0 + np.abs(roots.real))
        out[:, k] = np.where(real, roots.real, 0.0).T
    rest = np.flatnonzero(~cubic)
    if rest.size:
        a, b, c = c2[rest], c1[rest], c0[rest]
        quad = np.abs(a) > 1e-12 * (np.abs(b) / T + np.abs(c) / T ** 2 + 1e-300)
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r1 = np.where(quad, (-b + sq) / (2 * a), np.where(b != 0, -c / b, 0.0))
            r2 = np.where(quad, (-b - sq) / (2 * a), 0.0)
        ok = ~quad | (disc >= 0)
        out[0, rest] = np.where(ok, r1, 0.0)
        out[1, rest] = np.where(ok, r2, 0.0)
    out = np.where(np.isfinite(out), np.clip(out, 0.0, T), 0.0)
    return [row.reshape(shape) for row in out]


def swept_polygon_clearance(p: np.ndarray, u: np.ndarray, period: float,
                            obstacle: ConvexObstacle) -> np.ndarray:
    """Exact minimum over each held period of the payload clearance to a convex obstacle.

    For disjoint convex polygons the closest pair has a vertex of one of
    them, so the clearance over the period is the smaller of (a) each
    obstacle vertex against the moving ring, a disc of radius 0
    (:func:`swept_clearance`), and (b) each moving payload vertex q + t v
    against each static obstacle edge a + s e: min over (t, s) in
    [0, T] x [0, 1] of |q - a + t v - s e|^2, a convex quadratic in two
    variables, whose minimum is the unconstrained one when it lies in the
    box, else on one of the box's four sides (each a clamped 1-D quadratic).
    Overlap at either end of the period gives the signed distance there
    (negative); a vertex that passes through an edge within the period gives
    0 from (b). The obstacle's radius is subtracted throughout.

    Args:
        p: (S, 4, 2) positions at the start of each period [m].
        u: (S, 4, 2) held inputs [m/s]. period: T [s].
    Returns:
        (S,) [m].
    """
    from controllers.convex import ring_distances

    S = p.shape[0]
    if S == 0:
        return np.zeros(0)
    T = float(period)
    core = obstacle.array
    best = swept_clearance(p, u, T, core, np.zeros(core.shape[0])).min(axis=1)
    a = core  # (K, 2) edge starts
    e = np.roll(core, -1, axis=0) - core  # (K, 2)
    w = p[:, :, None, :] - a[None, None]  # q - a, (S, 4, K, 2)
    v = np.broadcast_to(u[:, :, None, :], w.shape)
    e_b = np.broadcast_to(e[None, None], w.shape)

    def dot(x, y):
        return (x * y).sum(-1)

    vv, ee, ve = dot(v, v), dot(e_b, e_b), dot(v, e_b)
    wv, we = dot(w, v), dot(w, e_b)

    def value(t, s):
        r = w + t[..., None] * v - s[..., None] * e_b
        return dot(r, r)

    safe_vv = np.where(vv > 0, vv, 1.0)
    cands = []
    for t_fixed in (0.0, T):  # sides t = 0, T: s = clamp((w + t v) . e / |e|^2)
        t = np.full(vv.shape, t_fixed)
        cands.append(value(t, np.clip((we + t * ve) / ee, 0.0, 1.0)))
    for s_fixed in (0.0, 1.0):  # sides s = 0, 1: t = clamp(-(w - s e) . v / |v|^2)
        s = np.full(vv.shape, s_fixed)
        t = np.where(vv > 0, np.clip(-(wv - s * ve) / safe_vv, 0.0, T), 0.0)
        cands.append(value(t, s))
    det = vv * ee - ve * ve  # interior: [vv -ve; -ve ee] [t; s] = [-wv; we]
    ok = det > 1e-12 * np.maximum(vv * ee, 1e-300)
    safe_det = np.where(ok, det, 1.0)
    t_in = (-wv * ee + ve * we) / safe_det
    s_in = (vv * we - ve * wv) / safe_det
    inside = ok & (t_in >= 0.0) & (t_in <= T) & (s_in >= 0.0) & (s_in <= 1.0)
    cands.append(np.where(inside, value(np.where(inside, t_in, 0.0), np.where(inside, s_in, 0.0)),
                          np.inf))
    vertex_edge = np.sqrt(np.maximum(np.minimum.reduce(cands), 0.0)).min(axis=(1, 2))  # (S,)
    best = np.minimum(best, vertex_edge)
    ends = np.minimum(ring_distances(p, ConvexObstacle(obstacle.vertices)),
                      ring_distances(p + T * u, ConvexObstacle(obstacle.vertices)))
    best = np.where(ends < 0.0, np.minimum(best, ends), best)
    return best - obstacle.radius
