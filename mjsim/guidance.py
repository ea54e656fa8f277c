"""Scenario -> controller parameters: the one place that decides what the QP sees."""

from __future__ import annotations

from controllers.cbf_qp import QpParams
from mjsim.scenario import Scenario


def qp_params(scenario: Scenario, with_safety: bool, *, sampled_data: bool = False,
              projection_allowance: bool = True) -> QpParams:
    """Parameters of eq. (19) for ``scenario``.

    Args:
        with_safety: Apply the ``[safety]`` table (obstacle radii, and box
            and polygon obstacles, inflated by ``obstacle_margin``, per-vehicle barriers of radius
            ``vehicle_radius``, the linear class-K term
            ``barrier_linear_gain``).
        sampled_data: Add the sampled-data bounds and the input certificate
            for the zero-order hold at the control rate
            (:mod:`controllers.sampled_data`). With both False: eq. (19)
            exactly as printed.
        projection_allowance: The runner projects the ring back onto its
            edge lengths after each period (the kinematic runner does).
    """
    g = scenario.guidance
    margin = scenario.safety.obstacle_margin if with_safety else 0.0
    return QpParams(
        edge_length=scenario.edge_length,
        target=scenario.target.position,
        standoff_radius=scenario.target.standoff_radius,
        obstacle_centers=tuple(o.center for o in scenario.obstacles),
        obstacle_radii=tuple(o.radius + margin for o in scenario.obstacles),
        polygon_obstacles=tuple(o.convex.inflated(margin) for o in scenario.polygon_obstacles),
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
        sampled_data_period=1.0 / g.control_rate if sampled_data else 0.0,
        projection_allowance=projection_allowance,
    )


GUIDANCE_NAMES = ("sampled-data", "paper-exact")


def guidance_name(paper_exact: bool) -> str:
    """How a run is labelled in logs and metrics: ``paper-exact`` (eq. (19)
    as printed) or ``sampled-data`` (the default: eq. (19) plus the
    sampled-data bounds and certificate, and in physics the [safety] margins)."""
    return GUIDANCE_NAMES[1] if paper_exact else GUIDANCE_NAMES[0]
