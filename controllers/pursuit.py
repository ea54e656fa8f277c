"""The escape layer's step along its route: the centroid, the flown path, the carrot.

Once per control step :class:`~controllers.escape.EscapeGuidance` needs, at
the UAV positions p (4, 2) [m]:

1. the centroid c = (p_1 + p_2 + p_3 + p_4) / 4;
2. whether c has moved a grid cell (``resolution``) from the last point of
   the flown path, which it then becomes (the back-out retraces that path);
3. the CLF target (pure pursuit): c projected on the route polyline, never
   behind the segment it was last projected on, and the point ``lookahead``
   further along (the route's end when nearer); without a route, the target
   itself. With it, the route length that remains from c [m], which the
   stall detector watches.

:func:`pursue` does the three as scalar code, one call a step; compiled
with numba when it is installed (:mod:`controllers.compiled`), the same
function runs as Python otherwise, on the same arrays, so both give the same
floats. Distances are ``sqrt(dx * dx + dy * dy)``, which both compute with
the same IEEE operations (``math.hypot`` differs between CPython and the
C library in the last bit).

The step's scalars live in one float64 array, ``state`` (the S_* entries);
the route is three arrays, which the layer replaces when it plans again.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from controllers.compiled import COMPILED_AVAILABLE, jit

# Entries of the step state (float64, STATE_SIZE).
S_GOAL_X, S_GOAL_Y = 0, 1  # out: the CLF target [m]
S_REMAINING = 2  # out: the route length from the centroid to the route's end [m]
S_CENTROID_X, S_CENTROID_Y = 3, 4  # out: c [m]
S_SEGMENT = 5  # in/out: the segment c was last projected on (an integer, 0 on a new route)
S_FLOWN_X, S_FLOWN_Y = 6, 7  # in/out: the flown path's last point [m]
S_HAS_FLOWN = 8  # in/out: 1 once the flown path has a point, else 0
S_LOOKAHEAD, S_RESOLUTION = 9, 10  # in: [m]
S_TARGET_X, S_TARGET_Y = 11, 12  # in: the CLF target without a route [m]
STATE_SIZE = 13

NO_ROUTE = (np.zeros((0, 2)), np.zeros(0), np.zeros(0))
"""The route arrays before the first plan (a polyline of no points)."""


def new_state(target: tuple[float, float], lookahead: float, resolution: float) -> np.ndarray:
    """A step state before the first step, for the target (x, y) [m]."""
    state = np.zeros(STATE_SIZE)
    state[S_LOOKAHEAD], state[S_RESOLUTION] = lookahead, resolution
    state[S_TARGET_X], state[S_TARGET_Y] = target
    return state


def route_arrays(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The route polyline ``points`` (K, 2) [m] as :func:`pursue` reads it:
    (points, the segment lengths (K-1,) [m], the length after each segment
    (K-1,) [m]).

    Raises:
        ValueError: fewer than two points.
    """
    route = [(float(x), float(y)) for x, y in points]
    if len(route) < 2:
        raise ValueError(f"route: needs at least 2 points, got {len(route)}")
    lengths = [math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(route)]
    tail = [sum(lengths[k + 1:]) for k in range(len(lengths))]
    return np.array(route).reshape(-1, 2), np.array(lengths), np.array(tail)


def pursue(p: np.ndarray, state: np.ndarray, route: np.ndarray, lengths: np.ndarray,
           tail: np.ndarray) -> bool:
    """One step at positions p (4, 2) [m] on the route (:func:`route_arrays`;
    no points: none): writes the S_* outputs and S_SEGMENT; returns True
    when the centroid is a new point of the flown path (then also in
    S_FLOWN_X/Y)."""
    cx = 0.25 * (p[0, 0] + p[1, 0] + p[2, 0] + p[3, 0])
    cy = 0.25 * (p[0, 1] + p[1, 1] + p[2, 1] + p[3, 1])
    state[S_CENTROID_X], state[S_CENTROID_Y] = cx, cy
    fx, fy = cx - state[S_FLOWN_X], cy - state[S_FLOWN_Y]
    moved = state[S_HAS_FLOWN] == 0.0 or math.sqrt(fx * fx + fy * fy) >= state[S_RESOLUTION]
    if moved:  # (a NaN centroid moves only the empty path, as a NaN distance compares)
        state[S_FLOWN_X], state[S_FLOWN_Y], state[S_HAS_FLOWN] = cx, cy, 1.0
    points = route.shape[0]
    if points == 0:
        tx, ty = state[S_TARGET_X] - cx, state[S_TARGET_Y] - cy
        state[S_GOAL_X], state[S_GOAL_Y] = state[S_TARGET_X], state[S_TARGET_Y]
        state[S_REMAINING] = math.sqrt(tx * tx + ty * ty)
        return moved
    first = int(state[S_SEGMENT])
    best_d, best_k, best_s = math.inf, first, 0.0
    for k in range(first, points - 1):
        ax, ay, bx, by = route[k, 0], route[k, 1], route[k + 1, 0], route[k + 1, 1]
        ex, ey = bx - ax, by - ay
        s = min(max(((cx - ax) * ex + (cy - ay) * ey) / max(ex * ex + ey * ey, 1e-18), 0.0),
                1.0)
        dx, dy = ax + s * ex - cx, ay + s * ey - cy
        dist = math.sqrt(dx * dx + dy * dy)
        if dist < best_d - 1e-12:
            best_d, best_k, best_s = dist, k, s
    k, s = best_k, best_s
    state[S_SEGMENT] = k
    state[S_REMAINING] = (1.0 - s) * lengths[k] + tail[k] + best_d
    ahead = state[S_LOOKAHEAD] + s * lengths[k]  # measured from route[k]
    while k < points - 1:
        if ahead <= lengths[k]:
            f = ahead / lengths[k]
            ax, ay = route[k, 0], route[k, 1]
            state[S_GOAL_X] = ax + f * (route[k + 1, 0] - ax)
            state[S_GOAL_Y] = ay + f * (route[k + 1, 1] - ay)
            return moved
        ahead -= lengths[k]
        k += 1
    state[S_GOAL_X], state[S_GOAL_Y] = route[points - 1, 0], route[points - 1, 1]
    return moved  # the target, or the back-out point


compiled_pursue = jit(pursue) if COMPILED_AVAILABLE else None
""":func:`pursue` compiled, or None without numba."""
