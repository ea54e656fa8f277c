"""Box and polygon obstacles in the QP, the certificate, the sweep, the metrics and the runs.

The independent side, written here: the signed distance between the payload
polygon and a convex obstacle core from scratch (vertex-segment distances in
both directions when a separating axis exists, else minus the smallest
overlap over the edge normals of both polygons), evaluated on fine time
grids for the between-sample checks.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import controllers.cbf_rows
from controllers.cbf_qp import CbfQp, QpParams
from controllers.convex import convex_polygon, ring_contact_floats
from controllers.geometry import project_edges
from controllers.sampled_data import ZohBounds, safe_input_scale, swept_polygon_clearance
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics, intersample_clearances, obstacle_clearances
from mjsim.scenario import parse_scenario

T = 0.01
D = 2.0
FD_EPS = 1e-6
START = [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]


# ---------------------------------------------------------------- independent geometry


def _point_segment(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|q - segment(a, b)| elementwise over broadcast (..., 2) arrays."""
    e = b - a
    t = np.clip(((q - a) * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
    return np.linalg.norm(q - a - t[..., None] * e, axis=-1)


def brute_sd(p: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Signed distance between the filled ring p (N, 4, 2) and the convex polygon core (K, 2)."""
    p = np.asarray(p, dtype=float).reshape(-1, 4, 2)
    n_rows = p.shape[0]
    a, a_next = p, np.roll(p, -1, axis=1)
    b, b_next = core, np.roll(core, -1, axis=0)
    ring_to_core = _point_segment(a[:, :, None], b[None, None], b_next[None, None])  # (N, 4, K)
    core_to_ring = _point_segment(b[None, :, None], a[:, None], a_next[:, None])  # (N, K, 4)
    gap = np.minimum(ring_to_core.reshape(n_rows, -1).min(1),
                     core_to_ring.reshape(n_rows, -1).min(1))
    # Separating axes: the edge normals of both polygons.
    ea = a_next - a
    axes = np.concatenate([np.stack([ea[..., 1], -ea[..., 0]], -1),
                           np.broadcast_to(np.stack([(b_next - b)[:, 1], -(b_next - b)[:, 0]], -1),
                                           (n_rows, b.shape[0], 2))], axis=1)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    pa = np.einsum("nij,nkj->nik", axes, p)  # (N, axes, 4)
    pb = np.einsum("nij,kj->nik", axes, core)
    separation = np.maximum(pb.min(-1) - pa.max(-1), pa.min(-1) - pb.max(-1)).max(axis=1)
    return np.where(separation > 0, gap, separation)


def brute_point_sd(q: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Signed distance from points q (..., 2) to the convex polygon core (K, 2)."""
    b, b_next = core, np.roll(core, -1, axis=0)
    dist = _point_segment(q[..., None, :], b, b_next).min(-1)
    e = b_next - b
    side = e[:, 0] * (q[..., None, 1] - b[:, 1]) - e[:, 1] * (q[..., None, 0] - b[:, 0])
    ccw = np.sign(np.sum(b[:, 0] * b_next[:, 1] - b_next[:, 0] * b[:, 1]))
    inside = np.all(side * ccw > 0, axis=-1)
    return np.where(inside, -dist, dist)


def ring_point_sd(p: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Signed distance from the point c to the filled ring p (N, 4, 2), (N,)."""
    a, a_next = p, np.roll(p, -1, axis=1)
    dist = _point_segment(c[None, None], a, a_next).min(axis=1)
    e = a_next - a
    side = e[..., 0] * (c[1] - a[..., 1]) - e[..., 1] * (c[0] - a[..., 0])
    inside = np.all(side > 0, axis=1) | np.all(side < 0, axis=1)
    return np.where(inside, -dist, dist)


def box(center, size, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    hx, hy = size[0] / 2, size[1] / 2
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.array(center)


def rhombus(diag13: float, angle: float, center: np.ndarray) -> np.ndarray:
    h13, h24 = diag13 / 2, math.sqrt(D * D - diag13 * diag13 / 4)
    local = np.array([[-h13, 0.0], [0.0, -h24], [h13, 0.0], [0.0, h24]])
    c, s = math.cos(angle), math.sin(angle)
    return local @ np.array([[c, s], [-s, c]]) + center


BOX = box((6.0, 4.0), (1.2, 0.7), 0.4)


def near_states(rng: np.random.Generator, core: np.ndarray, n: int, lo: float, hi: float,
                radius: float = 0.0) -> list[np.ndarray]:
    """Rhombi whose clearance to core inflated by ``radius`` is in [lo, hi] [m]."""
    states = []
    while len(states) < n:
        p = rhombus(rng.uniform(1.3, 3.5), rng.uniform(0, 2 * np.pi),
                    core.mean(axis=0) + rng.uniform(-3.0, 3.0, 2))
        h = float(brute_sd(p, core)[0]) - radius
        if lo <= h <= hi:
            states.append(p)
    return states


def polygon_params(obstacles, **changes) -> QpParams:
    prm = QpParams(edge_length=D, target=(10.0, 4.0), standoff_radius=math.sqrt(2.0),
                   polygon_obstacles=tuple(obstacles))
    return replace(prm, **changes)


# ---------------------------------------------------------------- rows


def sub_feature_distance(q: np.ndarray, core: np.ndarray, kind: str, index: int) -> float:
    """Brute-force distance of one sub-feature: payload vertex ``index`` against the
    core, or core vertex ``index`` against the filled ring q (4, 2) [m]."""
    if kind == "payload":
        return float(brute_point_sd(q[index], core))
    return float(ring_point_sd(q[None], core[index])[0])


def second_row_feature(p: np.ndarray, core: np.ndarray, margin: float, h2: float,
                       witness) -> tuple[str, int]:
    """The sub-feature a second row measures, found by brute force: the payload
    vertex or core vertex whose distance (minus the margin) is h2 and which the
    row's witness (a FloatWitness: weights, point, normal) touches."""
    weights, point, normal = np.array(witness[:4]), np.array(witness[4:6]), np.array(witness[6:8])
    obstacle_point = point - (h2 + margin) * normal
    for j, v in enumerate(core):
        if np.linalg.norm(obstacle_point - v) < 1e-9 and abs(
                sub_feature_distance(p, core, "core", j) - margin - h2) < 1e-9:
            return "core", j
    for k in range(4):
        if weights[k] == 1.0 and abs(sub_feature_distance(p, core, "payload", k) - margin
                                     - h2) < 1e-9:
            return "payload", k
    raise AssertionError(f"h2 = {h2} is no sub-feature's distance")


@pytest.mark.parametrize("margin", [0.0, 0.2])
def test_polygon_rows_are_the_distance_derivative(margin: float) -> None:
    """Danskin: at a state with one witness, row 1's u-part is -dh/dt of the true
    signed distance (the brute force above); row 2's is -dh2/dt of the distance of
    its own sub-feature (a payload vertex against the box, or a box corner against
    the ring), h2 >= h; both from central finite differences."""
    obstacle = convex_polygon(BOX).inflated(margin)
    qp = CbfQp(polygon_params([obstacle]))
    rng = np.random.default_rng(3)
    rows_checked = 0
    kinds = set()
    for p in near_states(rng, BOX, 25, 0.05 + margin, 1.5 + margin):
        rows = qp.constraint_rows(p)
        a = rows.A[qp.row_polygons, :8]
        family = qp.families[qp.family_rows.index(qp.row_polygons)]
        h, h2 = family.h
        assert h == pytest.approx(float(brute_sd(p, BOX)[0]) - margin, abs=1e-12)
        assert h2 >= h
        kind, index = second_row_feature(p, BOX, margin, h2, family.witnesses[0][1])
        kinds.add(kind)
        for _ in range(3):
            u = rng.uniform(-1, 1, (4, 2))

            def h_of(q: np.ndarray) -> float:
                return float(brute_sd(q, BOX)[0]) - margin

            def h2_of(q: np.ndarray, kind: str = kind, index: int = index) -> float:
                return sub_feature_distance(q, BOX, kind, index) - margin

            deriv = (h_of(p + FD_EPS * u) - h_of(p - FD_EPS * u)) / (2 * FD_EPS)
            deriv2 = (h2_of(p + FD_EPS * u) - h2_of(p - FD_EPS * u)) / (2 * FD_EPS)
            assert -(a[0] @ u.ravel()) == pytest.approx(deriv, abs=1e-6)
            assert -(a[1] @ u.ravel()) == pytest.approx(deriv2, abs=1e-6)
            rows_checked += 1
        assert rows.names[qp.row_polygons] == ["polygon1_witness1", "polygon1_witness2"]
    assert rows_checked == 75
    assert kinds == {"payload", "core"}


def test_parallel_contact_gives_both_ends_of_the_segment() -> None:
    """A ring edge parallel to a box face: the two rows are the two ends of the
    contact segment, and dh/dt along any u is the smaller of the two rows (one-sided
    finite difference of the brute-force distance)."""
    core = box((6.2, 4.0), (1.0, 1.0), 0.0)  # face x = 5.7 facing the ring's edge x = 5.5
    p = np.array([[3.5, 5.0], [3.5, 3.0], [5.5, 3.0], [5.5, 5.0]])
    qp = CbfQp(polygon_params([convex_polygon(core)]))
    rows = qp.constraint_rows(p)
    a = rows.A[qp.row_polygons, :8]
    assert not np.allclose(a[0], a[1])
    rng = np.random.default_rng(4)
    for _ in range(20):
        u = rng.uniform(-1, 1, (4, 2))
        step = 1e-7
        one_sided = (float(brute_sd(p + step * u, core)[0]) - float(brute_sd(p, core)[0])) / step
        assert min(-(a[0] @ u.ravel()), -(a[1] @ u.ravel())) == pytest.approx(one_sided, abs=1e-5)


def test_vehicle_polygon_rows_are_the_point_distance_derivative() -> None:
    r_v = 0.17
    qp = CbfQp(polygon_params([convex_polygon(BOX)], vehicle_radius=r_v))
    rng = np.random.default_rng(5)
    rows_of = slice(qp.row_vehicles.stop, qp.row_box.start)
    for p in near_states(rng, BOX, 15, 0.3, 1.5):
        rows = qp.constraint_rows(p)
        a = rows.A[rows_of, :8]
        assert a.shape[0] == 4
        h_expected = brute_point_sd(p, BOX) - r_v
        np.testing.assert_allclose(qp.families[-2].h, h_expected, atol=1e-12)
        u = rng.uniform(-1, 1, (4, 2))
        deriv = (brute_point_sd(p + FD_EPS * u, BOX) - brute_point_sd(p - FD_EPS * u, BOX)) / (
            2 * FD_EPS)
        np.testing.assert_allclose(-(a @ u.ravel()), deriv, atol=1e-6)


def test_polygon_row_bounds() -> None:
    """Upper bounds: min(gamma h_i^3 + kappa h_i, box cap, (h_i - c(h_i + r_o) - e_p) / T)
    with h_1 = h and h_2 (row 2's sub-feature) from the brute force, the c of
    sampled_data's docstring written out."""
    margin, kappa = 0.15, 1.5
    prm = polygon_params([convex_polygon(BOX).inflated(margin)], sampled_data_period=T,
                         barrier_linear_gain=kappa)
    qp = CbfQp(prm)
    V, dd = math.sqrt(2.0), 2 * math.sqrt(2.0)
    omega = dd / (D - T * dd)
    family = qp.families[qp.family_rows.index(qp.row_polygons)]
    for p in near_states(np.random.default_rng(6), BOX, 15, 0.0 + margin, 0.8 + margin, margin):
        rows = qp.constraint_rows(p)
        h = float(brute_sd(p, BOX)[0]) - margin
        # Row 2: its own sub-feature's distance, found by brute force.
        kind, index = second_row_feature(p, BOX, margin, family.h[1], family.witnesses[0][1])
        h2 = sub_feature_distance(p, BOX, kind, index) - margin
        e_p = ZohBounds.for_box(1.0, D, T).projection_allowance(float(np.linalg.norm(p[0] - p[2])))
        for row, h_row in zip(range(qp.row_polygons.start, qp.row_polygons.stop), (h, h2)):
            r = h_row + margin
            c = T * T * (omega * omega * (r + T * V) / 2 + omega * V) + e_p
            cap = np.abs(rows.A[row, :8]).sum() + 1.0
            expected = min(prm.gamma * h_row ** 3 + kappa * h_row, cap, (h_row - c) / T)
            assert rows.upper[row] == pytest.approx(expected, rel=1e-9, abs=1e-9)


# ---------------------------------------------------------------- sampled data


def segment_min(p: np.ndarray, u: np.ndarray, period: float, core: np.ndarray,
                points: int = 401) -> float:
    """Brute force: min of brute_sd over a grid of the held segment p + t u."""
    t = np.linspace(0.0, period, points)
    return float(brute_sd(p[None] + t[:, None, None] * u[None], core).min())


def test_certified_scale_keeps_every_polygon_barrier() -> None:
    """Random states near a box (margin 0.1) and random inputs: the input scaled by
    safe_input_scale keeps the inflated barrier >= min(h(0), 0) on the whole period
    (brute force on a grid, with the grid's Lipschitz allowance)."""
    margin = 0.1
    obstacle = convex_polygon(BOX).inflated(margin)
    rng = np.random.default_rng(7)
    scaled = 0
    period = 0.05  # longer than the control period: sharper test of the bound
    for p in near_states(rng, BOX, 150, margin - 0.002, margin + 0.05):
        u = rng.uniform(-1, 1, (4, 2))
        alpha = safe_input_scale(p, u, period, np.zeros((0, 2)), np.zeros(0), projection=False,
                                 polygons=(obstacle,))
        scaled += alpha < 1.0
        h0 = float(brute_sd(p, BOX)[0]) - margin
        lipschitz = float(np.abs(alpha * u).sum(axis=1).max()) * period / 400
        assert segment_min(p, alpha * u, period, BOX) - margin >= min(h0, 0.0) - lipschitz - 1e-12
    assert scaled > 10  # the bound was exercised


def test_unscaled_input_can_cut_the_box_so_the_certificate_matters() -> None:
    """The certificate is not vacuous: among the random inputs of the test above some
    cross the boundary between samples when they are not scaled."""
    margin = 0.1
    rng = np.random.default_rng(7)
    crossed = 0
    for p in near_states(rng, BOX, 150, margin - 0.002, margin + 0.05):
        u = rng.uniform(-1, 1, (4, 2))
        crossed += segment_min(p, u, 0.05, BOX) - margin < 0
    assert crossed > 10


def test_swept_polygon_clearance_equals_brute_force() -> None:
    rng = np.random.default_rng(8)
    period = 0.5
    core = box((6.0, 4.0), (1.0, 0.6), 0.7)
    obstacle = convex_polygon(core)
    states = near_states(rng, core, 60, 0.0, 0.6)
    p = np.array(states)
    u = rng.uniform(-1, 1, p.shape)
    swept = swept_polygon_clearance(p, u, period, obstacle)
    for k in range(len(states)):
        grid = segment_min(p[k], u[k], period, core, points=4001)
        lipschitz = float(np.abs(u[k]).sum(axis=1).max()) * period / 4000
        if grid > 0:
            assert swept[k] <= grid + 1e-9
            assert swept[k] >= grid - lipschitz
        else:  # the segment reaches the box: a non-positive value is all the metric needs
            assert swept[k] <= lipschitz
    inflated = swept_polygon_clearance(p, u, period, obstacle.inflated(0.2))
    np.testing.assert_allclose(inflated, swept - 0.2, atol=1e-12)


# ---------------------------------------------------------------- runs


def scenario(obstacles: list[dict], duration: float):
    return parse_scenario({
        "name": "polygon-test",
        "formation": {"positions": START, "altitude": 1.5},
        "target": {"position": [10.0, 4.0], "standoff_radius": math.sqrt(2.0)},
        "obstacles": obstacles, "sim": {"duration": duration}})


WALL_WITH_DOOR = [  # a wall at x = 5.5..6 with a 2.2 m door around y = 4
    {"type": "box", "center": [5.75, 0.4], "size": [0.5, 5.0], "yaw": 0.0},
    {"type": "box", "center": [5.75, 7.6], "size": [0.5, 5.0], "yaw": 0.0},
]
ROTATED_BOXES = [
    {"type": "box", "center": [5.5, 6.3], "size": [0.8, 0.8], "yaw": 0.5},
    {"type": "box", "center": [6.0, 1.6], "size": [1.0, 0.7], "yaw": -0.3},
    {"type": "box", "center": [7.6, 5.4], "size": [0.6, 0.6], "yaw": 0.9},
    {"type": "box", "center": [7.6, 2.4], "size": [0.6, 0.6], "yaw": 0.2},
    {"center": [4.3, 1.2], "radius": 0.4},
]


def independent_clearances(log, s) -> tuple[np.ndarray, np.ndarray]:
    """(at samples (M,), between samples (M,)): brute force over every sample and
    a 20-point grid of every held segment (ZOH: p + t u before the projection)."""
    cores = [np.array(o.vertices) for o in s.polygon_obstacles]
    disc = [(np.array(o.center), o.radius) for o in s.obstacles]
    period = 1.0 / s.guidance.control_rate
    t = np.linspace(0.0, period, 20)
    segments = (log.p[:-1, None] + t[None, :, None, None] * log.u[:-1, None]).reshape(-1, 4, 2)
    at, between = [], []
    for c, r in disc:  # a disc: the ring's signed distance to its centre minus r
        at.append(ring_point_sd(log.p, c).min() - r)
        between.append(ring_point_sd(segments, c).min() - r)
    for core in cores:
        at.append(brute_sd(log.p, core).min())
        between.append(brute_sd(segments, core).min())
    return np.array(at), np.array(between)


@pytest.mark.parametrize("obstacles, arrival_by", [(WALL_WITH_DOOR, 60.0), (ROTATED_BOXES, 60.0)],
                         ids=["wall-with-door", "rotated-boxes"])
def test_kinematic_run_through_polygons_is_safe_and_arrives(obstacles, arrival_by) -> None:
    s = scenario(obstacles, arrival_by)
    log = run_kinematic(s)
    metrics = compute_metrics(log, s)
    at, between = independent_clearances(log, s)
    order = s.obstacles + s.polygon_obstacles
    assert len(metrics["obstacle_clearance_min_m"]) == len(order)
    assert np.all(at > 0) and np.all(between > 0)
    np.testing.assert_allclose(metrics["obstacle_clearance_min_m"], at, atol=1e-6)
    assert np.all(np.array(metrics["intersample_clearance_min_m"]) > 0)
    # The exact sweep is at most the sampled minimum and at most the grid.
    assert np.all(np.array(metrics["intersample_clearance_min_m"])
                  <= np.minimum(at, between) + 1e-9)
    assert metrics["converged"] and metrics["qp_failures"] == 0


def press_against_face(yaw: float, target: tuple[float, float], steps: int = 400
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kinematic loop (ZOH: p + T u, then the edge projection) of a square
    tilted by ``yaw`` starting 0.3 m from the face x = 5 of a box, with the
    target behind the box: the CLF presses the ring against the face, and the
    contact torque turns the near edge through parallel to it.

    Returns:
        (p (S, 4, 2) [m], u (S, 4, 2) [m/s], zoh_scale (S,)) at every step.
    """
    core = np.array([[5.0, 2.5], [6.0, 2.5], [6.0, 5.5], [5.0, 5.5]])
    qp = CbfQp(polygon_params([convex_polygon(core)], target=target, sampled_data_period=T))
    c, s_ = math.cos(yaw), math.sin(yaw)
    p = np.array([[-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [1.0, 1.0]]) @ np.array(
        [[c, s_], [-s_, c]])
    p = p + np.array([5.0 - 0.3 - p[:, 0].max(), 4.0])
    ps, us, scales = [], [], []
    for _ in range(steps):
        result = qp.solve(p)
        ps.append(p)
        us.append(result.u.copy())
        scales.append(result.zoh_scale)
        p = project_edges(p + T * result.u, D)
    return np.array(ps), np.array(us), np.array(scales)


PRESS_CASES = [(0.05, (9.0, 3.0)), (0.2, (9.0, 4.3)), (-0.1, (9.0, 5.5))]


@pytest.mark.parametrize("yaw, target", PRESS_CASES)
def test_edge_turning_through_parallel_to_a_face_stays_clear(yaw, target) -> None:
    """Regression for the near-parallel gap (campaign seed 2, scenarios 1, 12, 22):
    pressed against a box face, the ring's near edge turns through parallel to it
    and the closest pair jumps from one end of the edge to the other. With the
    second row holding the other end, h stays > 0 at every sample and between
    samples (exact sweep and a brute-force grid) and the certificate never has to
    scale the input; with the old rows (the second repeating the first) the same
    loop reaches h = 0 (to rounding), held there only by the certificate."""
    core = np.array([[5.0, 2.5], [6.0, 2.5], [6.0, 5.5], [5.0, 5.5]])
    p, u, scales = press_against_face(yaw, target)
    at = brute_sd(p, core)
    t = np.linspace(0.0, T, 21)
    grid = brute_sd((p[:, None] + t[None, :, None, None] * u[:, None]).reshape(-1, 4, 2), core)
    swept = swept_polygon_clearance(p, u, T, convex_polygon(core))
    assert at.min() > 0.05 and grid.min() > 0.05 and swept.min() > 0.05
    assert np.all(scales == 1.0)
    # The ring did press: its clearance fell from 0.3 m to ~0.1 m (gamma h^3).
    assert at.min() < 0.12


@pytest.mark.parametrize("yaw, target", PRESS_CASES[:1])
def test_edge_turning_through_parallel_with_one_witness_row_reaches_the_face(
        yaw, target, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same loop with the rows as they were (the second row repeating the
    first at a single-point contact) reaches h = 0: the test above discriminates."""
    def one_witness_rows(points, obstacle):
        h, witnesses = ring_contact_floats(points, obstacle)
        return (h, witnesses[0]), (h, witnesses[-1])

    monkeypatch.setattr(controllers.cbf_rows, "ring_rows_floats", one_witness_rows)
    monkeypatch.setattr(controllers.cbf_rows, "compiled_ring_rows", None)  # the float path
    core = np.array([[5.0, 2.5], [6.0, 2.5], [6.0, 5.5], [5.0, 5.5]])
    p, _, scales = press_against_face(yaw, target)
    assert brute_sd(p, core).min() < 1e-9
    assert (scales < 1e-3).any()  # only the certificate held it


SEED2_0001 = {  # campaign --obstacle-types circle,box,polygon --n 100 --seed 2, scenario 1
    "name": "seed2-0001",
    "formation": {"positions": [[1.2479322404664426, 5.197661924363539],
                                [0.8023380756364611, 3.247932240466443],
                                [2.752067759533557, 2.8023380756364613],
                                [3.1976619243635387, 4.752067759533557]], "altitude": 1.5},
    "target": {"position": [10.336183286699994, 4.977885796784405],
               "standoff_radius": 1.4142135623730951},
    "obstacles": [
        {"center": [7.228076587465024, 0.7680619153787397], "radius": 0.5562996401670768},
        {"type": "polygon", "vertices": [
            [7.997536187101781, 5.594483557601005], [8.130534011985254, 5.136541082586362],
            [8.458383204804088, 5.492198405372178]]},
        {"type": "polygon", "vertices": [
            [5.102183271540004, 4.067452306426351], [5.631244897193793, 4.742231021931019],
            [5.268355867871034, 5.247274937764701], [4.612447928739567, 5.12201632857118],
            [4.535105129013223, 4.212929037044108]]},
        {"type": "polygon", "vertices": [
            [5.241178323128771, 5.753440340334661], [5.5227839458317085, 6.658346309206605],
            [4.480415186218803, 6.982730183039157], [4.198809563515866, 6.077824214167213]]},
        {"type": "polygon", "vertices": [
            [4.366571376160458, 1.9326494810860795], [4.364564114615647, 1.509976447451202],
            [4.565619219276645, 1.3616224070360627], [4.997215433224136, 1.4742995976978246],
            [5.078400106647405, 1.6878699344794852], [4.873265161845437, 2.029915197989486],
            [4.4804796287625, 2.0309813281084814]]},
    ],
    "sim": {"duration": 5.0},
}


def test_campaign_scenario_with_a_near_parallel_pentagon_edge_stays_clear() -> None:
    """seed2-0001 of the mixed campaign: the ring's edge 3-4 comes nearly parallel
    to an edge of the pentagon at t ~ 3.5 s and the closest pair alternated
    between the pentagon's two vertices every step. Measured with the rows as
    they were: clearance -1e-16 m at t = 3.57 s (kinematic, unsafe), 18 scaled
    steps. Now every clearance stays > 0.1 m at and between samples, no step is
    scaled."""
    s = parse_scenario(SEED2_0001)
    log = run_kinematic(s)
    metrics = compute_metrics(log, s)
    at, between = independent_clearances(log, s)
    assert np.all(at > 0.1) and np.all(between > 0.1)
    assert min(metrics["intersample_clearance_min_m"]) > 0.1
    assert metrics["zoh_scaled_steps"] == 0


def test_door_too_narrow_holds_the_formation_safely() -> None:
    """A 1.0 m door is narrower than the ring can get (diag >= delta_min = 1 m, edges
    2 m): no route, so no convergence, and still no contact."""
    wall = [{"type": "box", "center": [5.75, 0.75], "size": [0.5, 5.5], "yaw": 0.0},
            {"type": "box", "center": [5.75, 7.25], "size": [0.5, 5.5], "yaw": 0.0}]
    s = scenario(wall, 25.0)
    log = run_kinematic(s)
    metrics = compute_metrics(log, s)
    at, between = independent_clearances(log, s)
    assert np.all(at > 0) and np.all(between > 0)
    assert not metrics["converged"]


def test_metrics_order_and_intersample_on_a_crafted_log() -> None:
    """obstacle_clearances: discs then polygons, each equal to the brute force;
    intersample_clearances finds a dip between samples that the samples miss."""
    s = scenario([{"type": "box", "center": [6.0, 4.0], "size": [1.0, 1.0], "yaw": 0.0},
                  {"center": [6.0, 8.0], "radius": 0.5}], 1.0)
    from mjsim.runlog import RunLog

    # The ring's top-right vertex q passes the box's lower-left corner (5.5, 3.5) on
    # the line x + y = 8.8 within one period: 0.5 m from the box at both samples,
    # 0.2 / sqrt(2) m at the corner.
    q = np.array([5.0, 3.8])
    p0 = q + np.array([[-2.0, 0.0], [-2.0, -2.0], [0.0, -2.0], [0.0, 0.0]])
    u = np.tile([[80.0, -80.0]], (4, 1))
    p = np.stack([p0, p0 + 0.01 * u])
    log = RunLog(mode="kinematic", t=np.array([0.0, 0.01]), p=p, u=np.stack([u, u]),
                 h_obstacle=np.zeros((2, 1)), h_shape=np.ones(2), lambda_point=np.zeros((2, 1, 2)),
                 slack=np.zeros((2, 2)), qp_fallback=np.zeros(2, dtype=bool), extra={},
                 events=[], wall_time_s=0.0)
    clear = obstacle_clearances(p, s)
    assert clear.shape == (2, 2)
    core = box((6.0, 4.0), (1.0, 1.0), 0.0)
    np.testing.assert_allclose(clear[:, 1], brute_sd(p, core), atol=1e-12)
    assert clear[0, 0] == pytest.approx(float(np.linalg.norm(p0 - [6.0, 8.0], axis=1).min()
                                              ) - 0.5, abs=1e-12)
    np.testing.assert_allclose(clear[:, 1], 0.5, atol=1e-12)
    between = intersample_clearances(log, s)
    assert between[1] == pytest.approx(0.2 / math.sqrt(2.0), abs=1e-9)


def test_cli_prints_scenario_notes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from mjsim.cli import main

    shifted = [[x + (4e-4 if k == 0 else 0.0), y] for k, (x, y) in enumerate(START)]
    text = (f"name = \"noted\"\n[formation]\npositions = {shifted}\n"
            "[target]\nposition = [10.0, 4.0]\nstandoff_radius = 1.4142135623730951\n")
    path = tmp_path / "noted.toml"
    path.write_text(text, encoding="utf-8")
    from mjsim.scenario import load_scenario

    notes = load_scenario(path).notes
    assert notes
    main(["kinematic", str(path), "--out", str(tmp_path / "out"), "--duration", "0.05"])
    err = capsys.readouterr().err.splitlines()
    assert err[: len(notes)] == [f"note: {n}" for n in notes]  # first, before any work


def test_physics_step_clearance_covers_polygons() -> None:
    """The per-physics-step clearance (minimum over each period's steps, then the
    final state) over discs then polygons, against the brute force."""
    from mjsim.physics_log import step_clearance

    s = scenario([{"type": "box", "center": [6.0, 4.0], "size": [1.0, 0.6], "yaw": 0.3},
                  {"center": [6.0, 8.0], "radius": 0.5}], 1.0)
    rng = np.random.default_rng(11)
    periods, substeps = 6, 5
    step_xy = np.array(near_states(rng, np.array(s.polygon_obstacles[0].vertices),
                                   periods * substeps, 0.0, 1.0)).reshape(periods, substeps, 4, 2)
    final = step_xy[-1, -1] + 0.01
    clear = step_clearance(step_xy, final, s)
    core = np.array(s.polygon_obstacles[0].vertices)
    every = brute_sd(step_xy.reshape(-1, 4, 2), core).reshape(periods, substeps)
    expected_box = np.r_[every.min(1), brute_sd(final, core)]
    expected_disc = np.r_[(ring_point_sd(step_xy.reshape(-1, 4, 2), np.array([6.0, 8.0]))
                           .reshape(periods, substeps).min(1)),
                          ring_point_sd(final[None], np.array([6.0, 8.0]))] - 0.5
    np.testing.assert_allclose(clear[:, 0], expected_disc, atol=1e-12)
    np.testing.assert_allclose(clear[:, 1], expected_box, atol=1e-12)


# ---------------------------------------------------------------- physics contacts


def wedge_scenario(duration: float, gamma: float = 100.0):
    """A wedge whose tip points at the middle of the formation's front edge,
    0.6 m ahead of it, on the straight line to the target; obstacle gain
    gamma = 100 by default (10x the paper's), so eq. (19) as printed lets the
    formation close in on it faster than the vehicles can stop."""
    return parse_scenario({
        "name": "wedge", "formation": {"positions": START},
        "target": {"position": [8.0, 4.0], "standoff_radius": math.sqrt(2.0)},
        "guidance": {"gamma": gamma}, "sim": {"duration": duration},
        "obstacles": [{"type": "polygon", "vertices": [[3.6, 4.0], [5.0, 2.5], [5.0, 5.5]]}]})


def test_physics_boom_touching_a_polygon_is_a_contact_and_the_safe_run_has_none() -> None:
    """Eq. (19) as printed (no margins, record_state) on the MuJoCo plant lets
    the front boom graze the wedge's tip: a sample where the closest payload point is inside an
    edge, far from both vehicles, closer than the boom radius, and the model at
    that logged state has a boom-wedge contact; the run counts contacts. With
    the default safety layer and the paper's gamma = 10: no contact and
    positive clearance throughout. (At gamma = 100 the safety layer's 0.1 m
    margin is not enough on this plant: one contact; README.)"""
    import mujoco

    from mjsim.assembly import BOOM_RADIUS, compile_scene
    from mjsim.physics import PhysicsOptions, run_physics

    s = wedge_scenario(8.0)
    core = np.array(s.polygon_obstacles[0].vertices)
    log = run_physics(s, PhysicsOptions(with_safety=False, duration=8.0))
    clearance = brute_sd(log.p, core)
    k = int(clearance.argmin())
    assert clearance[k] < BOOM_RADIUS
    assert int(log.extra["collisions"]) > 0
    # Where it grazes: the nearest payload point to the tip, on edge (i, j).
    tip = core[0]
    edges = [(0, 1), (1, 2), (2, 3), (3, 0)]
    dist = [_point_segment(tip, log.p[k, i], log.p[k, j]) for i, j in edges]
    i, j = edges[int(np.argmin(dist))]
    assert min(np.linalg.norm(log.p[k, i] - tip), np.linalg.norm(log.p[k, j] - tip)) > 0.5
    model, ids = compile_scene(s)
    data = mujoco.MjData(model)
    data.qpos[:] = log.extra["qpos"][k]  # inspection of the logged state only
    mujoco.mj_forward(model, data)
    pairs = {tuple(sorted(map(int, c.geom))) for c in data.contact[: data.ncon]}
    wedge = int(ids.obstacle_geoms[0])
    assert any(tuple(sorted((int(b), wedge))) in pairs for b in ids.boom_geoms)

    safe = run_physics(wedge_scenario(8.0, gamma=10.0),
                       PhysicsOptions(with_safety=True, record_state=False, duration=8.0))
    assert int(safe.extra["collisions"]) == 0
    assert safe.extra["step_clearance"].min() > 0


# ---------------------------------------------------------------- the shipped warehouse


def warehouse():
    from mjsim.scenario import load_scenario

    return load_scenario(Path(__file__).parents[1] / "mjsim" / "scenarios" / "warehouse.toml")


def test_warehouse_loads_with_a_door_wider_than_the_narrowest_formation() -> None:
    """Two wall boxes leave a door between them; it is wider than the narrowest
    admissible formation (the rhombus with |p_13| = delta_min: area / side) and
    than the start square itself, and both start and target are clear."""
    s = warehouse()
    assert not s.obstacles and len(s.polygon_obstacles) == 5
    walls = [np.array(o.vertices) for o in s.polygon_obstacles[:2]]
    # Same x-span (one wall), stacked in y with a gap: the door.
    np.testing.assert_allclose(walls[0][:, 0].min(), walls[1][:, 0].min())
    low, high = sorted(walls, key=lambda v: v[:, 1].min())
    door = high[:, 1].min() - low[:, 1].max()
    d, g = s.edge_length, s.guidance
    h13, h24 = g.delta_min / 2, math.sqrt(d * d - g.delta_min ** 2 / 4)
    narrowest = (2 * h13 * h24) / d  # rhombus area / side
    assert narrowest == pytest.approx(0.968, abs=1e-3)
    assert door == pytest.approx(2.2, abs=1e-12)
    assert door > d > narrowest
    # The start square faces the door: its y-span is inside the door.
    p = s.formation.array
    assert low[:, 1].max() < p[:, 1].min() and p[:, 1].max() < high[:, 1].min()
    assert np.all(p[:, 0] < walls[0][:, 0].min()) and s.target.position[0] > walls[0][:, 0].max()


def _through_the_door(log, s) -> None:
    """Safe at every sample (brute force) and between samples (kinematic: the
    held segments, brute force; physics: every physics step), no QP failure."""
    at, between = independent_clearances(log, s)
    assert np.all(at > 0)
    if log.mode == "kinematic":
        assert np.all(between > 0)
    else:
        assert log.extra["step_clearance"].min() > 0
    assert not log.qp_fallback.any()


def test_warehouse_short_runs_pass_the_door_safely() -> None:
    """CI twin of the slow test below: 12 s in each runner, by which time the
    whole formation is through the wall; 0 contacts on the MuJoCo plant."""
    from mjsim.physics import PhysicsOptions, run_physics

    s = warehouse()
    far_face = max(np.array(o.vertices)[:, 0].max() for o in s.polygon_obstacles[:2])
    kinematic = run_kinematic(s, duration=12.0)
    _through_the_door(kinematic, s)
    assert np.all(kinematic.p[-1, :, 0] > far_face)
    physics = run_physics(s, PhysicsOptions(duration=12.0, record_state=False))
    _through_the_door(physics, s)
    assert np.all(physics.p[-1, :, 0] > far_face)
    assert int(physics.extra["collisions"]) == 0
    assert physics.extra["step_clearance"].min() > 0


@pytest.mark.slow
def test_warehouse_full_runs_arrive_safely() -> None:
    """The shipped 60 s in both runners: arrival, 0 contacts, clearance > 0."""
    from mjsim.physics import PhysicsOptions, run_physics

    s = warehouse()
    for log in (run_kinematic(s), run_physics(s, PhysicsOptions(record_state=False))):
        _through_the_door(log, s)
        metrics = compute_metrics(log, s)
        assert metrics["converged"] and not metrics["deadlock"]
        assert min(metrics["intersample_clearance_min_m"]) > 0
        if log.mode == "physics":
            assert int(log.extra["collisions"]) == 0


def test_plan_figures_fill_box_and_polygon_obstacles() -> None:
    """The figures' world layer has one filled patch per obstacle: discs as
    circles of their radius, boxes and polygons with exactly the typed corners."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    from mjsim.figures import _draw_world

    s = scenario(ROTATED_BOXES, 1.0)
    fig, ax = plt.subplots()
    _draw_world(ax, s)
    circles = [p for p in ax.patches if isinstance(p, Circle) and p.get_fill()]
    polygons = [p for p in ax.patches if isinstance(p, Polygon)]
    plt.close(fig)
    assert [(c.center, c.radius) for c in circles] == [((4.3, 1.2), 0.4)]
    assert len(polygons) == 4
    for patch, entry in zip(polygons, ROTATED_BOXES[:4]):
        corners = box(entry["center"], entry["size"], entry["yaw"])
        xy = patch.get_xy()[:4]  # closed: the first corner repeats
        assert patch.get_fill()
        dist = np.linalg.norm(xy[:, None] - corners[None], axis=2)  # as sets of points
        assert np.all(dist.min(axis=0) < 1e-12) and np.all(dist.min(axis=1) < 1e-12)


OFFSET_DOOR = [  # a wall at x = 5.8..6.2 with a 2.2 m door at y = 1.4..3.6, off the start's line
    {"type": "box", "center": [6.0, -1.6], "size": [0.4, 6.0]},
    {"type": "box", "center": [6.0, 5.1], "size": [0.4, 3.0]},
    {"type": "circle", "center": [8.5, 1.0], "radius": 0.5},
]


def offset_door(duration: float):
    """The start square faces the lower wall (y in [-1, 1]), the target (11, 0)
    lies behind it: the formation has to turn into the door and out again."""
    return parse_scenario({
        "name": "offset-door",
        "formation": {"center": [1.5, 0.0], "heading": 0.0, "edge_length": 2.0},
        "target": {"position": [11.0, 0.0], "standoff_radius": math.sqrt(2.0)},
        "obstacles": OFFSET_DOOR, "sim": {"duration": duration}})


def test_offset_door_is_found_and_passed_safely_in_the_kinematic_runner() -> None:
    """Held against the wall (a KKT detection), routed through the door, safe
    at and between every sample (brute force), and at the target (measured:
    arrival at 50.0 s)."""
    s = offset_door(60.0)
    log = run_kinematic(s)
    _through_the_door(log, s)
    m = compute_metrics(log, s)
    assert m["equilibria_detected_s"] and m["converged"] and not m["deadlock"]
    centroid = log.p.mean(axis=1)
    crossing = np.flatnonzero(np.diff(np.sign(centroid[:, 0] - 6.0)) > 0)
    assert len(crossing) == 1 and 1.4 < centroid[crossing[0], 1] < 3.6  # through the door


@pytest.mark.slow
def test_offset_door_physics_arrives_without_contact() -> None:
    """The MuJoCo plant (80 s): it stalls in the door, where the margins leave
    the square no room, walls it off and goes round the upper wall (measured:
    two detections, arrival at 66.9 s); 0 contacts, clearance > 0."""
    from mjsim.physics import PhysicsOptions, run_physics

    s = offset_door(80.0)
    log = run_physics(s, PhysicsOptions(record_state=False))
    _through_the_door(log, s)
    m = compute_metrics(log, s)
    assert m["converged"] and not m["deadlock"]
    assert m["collisions"] == 0 and min(m["intersample_clearance_min_m"]) > 0
