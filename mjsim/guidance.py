"""Scenario -> controller parameters: the one place that decides what the QP sees."""

from __future__ import annotations

from controllers.cbf_qp import QpParams
from mjsim.scenario import Scenario, require_disc_obstacles


def qp_params(scenario: Scenario, with_safety: bool) -> QpParams:
    """Parameters of eq. (19) for ``scenario``.

    Args:
        with_safety: Apply the ``[safety]`` table (obstacle radii inflated by
            ``obstacle_margin``, per-vehicle barriers of radius
            ``vehicle_radius``, the linear class-K term
            ``barrier_linear_gain``). False gives eq. (19) exactly as printed.
    """
    require_disc_obstacles(scenario)  # until the QP has rows for box and polygon obstacles
    g = scenario.guidance
    margin = scenario.safety.obstacle_margin if with_safety else 0.0
    return QpParams(
        edge_length=scenario.edge_length,
        target=scenario.target.position,
        standoff_radius=scenario.target.standoff_radius,
        obstacle_centers=tuple(o.center for o in scenario.obstacles),
        obstacle_radii=tuple(o.radius + margin for o in scenario.obstacles),
        eta=g.eta,
        delta_min=g.delta_min,
        delta_max=g.delta_max,
        beta_T=g.beta_T,
        beta_c=g.beta_c,
        w1=g.w1,
        w2=g.w2,
        gamma=g.gamma,
        u_max=g.u_max,
        edge_stabilization=g.edge_stabilization,
        vehicle_radius=scenario.safety.vehicle_radius if with_safety else 0.0,
        barrier_linear_gain=scenario.safety.barrier_linear_gain if with_safety else 0.0,
    )
