"""The escape layer's step along its route (controllers/pursuit.py).

Checked against a brute force: the route sampled every 0.1 mm, the
centroid's nearest sample (from the remembered segment on), and the carrot
found by walking the samples' arc length; the stall watch's ring buffer
against a ``collections.deque`` with the same length; and the compiled
steps against the same functions run as Python, bit for bit.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from controllers.pursuit import (
    NO_ROUTE,
    S_CENTROID_X,
    S_FLOWN_X,
    S_FLOWN_Y,
    S_GOAL_X,
    S_GOAL_Y,
    S_HELD,
    S_REMAINING,
    S_SEGMENT,
    SLACK_TOL,
    compiled_pursue,
    compiled_watch,
    forget,
    new_state,
    pursue,
    route_arrays,
    watch,
)

LOOKAHEAD, RESOLUTION = 2.0, 0.1
TARGET = (9.0, 4.0)


def random_route(rng: np.random.Generator) -> np.ndarray:
    """A polyline of 2-7 points with segments 0.5-3 m long."""
    k = int(rng.integers(2, 8))
    steps = rng.uniform(0.5, 3.0, size=k - 1)[:, None] * np.stack(
        [np.cos(a := rng.uniform(-1.2, 1.2, size=k - 1)), np.sin(a)], axis=1)
    return np.vstack([rng.uniform(-2, 2, size=(1, 2)), rng.uniform(-2, 2, size=(1, 2))
                      + np.cumsum(steps, axis=0)])


def ring_about(rng: np.random.Generator, centroid: np.ndarray) -> np.ndarray:
    """Four points whose mean is ``centroid`` (to rounding)."""
    offsets = rng.normal(scale=0.8, size=(4, 2))
    return centroid + offsets - offsets.mean(axis=0)


def brute_force(route: np.ndarray, c: np.ndarray, first: int) -> tuple[np.ndarray, float, int]:
    """(carrot, remaining length, segment) by dense sampling of the route."""
    lengths = np.linalg.norm(np.diff(route, axis=0), axis=1)
    samples, arc, segment = [], [], []
    start = float(np.sum(lengths[:first]))
    for k in range(first, len(route) - 1):
        t = np.linspace(0.0, 1.0, max(2, int(lengths[k] / 1e-4)))
        samples.append(route[k] + t[:, None] * (route[k + 1] - route[k]))
        arc.append(start + t * lengths[k])
        segment.append(np.full(t.size, k))
        start += lengths[k]
    samples, arc, segment = np.vstack(samples), np.concatenate(arc), np.concatenate(segment)
    nearest = int(np.argmin(np.linalg.norm(samples - c, axis=1)))
    distance = float(np.linalg.norm(samples[nearest] - c))
    total = float(np.sum(lengths))
    remaining = total - arc[nearest] + distance
    goal_arc = arc[nearest] + LOOKAHEAD
    if goal_arc >= total:
        return route[-1], remaining, int(segment[nearest])
    j = int(np.searchsorted(arc, goal_arc))
    return samples[j], remaining, int(segment[nearest])


def test_carrot_matches_a_brute_force_along_random_routes() -> None:
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(60):
        points = random_route(rng)
        route = route_arrays(points)
        state, _ = new_state(TARGET, LOOKAHEAD, RESOLUTION)
        # Walk the centroid near the route, forward, as a formation does.
        for s in np.linspace(0.0, 1.0, 8):
            along = points[0] + s * (points[-1] - points[0])
            c = along + rng.normal(scale=0.3, size=2)
            first = int(state[S_SEGMENT])
            p = ring_about(rng, c)
            pursue(p, state, *route)
            goal, remaining, segment = brute_force(points, state[[S_CENTROID_X, S_CENTROID_X + 1]],
                                                   first)
            if int(state[S_SEGMENT]) != segment:
                continue  # a near tie between two segments: either is the projection
            np.testing.assert_allclose(state[[S_GOAL_X, S_GOAL_Y]], goal, atol=3e-4)
            assert state[S_REMAINING] == pytest.approx(remaining, abs=3e-4)
            assert int(state[S_SEGMENT]) >= first  # never behind the last segment
            checked += 1
    assert checked >= 400


def test_without_a_route_the_carrot_is_the_target_and_the_flown_path_grows_by_cells() -> None:
    state, _ = new_state(TARGET, LOOKAHEAD, RESOLUTION)
    rng = np.random.default_rng(3)
    flown = []
    c = np.array([0.0, 0.0])
    for _ in range(200):
        c = c + rng.normal(scale=0.03, size=2)
        p = ring_about(rng, c)
        if pursue(p, state, *NO_ROUTE):
            flown.append(state[[S_FLOWN_X, S_FLOWN_Y]].copy())
        centroid = p.mean(axis=0)
        np.testing.assert_allclose(state[[S_GOAL_X, S_GOAL_Y]], TARGET, atol=0)
        assert state[S_REMAINING] == pytest.approx(math.dist(centroid, TARGET), abs=1e-12)
        # The last flown point is within one cell of the centroid, and each is a cell on.
        assert math.dist(centroid, state[[S_FLOWN_X, S_FLOWN_Y]]) < RESOLUTION + 1e-12
    steps = np.linalg.norm(np.diff(np.array(flown), axis=0), axis=1)
    assert len(flown) > 5 and np.all(steps >= RESOLUTION - 1e-12)


def test_a_route_needs_two_points() -> None:
    with pytest.raises(ValueError, match="at least 2 points"):
        route_arrays(np.zeros((1, 2)))


@pytest.mark.skipif(compiled_pursue is None, reason="numba is not installed")
def test_compiled_step_is_the_python_step_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    for trial in range(80):
        route = route_arrays(random_route(rng)) if trial % 5 else NO_ROUTE
        (a, _), (b, _) = (new_state(TARGET, LOOKAHEAD, RESOLUTION) for _ in range(2))
        for step in range(30):
            p = ring_about(rng, rng.uniform(-2, 8, size=2))
            if step == 7:
                p[1, 0] = math.nan  # a non-finite state gives the same NaNs on both
            moved_a, moved_b = pursue(p, a, *route), compiled_pursue(p, b, *route)
            assert moved_a == moved_b
            if step == 7:  # and is no point of the flown path (only the first point is)
                assert moved_a == (step == 0)
            np.testing.assert_array_equal(a, b, err_msg=f"trial {trial}, step {step}")


@pytest.mark.parametrize("compiled", [False, True])
def test_stall_watch_is_the_detector_written_with_a_deque(compiled: bool) -> None:
    """The window of the last W + 1 remaining lengths, the held count and the
    candidate test, against a deque(maxlen=W + 1) and the escape layer's
    rule written out; with clears and drops of the oldest entries between."""
    step = compiled_watch if compiled else watch
    if step is None:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(21)
    window, short_of, progress = 12, 1.0, 0.05
    state, ring = new_state(TARGET, LOOKAHEAD, RESOLUTION, window, short_of, progress)
    remaining_log: deque[float] = deque(maxlen=window + 1)
    held = 0
    candidates = 0
    remaining = 5.0
    for k in range(3000):
        remaining -= float(rng.choice([0.0, 0.001, 0.02]))  # often stuck, sometimes moving
        slack = float(rng.choice([0.0, 2e-6, 0.3], p=[0.05, 0.05, 0.9]))
        remaining_log.append(remaining)
        held = held + 1 if slack > SLACK_TOL else 0
        expected = (len(remaining_log) > window and held > window and remaining > short_of
                    and remaining_log[0] - remaining < progress)
        assert step(state, ring, remaining, slack) == expected, k
        assert state[S_HELD] == held
        candidates += expected
        if expected and k % 2:  # held by nothing: drop a tenth of the window
            forget(state, window // 10)
            for _ in range(window // 10):
                remaining_log.popleft()
        elif expected or k % 397 == 0:  # a detection, or a new route: start over
            forget(state)
            remaining_log.clear()
            if expected:
                state[S_HELD], held = 0.0, 0
        if remaining < 1.5:
            remaining = 5.0
    assert candidates > 20
