"""The kinematic runner on the paper scenario, on other scenarios, and on random ones.

Safety is measured here from the logged positions alone (exact point-segment
distances and an even-odd ray cast), independently of the QP's own lambda*.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import osqp
import pytest
from hypothesis import HealthCheck, Phase, assume, example, given, settings
from hypothesis import strategies as st

from controllers.cbf_qp import CbfQp
from controllers.osqp_session import OsqpSession, OsqpSolution
from mjsim.guidance import qp_params
from mjsim.kinematic import run_kinematic
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario, ScenarioError, load_scenario, parse_scenario

U_TOL = 1e-6  # [m/s] the QP accepts rows (the box among them) violated by qp_solvers.FEASIBILITY_TOL
EDGE_DRIFT_TOL = 1e-4  # [m] the runner projects onto the edge manifold every step
ARRIVAL_TOL = 0.1  # [m] centroid to target and UAV-target distance to R at the end


# ---------------------------------------------------------------- independent measurements


def clearances(p: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Signed distance from each obstacle centre to the filled polygon minus its radius.

    Args:
        p: (T, 4, 2) [m]. centers: (M, 2) [m]. radii: (M,) [m].
    Returns:
        (T, M) [m]; negative when the ball overlaps the payload polygon.
    """
    a = p[:, :, None, :]  # (T, 4, 1, 2) edge start k
    b = np.roll(p, -1, axis=1)[:, :, None, :]  # edge end k + 1
    c = centers[None, None, :, :]  # (1, 1, M, 2)
    ab, ac = b - a, c - a
    t = np.clip((ab * ac).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    dist = np.linalg.norm(a + t[..., None] * ab - c, axis=-1).min(axis=1)  # (T, M)
    # Even-odd ray cast towards +x from every centre.
    ya, yb = a[..., 1], b[..., 1]
    xa, xb = a[..., 0], b[..., 0]
    crosses = (ya > c[..., 1]) != (yb > c[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = xa + (c[..., 1] - ya) * (xb - xa) / (yb - ya)
    inside = (crosses & (x_cross > c[..., 0])).sum(axis=1) % 2 == 1
    return np.where(inside, -dist, dist) - radii[None, :]


def diag13(p: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p[:, 0] - p[:, 2], axis=1)


def edge_drift(p: np.ndarray, d: float) -> float:
    e = np.linalg.norm(p - np.roll(p, -1, axis=1), axis=2)
    return float(np.max(np.abs(e - d)))


def assert_safe(log: RunLog, s: Scenario) -> None:
    """Every obstacle clearance > 0, diag13 in [delta_min, delta_max], |u| bounded, no fallback."""
    g = s.guidance
    if s.obstacles:
        clear = clearances(log.p, s.obstacle_centers, s.obstacle_radii)
        assert clear.min() > 0.0, f"collision: clearance {clear.min():.3g} m"
        # The log's h_obstacle is the same quantity, from the QP's lambda*-points.
        np.testing.assert_allclose(log.h_obstacle, clear, atol=1e-9)  # rounding at ~10 m
    d13 = diag13(log.p)
    assert g.delta_min <= d13.min() and d13.max() <= g.delta_max
    assert np.abs(log.u).max() <= g.u_max + U_TOL
    assert log.qp_failures == 0, log.events
    assert edge_drift(log.p, s.edge_length) <= EDGE_DRIFT_TOL


def assert_arrived(log: RunLog, s: Scenario) -> None:
    target = np.array(s.target.position)
    assert np.linalg.norm(log.p[-1].mean(axis=0) - target) <= ARRIVAL_TOL
    to_target = np.linalg.norm(log.p[-1] - target, axis=1)
    np.testing.assert_allclose(to_target, s.target.standoff_radius, atol=ARRIVAL_TOL)


# ---------------------------------------------------------------- the paper scenario


def test_paper_run_meets_the_papers_claims(paper: Scenario, paper_log: RunLog) -> None:
    assert paper_log.t[-1] == pytest.approx(100.0)
    assert_safe(paper_log, paper)
    assert_arrived(paper_log, paper)
    # Figs. 4-6: the payload squeezes (|p_13| opens towards delta_max) while passing
    # between O1 and O2/O3 around t = 5 s; |p_13| starts at the square's 2 sqrt(2).
    d13 = diag13(paper_log.p)
    assert d13[0] == pytest.approx(2 * math.sqrt(2), abs=1e-12)
    assert d13[(paper_log.t > 3) & (paper_log.t < 9)].max() > 3.5


def test_two_runs_are_bit_identical(paper: Scenario, paper_log: RunLog) -> None:
    again = run_kinematic(paper)
    for name, array in paper_log.arrays().items():
        np.testing.assert_array_equal(again.arrays()[name], array, err_msg=name)
    assert again.events == paper_log.events


# ---------------------------------------------------------------- other scenarios

SQUARE_TOML = """
name = "{name}"
[formation]
positions = [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]
[target]
position = {target}
standoff_radius = 1.4142135623730951
[sim]
duration = {duration}
"""


def obstacle_toml(center: tuple[float, float], radius: float) -> str:
    return f"\n[[obstacles]]\ncenter = [{center[0]}, {center[1]}]\nradius = {radius}\n"


@pytest.mark.parametrize("name, target, obstacles, duration", [
    ("no-obstacles", (10.0, 4.0), [], 30.0),
    ("target-north", (3.0, 13.0), [((5.0, 8.0), 0.8)], 40.0),
    ("other-layout", (10.0, 4.0), [((6.0, 2.8), 0.7), ((8.0, 6.0), 0.8), ((5.0, 7.5), 0.6)],
     60.0),
])
def test_other_scenarios_run_unchanged(tmp_path: Path, name: str, target: tuple[float, float],
                                       obstacles: list, duration: float) -> None:
    text = SQUARE_TOML.format(name=name, target=list(target), duration=duration)
    text += "".join(obstacle_toml(c, r) for c, r in obstacles)
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    s = load_scenario(path)
    log = run_kinematic(s)
    assert log.t[-1] == pytest.approx(duration)
    assert log.h_obstacle.shape == (len(log.t), len(obstacles))
    assert_safe(log, s)
    assert_arrived(log, s)


# ---------------------------------------------------------------- fallback bookkeeping


class FlakyQp(CbfQp):
    """CbfQp whose OSQP reports "primal infeasible", unrecoverably, on the given steps."""

    def __init__(self, params, fail_steps: set[int]) -> None:
        super().__init__(params, solver="osqp")  # OSQP on every step: where it fails
        self.fail_steps, self.step = fail_steps, 0

    def solve(self, p: np.ndarray):
        step, self.step = self.step, self.step + 1
        if step not in self.fail_steps:
            return super().solve(p)
        failed = OsqpSolution(int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE), "primal infeasible",
                              1, np.zeros(10), np.zeros(self.num_rows))
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(OsqpSession, "solve", lambda self, eps=None, max_iter=None: failed)
            return super().solve(p)


def test_runner_reports_every_fallback(paper: Scenario) -> None:
    fail_steps = {10, 11, 12, 50, 51, 52, 53}  # more than MAX_LOGGED_EVENTS = 5
    qp = FlakyQp(qp_params(paper, with_safety=False), fail_steps)
    log = run_kinematic(paper, duration=1.0, qp=qp)
    assert set(np.flatnonzero(log.qp_fallback).tolist()) == fail_steps
    assert qp.failures == log.qp_failures == len(fail_steps)
    np.testing.assert_array_equal(log.u[sorted(fail_steps)], 0.0)
    # Hover: the formation does not move over a fallback step (projection round-off only).
    np.testing.assert_allclose(log.p[13], log.p[12], atol=1e-12)
    assert log.events[0] == "t=0.100 s: QP primal infeasible (not certified); fallback u = 0"
    assert len(log.events) == 6 and log.events[-1] == "... 7 QP fallbacks in total"


# ---------------------------------------------------------------- random scenarios

PROPERTY_DURATION = 15.0  # [s] long enough to reach the obstacles at u_max >= 0.5 m/s
PROPERTY_RATE = 500.0  # [Hz] QP rate of the property test (see its docstring)
BARRIER_TOL = 1e-6  # [m] / [m^2], see the property test's docstring


@st.composite
def random_scenarios(draw: st.DrawFn) -> dict[str, Any]:
    """A feasible scenario mapping; the ranges are in the property test's docstring."""
    diag = draw(st.floats(1.5, 3.5))
    angle = draw(st.floats(0.0, 2 * math.pi))
    h13, h24 = diag / 2, math.sqrt(4.0 - diag**2 / 4)
    c, s = math.cos(angle), math.sin(angle)
    local = [(-h13, 0.0), (0.0, -h24), (h13, 0.0), (0.0, h24)]
    ring = [[2.0 + x * c - y * s, 4.0 + x * s + y * c] for x, y in local]
    obstacles = [{"center": [draw(st.floats(5.0, 9.5)), draw(st.floats(0.5, 7.5))],
                  "radius": draw(st.floats(0.3, 1.0))}
                 for _ in range(draw(st.integers(0, 3)))]
    target = [draw(st.floats(8.0, 13.0)), draw(st.floats(1.0, 7.0))]
    assume(all(math.dist(o["center"], target) > o["radius"] for o in obstacles))
    guidance = {
        "eta": draw(st.floats(1.0, 10.0)), "gamma": draw(st.floats(1.0, 20.0)),
        "beta_T": draw(st.floats(0.5, 4.0)), "beta_c": draw(st.floats(0.5, 4.0)),
        "w1": draw(st.floats(0.5, 4.0)), "w2": draw(st.floats(0.5, 8.0)),
        "u_max": draw(st.floats(0.5, 2.0)),
    }
    return {"formation": {"positions": ring},
            "target": {"position": target, "standoff_radius": math.sqrt(2.0)},
            "obstacles": obstacles, "guidance": guidance}


# Regressions: each breaks h >= 0 (code of commit 4e3501a). In a deadlock in
# front of two obstacles u flips sign every 10 ms step (period-2 chattering at
# ~u_max). Each step turns the lambda*-edge by theta = omega dt about the
# lambda*-point, which the row (first order in u) does not see; h loses
# R_o theta^2 / 2 ~ 1e-4 m per step and reaches -0.02 .. -0.03 m by t = 15 s.
# At 500 Hz the chattering and the leak vanish.
TOUCHING_PAIR = {  # found and shrunk by this test: two touching unit discs, target behind
    "formation": {"positions": [[1.0, 4.0], [2.0, 2.267949192431123], [3.0, 4.0],
                                [2.0, 5.732050807568877]]},
    "target": {"position": [8.0, 1.0], "standoff_radius": 1.4142135623730951},
    "obstacles": [{"center": [5.0, 1.0], "radius": 1.0}, {"center": [5.0, 3.0], "radius": 1.0}],
    "guidance": {"eta": 1.0, "gamma": 3.0, "beta_T": 1.0, "beta_c": 1.0, "w1": 2.0, "w2": 1.0,
                 "u_max": 2.0},
}
CHATTER_1 = {  # found by a numpy random search over the same ranges
    "formation": {"positions": [[1.6096330906001115, 3.340151664442213],
                                [3.589836897437136, 3.0594509637160545],
                                [2.3903669093998885, 4.659848335557787],
                                [0.41016310256286403, 4.9405490362839455]]},
    "target": {"position": [9.033611639792333, 6.798956049991022],
               "standoff_radius": 1.4142135623730951},
    "obstacles": [{"center": [7.42923918418356, 4.769351913567827], "radius": 0.3575499114909777},
                  {"center": [7.863700439502238, 6.388548038569772], "radius": 0.5007485381383519},
                  {"center": [7.345988503880949, 6.842834924462035], "radius": 0.7920717796720367}],
    "guidance": {"eta": 4.078675395661422, "gamma": 16.65984637574966,
                 "beta_T": 2.083811165032226, "beta_c": 3.264186467712231,
                 "w1": 3.723229359457622, "w2": 7.2704250043370875, "u_max": 1.7069036909814008},
}
CHATTER_2 = {  # idem
    "formation": {"positions": [[1.0673403683068021, 4.146846245322984],
                                [1.7257773199557722, 2.2583386915379298],
                                [2.932659631693198, 3.853153754677016],
                                [2.2742226800442276, 5.741661308462071]]},
    "target": {"position": [12.982519327136622, 3.5431018682203788],
               "standoff_radius": 1.4142135623730951},
    "obstacles": [{"center": [5.592736033470435, 0.5330355001200306], "radius": 0.586322550095704},
                  {"center": [6.954918986497951, 4.2296237751330725], "radius": 0.7765585386590075},
                  {"center": [5.6928881217559075, 2.728538992194729],
                   "radius": 0.33709000506351094}],
    "guidance": {"eta": 7.1063659994864645, "gamma": 6.420001066959395,
                 "beta_T": 0.9977625694652141, "beta_c": 1.177370939235399,
                 "w1": 0.5531662019210354, "w2": 5.662089508486486, "u_max": 1.9845343124980932},
}
# OSQP could not certify this QP at t = 8.4 s (fallback u = 0) before the
# active-set certification of commit 4a4900c; kept as a regression for that.
FALLBACK_1 = {
    "formation": {"positions": [[0.7721731162174224, 5.028201477443958],
                                [1.230838038005007, 3.0815051761371546],
                                [3.2278268837825776, 2.9717985225560417],
                                [2.769161961994993, 4.918494823862845]]},
    "target": {"position": [9.904507035404553, 2.461435001812875],
               "standoff_radius": 1.4142135623730951},
    "obstacles": [{"center": [5.042256663295321, 2.549270809736746], "radius": 0.580521337433095},
                  {"center": [9.367022330368282, 0.9998601793743795], "radius": 0.846913685659811},
                  {"center": [7.1394122911447795, 1.4091146734119424],
                   "radius": 0.556256216069461}],
    "guidance": {"eta": 3.649273817714918, "gamma": 8.978457792848925,
                 "beta_T": 3.86791488220164, "beta_c": 2.1060119914355404,
                 "w1": 3.825472542393111, "w2": 0.7289905368766665, "u_max": 0.5991653878598293},
}


# No shrink phase: shrinking a failure here takes minutes (one run is ~0.3 s). To
# minimise a new counterexample locally, add Phase.shrink, then record it above.
@settings(max_examples=30, deadline=None, derandomize=True,
          phases=(Phase.explicit, Phase.generate),
          suppress_health_check=[HealthCheck.filter_too_much])
@given(mapping=random_scenarios())
@example(mapping=TOUCHING_PAIR)
@example(mapping=CHATTER_1)
@example(mapping=CHATTER_2)
@example(mapping=FALLBACK_1)
def test_random_scenarios_stay_safe_and_report_fallbacks(mapping: dict[str, Any]) -> None:
    """Barriers stay >= 0 on random feasible scenarios; every QP fallback is counted.

    Drawn (all uniform): start = rhombus of side 2 m about (2, 4) m with
    |p_13| in [1.5, 3.5] m (delta in [1, 3.87] m) and any rotation; 0-3
    obstacles with centre x in [5, 9.5] m, y in [0.5, 7.5] m, radius in
    [0.3, 1.0] m (the start polygon lies within 1.86 m of (2, 4), so it is
    always clear); target x in [8, 13] m, y in [1, 7] m, outside every
    obstacle, R = sqrt(2) m; eta in [1, 10], gamma in [1, 20], beta_T, beta_c
    in [0.5, 4] 1/s, w1 in [0.5, 4], w2 in [0.5, 8], u_max in [0.5, 2] m/s;
    15 s at PROPERTY_RATE (500 Hz): Theorem 3 is a continuous-time result,
    and at 100 Hz the zero-order hold itself breaks it in deadlock-like
    states (the recorded regressions; see the 100 Hz test below).

    Tolerance: h >= -1e-6. Theorem 3 is a continuous-time guarantee; at the
    sampled states the QP's accepted row violation (1e-6 m/s) moves h by at
    most 1e-8 m per 10 ms step, and geometry round-off is ~1e-12 m, so -1e-6
    leaves room for those and nothing else: any larger dip is a real loss of
    forward invariance (see the recorded regressions above).
    """
    # Eq. (19)'s own property: the plain QP (the escape layer moves the CLF target).
    mapping = {**mapping, "guidance": {**mapping["guidance"], "control_rate": PROPERTY_RATE},
               "escape": {"mode": "off"}}
    try:
        s = parse_scenario(mapping)
    except ScenarioError:
        assume(False)
        raise
    qp = CbfQp(qp_params(s, with_safety=False))
    log = run_kinematic(s, duration=PROPERTY_DURATION, qp=qp)
    # Fallbacks are never hidden: counted by the QP, flagged in the log, u = 0, reported.
    assert qp.failures == log.qp_failures == int(np.count_nonzero(log.qp_fallback))
    np.testing.assert_array_equal(log.u[log.qp_fallback], 0.0)
    # (Other events, e.g. the escape layer's detected equilibria, are not about the QP.)
    qp_events = [e for e in log.events if "QP" in e]
    assert bool(qp_events) == bool(log.qp_failures)
    assert all("fallback u = 0" in e or "QP fallbacks in total" in e for e in qp_events)
    assert np.abs(log.u).max() <= s.guidance.u_max + U_TOL
    assert log.h_shape.min() >= -BARRIER_TOL
    if s.obstacles:
        assert log.h_obstacle.min() >= -BARRIER_TOL, (
            f"h_obstacle = {log.h_obstacle.min():.3g} m at t = "
            f"{log.t[np.argmin(log.h_obstacle.min(axis=1))]:.2f} s")
        clear = clearances(log.p, s.obstacle_centers, s.obstacle_radii)
        assert clear.min() >= -BARRIER_TOL


def test_fallback_1_is_solved_by_daqp_on_every_step() -> None:
    """FALLBACK_1 was a regression of the OSQP path's certification (hand-written
    active-set steps, deleted with DAQP as the primary solver; OSQP alone fails
    on most of its steps, which are degenerate). DAQP solves every step itself:
    no fallback, no step handed to OSQP, the barriers held."""
    mapping = {**FALLBACK_1, "guidance": {**FALLBACK_1["guidance"], "control_rate": PROPERTY_RATE}}
    s = parse_scenario(mapping)
    qp = CbfQp(qp_params(s, with_safety=False))
    log = run_kinematic(s, duration=PROPERTY_DURATION, qp=qp)
    assert qp.failures == log.qp_failures == 0 and qp.osqp_fallbacks == 0
    assert log.h_obstacle.min() >= -BARRIER_TOL


@pytest.mark.parametrize("mapping", [TOUCHING_PAIR, CHATTER_1, CHATTER_2],
                         ids=["touching_pair", "chatter_1", "chatter_2"])
def test_zero_order_hold_at_100hz_leaks_where_500hz_does_not(mapping: dict[str, Any]) -> None:
    """The recorded counterexamples, at both rates.

    At 100 Hz u chatters with period 2 and the lambda*-edge turns about the
    lambda*-point by ~u dt / d per step, which the first-order row does not
    see: h loses ~R_o theta^2 / 2 per step. At 500 Hz the chattering stops and
    h stays >= 0. The leak is a property of eq. (19) under a zero-order hold,
    reported in the README; this test pins both halves of that statement.
    """
    leaks = {}
    for rate in (100.0, PROPERTY_RATE):
        s = parse_scenario({**mapping, "guidance": {**mapping["guidance"], "control_rate": rate},
                            "escape": {"mode": "off"}})
        log = run_kinematic(s, duration=PROPERTY_DURATION, qp=CbfQp(qp_params(s, False)))
        leaks[rate] = float(log.h_obstacle.min())
    assert leaks[100.0] < -1e-3
    assert leaks[PROPERTY_RATE] >= -BARRIER_TOL


# ---------------------------------------------------------------- against the previous solver chain

REFERENCE = Path(__file__).parent / "data" / "paper_kinematic_f7bee7a.npz"
"""Every 10th sample (p, u) of the paper run's 100 s kinematic log, produced at
commit f7bee7a (hot start + OSQP + hand-written active-set methods, numpy
assembly and projection)."""

SENSITIVE_FROM = 2.3
"""[s] From here the paper run's closed loop amplifies a perturbation about
tenfold every three control steps for a while (u_y of the ring flips between
steps with u_x on the box): test_paper_run_amplifies_a_1e13_perturbation."""


def test_paper_run_amplifies_a_1e13_perturbation(paper: Scenario) -> None:
    """Why the run below is compared with tolerances: moving one UAV by 1e-13 m at
    t = 0 leaves the trajectory equal to ~1e-13 m until SENSITIVE_FROM, then grows
    by seven orders of magnitude, past 1e-6 m, by t = 3 s (measured: 8e-7 m at
    t = 2.6 s; with the previous solver chain 3e-4 m at t = 2.6 s)."""
    a = run_kinematic(paper, duration=3.0)
    moved = np.array(paper.formation.positions, dtype=float)
    moved[0, 0] += 1e-13
    b = run_kinematic(paper.with_overrides(**{"formation.positions": moved.tolist()}),
                      duration=3.0)
    diff = np.abs(a.p - b.p).max(axis=(1, 2))
    assert diff[a.t < SENSITIVE_FROM].max() <= 1e-11
    assert diff.max() >= 1e-6


def test_paper_run_matches_the_previous_solver_chain(paper_log: RunLog) -> None:
    """The paper run today against the log of f7bee7a: equal to 1e-9 m before
    SENSITIVE_FROM, the final positions to 1e-4 m (measured 3.9e-5 m: the
    perturbation left by the transient, which both runs then carry to the target),
    every sample to 2e-2 m (measured 7e-3 m, in the transient)."""
    ref = np.load(REFERENCE)
    p = paper_log.p[ref["step"]]
    t = paper_log.t[ref["step"]]
    diff = np.abs(p - ref["p"]).max(axis=(1, 2))
    assert diff[t < SENSITIVE_FROM].max() <= 1e-9
    assert np.abs(paper_log.p[-1] - ref["p_final"]).max() <= 1e-4
    assert diff.max() <= 2e-2
