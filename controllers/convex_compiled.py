"""The two QP rows of a convex obstacle as scalar code, compiled by numba.

:func:`controllers.convex.ring_rows_floats` gives, per obstacle and QP step,
the barrier h and witness of the closest pair between the payload ring and
the obstacle core, and the second row (the contact segment's other end, or
the next-nearest feature; that module's docstring derives both). It is most
of a QP step's cost in a field of boxes: about 0.1 ms a call in Python
floats. :func:`ring_rows` is the same computation, function for function
and operation for operation, on arrays instead of tuples, with Python's
``min``/``max`` spelled as the comparisons they make (``min(a, b)`` is
``b if b < a else a``). Compiled without fastmath it returns the Python
version's floats bit for bit (tests/test_convex.py, on random convex pairs,
near-parallel pairs and discs).

The output row layout, shape (2, ROW_SIZE): ``[h, w_1, w_2, w_3, w_4, p_x,
p_y, n_x, n_y]`` per row, i.e. h [m] and the FloatWitness tuple of
:mod:`controllers.convex` (weights over the UAVs, the payload witness point
[m], the unit normal from the obstacle to the payload).

numba is optional (the ``[fast]`` extra): without it, or with
``NUMBA_DISABLE_JIT=1``, :data:`compiled_ring_rows` is None and the rows
keep the Python-float version.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit
from controllers.convex import ConvexObstacle

ROW_SIZE = 9
"""Floats per row: h, four weights, the witness point, the normal."""


def _clip01(t: float) -> float:
    return 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)


def _witness(out: np.ndarray, row: int, h: float, ua: int, wa: float, ub: int, wb: float,
             px: float, py: float, nx: float, ny: float) -> None:
    """Write row ``row``: h, weight wa on UAV ua and wb on UAV ub, p, n."""
    for k in range(4):
        out[row, 1 + k] = 0.0
    out[row, 1 + ua] += wa
    out[row, 1 + ub] += wb
    out[row, 0] = h
    out[row, 5], out[row, 6], out[row, 7], out[row, 8] = px, py, nx, ny


def _point_polygon(qx: float, qy: float, xs: np.ndarray, ys: np.ndarray, exs: np.ndarray,
                   eys: np.ndarray) -> tuple[float, int, float, float, float]:
    """``convex._point_polygon``: (sd [m], i, t, n_x, n_y) of q against the
    counter-clockwise polygon xs, ys with edges exs, eys."""
    best_out = math.inf
    best_in = math.inf
    inside = True
    bi, bt, bgx, bgy = 0, 0.0, 0.0, 0.0
    for i in range(xs.shape[0]):
        ex, ey = exs[i], eys[i]
        wx, wy = qx - xs[i], qy - ys[i]
        side = ex * wy - ey * wx
        if side < 0.0:
            inside = False
            t = _clip01((wx * ex + wy * ey) / (ex * ex + ey * ey))
            gx, gy = wx - t * ex, wy - t * ey
            d2 = gx * gx + gy * gy
            if d2 < best_out:
                best_out, bi, bt, bgx, bgy = d2, i, t, gx, gy
        elif inside:
            d2 = side * side / (ex * ex + ey * ey)
            if d2 < best_in:
                best_in, bi = d2, i
    ex, ey = exs[bi], eys[bi]
    if not inside:
        dist = math.sqrt(best_out)
        if 0.0 < bt < 1.0 or dist == 0.0:
            length = math.sqrt(ex * ex + ey * ey)
            return dist, bi, bt, ey / length, -ex / length
        return dist, bi, bt, bgx / dist, bgy / dist
    wx, wy = qx - xs[bi], qy - ys[bi]
    length2 = ex * ex + ey * ey
    t = _clip01((wx * ex + wy * ey) / length2)
    length = math.sqrt(length2)
    return -math.sqrt(best_in) + 0.0, bi, t, ey / length, -ex / length


def _vertex_ring(out: np.ndarray, row: int, uav: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                 ox: float, oy: float, radius: float) -> None:
    """``convex._vertex_ring``: the point (ox, oy) inflated by ``radius``
    against the counter-clockwise ring, written as row ``row``."""
    exs = np.empty(4)
    eys = np.empty(4)
    for i in range(4):
        exs[i] = xs[(i + 1) % 4] - xs[i]
        eys[i] = ys[(i + 1) % 4] - ys[i]
    core, i, t, nx, ny = _point_polygon(ox, oy, xs, ys, exs, eys)
    k = (i + 1) % 4
    _witness(out, row, core - radius, uav[i], 1.0 - t, uav[k], t,
             (1.0 - t) * xs[i] + t * xs[k], (1.0 - t) * ys[i] + t * ys[k], -nx, -ny)


def _side_edge(xs: np.ndarray, ys: np.ndarray, i0: int, i1: int, wx: float, wy: float,
               dx: float, dy: float, nx: float, ny: float) -> tuple[int, float, float]:
    """``convex._side_edge``: (far vertex, its run [m], the edge's angle [rad])."""
    if i0 != i1:
        r0 = dx * (xs[i0] - wx) + dy * (ys[i0] - wy)
        r1 = dx * (xs[i1] - wx) + dy * (ys[i1] - wy)
        if r0 >= r1:
            return i0, r0, 0.0
        return i1, r1, 0.0
    count = xs.shape[0]
    best_angle, best_vertex = math.inf, i0
    for v in ((i0 - 1) % count, (i0 + 1) % count):
        ex, ey = xs[v] - xs[i0], ys[v] - ys[i0]
        rise = nx * ex + ny * ey
        angle = math.atan2(rise if rise > 0.0 else 0.0, dx * ex + dy * ey)
        if angle < best_angle:
            best_angle, best_vertex = angle, v
    run = dx * (xs[best_vertex] - wx) + dy * (ys[best_vertex] - wy)
    return best_vertex, run, best_angle


def _next_feature(ax: np.ndarray, ay: np.ndarray, a0: int, a1: int, bx: np.ndarray,
                  by: np.ndarray, b0: int, b1: int, px: float, py: float, qx: float, qy: float,
                  nx: float, ny: float) -> tuple[bool, int]:
    """``convex._next_feature``: (True, k) payload vertex k or (False, j) core vertex j."""
    tx, ty = -ny, nx
    best_score = math.inf
    best_payload, best_index = True, a0
    for side in (1.0, -1.0):
        dx, dy = side * tx, side * ty
        far_a, run_a, angle_a = _side_edge(ax, ay, a0, a1, px, py, dx, dy, nx, ny)
        far_b, run_b, angle_b = _side_edge(bx, by, b0, b1, qx, qy, dx, dy, -nx, -ny)
        score = angle_a + angle_b
        if score < best_score:
            best_score = score
            if run_a <= run_b:
                best_payload, best_index = True, far_a
            else:
                best_payload, best_index = False, far_b
    return best_payload, best_index


def _polygon_ring(out: np.ndarray, uav: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                  fx: np.ndarray, fy: np.ndarray, bex: np.ndarray, bey: np.ndarray,
                  lb: np.ndarray, radius: float, tol: float, features: np.ndarray) -> int:
    """``convex._polygon_ring``: writes the witnesses into ``out`` and the
    closest pair's features (payload a0, a1, core b0, b1) into ``features``.

    Returns:
        1: one witness (row 0), features set; 2: a contact segment, both
        rows written, no features.
    """
    sqrt = math.sqrt
    nb = bex.shape[0]
    s = 0  # max(range(4), key=lambda k: (ys[k], xs[k])): the first of the greatest
    for k in range(1, 4):
        if ys[k] > ys[s] or (ys[k] == ys[s] and xs[k] > xs[s]):
            s = k
    order = np.empty(4, dtype=np.int64)
    ax = np.empty(4)
    ay = np.empty(4)
    for k in range(4):
        order[k] = (s + k) % 4
        ax[k] = xs[order[k]]
        ay[k] = ys[order[k]]
    aex = np.empty(4)
    aey = np.empty(4)
    la = np.empty(4)
    for k in range(4):
        aex[k] = ax[k] - ax[(k + 1) % 4]
        aey[k] = ay[k] - ay[(k + 1) % 4]
        la[k] = sqrt(aex[k] * aex[k] + aey[k] * aey[k])
    mx, my = fx[0] - ax[0], fy[0] - ay[0]
    i = j = 0
    partner, offset = 0, 0.0
    best_out = best_in = math.inf
    inside = True
    # the best candidates: (kind, i, j, t, gx, gy, ex, ey, offset)
    o_kind, o_i, o_j, o_t, o_gx, o_gy, o_ex, o_ey, o_off = 0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    n_kind, n_i, n_j, n_mx, n_my, n_ex, n_ey, n_off = 0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0
    while i < nb or j < 4:
        if partner:
            kind = 2
            offset = la[j] if partner == 1 else lb[i]
            if partner == 1:
                ex, ey = bex[i], bey[i]
            else:
                ex, ey = aex[j], aey[j]
        elif i < nb and j < 4:
            ebx, eby, eax, eay = bex[i], bey[i], aex[j], aey[j]
            cross = ebx * eay - eby * eax
            bound = tol * lb[i] * la[j]
            if -bound <= cross <= bound and ebx * eax + eby * eay > 0.0:
                kind, offset = 2, 0.0
                if cross >= 0.0:
                    ex, ey, partner = ebx, eby, 2
                else:
                    ex, ey, partner = eax, eay, 1
            elif cross > 0.0:
                kind, ex, ey = 0, ebx, eby
            else:
                kind, ex, ey = 1, eax, eay
        elif i < nb:
            kind, ex, ey = 0, bex[i], bey[i]
        else:
            kind, ex, ey = 1, aex[j], aey[j]
        side = ey * mx - ex * my
        length2 = ex * ex + ey * ey
        if side < 0.0:
            inside = False
            if side * side < best_out * length2:
                t = _clip01(-(mx * ex + my * ey) / length2)
                gx, gy = mx + t * ex, my + t * ey
                d2 = gx * gx + gy * gy
                if d2 < best_out:
                    best_out = d2
                    o_kind, o_i, o_j, o_t, o_gx, o_gy, o_ex, o_ey, o_off = (
                        kind, i, j, t, gx, gy, ex, ey, offset)
        elif inside and side * side < best_in * length2:
            best_in = side * side / length2
            n_kind, n_i, n_j, n_mx, n_my, n_ex, n_ey, n_off = kind, i, j, mx, my, ex, ey, offset
        if kind == 0:
            i += 1
        elif kind == 1:
            j += 1
        elif partner and offset == 0.0:
            pass
        else:
            i += 1
            j += 1
            partner = 0
        mx, my = mx + ex, my + ey
    if not inside:
        kind, i, j, t, gx, gy, ex, ey, offset = o_kind, o_i, o_j, o_t, o_gx, o_gy, o_ex, o_ey, o_off
        core = sqrt(best_out)
        length = sqrt(ex * ex + ey * ey)
        if 0.0 < t < 1.0 or core == 0.0:
            nx, ny = ey / length, -ex / length
        else:
            nx, ny = -gx / core, -gy / core
    else:
        kind, i, j, mx, my, ex, ey, offset = n_kind, n_i, n_j, n_mx, n_my, n_ex, n_ey, n_off
        core = -sqrt(best_in) + 0.0
        length2 = ex * ex + ey * ey
        t = -(mx * ex + my * ey) / length2
        length = sqrt(length2)
        nx, ny = ey / length, -ex / length
        if kind == 2:  # min(max(t, lo), hi)
            lo = -offset / length
            hi = (lb[i] + la[j % 4] - offset) / length
            t = lo if lo > t else t
            t = hi if hi < t else t
        else:
            t = _clip01(t)
    h = core - radius
    j %= 4
    i %= nb
    ua, ub = uav[order[j]], uav[order[(j + 1) % 4]]
    xa, ya, xb, yb = ax[j], ay[j], ax[(j + 1) % 4], ay[(j + 1) % 4]
    if kind == 0:
        features[0] = features[1] = order[j]
        if inside or 0.0 < t < 1.0:
            features[2], features[3] = i, (i + 1) % nb
        elif t <= 0.0:
            features[2] = features[3] = i
        else:
            features[2] = features[3] = (i + 1) % nb
        _witness(out, 0, h, ua, 1.0, ub, 0.0, xa, ya, nx, ny)
        return 1
    if kind == 1:
        if inside or 0.0 < t < 1.0:
            features[0], features[1] = order[j], order[(j + 1) % 4]
        elif t <= 0.0:
            features[0] = features[1] = order[j]
        else:
            features[0] = features[1] = order[(j + 1) % 4]
        features[2] = features[3] = i
        _witness(out, 0, h, ua, 1.0 - t, ub, t, (1.0 - t) * xa + t * xb,
                 (1.0 - t) * ya + t * yb, nx, ny)
        return 1
    len_b, len_a = lb[i], la[j]
    along = offset + t * length
    tau_lo = (along - len_b) / len_a
    tau_lo = tau_lo if tau_lo > 0.0 else 0.0  # max(0.0, .)
    tau_hi = along / len_a
    tau_hi = tau_hi if tau_hi < 1.0 else 1.0  # min(1.0, .)
    if tau_hi - tau_lo <= tol:
        tau = 0.5 * (tau_lo + tau_hi)
        s_b = (along - tau * len_a) / len_b
        if tol < tau < 1.0 - tol:
            features[0], features[1] = order[j], order[(j + 1) % 4]
        elif tau <= tol:
            features[0] = features[1] = order[j]
        else:
            features[0] = features[1] = order[(j + 1) % 4]
        if tol < s_b < 1.0 - tol:
            features[2], features[3] = i, (i + 1) % nb
        elif s_b <= tol:
            features[2] = features[3] = i
        else:
            features[2] = features[3] = (i + 1) % nb
        _witness(out, 0, h, ua, 1.0 - tau, ub, tau, (1.0 - tau) * xa + tau * xb,
                 (1.0 - tau) * ya + tau * yb, nx, ny)
        return 1
    _witness(out, 0, h, ua, 1.0 - tau_lo, ub, tau_lo, (1.0 - tau_lo) * xa + tau_lo * xb,
             (1.0 - tau_lo) * ya + tau_lo * yb, nx, ny)
    _witness(out, 1, h, ua, 1.0 - tau_hi, ub, tau_hi, (1.0 - tau_hi) * xa + tau_hi * xb,
             (1.0 - tau_hi) * ya + tau_hi * yb, nx, ny)
    return 2


def core_arguments(obstacle: ConvexObstacle) -> tuple:
    """The arguments of :func:`ring_rows` after ``points`` that describe
    ``obstacle``: its core's vertices, edges and edge lengths as float arrays
    (K,) [m] (the walk ``ConvexObstacle`` stores), its radius and whether it
    is a disc; built once per obstacle."""
    arrays = tuple(np.array(a, dtype=float) for a in
                   (obstacle._fx, obstacle._fy, obstacle._fex, obstacle._fey, obstacle._flen))
    return (*arrays, float(obstacle.radius), bool(obstacle.is_disc))


def ring_rows(points: np.ndarray, fx: np.ndarray, fy: np.ndarray, fex: np.ndarray,
              fey: np.ndarray, flen: np.ndarray, radius: float, is_disc: bool, tol: float,
              out: np.ndarray) -> None:
    """:func:`controllers.convex.ring_rows_floats` on arrays.

    Args:
        points: the ring p_1..p_4, (4, 2) [m], either orientation.
        fx, fy, fex, fey, flen: the obstacle core's vertices, edges and edge
            lengths as ``ConvexObstacle`` stores them (``_fx`` ...), (K,) [m].
        radius: the obstacle's inflation r [m]; is_disc: a one-point core.
        tol: ``convex.PARALLEL_TOL``.
        out: (2, ROW_SIZE), overwritten with the two rows (module docstring).
    """
    x1, y1, x2, y2 = points[0, 0], points[0, 1], points[1, 0], points[1, 1]
    x3, y3, x4, y4 = points[2, 0], points[2, 1], points[3, 0], points[3, 1]
    area2 = (x1 * y2 - x2 * y1) + (x2 * y3 - x3 * y2) + (x3 * y4 - x4 * y3) + (x4 * y1 - x1 * y4)
    uav = np.empty(4, dtype=np.int64)
    xs = np.empty(4)
    ys = np.empty(4)
    if area2 >= 0:
        uav[0], uav[1], uav[2], uav[3] = 0, 1, 2, 3
        xs[0], xs[1], xs[2], xs[3] = x1, x2, x3, x4
        ys[0], ys[1], ys[2], ys[3] = y1, y2, y3, y4
    else:
        uav[0], uav[1], uav[2], uav[3] = 0, 3, 2, 1
        xs[0], xs[1], xs[2], xs[3] = x1, x4, x3, x2
        ys[0], ys[1], ys[2], ys[3] = y1, y4, y3, y2
    if is_disc:
        _vertex_ring(out, 0, uav, xs, ys, fx[0], fy[0], radius)
        for k in range(ROW_SIZE):
            out[1, k] = out[0, k]
        return
    features = np.empty(4, dtype=np.int64)
    if _polygon_ring(out, uav, xs, ys, fx, fy, fex, fey, flen, radius, tol, features) == 2:
        return
    h = out[0, 0]
    core = h + radius
    px, py, nx, ny = out[0, 5], out[0, 6], out[0, 7], out[0, 8]
    on_payload, index = _next_feature(xs, ys, features[0], features[1], fx, fy, features[2],
                                      features[3], px, py, px - core * nx, py - core * ny,
                                      nx, ny)
    if on_payload:
        x, y = xs[index], ys[index]
        sd, _, _, mx, my = _point_polygon(x, y, fx, fy, fex, fey)
        u = uav[index]
        _witness(out, 1, sd - radius, u, 1.0, u, 0.0, x, y, mx, my)
        return
    _vertex_ring(out, 1, uav, xs, ys, fx[index], fy[index], radius)


if COMPILED_AVAILABLE:
    # No fastmath: IEEE arithmetic as written. The helpers are rebound to
    # their compiled versions first, since the callers use their global names.
    _clip01 = jit(_clip01)
    _witness = jit(_witness)
    _point_polygon = jit(_point_polygon)
    _vertex_ring = jit(_vertex_ring)
    _side_edge = jit(_side_edge)
    _next_feature = jit(_next_feature)
    _polygon_ring = jit(_polygon_ring)
    compiled_ring_rows = jit(ring_rows)
    """:func:`ring_rows` compiled (same signature)."""
else:
    compiled_ring_rows = None
