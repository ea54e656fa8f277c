"""The escape layer's step along its route: the centroid, the flown path, the
carrot, and the stall watch.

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

After the QP, :func:`watch` keeps the stall detector's window: the
remaining route lengths of the last W + 1 steps (a ring buffer) and the
count of consecutive steps with the CLF row held (zeta_1 > SLACK_TOL), and
tells whether the step is a stall candidate (:mod:`controllers.escape`,
"Detection"): the window is full, the row has been held all through it, the
formation is farther than the standoff from the target and has made less
than ``stall_progress`` of progress over it.

:func:`pursue` does the first three as scalar code, one call a step; compiled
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
S_OLDEST, S_COUNT = 13, 14  # in/out: the window's ring: index of its oldest entry, entries
S_HELD = 15  # in/out: consecutive steps with the CLF row held
S_WINDOW = 16  # in: W [steps]; the ring holds W + 1 entries
S_SHORT_OF, S_STALL_PROGRESS = 17, 18  # in: the standoff [m]; the least progress over W [m]
STATE_SIZE = 19

SLACK_TOL = 1e-6
"""zeta_1 above this means the CLF target row is held (its multiplier 2 w1 zeta_1 > 0)."""

# Entries of a step context (int64, E_SIZE): the step's arrays by address.
E_STATE = 0  # (STATE_SIZE,) float64
E_RING, E_RING_SIZE = 1, 2  # (W + 1,) float64
E_ROUTE, E_POINTS = 3, 4  # (K, 2) float64
E_LENGTHS, E_TAIL = 5, 6  # (K - 1,) float64 each
E_SIZE = 7

NO_ROUTE = (np.zeros((0, 2)), np.zeros(0), np.zeros(0))
"""The route arrays before the first plan (a polyline of no points)."""


def new_state(target: tuple[float, float], lookahead: float, resolution: float,
              window: int = 1, short_of: float = 0.0, stall_progress: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """A step state before the first step, for the target (x, y) [m], and
    its window's ring, (window + 1,) [m]."""
    state = np.zeros(STATE_SIZE)
    state[S_LOOKAHEAD], state[S_RESOLUTION] = lookahead, resolution
    state[S_TARGET_X], state[S_TARGET_Y] = target
    state[S_WINDOW], state[S_SHORT_OF], state[S_STALL_PROGRESS] = window, short_of, stall_progress
    return state, np.zeros(window + 1)


def step_context(state: np.ndarray, ring: np.ndarray, route: np.ndarray,
                 lengths: np.ndarray, tail: np.ndarray) -> np.ndarray:
    """The E_* context of these arrays, after checking their dtype, shape and
    layout (a compiled reader checks none); the caller keeps them alive as
    long as it is used, and makes a new one with a new route.

    Raises:
        ValueError: an array a compiled step could not read at its address.
    """
    k = route.shape[0]
    for name, array, shape in (("state", state, (STATE_SIZE,)), ("ring", ring, ring.shape[:1]),
                               ("route", route, (k, 2)), ("lengths", lengths, (max(k - 1, 0),)),
                               ("tail", tail, (max(k - 1, 0),))):
        if array.dtype != np.float64 or array.shape != shape or not array.flags.c_contiguous:
            raise ValueError(f"pursuit step context: {name} must be C-contiguous float64 "
                             f"{shape}, got {array.dtype} {array.shape}")
    context = np.zeros(E_SIZE, dtype=np.int64)
    context[E_STATE], context[E_RING], context[E_RING_SIZE] = (state.ctypes.data,
                                                               ring.ctypes.data, ring.shape[0])
    context[E_ROUTE], context[E_POINTS] = route.ctypes.data, k
    context[E_LENGTHS], context[E_TAIL] = lengths.ctypes.data, tail.ctypes.data
    return context


def forget(state: np.ndarray, steps: int | None = None) -> None:
    """Drop the ``steps`` oldest entries of the window (None: all of them)."""
    count = int(state[S_COUNT])
    steps = count if steps is None else min(steps, count)
    state[S_OLDEST] = (int(state[S_OLDEST]) + steps) % (int(state[S_WINDOW]) + 1)
    state[S_COUNT] = count - steps


def watch(state: np.ndarray, ring: np.ndarray, remaining: float, slack: float) -> bool:
    """Add the step's remaining route length [m] to the window and count the
    CLF row held when zeta_1 = ``slack`` > SLACK_TOL; True when the step is a
    stall candidate (module docstring)."""
    size = ring.shape[0]
    oldest, count = int(state[S_OLDEST]), int(state[S_COUNT])
    if count < size:
        ring[(oldest + count) % size] = remaining
        count += 1
    else:  # full: the oldest entry gives way
        ring[oldest] = remaining
        oldest = (oldest + 1) % size
    state[S_OLDEST], state[S_COUNT] = oldest, count
    held = state[S_HELD] + 1.0 if slack > SLACK_TOL else 0.0
    state[S_HELD] = held
    window = state[S_WINDOW]
    return (count > window and held > window and remaining > state[S_SHORT_OF]
            and ring[oldest] - remaining < state[S_STALL_PROGRESS])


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
    return (np.array(route, dtype=float).reshape(-1, 2), np.array(lengths, dtype=float),
            np.array(tail, dtype=float))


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
compiled_watch = jit(watch) if COMPILED_AVAILABLE else None
""":func:`watch` compiled, or None without numba."""
