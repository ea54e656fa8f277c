"""Whole jobs behind the CLI: run, then write metrics, log and figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mjsim.figures import write_paper_figures
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics, summary_lines
from mjsim.runlog import atomic_write_json
from mjsim.scenario import Scenario


def kinematic_job(scenario: Scenario, out: Path, quiet: bool = False) -> dict[str, Any]:
    """``mjsim kinematic``: eq. (19) as printed on the single-integrator model."""
    log = run_kinematic(scenario)
    metrics = compute_metrics(log, scenario)
    log.save(out / "log.npz")
    atomic_write_json(out / "metrics.json", metrics)
    write_paper_figures(log, scenario, out)
    if not quiet:
        print("\n".join(summary_lines(metrics)))
        for event in log.events:
            print(f"  event: {event}")
        print(f"  wrote {out}/metrics.json, log.npz, fig4/5/6 PNGs")
    return metrics
