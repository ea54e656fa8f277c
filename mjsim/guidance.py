"""Scenario -> controller parameters: the one place that decides what the QP sees."""

from __future__ import annotations

import numpy as np

from controllers.cbf_qp import QpParams
from controllers.escape import EscapeGuidance, EscapeParams, PlainGuidance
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


def escape_params(scenario: Scenario, paper_exact: bool = False) -> EscapeParams | None:
    """Settings of the escape layer for ``scenario``; None (the plain QP) with
    ``escape.mode = "off"`` or for eq. (19) as printed."""
    e = scenario.escape
    if paper_exact or e.mode == "off":
        return None
    return EscapeParams(stall_window=e.stall_window, stall_speed=e.stall_speed,
                        lookahead=e.lookahead, resolution=e.resolution,
                        detour_weight=e.detour_weight, max_replans=int(e.max_replans),
                        max_backout=e.max_backout)


def escape_extra(guide: EscapeGuidance | PlainGuidance, enabled: bool) -> tuple[dict[str, np.ndarray], list[str]]:
    """The escape layer's record for a run log: ``extra`` entries and event lines.

    ``escape_detections_s``: time of each detected equilibrium [s];
    ``escape_backout_m``: per detection, the length of flown path its route
    retraces first [m] (0: none);
    ``escape_unreachable``: 1 when the target was proven unreachable;
    ``escape_gave_up_s``: when the layer stopped escaping [s], NaN if never;
    ``escape``: "route" or "off". The per-step CLF target is logged by the
    runner as ``clf_target``."""
    state = guide.state
    extra = {
        "escape": np.array("route" if enabled else "off"),
        "escape_detections_s": np.array([d.time for d in state.detections], dtype=float),
        "escape_backout_m": np.array([d.backout for d in state.detections], dtype=float),
        "escape_unreachable": np.array(int(state.unreachable)),
        "escape_gave_up_s": np.array(np.nan if state.gave_up_time is None
                                     else state.gave_up_time),
    }
    events = []
    if state.unreachable:
        events.append("t=0.000 s: target unreachable: no centroid path keeps the least "
                      f"inradius of an admissible ring ({guide.hard_clearance:.3f} m) "
                      "from every obstacle")
    for detection in state.detections:
        events.append(detection.describe())
        route = detection.route
        if route is not None:
            events.append(f"  escape route: {len(route.points) - 1} segments, "
                          f"{route.length:.2f} m, clearance >= {route.clearance:.3f} m"
                          + (f", first retracing {detection.backout:.2f} m of the flown path"
                             if detection.backout > 0.0 else ""))
    if enabled and state.gave_up_time is not None and not state.unreachable:
        events.append(f"t={state.gave_up_time:.3f} s: escape gave up (no route left "
                      "or the replans used up)")
    return extra, events
