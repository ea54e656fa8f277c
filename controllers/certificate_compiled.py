"""The sampled-data certificate for disc obstacles as scalar code, compiled by numba.

:func:`controllers.sampled_data.safe_input_scale` certifies the held input
of every control step near an obstacle: the largest alpha in [0, 1] such
that alpha u keeps every barrier >= min(h, 0) over the whole period (the
bounds are derived in that module's docstring). Without convex obstacles it
runs :func:`certificate_discs`, written here one scalar at a time on the
arrays themselves: the same bounds, term for term and in the same order as
the Python-float version ``sampled_data._safe_input_scale_discs``, with
Python's ``min``/``max`` spelled as the comparisons they make (NaN
included: ``min(a, b)`` is ``b if b < a else a``). Compiled
without fastmath, IEEE arithmetic is evaluated as written, so the compiled
alpha equals the Python one bit for bit (tests/test_sampled_data.py, on
states where most inputs are scaled).

numba is optional (the ``[fast]`` extra): without it, or with
``NUMBA_DISABLE_JIT=1``, :data:`compiled_certificate_discs` is None and the
caller keeps the Python-float version. The Python version costs ~75 us a
call on this machine near three discs (most of a QP step's certificate
time); the compiled call is dominated by numba's argument dispatch.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit


def certificate_discs(p: np.ndarray, u: np.ndarray, period: float, centers: np.ndarray,
                      radii: np.ndarray, vehicle_radius: float, projection: bool,
                      safety_factor: float) -> float:
    """alpha of :func:`~controllers.sampled_data.safe_input_scale` without convex obstacles.

    Args:
        p: positions (4, 2) [m]; u: held input (4, 2) [m/s]; period: T [s].
        centers: (M, 2) [m]; radii: (M,) [m] (as the QP inflates them).
        vehicle_radius: r_v of the per-vehicle discs [m]; 0: none.
        projection: include the edge projection's allowance (kinematic runner).
        safety_factor: ``sampled_data.PROJECTION_SAFETY_FACTOR`` (passed in,
            so that this module does not import the one that calls it).
    Returns:
        alpha in [0, 1].
    """
    T = period
    V2 = u[0, 0] * u[0, 0] + u[0, 1] * u[0, 1]
    for k in range(1, 4):  # max(...): the first of the largest
        s2 = u[k, 0] * u[k, 0] + u[k, 1] * u[k, 1]
        if s2 > V2:
            V2 = s2
    V = math.sqrt(V2)
    if V == 0.0:
        return 1.0
    # Edges (i, i + 1): e = p_j - p_i, du = u_j - u_i.
    edge_x = np.empty(4)
    edge_y = np.empty(4)
    edge_n2 = np.empty(4)
    omega = 0.0
    sigma = 0.0
    rel_max = 0.0
    total = 0.0
    for i in range(4):
        j = (i + 1) % 4
        ex, ey = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]
        dux, duy = u[j, 0] - u[i, 0], u[j, 1] - u[i, 1]
        length = math.sqrt(ex * ex + ey * ey)
        rel = math.sqrt(dux * dux + duy * duy)
        room = length - T * rel
        if 1e-9 > room:  # max(room, 1e-9)
            room = 1e-9
        rate = rel / room
        if rate > omega:
            omega = rate
        stretch = abs(ex * dux + ey * duy) / length
        if stretch > sigma:
            sigma = stretch
        if rel > rel_max:
            rel_max = rel
        total += length
        edge_x[i], edge_y[i], edge_n2[i] = ex, ey, length * length
    d = total / 4.0
    if projection:
        # projection_allowance(1, d, 1, |p_13|) / (1 / (2 d)), inlined.
        diag_x, diag_y = p[0, 0] - p[2, 0], p[0, 1] - p[2, 1]
        diag13 = math.sqrt(diag_x ** 2 + diag_y ** 2)
        stretch_unit = 1.0 * 1.0 * 1.0 * 1.0 / (2.0 * d)
        cos_alpha = 1.0 - diag13 * diag13 / (2.0 * d * d)
        spread = 2.0 - 2.0 * abs(cos_alpha)
        if 1e-6 > spread:  # max(spread, 1e-6)
            spread = 1e-6
        allowance = safety_factor * 2.0 * stretch_unit / math.sqrt(spread)
        gain = allowance / (1.0 / (2.0 * d))
        e_lin, e_quad = gain * T * sigma, gain * T * T * rel_max ** 2 / (2.0 * d)
    else:
        e_lin = e_quad = 0.0
    alpha = 1.0
    rotation = omega * omega * 0.5
    for m in range(centers.shape[0]):  # lambda*-rows
        cx, cy, radius = centers[m, 0], centers[m, 1], radii[m]
        best, bt, bx, by, bi, bj = math.inf, 0.0, math.nan, math.nan, 0, 1
        for i in range(4):
            acx, acy = cx - p[i, 0], cy - p[i, 1]
            t = (acx * edge_x[i] + acy * edge_y[i]) / edge_n2[i]
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            ox, oy = t * edge_x[i] - acx, t * edge_y[i] - acy  # closest point minus centre
            dist2 = ox * ox + oy * oy
            if dist2 < best:
                best, bt, bx, by, bi, bj = dist2, t, ox, oy, i, (i + 1) % 4
        r = math.sqrt(best)
        scale = 1e-12 if 1e-12 > r else r  # max(r, 1e-12)
        s = (bx * ((1.0 - bt) * u[bi, 0] + bt * u[bj, 0])
             + by * ((1.0 - bt) * u[bi, 1] + bt * u[bj, 1])) / scale
        a = T * T * (rotation * (r + T * V) + omega * V) + e_quad
        scaled = largest_scale(r - radius, T * s - e_lin, a)
        if scaled < alpha:
            alpha = scaled
    if vehicle_radius > 0.0:
        for m in range(centers.shape[0]):
            cx, cy = centers[m, 0], centers[m, 1]
            clear = radii[m] + vehicle_radius
            for k in range(4):
                ox, oy = p[k, 0] - cx, p[k, 1] - cy
                dist = math.sqrt(ox * ox + oy * oy)
                scale = 1e-12 if 1e-12 > dist else dist
                s_v = (ox * u[k, 0] + oy * u[k, 1]) / scale
                scaled = largest_scale(dist - clear, T * s_v - e_lin, e_quad)
                if scaled < alpha:
                    alpha = scaled
    return alpha


def largest_scale(h: float, b: float, a: float) -> float:
    """Largest alpha in [0, 1] with h + b alpha - a alpha^2 >= min(h, 0), a >= 0
    (``sampled_data._largest_scale``, the same operations)."""
    floor = 0.0 if 0.0 < h else h  # min(h, 0.0)
    slack = h - floor
    if a <= 0.0:
        if b >= 0.0:
            return 1.0
        return 1.0 if slack + b >= 0.0 else slack / -b
    root = (b + math.sqrt(b * b + 4.0 * a * slack)) / (2.0 * a)
    clipped = root if root < 1.0 else 1.0  # min(1.0, root)
    return clipped if clipped > 0.0 else 0.0  # max(0.0, clipped)


if COMPILED_AVAILABLE:
    # error_model="numpy": a degenerate ring (an edge of length 0) gives
    # inf/NaN instead of raising ZeroDivisionError; no fastmath, so the
    # arithmetic is IEEE as written. largest_scale is rebound to its compiled
    # version first, since certificate_discs calls it by its global name.
    largest_scale = jit(largest_scale)
    compiled_certificate_discs = jit(certificate_discs)
    """:func:`certificate_discs` compiled (same signature)."""
else:
    compiled_certificate_discs = None
