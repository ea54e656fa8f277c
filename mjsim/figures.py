"""The paper's Figs. 4-6 (and the physics comparisons) from a RunLog."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from controllers.geometry import EDGES
from mjsim.closest import polygon_closest_points
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario

UAV_COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd")
SNAPSHOT_TIMES = (0.0, 5.0, 100.0)
DPI = 110


def _sample(log: RunLog, time_s: float) -> int:
    return int(np.argmin(np.abs(log.t - min(time_s, log.t[-1]))))


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _draw_world(ax: plt.Axes, scenario: Scenario) -> None:
    for m, obstacle in enumerate(scenario.obstacles):
        ax.add_patch(plt.Circle(obstacle.center, obstacle.radius, color="0.55", alpha=0.6))
        ax.annotate(f"O{m + 1}", obstacle.center, ha="center", va="center", fontsize=8)
    for m, polygon in enumerate(scenario.polygon_obstacles, start=len(scenario.obstacles)):
        ax.add_patch(plt.Polygon(polygon.vertices, closed=True, color="0.55", alpha=0.6))
        ax.annotate(f"O{m + 1}", np.mean(polygon.vertices, axis=0), ha="center", va="center",
                    fontsize=8)
    target = scenario.target
    ax.add_patch(plt.Circle(target.position, target.standoff_radius, fill=False, ls="--",
                            color="k", lw=1.0, label="standoff circle S"))
    ax.plot(*target.position, "k*", ms=10, label="target T")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)


def fig4_trajectories(log: RunLog, scenario: Scenario, path: Path,
                      title: str = "Fig. 4: trajectories") -> Path:
    """Paths, obstacles, standoff circle; payload and lambda*-points at 0, 5, 100 s
    (for box and polygon obstacles with a line to the obstacle's nearest point)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    _draw_world(ax, scenario)
    for k in range(4):
        ax.plot(log.p[:, k, 0], log.p[:, k, 1], color=UAV_COLORS[k], lw=1.2, label=f"UAV {k + 1}")
    for n, time_s in enumerate(SNAPSHOT_TIMES):
        i = _sample(log, time_s)
        ring = log.p[i, list(EDGES[:, 0]) + [0]]
        ax.plot(ring[:, 0], ring[:, 1], color="k", lw=1.6, alpha=0.85)
        ax.plot(log.p[i, :, 0], log.p[i, :, 1], "ko", ms=3)
        if log.lambda_point.shape[1]:
            ax.plot(log.lambda_point[i, :, 0], log.lambda_point[i, :, 1], "x", color="C1", ms=7,
                    mew=2, label="lambda*-points" if n == 0 else None)
        if scenario.polygon_obstacles:
            lam, surface, _ = polygon_closest_points(log.p[i], scenario)
            for a, b in zip(lam, surface):
                ax.plot([a[0], b[0]], [a[1], b[1]], color="C1", lw=0.7, ls=":", alpha=0.7)
            ax.plot(lam[:, 0], lam[:, 1], "x", color="C1", ms=7, mew=2,
                    label="lambda*-points" if n == 0 and not log.lambda_point.shape[1] else None)
        ax.annotate(f"t={log.t[i]:.0f} s", ring[0], textcoords="offset points", xytext=(-8, 6),
                    fontsize=8)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    return _save(fig, path)


def fig5_distances(log: RunLog, scenario: Scenario, path: Path) -> Path:
    """(a) UAV-target distances and edge lengths, (b) payload-obstacle distances."""
    fig, (ax_a, ax_b) = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True)
    target = np.array(scenario.target.position)
    for k in range(4):
        ax_a.plot(log.t, np.linalg.norm(log.p[:, k] - target, axis=1), color=UAV_COLORS[k],
                  label=f"|p_{k + 1} - p_T|")
    edges = np.linalg.norm(log.p[:, EDGES[:, 0]] - log.p[:, EDGES[:, 1]], axis=2)
    for r, (i, j) in enumerate(EDGES):
        ax_a.plot(log.t, edges[:, r], ls="--", lw=1, label=f"|p_{i + 1}{j + 1}|")
    ax_a.axhline(scenario.target.standoff_radius, color="k", lw=0.8, ls=":", label="R")
    ax_a.set_ylabel("distance [m]")
    ax_a.set_title("Fig. 5(a): UAV-target distances and edge lengths")
    ax_a.legend(fontsize=7, ncol=4)
    for m in range(log.h_obstacle.shape[1]):
        ax_b.plot(log.t, log.h_obstacle[:, m], label=f"O{m + 1}")
    if scenario.polygon_obstacles:  # the logs carry the discs' barriers only
        _, _, h_polygons = polygon_closest_points(log.p, scenario)
        for m in range(h_polygons.shape[1]):
            ax_b.plot(log.t, h_polygons[:, m], label=f"O{log.h_obstacle.shape[1] + m + 1}")
    ax_b.axhline(0.0, color="k", lw=0.8)
    ax_b.set_ylabel("closest distance [m]")
    ax_b.set_xlabel("t [s]")
    ax_b.set_title("Fig. 5(b): payload-obstacle distance h_lambda*")
    ax_b.legend(fontsize=7)
    return _save(fig, path)


def fig6_controls(log: RunLog, scenario: Scenario, path: Path) -> Path:
    """(a) control components with +-u_max, (b) both diagonals with the delta bounds."""
    fig, (ax_a, ax_b) = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True)
    u_max = scenario.guidance.u_max
    for k in range(4):
        ax_a.plot(log.t, log.u[:, k, 0], color=UAV_COLORS[k], lw=1, label=f"u_{k + 1}^x")
        ax_a.plot(log.t, log.u[:, k, 1], color=UAV_COLORS[k], lw=1, ls="--", label=f"u_{k + 1}^y")
    for bound in (u_max, -u_max):
        ax_a.axhline(bound, color="k", lw=0.8, ls=":")
    ax_a.set_ylabel("u [m/s]")
    ax_a.set_title("Fig. 6(a): control inputs and +-u_max")
    ax_a.legend(fontsize=7, ncol=4)
    ax_b.plot(log.t, np.linalg.norm(log.p[:, 0] - log.p[:, 2], axis=1), label="|p_13|")
    ax_b.plot(log.t, np.linalg.norm(log.p[:, 1] - log.p[:, 3], axis=1), label="|p_24|")
    ax_b.axhline(scenario.guidance.delta_min, color="k", lw=0.8, ls=":", label="delta_min/max")
    ax_b.axhline(scenario.guidance.delta_max, color="k", lw=0.8, ls=":")
    ax_b.set_ylabel("diagonal [m]")
    ax_b.set_xlabel("t [s]")
    ax_b.set_title("Fig. 6(b): diagonals")
    ax_b.legend(fontsize=7)
    return _save(fig, path)


def fig_edge_drift(log: RunLog, scenario: Scenario, path: Path) -> Path:
    """3-D boom-anchor edge drift and its xy projection against time (physics)."""
    d = scenario.edge_length
    fig, ax = plt.subplots(figsize=(7, 3.6))
    hard = log.extra["hardpoints"]
    drift3 = np.linalg.norm(hard[:, EDGES[:, 0]] - hard[:, EDGES[:, 1]], axis=2) - d
    drift_xy = np.linalg.norm(log.p[:, EDGES[:, 0]] - log.p[:, EDGES[:, 1]], axis=2) - d
    for r, (i, j) in enumerate(EDGES):
        ax.plot(log.t, 1e3 * drift3[:, r], lw=1, color=f"C{r}", label=f"3-D ({i + 1},{j + 1})")
        ax.plot(log.t, 1e3 * drift_xy[:, r], lw=0.8, ls="--", color=f"C{r}",
                label=f"xy ({i + 1},{j + 1})")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|p_ij| - d [mm]")
    ax.set_title("Edge-length drift between boom anchors")
    ax.legend(fontsize=7, ncol=4)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_paths_overlay(physics: RunLog, kinematic: RunLog, scenario: Scenario,
                      path: Path) -> Path:
    """Physics hardpoint paths over the kinematic twin's paths."""
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    _draw_world(ax, scenario)
    for k in range(4):
        ax.plot(kinematic.p[:, k, 0], kinematic.p[:, k, 1], color=UAV_COLORS[k], lw=2.5,
                alpha=0.35, label=f"UAV {k + 1} kinematic" if k == 0 else None)
        ax.plot(physics.p[:, k, 0], physics.p[:, k, 1], color=UAV_COLORS[k], lw=1,
                label=f"UAV {k + 1} physics" if k == 0 else None)
    ax.set_title("Physics (thin) vs kinematic twin (wide) paths")
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def write_paper_figures(log: RunLog, scenario: Scenario, out: Path) -> list[Path]:
    """fig4/fig5/fig6 PNGs in ``out``."""
    return [
        fig4_trajectories(log, scenario, out / "fig4_trajectories.png"),
        fig5_distances(log, scenario, out / "fig5_distances.png"),
        fig6_controls(log, scenario, out / "fig6_controls.png"),
    ]
