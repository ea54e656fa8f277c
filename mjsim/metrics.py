"""RunLog -> metrics.json: one implementation for kinematic and physics runs.

Every key is in SI units; the names are the public contract (see README).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controllers.convex import point_distances, ring_distances
from controllers.geometry import EDGES, signed_distances
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario

CONVERGENCE_TOL_M = 0.1
"""Final centroid and standoff errors below this count as converged [m]."""


def obstacle_clearances(p: np.ndarray, scenario: Scenario) -> np.ndarray:
    """Payload-obstacle clearance per obstacle, discs then box and polygon
    obstacles (``scenario.obstacles + scenario.polygon_obstacles``): the
    signed distance between the payload polygon and the obstacle (a disc:
    signed distance to the centre minus the radius), (T, M) [m]."""
    columns = []
    if scenario.obstacles:
        columns.append(signed_distances(p, scenario.obstacle_centers)
                       - scenario.obstacle_radii[None, :])
    columns += [ring_distances(p, o.convex)[:, None] for o in scenario.polygon_obstacles]
    return np.concatenate(columns, axis=1) if columns else np.zeros((p.shape[0], 0))


def intersample_clearances(log: RunLog, scenario: Scenario) -> np.ndarray:
    """Smallest payload clearance per obstacle between samples, (M,) [m],
    in :func:`obstacle_clearances`' order.

    Kinematic runs: exact on the zero-order-hold segments p_k + t u_k,
    t in [0, T] (:func:`controllers.sampled_data.swept_clearance` for discs,
    :func:`~controllers.sampled_data.swept_polygon_clearance` for box and
    polygon obstacles); only the periods that could reach below the smallest
    sampled clearance are computed (no point moves farther than
    T max_k |u_k| in a period). Physics runs: the minimum over every physics
    step (``extra["step_clearance"]``, the polygon of the hardpoints at each
    MuJoCo step).
    """
    m_disc = len(scenario.obstacles)
    if not m_disc + len(scenario.polygon_obstacles):
        return np.zeros(0)
    if "step_clearance" in log.extra:
        return log.extra["step_clearance"].min(axis=0)
    from controllers.sampled_data import swept_clearance, swept_polygon_clearance

    period = 1.0 / scenario.guidance.control_rate
    sample = obstacle_clearances(log.p, scenario)  # (T, M)
    best = sample.min(axis=0)
    reach = period * np.sqrt((log.u[:-1] ** 2).sum(axis=2)).max(axis=1)  # (T - 1,)
    close = (sample[:-1] - reach[:, None]) < best[None]  # (T - 1, M)
    steps = np.flatnonzero(close[:, :m_disc].any(axis=1))
    if steps.size:
        swept = swept_clearance(log.p[steps], log.u[steps], period, scenario.obstacle_centers,
                                scenario.obstacle_radii)
        best[:m_disc] = np.minimum(best[:m_disc], swept.min(axis=0))
    for m, polygon in enumerate(scenario.polygon_obstacles, start=m_disc):
        steps = np.flatnonzero(close[:, m])
        if steps.size:
            swept = swept_polygon_clearance(log.p[steps], log.u[steps], period, polygon.convex)
            best[m] = min(best[m], float(swept.min()))
    return best


def detect_deadlock(t: np.ndarray, p: np.ndarray, short: np.ndarray,
                    hold_time: float, speed_tol: float) -> float | None:
    """First time the formation has been at rest short of the target for ``hold_time``.

    "At rest" is judged on net displacement, not instantaneous speed: the QP
    output can chatter at the control rate (see README) while the formation
    goes nowhere. At sample k the formation is at rest when every UAV is
    within ``speed_tol * hold_time`` of where it was ``hold_time`` earlier.

    Args:
        t: (T,) [s]. p: positions (T, 4, 2) [m].
        short: whether the formation is short of the standoff circle per
            sample (centroid farther than R from the target), (T,).
        speed_tol: mean speed below which a UAV counts as at rest [m/s].
    Returns:
        The detection time [s], or None.
    """
    lag = int(np.searchsorted(t, t[0] + hold_time))
    if lag <= 0 or lag >= t.size:
        return None
    moved = np.linalg.norm(p[lag:] - p[:-lag], axis=2).max(axis=1)  # (T - lag,)
    stuck = (moved < speed_tol * hold_time) & short[lag:] & short[:-lag]
    hits = np.flatnonzero(stuck)
    return float(t[lag + hits[0]]) if hits.size else None


def standoff_state(p: np.ndarray, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Centroid-target distance (T,) and largest | |p_k - p_T| - R | (T,) [m]."""
    target = np.array(scenario.target.position)
    centroid_err = np.linalg.norm(p.mean(axis=1) - target, axis=1)
    standoff_err = np.abs(np.linalg.norm(p - target, axis=2)
                          - scenario.target.standoff_radius).max(axis=1)
    return centroid_err, standoff_err


def compute_metrics(log: RunLog, scenario: Scenario) -> dict[str, Any]:
    """The metrics.json payload for one run (kinematic or physics).

    ``arrival_time_s`` [s] is the first sample time from which both the
    centroid and the standoff error stay below :data:`CONVERGENCE_TOL_M` to
    the end of the run (the last entry into the converged set); None when the
    run ends unconverged, so it is set exactly when ``converged`` is true.
    """
    p = log.p
    d = scenario.edge_length
    g = scenario.guidance
    target = np.array(scenario.target.position)
    xy_edges = np.linalg.norm(p[:, EDGES[:, 0]] - p[:, EDGES[:, 1]], axis=2)
    diag13 = np.linalg.norm(p[:, 0] - p[:, 2], axis=1)
    diag24 = np.linalg.norm(p[:, 1] - p[:, 3], axis=1)
    clearance = obstacle_clearances(p, scenario)
    centroid_err, standoff_err = standoff_state(p, scenario)
    converged = (centroid_err < CONVERGENCE_TOL_M) & (standoff_err < CONVERGENCE_TOL_M)
    outside = np.flatnonzero(~converged)  # samples not (yet, or no longer) converged
    arrival_index = (outside[-1] + 1 if outside.size else 0) if converged[-1] else None

    short = centroid_err > scenario.target.standoff_radius
    deadlock_at = detect_deadlock(log.t, p, short, scenario.sim.deadlock_time,
                                  scenario.sim.deadlock_speed)

    if "hardpoints" in log.extra:  # physics: boom anchors in 3-D (T, 4, 3)
        h = log.extra["hardpoints"]
        edge_drift = np.abs(np.linalg.norm(h[:, EDGES[:, 0]] - h[:, EDGES[:, 1]], axis=2) - d)
    else:
        edge_drift = np.abs(xy_edges - d)

    detections = np.asarray(log.extra.get("escape_detections_s", np.zeros(0)), dtype=float)
    unreachable = bool(int(log.extra.get("escape_unreachable", 0)))
    gave_up = float(log.extra.get("escape_gave_up_s", np.nan))
    equilibrium_at_end = final_equilibrium(detections, float(log.t[-1]),
                                           scenario.escape.stall_window)
    deadlock, deadlock_time = deadlock_verdict(deadlock_at, equilibrium_at_end, unreachable,
                                               bool(converged[-1]))

    final = p[-1]
    metrics: dict[str, Any] = {
        "mode": log.mode,
        # Logs written before the sampled-data guidance existed ran eq. (19) as printed.
        "guidance": str(log.extra.get("guidance", "paper-exact")),
        "scenario": scenario.name,
        "duration_s": float(log.t[-1]),
        "wall_time_s": float(log.wall_time_s),
        "edge_length_drift_max_m": float(edge_drift.max()),
        "edge_length_drift_rms_m": float(np.sqrt(np.mean(edge_drift ** 2))),
        "edge_length_drift_xy_max_m": float(np.abs(xy_edges - d).max()),
        "diag13_min_m": float(diag13.min()),
        "diag13_max_m": float(diag13.max()),
        "diag24_min_m": float(diag24.min()),
        "diag24_max_m": float(diag24.max()),
        "obstacle_clearance_min_m": [float(v) for v in clearance.min(axis=0)],
        "intersample_clearance_min_m": [float(v) for v in intersample_clearances(log, scenario)],
        "control_inf_norm_max_mps": float(np.abs(log.u).max()),
        "final_centroid_m": [float(v) for v in final.mean(axis=0)],
        "final_target_distance_m": [float(v) for v in np.linalg.norm(final - target, axis=1)],
        "final_centroid_error_m": float(centroid_err[-1]),
        "final_standoff_error_m": float(standoff_err[-1]),
        "qp_failures": log.qp_failures,
        "deadlock": deadlock,
        "deadlock_time_s": deadlock_time,
        "deadlock_at_rest_s": deadlock_at,
        "escape": str(log.extra.get("escape", "off")),
        "equilibria_detected_s": [float(v) for v in detections],
        "equilibrium_at_end_s": equilibrium_at_end,
        "unreachable": unreachable,
        "escape_gave_up_s": None if not np.isfinite(gave_up) else float(gave_up),
        "escape_backout_m": [float(v) for v in np.asarray(
            log.extra.get("escape_backout_m", np.zeros(0)), dtype=float)],
        "shape_in_bounds": bool(diag13.min() >= g.delta_min and diag13.max() <= g.delta_max),
        "converged": bool(converged[-1]),
        "arrival_time_s": None if arrival_index is None else float(log.t[arrival_index]),
    }
    if "zoh_scale" in log.extra:
        metrics["zoh_scaled_steps"] = int((log.extra["zoh_scale"] < 1.0).sum())
        metrics["qp_relaxed_steps"] = int(log.extra["qp_relaxed"].sum())
    if "edge_projection_m" in log.extra:
        metrics["edge_projection_max_m"] = float(log.extra["edge_projection_m"].max())
    if log.mode == "physics":
        metrics.update(physics_metrics(log, scenario))
    return metrics


def physics_metrics(log: RunLog, scenario: Scenario) -> dict[str, Any]:
    """Keys only a physics run has (see README, "Metrics")."""
    extra = log.extra
    tracking = extra["velocity"][..., :2] - extra["v_cmd"]  # (T, 4, 2)
    altitude = extra["hardpoints"][..., 2] - float(extra["altitude_ref_m"])
    hard_xy = extra["hardpoints"][..., :2]
    vehicle_clearance = [
        (np.linalg.norm(hard_xy[:, :, None, :] - scenario.obstacle_centers[None, None], axis=3)
         - scenario.obstacle_radii[None, None, :]).min(axis=(0, 1))]
    vehicle_clearance += [np.atleast_1d(point_distances(hard_xy, o.convex).min())
                          for o in scenario.polygon_obstacles]
    vehicle_clearance = np.concatenate(vehicle_clearance)  # discs then polygons
    return {
        "collisions": int(extra["collisions"]),
        "tracking_error_rms_mps": float(np.sqrt(np.mean(np.sum(tracking ** 2, axis=2)))),
        "rotor_saturation_fraction": float(extra["rotor_saturation_fraction"]),
        "altitude_error_max_m": float(np.abs(altitude).max()),
        "payload_mass_kg": float(extra["payload_mass_kg"]),
        "compensation": str(extra["compensation"]),
        "hardpoint_clearance_min_m": [float(v) for v in vehicle_clearance],
        "unstable": bool(int(extra["unstable"])),
        "safety_margins": bool(int(extra["with_safety"])),
        "guidance_input": str(extra["guidance_input"]),
        # Logs written before the compiled kernel existed were all flown by numpy.
        "flight_kernel": str(extra.get("flight_kernel", "numpy")),
        "reference_deviation_max_m": float(
            np.linalg.norm(log.p - extra["reference"], axis=2).max()),
    }


ALTITUDE_LOSS_M = 0.25
"""A physics run whose hardpoints left their altitude by more than this did
not carry the payload (it sank or fell); it is not safe [m]."""


def min_clearance(metrics: dict[str, Any]) -> float:
    """Smallest payload-obstacle clearance of a run [m]: over the obstacles
    and, when the run has it, over ``intersample_clearance_min_m`` (between
    samples); +inf without obstacles."""
    values = list(metrics.get("obstacle_clearance_min_m") or [])
    values += list(metrics.get("intersample_clearance_min_m") or [])
    return min(values) if values else math.inf


def is_safe(metrics: dict[str, Any]) -> bool:
    """The one definition of a safe run, for exit codes, sweeps and campaigns.

    Safe: the run stayed stable (an unstable run stopped early, so its
    clearances prove nothing), had no contact onset between a vehicle or
    boom and an obstacle, every payload clearance is > 0 at the samples and
    between them (:func:`min_clearance`), and every hardpoint stayed within
    :data:`ALTITUDE_LOSS_M` of its altitude (a formation that sank to the
    floor touched no obstacle but did not fly).
    """
    return (not metrics.get("unstable", False)
            and metrics.get("collisions", 0) == 0
            and min_clearance(metrics) > 0
            and metrics.get("altitude_error_max_m", 0.0) <= ALTITUDE_LOSS_M)


def final_equilibrium(detections: np.ndarray, end: float, window: float) -> float | None:
    """Start of the chain of equilibrium detections that lasts to the end of a run [s].

    The escape layer (:mod:`controllers.escape`) re-arms its detector after
    each detection, so a formation held to the end is detected again every
    ``window`` [s]. A chain is a run of detections less than 1.5 windows
    apart; it lasts to the end when its last detection is within 1.5 windows
    of ``end`` [s]. None when there is no such chain.
    """
    times = np.sort(np.asarray(detections, dtype=float))
    if times.size == 0 or end - times[-1] > 1.5 * window:
        return None
    start = times.size - 1
    while start > 0 and times[start] - times[start - 1] < 1.5 * window:
        start -= 1
    return float(times[start])


def deadlock_verdict(rest_time: float | None, equilibrium_time: float | None,
                     unreachable: bool, converged: bool) -> tuple[bool, float | None]:
    """(deadlock, deadlock_time_s) of a run.

    A run that did not converge is deadlocked when the target was proven
    unreachable (time 0: known before the first step), or when a KKT-detected
    equilibrium lasted to the end (the chain's first detection), or, as a
    fallback, when the rest-based :func:`detect_deadlock` fired (its time);
    the earliest of these times is reported.
    """
    if converged:
        return False, None
    if unreachable:
        return True, 0.0
    times = [t for t in (equilibrium_time, rest_time) if t is not None]
    return (True, min(times)) if times else (False, None)


OUTCOMES = ("arrived", "deadlock", "not_arrived", "unsafe", "unstable")
"""Verdicts of one run, worst first in :func:`outcome`'s order of checks."""


def outcome(metrics: dict[str, Any]) -> str:
    """The run's verdict, one of :data:`OUTCOMES`: ``unstable`` (MuJoCo blew
    up), else ``unsafe`` (not :func:`is_safe`; also when it deadlocked),
    else ``deadlock`` (Section V's local equilibrium), else ``arrived``
    (converged) or ``not_arrived`` (still on its way when the run ended)."""
    if metrics.get("unstable", False):
        return "unstable"
    if not is_safe(metrics):
        return "unsafe"
    if metrics["deadlock"]:
        return "deadlock"
    return "arrived" if metrics["converged"] else "not_arrived"


def summary_lines(metrics: dict[str, Any]) -> list[str]:
    """A short human-readable summary for stdout."""
    clear = ", ".join(f"{c:+.3f}" for c in metrics["obstacle_clearance_min_m"]) or "none"
    lines = [
        (f"{metrics['mode']} run '{metrics['scenario']}': {metrics['duration_s']:.1f} s "
         f"simulated in {metrics['wall_time_s']:.2f} s"),
        f"  obstacle clearance min [m]: {clear}",
        (f"  diag13 [m]: {metrics['diag13_min_m']:.3f} .. {metrics['diag13_max_m']:.3f}; "
         f"edge drift max: {metrics['edge_length_drift_max_m']:.2e} m"),
        (f"  |u|_inf max: {metrics['control_inf_norm_max_mps']:.6f} m/s; "
         f"QP failures: {metrics['qp_failures']}"),
        (f"  final centroid error: {metrics['final_centroid_error_m']:.3f} m; "
         f"standoff error: {metrics['final_standoff_error_m']:.3f} m"),
    ]
    if "collisions" in metrics:
        lines.append(
            f"  collisions: {metrics['collisions']}; tracking error rms: "
            f"{metrics['tracking_error_rms_mps']:.3f} m/s; deviation from kinematic: "
            f"{metrics['deviation_from_kinematic_max_m']:.3f} m; rotor saturation: "
            f"{100 * metrics['rotor_saturation_fraction']:.2f} %")
    detected = metrics.get("equilibria_detected_s", [])
    if detected:
        lines.append(f"  equilibria detected (KKT): {len(detected)}, first at t = "
                     f"{detected[0]:.1f} s; escape: {metrics.get('escape', 'off')}")
    if metrics.get("unreachable"):
        lines.append("  UNREACHABLE: no admissible ring can reach the target "
                     "(proven by the route planner before the first step)")
    if metrics["deadlock"]:
        if metrics.get("unreachable"):
            why = "target unreachable"
        elif metrics.get("equilibrium_at_end_s") is not None:
            why = "held at a KKT equilibrium of the QP to the end"
        else:
            why = "formation at rest short of the standoff circle"
        lines.append(f"  DEADLOCK: {why} (detected at t = {metrics['deadlock_time_s']:.1f} s)")
    return lines
