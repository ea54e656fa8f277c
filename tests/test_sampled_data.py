"""Sampled-data safety (controllers/sampled_data.py) against brute force.

The independent side: the distance from a disc centre to the moving payload
polygon is computed here from scratch (point-segment distances, a
crossing-number inside test), minimized over the held period on a fine grid
and then refined by golden-section search around every grid minimum.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controllers.cbf_qp import CbfQp, QpParams
from controllers.certificate_compiled import compiled_certificate_discs
from controllers.geometry import project_edges
from controllers.sampled_data import (
    PROJECTION_SAFETY_FACTOR,
    ZohBounds,
    _largest_scale,
    _safe_input_scale_discs,
    _safe_input_scale_numpy,
    safe_input_scale,
    swept_clearance,
)
from mjsim.kinematic import run_kinematic
from mjsim.scenario import parse_scenario

T = 0.01
D = 2.0
U_MAX = 1.0


# ---------------------------------------------------------------- independent geometry


def _segment_distance(o, a, b) -> float:
    ab = (b[0] - a[0], b[1] - a[1])
    ao = (o[0] - a[0], o[1] - a[1])
    n2 = ab[0] * ab[0] + ab[1] * ab[1]
    t = 0.0 if n2 == 0 else max(0.0, min(1.0, (ao[0] * ab[0] + ao[1] * ab[1]) / n2))
    return math.hypot(a[0] + t * ab[0] - o[0], a[1] + t * ab[1] - o[1])


def _inside(o, poly) -> bool:
    crossings = 0
    for k in range(4):
        (x1, y1), (x2, y2) = poly[k], poly[(k + 1) % 4]
        if (y1 > o[1]) != (y2 > o[1]):
            x = x1 + (o[1] - y1) * (x2 - x1) / (y2 - y1)
            crossings += x > o[0]
    return crossings % 2 == 1


def _clearance(poly, o, radius) -> float:
    dist = min(_segment_distance(o, poly[k], poly[(k + 1) % 4]) for k in range(4))
    return (-dist if _inside(o, poly) else dist) - radius


def _clearance_along(p, u, times, o, radius) -> np.ndarray:
    """The clearance at each time of ``times`` (G,), vectorized over the grid
    with the same point-segment distances and crossing-number test."""
    q = p[None] + times[:, None, None] * u[None]  # (G, 4, 2)
    a, b = q, np.roll(q, -1, axis=1)
    ab, ao = b - a, np.asarray(o)[None, None] - a
    t = np.clip((ao * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    dist = np.linalg.norm(a + t[..., None] * ab - np.asarray(o)[None, None], axis=-1).min(axis=1)
    y1, y2 = a[..., 1], b[..., 1]
    straddle = (y1 > o[1]) != (y2 > o[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[..., 0] + (o[1] - y1) * ab[..., 0] / ab[..., 1]
    inside = (straddle & (x > o[0])).sum(axis=1) % 2 == 1
    return np.where(inside, -dist, dist) - radius


def _brute_min_over_period(p, u, period, o, radius, grid=400) -> float:
    """min over t in [0, period] of the clearance: a grid, then golden-section
    refinement around every grid minimum."""
    ts = np.linspace(0.0, period, grid + 1)
    vals = _clearance_along(p, u, ts, o, radius)
    best = float(vals.min())
    local = np.flatnonzero((vals[1:-1] <= vals[:-2]) & (vals[1:-1] <= vals[2:])) + 1
    for i in local[np.argsort(vals[local])][:4]:
        lo, hi = ts[i - 1], ts[i + 1]
        for _ in range(50):
            m1, m2 = lo + (hi - lo) * 0.382, lo + (hi - lo) * 0.618
            f1, f2 = _clearance_along(p, u, np.array([m1, m2]), o, radius)
            if f1 < f2:
                hi = m2
            else:
                lo = m1
        best = min(best, float(_clearance_along(p, u, np.array([0.5 * (lo + hi)]), o, radius)[0]))
    return best


def rhombus(center, heading, diag13, d=D) -> np.ndarray:
    """UAVs 1..4 of a rhombus of side d with |p_13| = diag13, ring order."""
    half13, half24 = diag13 / 2, math.sqrt(d * d - diag13 * diag13 / 4)
    local = np.array([[-half13, 0.0], [0.0, -half24], [half13, 0.0], [0.0, half24]])
    c, s = math.cos(heading), math.sin(heading)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)


# ---------------------------------------------------------------- the exact sweep


@settings(max_examples=30, deadline=None)
@given(heading=st.floats(-math.pi, math.pi), diag=st.floats(1.0, 3.8),
       seed=st.integers(0, 2 ** 31 - 1), fast=st.booleans())
def test_swept_clearance_equals_brute_force(heading, diag, seed, fast) -> None:
    rng = np.random.default_rng(seed)
    p = rhombus((0.0, 0.0), heading, diag)
    u = rng.uniform(-1, 1, (4, 2)) * (40.0 if fast else 1.0)  # fast: strong rotation in T
    centers = rng.uniform(-3.5, 3.5, (3, 2))
    radii = rng.uniform(0.1, 1.0, 3)
    exact = swept_clearance(p[None], u[None], T, centers, radii)[0]
    for m in range(3):
        brute = _brute_min_over_period(p, u, T, centers[m], radii[m])
        outside_throughout = brute + radii[m] > 1e-9
        if outside_throughout:
            assert exact[m] <= brute + 1e-12  # a true value, never above the minimum
            assert exact[m] == pytest.approx(brute, abs=1e-9)
        else:
            assert exact[m] < 0


# ---------------------------------------------------------------- the bound behind the rows


def _states_near_obstacle(rng, h0):
    """A rhombus and a disc at clearance h0 from it (the disc beyond a random
    boundary point, along that point's outward normal)."""
    p = rhombus(rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi), rng.uniform(1.0, 3.8))
    radius = rng.uniform(0.3, 1.0)
    edge = rng.integers(4)
    a, b = p[edge], p[(edge + 1) % 4]
    s = rng.uniform(-0.2, 1.2)  # beyond [0, 1]: a vertex contact
    s = min(max(s, 0.0), 1.0)
    point = a + s * (b - a)
    e = (b - a) / np.linalg.norm(b - a)
    outward = np.array([e[1], -e[0]])
    if np.dot(outward, point - p.mean(axis=0)) < 0:
        outward = -outward
    if s in (0.0, 1.0):  # vertex: any direction of its normal cone
        vertex = point
        k = edge if s == 0.0 else (edge + 1) % 4
        prev_e = p[k] - p[(k - 1) % 4]
        next_e = p[(k + 1) % 4] - p[k]
        normals = []
        for ed in (prev_e, next_e):
            n = np.array([ed[1], -ed[0]]) / np.linalg.norm(ed)
            normals.append(n if np.dot(n, vertex - p.mean(axis=0)) > 0 else -n)
        w = rng.uniform()
        outward = w * normals[0] + (1 - w) * normals[1]
        outward /= np.linalg.norm(outward)
    center = point + (radius + h0) * outward
    return p, center, radius


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 31 - 1), h0=st.floats(0.0, 0.01))
def test_every_input_meeting_the_sampled_row_keeps_the_barrier(seed, h0) -> None:
    """The theorem of the module docstring, checked on inputs, not on the QP:
    any u in the box that keeps the edges (rate 0) and meets
    -<n, u_lambda*> <= (h - c) / T has clearance >= 0 on the whole period and
    at the projected sample."""
    rng = np.random.default_rng(seed)
    p, center, radius = _states_near_obstacle(rng, h0)
    bounds = ZohBounds.for_box(U_MAX, D, T)
    from controllers.geometry import lambda_points

    lp = lambda_points(p, center[None])
    r = float(lp.distances[0])
    n = (lp.points[0] - center) / r
    diag13 = float(np.linalg.norm(p[0] - p[2]))
    c = bounds.rotation_margin(r) + bounds.projection_allowance(diag13)
    checked = 0
    for _ in range(12):
        # A random rigid-plus-shear motion that keeps the edge lengths to first order:
        # translation, rotation about the centroid, and the rhombus' shear mode.
        v = rng.uniform(-1, 1, 2)
        w = rng.uniform(-1.5, 1.5)
        rel = p - p.mean(axis=0)
        u = v + w * np.stack([-rel[:, 1], rel[:, 0]], axis=1)
        u = u + rng.uniform(-1, 1) * _shear_mode(p)
        u = u * (rng.uniform(0.2, 1.0) * U_MAX / np.abs(u).max())
        s = float(n @ (lp.weights[0] @ u))
        if -s > (h0 - c) / T:
            continue  # violates the sampled-data row
        checked += 1
        clear = _brute_min_over_period(p, u, T, center, radius, grid=100)
        assert clear >= -1e-12, (clear, h0, s)
        projected = project_edges(p + T * u, D)
        assert _clearance([tuple(x) for x in projected], center, radius) >= -1e-12
    assert checked > 0 or h0 < c  # some inputs meet the row whenever it admits moving away


def _shear_mode(p: np.ndarray) -> np.ndarray:
    """Velocities that change the rhombus' angle and keep every edge length:
    the first-order null space of the edge Jacobian minus rigid motions."""
    from controllers.geometry import EDGES

    jac = np.zeros((4, 8))
    for row, (i, j) in enumerate(EDGES):
        e = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j])
        jac[row, 2 * i:2 * i + 2], jac[row, 2 * j:2 * j + 2] = e, -e
    _, _, vt = np.linalg.svd(jac)
    null = vt[4:]  # 4-dimensional: 2 translations, 1 rotation, 1 shear
    rel = p - p.mean(axis=0)
    rigid = np.stack([np.tile([1.0, 0.0], 4), np.tile([0.0, 1.0], 4),
                      np.stack([-rel[:, 1], rel[:, 0]], axis=1).ravel()])
    basis = np.linalg.qr(rigid.T)[0]
    shear = null - (null @ basis) @ basis.T
    k = np.argmax(np.linalg.norm(shear, axis=1))
    mode = shear[k] / np.linalg.norm(shear[k])
    return mode.reshape(4, 2)


def test_rotation_margin_covers_the_worst_leak_found_by_search() -> None:
    """The largest drop below the first-order prediction, over random inputs
    in the box at a tangent contact, stays below rotation_margin(r)."""
    rng = np.random.default_rng(3)
    bounds = ZohBounds.for_box(U_MAX, D, T)
    worst_ratio = 0.0
    for _ in range(120):
        p, center, radius = _states_near_obstacle(rng, 0.0)
        from controllers.geometry import lambda_points

        lp = lambda_points(p, center[None])
        r = float(lp.distances[0])
        n = (lp.points[0] - center) / r
        u = rng.choice([-U_MAX, U_MAX], (4, 2))  # corners of the box: the relay
        s = float(n @ (lp.weights[0] @ u))
        clear = _brute_min_over_period(p, u, T, center, radius, grid=60)
        predicted = min(0.0, T * s)  # first order, at t = T (or t = 0)
        drop = predicted - clear
        worst_ratio = max(worst_ratio, drop / bounds.rotation_margin(r))
    assert 0.0 < worst_ratio <= 1.0


# ---------------------------------------------------------------- the certificate


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), h0=st.floats(-0.02, 0.01))
def test_certified_scale_keeps_every_barrier(seed, h0) -> None:
    """alpha u from safe_input_scale, for ANY u in the box: the clearance never
    falls below min(h0, 0) over the period (and at the projected sample)."""
    rng = np.random.default_rng(seed)
    p, center, radius = _states_near_obstacle(rng, h0)
    u = rng.uniform(-U_MAX, U_MAX, (4, 2))
    alpha = safe_input_scale(p, u, T, center[None], np.array([radius]))
    assert 0.0 <= alpha <= 1.0
    floor = min(h0, 0.0)
    clear = _brute_min_over_period(p, alpha * u, T, center, radius, grid=100)
    assert clear >= floor - 1e-9
    if alpha > 0:
        projected = project_edges(p + T * alpha * u, D)
        assert _clearance([tuple(x) for x in projected], center, radius) >= floor - 1e-9


@pytest.mark.parametrize("vehicle_radius", [0.0, 0.17])
@pytest.mark.parametrize("projection", [False, True])
def test_float_certificate_equals_the_numpy_one(vehicle_radius: float, projection: bool) -> None:
    """Without convex obstacles safe_input_scale runs scalar code (Python
    floats, or the same code compiled); the numpy version (which also takes
    polygons) gives the same alpha to rounding, on states near one of three
    discs with inputs anywhere in the box, most of them scaled (alpha < 1).
    The compiled certificate equals the Python-float one bit for bit."""
    rng = np.random.default_rng(41)
    scaled = 0
    for _ in range(300):
        p, center, radius = _states_near_obstacle(rng, rng.uniform(-0.02, 0.01))
        centers = np.vstack([center, center + rng.uniform(2.0, 4.0, 2),
                             center - rng.uniform(0.5, 2.0, 2)])
        radii = np.array([radius, 0.4, 0.3])
        u = rng.uniform(-U_MAX, U_MAX, (4, 2))
        alpha = _safe_input_scale_discs(p, u, T, centers, radii, vehicle_radius, projection)
        reference = _safe_input_scale_numpy(p, u, T, centers, radii, vehicle_radius,
                                            projection, ())
        assert alpha == pytest.approx(reference, rel=1e-12, abs=1e-14)
        assert safe_input_scale(p, u, T, centers, radii, vehicle_radius,
                                projection=projection) == alpha
        if compiled_certificate_discs is not None:
            assert compiled_certificate_discs(p, u, T, centers, radii, vehicle_radius,
                                              projection, PROJECTION_SAFETY_FACTOR) == alpha
        scaled += reference < 1.0
    assert scaled >= 100


def test_certified_scale_is_one_far_from_obstacles() -> None:
    p = rhombus((0.0, 0.0), 0.3, 2.8)
    u = np.full((4, 2), U_MAX)
    assert safe_input_scale(p, u, T, np.array([[5.0, 0.0]]), np.array([1.0])) == 1.0


@pytest.mark.parametrize("h, b, a", [(0.01, -2.0, 1e-3), (0.0, 1.0, 1e-3), (0.0, -1.0, 1e-3),
                                     (-0.01, 0.5, 1e-3), (0.02, -0.01, 0.0), (0.005, -0.01, 0.0)])
def test_largest_scale_is_the_root_of_its_quadratic(h, b, a) -> None:
    """Against the inequality it solves, on a fine grid of alpha."""
    alpha = _largest_scale(h, b, a)
    grid = np.linspace(0.0, 1.0, 100001)
    ok = h + b * grid - a * grid ** 2 >= min(h, 0.0) - 1e-15
    expected = grid[ok].max() if ok[0] else 0.0
    assert ok[grid <= alpha + 1e-12].all()
    assert alpha == pytest.approx(expected, abs=2e-5)


# ---------------------------------------------------------------- the QP and the runner


def _pocket_params(sampled: bool) -> QpParams:
    return QpParams(edge_length=D, target=(10.0, 4.0), standoff_radius=math.sqrt(2),
                    obstacle_centers=((5.5, 3.0), (5.5, 5.2)), obstacle_radii=(0.8, 0.6),
                    edge_stabilization=2.0, sampled_data_period=T if sampled else 0.0)


@settings(max_examples=25, deadline=None)
@given(heading=st.floats(-0.5, 0.5), diag=st.floats(1.05, 3.8), x=st.floats(2.0, 4.6),
       y=st.floats(3.0, 5.2))
def test_qp_output_keeps_every_barrier_between_samples(heading, diag, x, y) -> None:
    """Random states of a pocket between two discs with h >= 0: the QP's
    (certified) input keeps h >= 0 on the whole held period."""
    p = rhombus((x, y), heading, diag)
    prm = _pocket_params(sampled=True)
    centers, radii = np.array(prm.obstacle_centers), np.array(prm.obstacle_radii)
    sample = [_clearance([tuple(q) for q in p], centers[m], radii[m]) for m in range(2)]
    if min(sample) < 0:
        return
    result = CbfQp(prm).solve(p)
    assert not result.fallback
    for m in range(2):
        assert _brute_min_over_period(p, result.u, T, centers[m], radii[m], grid=100) >= -1e-12


LEAK_SCENARIO = """
name = "leak17"
[formation]
positions = [[0.7652963421462331, 4.689570066985603], [1.3104299330143976, 2.7652963421462333],
             [3.2347036578537667, 3.3104299330143974], [2.6895700669856026, 5.234703657853767]]
[target]
position = [9.321946182338214, 4.2309781894627685]
standoff_radius = 1.4142135623730951
[[obstacles]]
center = [5.359767854247074, 3.314944225535191]
radius = 0.599715149365526
[[obstacles]]
center = [6.945372433995923, 5.418315223079719]
radius = 0.31070275961769805
[[obstacles]]
center = [5.516163655170557, 4.62487512738358]
radius = 0.3586156862810002
[[obstacles]]
center = [6.770159252593778, 4.65604082227062]
radius = 0.3048486056599877
[[obstacles]]
center = [5.216335495652938, 1.9895332811583741]
radius = 0.6233705366737049
"""


@pytest.fixture(scope="module")
def leak_scenario():
    import tomllib

    return parse_scenario(tomllib.loads(LEAK_SCENARIO))


def _run_min_clearance(log, scenario) -> float:
    """Brute-force min over every held period of the run (independent check)."""
    period = 1.0 / scenario.guidance.control_rate
    worst = math.inf
    for k in range(len(log.t) - 1):
        for o in scenario.obstacles:
            quick = _clearance([tuple(q) for q in log.p[k]], o.center, o.radius)
            if quick - period * np.abs(log.u[k]).max() * 1.5 > min(worst, 0.01):
                continue
            worst = min(worst, _brute_min_over_period(log.p[k], log.u[k], period, o.center,
                                                      o.radius, grid=40))
    return worst


def test_eq19_as_printed_leaks_and_the_default_does_not(leak_scenario) -> None:
    """A pocket between discs (one of the random scenarios in which eq. (19)
    at 100 Hz ends inside an obstacle): the printed QP leaks, the
    sampled-data guidance does not, between samples included."""
    from mjsim.metrics import compute_metrics

    printed = run_kinematic(leak_scenario, duration=40.0, paper_exact=True)
    # The sampled-data rows' own work: without the escape layer, which would
    # leave the pocket instead of holding the formation at its boundary.
    safe = run_kinematic(leak_scenario.with_overrides(**{"escape.mode": "off"}), duration=40.0)
    assert _run_min_clearance(printed, leak_scenario) < -0.01
    brute = _run_min_clearance(safe, leak_scenario)
    assert brute >= 0.0
    exact = min(compute_metrics(safe, leak_scenario)["intersample_clearance_min_m"])
    assert brute - 1e-6 <= exact <= brute + 1e-12  # the exact sweep against the refined grid
    assert exact >= 0.0
