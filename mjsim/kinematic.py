"""Kinematic runner: the paper's single-integrator model (1), p_dot_k = u_k.

The QP is solved at the control rate and its output held in between (zero-
order hold), which integrates exactly as p <- p + u dt. By default the QP
carries the sampled-data bounds and certificate of
controllers/sampled_data.py, so every obstacle barrier holds at and between
samples; ``paper_exact`` runs eq. (19) as printed. Holding a velocity
for dt stretches each edge by |(u_i - u_j) perpendicular|^2 dt^2 / (2 d) even
when eq. (4) holds exactly, so after every step the positions are projected
back onto the edge-length manifold (two Gauss-Newton steps, minimum-norm).
The size of that correction is logged.
"""

from __future__ import annotations

import time

import numpy as np

from controllers.cbf_qp import CbfQp
from controllers.escape import EscapeGuidance, PlainGuidance
from controllers.geometry import project_edges
from mjsim.guidance import escape_extra, escape_params, guidance_name, qp_params
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario

MAX_LOGGED_EVENTS = 5


def run_kinematic(scenario: Scenario, duration: float | None = None,
                  with_safety: bool = False, qp: CbfQp | None = None, *,
                  paper_exact: bool = False) -> RunLog:
    """Fly ``scenario`` on the kinematic model.

    Args:
        duration: Simulated time [s]; the scenario's by default.
        with_safety: Apply the scenario's [safety] margins (used for the
            physics run's kinematic twin); False keeps the printed radii.
        paper_exact: Eq. (19) exactly as printed (``mjsim kinematic
            --paper-exact``), without the sampled-data safety layer and
            without the escape layer.
        qp: A prepared controller (tests inject one); built from the
            scenario when None.
    Returns:
        The log, sampled at every control step including t = 0 and the end.
    """
    duration = scenario.sim.duration if duration is None else duration
    dt = 1.0 / scenario.guidance.control_rate
    steps = int(round(duration / dt))
    params = qp_params(scenario, with_safety, sampled_data=not paper_exact)
    qp = CbfQp(params) if qp is None else qp
    escape = escape_params(scenario, paper_exact)
    guide = PlainGuidance(qp) if paper_exact else EscapeGuidance(qp, escape, dt)
    margin = scenario.safety.obstacle_margin if with_safety else 0.0
    d = scenario.edge_length
    m_obs = len(scenario.obstacles)

    t = np.arange(steps + 1) * dt
    p_log = np.empty((steps + 1, 4, 2))
    u_log = np.empty((steps + 1, 4, 2))
    h_obs = np.empty((steps + 1, m_obs))
    h_shape = np.empty(steps + 1)
    lam = np.empty((steps + 1, m_obs, 2))
    slack = np.empty((steps + 1, 2))
    goal = np.empty((steps + 1, 2))
    fallback = np.zeros(steps + 1, dtype=bool)
    correction = np.zeros(steps + 1)
    zoh_scale = np.ones(steps + 1)
    relaxed = np.zeros(steps + 1, dtype=bool)
    events: list[str] = []

    p = scenario.formation.array
    start = time.perf_counter()
    for k in range(steps + 1):
        result = guide.solve(p, t[k])
        p_log[k], u_log[k], goal[k] = p, result.u, guide.goal
        h_obs[k] = result.h_obstacle + margin
        h_shape[k], lam[k], slack[k] = result.h_shape, result.lambda_points, result.slack
        zoh_scale[k], relaxed[k] = result.zoh_scale, result.relaxed
        if result.fallback:
            fallback[k] = True
            if len(events) < MAX_LOGGED_EVENTS:
                events.append(f"t={t[k]:.3f} s: QP {result.status}; fallback u = 0")
        if k < steps:
            p = project_edges(p + result.u * dt, d)
    wall = time.perf_counter() - start
    # The projection's correction at each step, |Pi(p + T u) - (p + T u)| over the
    # UAVs, from the log (the same floats as per step, in one pass).
    moved = p_log[:-1] + u_log[:-1] * dt
    correction[1:] = np.max(np.linalg.norm(p_log[1:] - moved, axis=2), axis=1)
    if fallback.sum() > len(events):
        events.append(f"... {int(fallback.sum())} QP fallbacks in total")
    escape_record, escape_events = escape_extra(guide, escape is not None)
    events += escape_events
    return RunLog(
        mode="kinematic", t=t, p=p_log, u=u_log, h_obstacle=h_obs, h_shape=h_shape,
        lambda_point=lam, slack=slack, qp_fallback=fallback,
        extra={"edge_projection_m": correction, "zoh_scale": zoh_scale, "qp_relaxed": relaxed,
               "guidance": np.array(guidance_name(paper_exact=paper_exact)),
               "clf_target": goal, **escape_record},
        events=events, wall_time_s=wall,
    )
