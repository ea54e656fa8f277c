"""Benchmark (not a test): one control step of eq. (19), CbfQp vs a cvxpy formulation.

:class:`CvxpyQp` writes the same QP the way a research user typically would:
cvxpy with a ``cp.Parameter`` for every coefficient and bound that changes
with the state (the problem is DPP, so it is canonicalized once), OSQP as the
backend with warm starts and tolerances of 1e-7 (``CVXPY_EPS``). A
cvxpy step is "set every parameter from the state in numpy, then
``problem.solve``"; a CbfQp step is :meth:`CbfQp.solve` (assembly + DAQP,
and again with ``solver="osqp"``: assembly + OSQP). All are timed side by
side on the same states in one process.

Run: ``python -m mjsim.bench_qp [scenario.toml]`` (prints JSON). cvxpy is a
test/bench extra and is imported only when needed.
"""

from __future__ import annotations

import gc
import json
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.cbf_qp import EDGE_RHS_FLUSH, CbfQp, QpParams

CVXPY_MAX_ITER = 4000
"""OSQP's default iteration cap, used on the cvxpy side."""

CVXPY_EPS = 1e-7
"""eps_abs = eps_rel on the cvxpy side. CbfQp stops at an absolute 5e-7
(``OSQP_SETTINGS``); 1e-7 absolute plus relative is tighter near the
target and comparable far from it, where |A x| ~ 1e2. The cvxpy step time
is dominated by cvxpy's own work: the absolute 5e-7 setting gives a median
within 2 % of this one (1638 vs 1611 us on 500 paper states)."""
from controllers.geometry import EDGES, lambda_points, shape_barrier
from mjsim.guidance import qp_params
from mjsim.scenario import Scenario

CVXPY_STRIDE = 10
"""Default: cvxpy is timed on every CVXPY_STRIDE-th state (it is the slow side)."""

QP_ROUNDS = 5
"""Timed rounds; each round is one pass over the states by CbfQp, one over
cvxpy's states by CbfQp and one by cvxpy, each from a fresh solver, so the
sides' passes alternate through the run. The reported median of each side
is the least of its passes' medians: load only ever adds time, and on this
shared machine one pass's median moves by 20-60 % with the load of the
moment (five passes, as ``timeit``'s default repeat). Every pass's median
is reported too."""

# Edge right-hand sides below EDGE_RHS_FLUSH are set to 0 in the cvxpy model
# too (as CbfQp does). Here it is also a work-around for cvxpy/cvxpy#2235:
# when only OSQP's ``u`` changes, cvxpy updates ``u`` alone, OSQP compares it
# with its *scaled* ``l`` and rejects the whole update when an unchanged,
# non-zero equality bound disagrees after scaling; OSQP then re-solves the
# previous state and cvxpy reports "optimal".

FEASIBILITY_TOL = 1e-6
"""A cvxpy answer violating a row of eq. (19) by more is counted as infeasible."""


@dataclass(frozen=True)
class CvxpySolution:
    """u (4, 2) [m/s], slack (2,), objective value of eq. (19), cvxpy status."""

    u: np.ndarray
    slack: np.ndarray
    objective: float
    status: str


class CvxpyQp:
    """Eq. (19) in cvxpy with DPP parameters and the OSQP backend.

    Row for row the same constraints as :class:`CbfQp` (see its module
    docstring), including the per-vehicle rows when ``vehicle_radius > 0``.

    Args:
        params: QP parameters.
        solver_options: Passed to ``problem.solve``; defaults: eps_abs =
            eps_rel = CVXPY_EPS, no OSQP polish, and OSQP's own default
            iteration cap (4000): CbfQp stops ADMM
            earlier because it certifies inexact iterates with an active-set
            step, which a plain cvxpy user does not have.
    """

    def __init__(self, params: QpParams, solver_options: dict[str, Any] | None = None) -> None:
        import cvxpy as cp
        import osqp

        self._cp = cp
        self.params = params
        polish_key = "polish" if int(osqp.__version__.split(".")[0]) < 1 else "polishing"
        self.solver_options: dict[str, Any] = {
            "eps_abs": CVXPY_EPS, "eps_rel": CVXPY_EPS,
            "max_iter": CVXPY_MAX_ITER, polish_key: False,
        }
        self.solver_options.update(solver_options or {})
        self._centers = np.array(params.obstacle_centers, dtype=float).reshape(-1, 2)
        self._radii = np.array(params.obstacle_radii, dtype=float)
        self._target = np.array(params.target, dtype=float)
        m_obs = params.num_obstacles
        self._vehicle_rows = params.vehicle_radius > 0 and m_obs > 0

        u = cp.Variable((4, 2), name="u")
        zeta = cp.Variable(2, name="zeta")
        self.u, self.zeta = u, zeta
        self.e_hat = cp.Parameter((4, 2), name="e_hat")
        self.edge_rhs = cp.Parameter(4, name="edge_rhs")
        self.g13 = cp.Parameter(2, name="g13")
        self.shape_ub = cp.Parameter(name="shape_ub")
        self.p_cT = cp.Parameter(2, name="p_cT")
        self.clf1_ub = cp.Parameter(name="clf1_ub")
        self.v1c = cp.Parameter(2, name="v1c")
        self.clf2_ub = cp.Parameter(name="clf2_ub")
        self.obs_g = [cp.Parameter((4, 2), name=f"obs_g{m}") for m in range(m_obs)]
        self.obs_ub = cp.Parameter(m_obs, name="obs_ub") if m_obs else None
        n_veh = 4 * m_obs if self._vehicle_rows else 0
        self.veh_n = cp.Parameter((n_veh, 2), name="veh_n") if n_veh else None
        self.veh_ub = cp.Parameter(n_veh, name="veh_ub") if n_veh else None

        u_sum = cp.sum(u, axis=0)
        cons = [self.e_hat[r] @ (u[i] - u[j]) == self.edge_rhs[r]
                for r, (i, j) in enumerate(EDGES.tolist())]
        cons.append(self.g13 @ (u[0] - u[2]) <= self.shape_ub)
        cons.append(self.p_cT @ u_sum - zeta[0] <= self.clf1_ub)
        cons.append(self.v1c @ (u[0] - u_sum / 4) - zeta[1] <= self.clf2_ub)
        cons += [cp.sum(cp.multiply(g, u)) <= self.obs_ub[m] for m, g in enumerate(self.obs_g)]
        if n_veh:
            cons += [self.veh_n[4 * m + k] @ u[k] <= self.veh_ub[4 * m + k]
                     for m in range(m_obs) for k in range(4)]
        cons += [u <= params.u_max, u >= -params.u_max]
        objective = (0.5 * cp.sum_squares(u) + params.w1 * cp.square(zeta[0])
                     + params.w2 * cp.square(zeta[1]))
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        if not self.problem.is_dpp():
            raise RuntimeError("the cvxpy formulation must be DPP")

    def set_state(self, p: np.ndarray) -> None:
        """Set every parameter from positions p (4, 2) [m], in numpy."""
        prm = self.params
        e = p[EDGES[:, 0]] - p[EDGES[:, 1]]
        length = np.linalg.norm(e, axis=1)
        self.e_hat.value = e / length[:, None]
        rhs = -prm.edge_stabilization * (length - prm.edge_length)
        rhs[np.abs(rhs) < EDGE_RHS_FLUSH] = 0.0
        self.edge_rhs.value = rhs

        p13 = p[0] - p[2]
        d13 = float(np.linalg.norm(p13))
        h_s = shape_barrier(d13, prm.delta_min, prm.delta_max)
        self.g13.value = -(prm.delta_min + prm.delta_max - 2.0 * d13) * p13 / d13
        self.shape_ub.value = prm.eta * h_s**3

        p_c = p.mean(axis=0)
        p_cT = p_c - self._target
        self.p_cT.value = p_cT
        self.clf1_ub.value = -prm.beta_T * float(p_cT @ p_cT)
        p1c = p[0] - p_c
        r1c = float(np.linalg.norm(p1c))
        err = r1c - prm.standoff_radius
        self.v1c.value = err * p1c / r1c
        self.clf2_ub.value = -prm.beta_c * err**2

        if self.obs_g:
            lp = lambda_points(p, self._centers)
            n = (lp.points - self._centers) / lp.distances[:, None]
            for m, g in enumerate(self.obs_g):
                g.value = -lp.weights[m][:, None] * n[m][None, :]
            self.obs_ub.value = prm.gamma * (lp.distances - self._radii) ** 3
        if self.veh_n is not None:
            rel = p[None, :, :] - self._centers[:, None, :]  # (M, 4, 2)
            dist = np.linalg.norm(rel, axis=2)
            self.veh_n.value = (-rel / dist[..., None]).reshape(-1, 2)
            clear = (self._radii + prm.vehicle_radius)[:, None]
            self.veh_ub.value = (prm.gamma * (dist - clear) ** 3).reshape(-1)

    def solve(self) -> CvxpySolution:
        """Solve at the last :meth:`set_state` (warm-started, OSQP)."""
        cp = self._cp
        self.problem.solve(solver=cp.OSQP, warm_start=True, **self.solver_options)
        u = self.u.value
        if u is None:
            return CvxpySolution(np.full((4, 2), np.nan), np.full(2, np.nan), np.nan,
                                 str(self.problem.status))
        return CvxpySolution(np.array(u), np.array(self.zeta.value),
                             float(self.problem.value), str(self.problem.status))


def objective(params: QpParams, u: np.ndarray, slack: np.ndarray) -> float:
    """1/2 |u|^2 + w1 zeta_1^2 + w2 zeta_2^2, the cost of eq. (19) with Q = I_8."""
    return float(0.5 * np.sum(u * u) + params.w1 * slack[0] ** 2 + params.w2 * slack[1] ** 2)


def violation(qp: CbfQp, p: np.ndarray, u: np.ndarray, slack: np.ndarray) -> float:
    """Largest violation of the rows of eq. (19) at p by (u, slack) [row units]; nan -> inf."""
    rows = qp.constraint_rows(p)
    ax = rows.A @ np.r_[np.ravel(u), slack]
    worst = max(float(np.max(rows.lower - ax)), float(np.max(ax - rows.upper)))
    return worst if np.isfinite(worst) else float("inf")


def _time_cbf_qp(params: QpParams, states: np.ndarray, solver: str = "daqp"
                 ) -> tuple[np.ndarray, list[float], np.ndarray, np.ndarray]:
    """Per-state wall time of CbfQp.solve [us] (after one untimed set-up solve),
    costs, inputs u (T, 4, 2) [m/s] and fallback flags (T,)."""
    qp = CbfQp(params, solver=solver)
    qp.solve(states[0])
    times, costs, inputs = np.empty(len(states)), [], np.empty((len(states), 4, 2))
    fallback = np.zeros(len(states), dtype=bool)
    for k, p in enumerate(states):
        start = time.perf_counter_ns()
        result = qp.solve(p)
        times[k] = (time.perf_counter_ns() - start) * 1e-3
        costs.append(objective(params, result.u, result.slack))
        inputs[k], fallback[k] = result.u, result.fallback
    return times, costs, inputs, fallback


def bench_qp(states: np.ndarray, scenario: Scenario, cvxpy_stride: int = CVXPY_STRIDE,
             with_safety: bool = False) -> dict[str, Any]:
    """Median time of one control step, CbfQp vs cvxpy, on the same states.

    Each side first solves ``states[0]`` untimed (OSQP set-up, cvxpy's
    one-off canonicalization), then solves the states in order, warm-started;
    QP_ROUNDS rounds of such passes, the sides alternating, each pass from a
    fresh solver; each side's least median is reported (:data:`QP_ROUNDS`).
    The garbage collector is off while timing.

    Args:
        states: Positions, (T, 4, 2) [m], e.g. ``run_kinematic(...).p``.
        scenario: Supplies the QP parameters (``mjsim.guidance.qp_params``).
        cvxpy_stride: cvxpy solves ``states[::cvxpy_stride]``.
        with_safety: Build the QP with the [safety] margins and vehicle rows.

    Returns:
        JSON-ready dict: ``control_step_median_us`` (CbfQp with DAQP, every
        state), ``control_step_median_us_osqp`` (CbfQp with OSQP alone,
        ``solver="osqp"``), ``daqp_speedup_vs_osqp``, the fallbacks of
        each, the largest |u| and relative objective differences between
        the two on the states both solved,
        ``cvxpy_step_median_us`` (parameter assembly + ``problem.solve``),
        ``speedup_vs_cvxpy`` (their ratio), the state counts each used,
        ``control_step_median_us_cvxpy_states`` and ``speedup_same_states``
        (CbfQp re-timed on exactly cvxpy's states, with the same gaps between
        warm starts), the largest relative objective difference between the
        two (over all of cvxpy's states, and over those it solved to
        "optimal"), how many cvxpy solves were not "optimal" and how many violate a
        row of eq. (19) by more than FEASIBILITY_TOL.
    """
    states = np.asarray(states, dtype=float)
    params = qp_params(scenario, with_safety)
    subset = states[::cvxpy_stride]
    gc_was_enabled = gc.isenabled()
    gc.disable()
    # cvxpy warns on every inexact solve; those are counted in cvxpy_not_optimal.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        try:
            osqp_times, osqp_cost, osqp_u, osqp_fallback = _time_cbf_qp(params, states,
                                                                        solver="osqp")
            rows = CbfQp(params)  # only to check cvxpy's answers, outside the timed region
            rounds, subset_rounds, theirs_rounds = [], [], []
            for round_ in range(QP_ROUNDS):
                rounds.append(_time_cbf_qp(params, states))
                subset_rounds.append(_time_cbf_qp(params, subset))
                cvx = CvxpyQp(params)
                cvx.set_state(subset[0])
                cvx.solve()
                theirs = np.empty(len(subset))
                check = round_ == 0  # the answers are checked once, outside the timed region
                rel_diff, optimal = [], []
                not_optimal = infeasible = 0
                for k, p in enumerate(subset):
                    start = time.perf_counter_ns()
                    cvx.set_state(p)
                    solution = cvx.solve()
                    theirs[k] = (time.perf_counter_ns() - start) * 1e-3
                    if not check:
                        continue
                    not_optimal += solution.status != "optimal"
                    optimal.append(solution.status == "optimal")
                    infeasible += not violation(rows, p, solution.u,
                                                solution.slack) <= FEASIBILITY_TOL
                    ref = subset_rounds[0][1][k]
                    rel_diff.append(abs(solution.objective - ref) / max(abs(ref), 1e-12))
                if check:
                    checked = (rel_diff, optimal, not_optimal, infeasible)
                theirs_rounds.append(float(np.median(theirs)))
            _, ours_cost, ours_u, ours_fallback = rounds[0]
            if any(not np.array_equal(r[2], ours_u) for r in rounds[1:]):
                raise RuntimeError("CbfQp is not deterministic: the timed passes differ")
            ours_rounds = [float(np.median(r[0])) for r in rounds]
            ours_subset_rounds = [float(np.median(r[0])) for r in subset_rounds]
            rel_diff, optimal, not_optimal, infeasible = checked
        finally:
            if gc_was_enabled:
                gc.enable()
    ours_med = min(ours_rounds)
    ours_subset_med = min(ours_subset_rounds)
    theirs_med = min(theirs_rounds)
    osqp_med = float(np.median(osqp_times))
    both = ~(ours_fallback | osqp_fallback)  # states both solved (OSQP alone fails on some)
    rel_cost = (np.abs(np.subtract(ours_cost, osqp_cost))
                / np.maximum(np.abs(ours_cost), 1e-12))[both]
    return {
        "control_step_median_us": ours_med,
        "control_step_median_us_rounds": ours_rounds,
        "cvxpy_step_median_us": theirs_med,
        "cvxpy_step_median_us_rounds": theirs_rounds,
        "qp_rounds": QP_ROUNDS,
        "speedup_vs_cvxpy": theirs_med / ours_med,
        "states_cbf_qp": len(states),
        "states_cvxpy": len(subset),
        "cvxpy_stride": int(cvxpy_stride),
        "control_step_median_us_cvxpy_states": ours_subset_med,
        "speedup_same_states": theirs_med / ours_subset_med,
        "objective_max_rel_diff": float(np.nanmax(rel_diff)),
        "objective_max_rel_diff_optimal": float(np.max(np.asarray(rel_diff)[optimal],
                                                       initial=0.0)),
        "cvxpy_not_optimal": int(not_optimal),
        "cvxpy_infeasible": int(infeasible),
        "with_safety": bool(with_safety),
        "control_step_median_us_osqp": osqp_med,
        "daqp_speedup_vs_osqp": osqp_med / ours_med,
        "qp_fallbacks_daqp": int(ours_fallback.sum()),
        "qp_fallbacks_osqp_alone": int(osqp_fallback.sum()),
        "daqp_vs_osqp_max_abs_u_diff": float(np.max(np.abs(ours_u - osqp_u)[both],
                                                    initial=0.0)),
        "daqp_vs_osqp_max_rel_objective_diff": float(np.max(rel_cost, initial=0.0)),
    }


def main(argv: list[str] | None = None) -> int:
    """Benchmark on the states of a kinematic run of the scenario (paper by default)."""
    from mjsim.kinematic import run_kinematic
    from mjsim.scenario import load_scenario

    argv = sys.argv[1:] if argv is None else argv
    scenario = load_scenario(argv[0] if argv else None)
    log = run_kinematic(scenario)
    print(json.dumps(bench_qp(log.p, scenario), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
