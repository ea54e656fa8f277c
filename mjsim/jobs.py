"""Whole jobs behind the CLI: run, then write metrics, log and figures."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mjsim.figures import fig_edge_drift, fig_paths_overlay, write_paper_figures
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics, summary_lines
from mjsim.runlog import RunLog, atomic_write_bytes, atomic_write_json
from mjsim.scenario import Scenario, scenario_to_toml

if TYPE_CHECKING:
    from mjsim.physics import PhysicsOptions


def kinematic_job(scenario: Scenario, out: Path, quiet: bool = False,
                  paper_exact: bool = False) -> dict[str, Any]:
    """``mjsim kinematic``: the guidance on the single-integrator model
    (``paper_exact``: eq. (19) as printed, see :func:`mjsim.kinematic.run_kinematic`)."""
    log = run_kinematic(scenario, paper_exact=paper_exact)
    metrics = compute_metrics(log, scenario)
    write_run_inputs(out, scenario, {"mode": "kinematic"})
    log.save(out / "log.npz")
    atomic_write_json(out / "metrics.json", metrics)
    write_paper_figures(log, scenario, out)
    if not quiet:
        _print_summary(metrics, log.events, f"{out}/metrics.json, log.npz, fig4/5/6 PNGs")
    return metrics


def fly_job(scenario: Scenario, out: Path, options: PhysicsOptions,
            quiet: bool = False) -> dict[str, Any]:
    """``mjsim fly``: the physics run plus its kinematic twin for comparison
    (:func:`fly_with_twin`), with log, model, metrics and figures in ``out``."""
    log, twin, metrics = fly_with_twin(scenario, options)
    write_run_inputs(out, scenario, {"mode": "physics", "with_safety": options.with_safety,
                                     "payload_mass": options.payload_mass,
                                     "compensation": options.compensation})
    log.save(out / "log.npz")
    save_model(out / "model.mjb", scenario, float(log.extra["payload_mass_kg"]))
    atomic_write_json(out / "metrics.json", metrics)
    write_paper_figures(log, scenario, out)
    fig_edge_drift(log, scenario, out / "fig_edge_drift.png")
    fig_paths_overlay(log, twin, scenario, out / "fig_paths_overlay.png")
    if not quiet:
        _print_summary(metrics, log.events, f"{out}/metrics.json, log.npz and figures")
    return metrics


def fly_with_twin(scenario: Scenario,
                  options: PhysicsOptions) -> tuple[RunLog, RunLog, dict[str, Any]]:
    """The physics run, its kinematic twin and the metrics of the physics run.

    The twin flies the same guidance (same safety margins) on the kinematic
    model for as long as the physics run lasted (``options.duration`` when
    given), so ``deviation_from_kinematic_max_m``, the largest xy distance
    between the two formations at equal times [m], isolates the plant.

    Returns:
        (physics log, twin log, metrics.json payload with that deviation).
    """
    from mjsim.physics import run_physics

    log = run_physics(scenario, options)
    duration = float(log.t[-1]) if options.duration is None else options.duration
    twin = run_kinematic(scenario, duration=duration, with_safety=options.with_safety)
    metrics = compute_metrics(log, scenario)
    n = min(len(log.t), len(twin.t))
    metrics["deviation_from_kinematic_max_m"] = float(
        np.linalg.norm(log.p[:n] - twin.p[:n], axis=2).max())
    return log, twin, metrics


def _print_summary(metrics: dict[str, Any], events: list[str], written: str) -> None:
    print("\n".join(summary_lines(metrics)))
    for event in events:
        print(f"  event: {event}")
    print(f"  wrote {written}")


def write_run_inputs(out: Path, scenario: Scenario, options: dict[str, Any]) -> None:
    """``scenario.toml`` (fully resolved) and ``run.json`` (options): enough to
    rebuild the model and re-render the run without simulating again."""
    atomic_write_bytes(out / "scenario.toml", scenario_to_toml(scenario).encode())
    atomic_write_json(out / "run.json", options)


def save_model(path: Path, scenario: Scenario, payload_mass: float) -> None:
    """The compiled plant as MJB, so ``mjsim render`` replays exactly what flew."""
    import os

    import mujoco

    from mjsim.assembly import compile_scene

    model, _ = compile_scene(scenario, payload_mass)
    tmp = path.with_name(f".{path.name}.tmp")
    mujoco.mj_saveModel(model, str(tmp), None)
    os.replace(tmp, path)
