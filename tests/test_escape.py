"""The escape layer (controllers/escape.py) against constructed equilibria,
an independent QP solver, and the QP without it.

- KKT multipliers against cvxpy's duals of the same rows;
- a formation pressed symmetrically against one disc, and one held in a
  pocket between two: detected from the KKT conditions before the
  rest-based detector fires, with the right rows active; with the escape
  layer both arrive;
- an enclosed target: unreachable, deadlock, exit 4, in both runners, safely;
- the escape changes no safety row: every row but the CLF target's equals
  the plain QP's at the same state.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from controllers.cbf_qp import CbfQp, QpParams
from controllers.escape import EscapeGuidance, EscapeParams, kkt_multipliers
from mjsim.cli import EXIT_STUCK, main
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics, min_clearance
from mjsim.scenario import load_scenario, parse_scenario

SQUARE = [[0.0, 1.0], [0.0, -1.0], [2.0, -1.0], [2.0, 1.0]]  # centroid (1, 0), side 2


def scenario(obstacles: list[tuple[tuple[float, float], float]], target=(10.0, 0.0),
             duration: float = 30.0, mode: str = "route"):
    raw = {
        "name": "constructed",
        "formation": {"positions": SQUARE},
        "target": {"position": list(target), "standoff_radius": 2 ** 0.5},
        "obstacles": [{"center": list(c), "radius": r} for c, r in obstacles],
        "sim": {"duration": duration},
        "escape": {"mode": mode},
    }
    return parse_scenario(raw)


POCKET = [((5.5, 1.3), 1.0), ((5.5, -1.3), 1.0)]
"""Two discs 0.6 m apart, less than twice the least inradius of any
admissible ring (2 x 0.484 m): the plain QP stops in the pocket between them."""


def pressed_state(h: float = 1e-3):
    """The square pressed symmetrically against one disc straight ahead of
    it: its right edge (x = 2) h [m] from a disc of radius 1.5 centred on
    the line to the target (y = 0). Returns (params, p)."""
    params = QpParams(edge_length=2.0, target=(10.0, 0.0), standoff_radius=2 ** 0.5,
                      obstacle_centers=((2.0 + h + 1.5, 0.0),), obstacle_radii=(1.5,),
                      sampled_data_period=0.01)
    return params, np.array(SQUARE, dtype=float)


def test_symmetric_press_is_an_equilibrium_the_detector_flags():
    params, p = pressed_state()
    qp = CbfQp(params)
    guide = EscapeGuidance(qp, None, 0.01)  # detect only
    window = int(round(EscapeParams().stall_window / 0.01))
    for k in range(window + 2):
        result = guide.solve(p, 0.01 * k)
    # The QP's answer at this state is rest: the CLF row's pull is cancelled.
    assert np.abs(result.u).max() < 1e-3
    assert result.slack[0] > 1.0
    assert len(guide.state.detections) == 1
    detection = guide.state.detections[0]
    assert detection.time == pytest.approx(0.01 * window)  # W after the first sample
    assert "obstacle1" in detection.multipliers and detection.obstacles == (0,)
    # The slack column of the CLF row: y_clf = 2 w1 zeta_1 (module docstring).
    assert detection.multipliers["clf_target"] == pytest.approx(2 * params.w1 * result.slack[0],
                                                                rel=1e-6)


@pytest.fixture(scope="module")
def pocket_run():
    s = scenario(POCKET, mode="off")
    log = run_kinematic(s)
    return s, log, compute_metrics(log, s)


def test_pocket_equilibrium_is_detected_before_rest(pocket_run):
    _, log, m = pocket_run
    assert m["deadlock"] is True and m["converged"] is False
    detected = m["equilibria_detected_s"]
    assert detected, "no KKT detection"
    rest = m["deadlock_at_rest_s"]
    assert rest is not None and detected[0] < rest - 1.0
    assert m["deadlock_time_s"] == pytest.approx(m["equilibrium_at_end_s"])
    assert m["deadlock_time_s"] == pytest.approx(detected[0])
    # The obstacles the formation is held by, by the rows the detector reported.
    event = next(e for e in log.events if "equilibrium at centroid" in e)
    active = {part.split(" (")[0].strip() for part in event.split("active rows: ")[1].split("),")}
    assert {"obstacle1", "obstacle2"} <= active


def _cvxpy_duals(qp: CbfQp, p: np.ndarray):
    cp = pytest.importorskip("cvxpy")
    params = qp.params
    rows = qp.constraint_rows(p)
    x = cp.Variable(10)
    objective = cp.sum_squares(x[:8]) / 2 + params.w1 * x[8] ** 2 + params.w2 * x[9] ** 2
    finite_l = np.isfinite(rows.lower)
    cons = [rows.A @ x <= rows.upper, rows.A[finite_l] @ x >= rows.lower[finite_l]]
    cp.Problem(cp.Minimize(objective), cons).solve(solver=cp.CLARABEL)
    return rows, x.value, cons[0].dual_value


@pytest.mark.parametrize("case", ["pressed", "pocket"])
def test_kkt_multipliers_match_an_independent_solver(pocket_run, case):
    if case == "pressed":
        params, p = pressed_state()
    else:
        params = QpParams(edge_length=2.0, target=(10.0, 0.0), standoff_radius=2 ** 0.5,
                          obstacle_centers=((5.5, 1.3), (5.5, -1.3)), obstacle_radii=(1.0, 1.0),
                          sampled_data_period=0.01)
        p = pocket_run[1].p[-1]
    qp = CbfQp(params)
    result = qp.solve(p)
    y = kkt_multipliers(qp, p, result)
    rows, x, duals = _cvxpy_duals(qp, p)
    np.testing.assert_allclose(x[:8], result.u.ravel(), atol=1e-4)
    assert y, "no active row"
    for name, value in y.items():
        r = rows.names.index(name)
        assert value == pytest.approx(duals[r], rel=1e-2, abs=1e-2), name
    # and every row the independent solver finds holding is reported
    for r, name in enumerate(rows.names):
        if duals[r] > 1e-1 and not name.startswith(("edge", "box")):
            assert name in y, name


def test_escape_arrives_where_the_plain_qp_stops():
    s = scenario(POCKET, duration=45.0)
    log = run_kinematic(s)
    m = compute_metrics(log, s)
    # Past the pocket and at the target: the centroid is there; the square's
    # slow recovery of the standoff (the soft CLF rows' tail) is not the
    # escape's to judge (measured: standoff error 0.106 m at 45 s).
    assert m["final_centroid_error_m"] < 0.1
    assert m["deadlock"] is False and m["equilibrium_at_end_s"] is None
    assert m["equilibria_detected_s"] and m["escape"] == "route"
    assert min_clearance(m) > 0
    # the CLF target moved along a route and came back to the target
    assert np.max(np.abs(log.extra["clf_target"][:, 1])) > 1.0
    np.testing.assert_allclose(log.extra["clf_target"][-1], s.target.position)


def test_escape_changes_only_the_clf_target_row():
    s = scenario(POCKET)
    from mjsim.guidance import qp_params

    params = qp_params(s, with_safety=False, sampled_data=True)
    guided, plain = CbfQp(params), CbfQp(params)
    guide = EscapeGuidance(guided, EscapeParams(stall_window=0.2), 0.01)
    rng = np.random.default_rng(0)
    p = np.array(SQUARE, dtype=float)
    moved_target = False
    for k in range(1200):
        guide.solve(p, 0.01 * k)
        a, b = guided.constraint_rows(p), plain.constraint_rows(p)
        keep = [i for i, n in enumerate(a.names) if n != "clf_target"]
        np.testing.assert_array_equal(a.A[keep], b.A[keep])
        np.testing.assert_array_equal(a.upper[keep], b.upper[keep])
        np.testing.assert_array_equal(a.lower[keep], b.lower[keep])
        moved_target |= guide.goal != tuple(s.target.position)
        # march the formation along with the plain QP's answer (plus a little noise)
        p = p + 0.01 * guided.solve(p).u + rng.normal(0.0, 1e-4, (1, 2))
    assert moved_target, "the escape never engaged, so nothing was compared"


ENCLOSED = [((10.0 + 3.2 * np.cos(a), 3.2 * np.sin(a)), 0.9)
            for a in np.linspace(0.0, 2 * np.pi, 8, endpoint=False)]
"""Eight discs of radius 0.9 on a circle of radius 3.2 around the target:
neighbouring surfaces 0.65 m apart, narrower than any admissible ring."""


def _enclosed_file(tmp_path: Path) -> str:
    lines = ['name = "enclosed"', "[formation]", f"positions = {SQUARE}", "[target]",
             "position = [10.0, 0.0]", "standoff_radius = 1.4142135623730951"]
    for (x, y), r in ENCLOSED:
        lines += ["[[obstacles]]", f"center = [{x}, {y}]", f"radius = {r}"]
    lines += ["[sim]", "duration = 20.0"]
    path = tmp_path / "enclosed.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


@pytest.mark.parametrize("command", ["kinematic", "fly"])
def test_enclosed_target_is_reported_unreachable_and_exits_4(tmp_path, capsys, monkeypatch,
                                                             command):
    import mjsim.jobs

    for name in ("write_paper_figures", "fig_edge_drift", "fig_paths_overlay"):
        monkeypatch.setattr(mjsim.jobs, name, lambda *args, **kwargs: None)
    out = tmp_path / command
    code = main([command, _enclosed_file(tmp_path), "--out", str(out)])
    err = capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    assert code == EXIT_STUCK
    assert m["unreachable"] is True and m["deadlock"] is True
    assert m["deadlock_time_s"] <= 20.0
    assert "unreachable" in err
    assert min(m["obstacle_clearance_min_m"]) > 0
    if command == "fly":
        assert m["collisions"] == 0


# ---------------------------------------------------------------- backing out

GAP_BOXES = (((5.0, 0.6), (6.0, 0.6), (6.0, 3.0), (5.0, 3.0)),
             ((5.0, -3.0), (6.0, -3.0), (6.0, -0.6), (5.0, -0.6)))
"""Two boxes with a 1.2 m gap at x = 5..6: wider than twice the least
inradius (2 x 0.484 m), so the grid sees a way through it."""


def _crosses(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    """Whether segments ab and cd intersect (orientation test, brute force)."""
    def orient(p, q, r):
        return np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))
    return (orient(a, b, c) != orient(a, b, d)) and (orient(c, d, a) != orient(c, d, b))


def _guide_at_the_gap(max_backout: float, with_ring: bool = False):
    """A guide whose formation has flown from x = 1 to x = 5.3 along y = 0 and
    is held in the mouth of the gap twice (the back-out is for a formation
    held again where it was): the centroid 0.2 m from the wall joining the
    boxes' centres, so the wall cuts its grid cell off."""
    from controllers.convex import ConvexObstacle

    params = QpParams(edge_length=2.0, target=(10.0, 0.0), standoff_radius=2 ** 0.5,
                      polygon_obstacles=tuple(ConvexObstacle(v) for v in GAP_BOXES),
                      sampled_data_period=0.01)
    guide = EscapeGuidance(CbfQp(params), EscapeParams(max_backout=max_backout), 0.01)
    square = np.array(SQUARE, dtype=float) - (1.0, 0.0)  # centroid at the origin
    for k, x in enumerate(np.arange(1.0, 5.3 + 1e-9, 0.05)):
        guide.solve(square + (x, 0.0), 0.01 * k)
    held_by = {"polygon1_witness1": 1.0, "polygon2_witness1": 1.0, "clf_target": 1.0}
    ring = square + (5.3, 0.0) if with_ring else None
    guide._detected(1.0, np.array([5.3, 0.0]), held_by, ring)
    first = guide.state.detections[-1]
    assert first.backout == 0.0 and not guide._walls  # the first time: replan, no back-out
    guide._detected(3.0, np.array([5.3, 0.0]), held_by, ring)  # held at the same place again
    return guide, guide.state.detections[-1]


def test_a_wall_refused_at_the_centroid_is_kept_by_backing_out_along_the_flown_path():
    from controllers.route import obstacle_clearance

    guide, detection = _guide_at_the_gap(max_backout=4.0)
    route = detection.route
    assert route is not None and detection.backout > 0.0
    points = route.points
    np.testing.assert_allclose(points[0], (5.3, 0.0))
    # The retraced part lies on the flown path (y = 0, x decreasing) and ends
    # at least c_hard + 2 s from the wall at x = 5.5.
    near = guide.hard_clearance + 2.0 * guide._settings.resolution
    retrace = points[np.cumsum(np.r_[0.0, np.linalg.norm(np.diff(points, axis=0), axis=1)])
                     <= detection.backout + 1e-9]
    assert len(retrace) >= 2
    np.testing.assert_allclose(retrace[:, 1], 0.0, atol=1e-12)
    assert np.all(np.diff(retrace[:, 0]) < 0)
    assert 5.5 - retrace[-1, 0] >= near
    assert detection.backout == pytest.approx(5.3 - retrace[-1, 0])
    # No segment of the route passes through the gap, and the whole route
    # keeps the hard clearance (up to the grid's s / sqrt(2)) from the boxes.
    gap = (np.array([5.5, -0.6]), np.array([5.5, 0.6]))
    assert not any(_crosses(a, b, *gap) for a, b in itertools.pairwise(points))
    dense = np.concatenate([np.linspace(a, b, 50) for a, b in itertools.pairwise(points)])
    onward = dense[np.linalg.norm(dense - (5.3, 0.0), axis=1) > near]  # off the retraced stretch
    assert obstacle_clearance(onward, guide.obstacles).min() >= (
        guide.hard_clearance - guide._settings.resolution / np.sqrt(2) - 1e-9)
    np.testing.assert_allclose(points[-1], (10.0, 0.0))


def test_backing_out_takes_the_whole_formation_out_of_the_gap_then_goes_on():
    """With the ring given, the back-out point q is the last flown point with
    the square translated there at least s = 0.1 m on the near side of the
    centre line x = 5.5 (its vertices at |y| = 1 lie beside the segment's
    span |y| <= 1.8): q_x <= 4.4, and the flown point after it does not
    qualify. The CLF target stays on the retrace (y = 0, x in [q_x, 5.3])
    until the formation is out of the gap, then follows the route on."""
    guide, detection = _guide_at_the_gap(max_backout=4.0, with_ring=True)
    square = np.array(SQUARE, dtype=float) - (1.0, 0.0)
    q_x = 5.3 - detection.backout
    assert 4.3 - 1e-9 < q_x <= 4.4 + 1e-9
    guide.solve(square + (5.0, 0.0), 2.0)  # still in the gap: aim along the retrace
    gx, gy = guide.goal
    assert gy == 0.0 and q_x - 1e-9 <= gx <= 5.3
    assert guide._onward is not None
    guide.solve(square + (q_x - 0.01, 0.0), 2.01)  # out of it: on along the route
    assert guide._onward is None
    assert abs(guide.goal[1]) > 0.5  # the route leaves y = 0 to go round a box


def test_without_backing_out_the_refused_wall_leaves_the_route_through_the_gap():
    guide, detection = _guide_at_the_gap(max_backout=0.0)
    assert detection.backout == 0.0 and not guide._walls
    gap = (np.array([5.5, -0.6]), np.array([5.5, 0.6]))
    points = detection.route.points
    assert any(_crosses(a, b, *gap) for a, b in itertools.pairwise(points))


WEDGE = Path(__file__).parent / "data" / "box_gap_wedge.toml"


def _wedge_gap_distance(log, s) -> np.ndarray:
    """Distance from the centroid to the segment joining the centres of the
    3rd and 4th boxes (the gap the formation wedges into), per sample [m]."""
    a, b = (np.mean(s.polygon_obstacles[k].vertices, axis=0) for k in (2, 3))
    c = log.p.mean(axis=1)
    t = np.clip(((c - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(c - (a + t[:, None] * (b - a)), axis=1)


def test_physics_wedge_backs_out_of_the_gap():
    """CI twin of the slow test below: within 15 s the formation is held in
    the gap (KKT detections at 8.8 s and, after a replan through the same
    gap, at 10.8 s), the escape then retraces the flown path, and the
    centroid has moved away from the gap; no contact, no QP failure."""
    from mjsim.physics import PhysicsOptions, run_physics

    s = load_scenario(WEDGE)
    log = run_physics(s, PhysicsOptions(duration=15.0, record_state=False))
    detections = log.extra["escape_detections_s"]
    assert len(detections) == 2
    assert any("first retracing" in e for e in log.events)
    backout = compute_metrics(log, s)["escape_backout_m"]
    assert backout[0] == 0.0 and 0.1 < backout[1] <= s.escape.max_backout
    k = int(np.searchsorted(log.t, detections[1]))
    distance = _wedge_gap_distance(log, s)
    assert distance[k] < 0.3  # pressed into the gap when detected
    assert distance[-1] > distance[k] + 0.5  # and out of it since
    assert int(log.extra["collisions"]) == 0 and not log.qp_fallback.any()
    assert log.extra["step_clearance"].min() > 0


@pytest.mark.slow
def test_physics_wedge_arrives_after_backing_out():
    """The full 60 s: two detections, arrival (measured: 59.2 s), 0 contacts,
    clearance > 0 (without backing out it deadlocks: five replans of the same
    route, then gives up)."""
    from mjsim.physics import PhysicsOptions, run_physics

    s = load_scenario(WEDGE)
    log = run_physics(s, PhysicsOptions(record_state=False))
    m = compute_metrics(log, s)
    assert m["converged"] and not m["deadlock"]
    assert len(m["equilibria_detected_s"]) == 2 and m["escape_backout_m"][1] > 0
    assert m["collisions"] == 0 and min(m["intersample_clearance_min_m"]) > 0
