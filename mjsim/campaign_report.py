"""``summary.md`` and ``report.png`` of a campaign (see :mod:`mjsim.campaign`).

Reads outcomes of :mod:`mjsim.batch` whose spec columns are ``scenario``,
``mode``, ``guidance`` and ``scenario_file``, and each run's ``scenario.toml``
and ``trajectory.npz`` for the thumbnails. Every verdict is
:mod:`mjsim.metrics`' (through :func:`mjsim.campaign.run_outcome`).
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from mjsim.batch_store import BatchFolder, RunOutcome
from mjsim.campaign import (
    FAILED,
    GUIDANCE_NO_ESCAPE,
    GUIDANCE_PAPER_EXACT,
    MODES,
    read_trajectory,
    run_is_safe,
    run_outcome,
)
from mjsim.metrics import ALTITUDE_LOSS_M, CONVERGENCE_TOL_M, min_clearance
from mjsim.runlog import atomic_write_bytes

DPI = 100
COUNT_COLUMNS = ("safe", "arrived", "deadlock", "not_arrived", "unsafe", "unstable", FAILED)
"""The summary's count columns: ``safe`` (:func:`mjsim.metrics.is_safe`), then
each :func:`mjsim.metrics.outcome` and ``failed``."""
SEVERITY = ("failed", "unstable", "unsafe", "deadlock", "not_arrived")
"""Worst first: the order of the worst-case lists and the thumbnails."""
MAX_WORST_CASES = 20
"""Rows of a mode's worst-case table (the rest are in results.csv)."""
MAX_THUMBNAILS = 24
THUMBNAIL_COLUMNS = 6
UAV_COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd")


def _mode(run: RunOutcome) -> str:
    return str(run.spec.columns["mode"])


def by_mode(outcomes: Sequence[RunOutcome]) -> dict[str, list[RunOutcome]]:
    """Runs per mode, kinematic first."""
    modes: dict[str, list[RunOutcome]] = {}
    for run in sorted(outcomes, key=lambda r: (MODES.index(_mode(r)) if _mode(r) in MODES
                                               else len(MODES), r.spec.run_id)):
        modes.setdefault(_mode(run), []).append(run)
    return modes


def counts(runs: Sequence[RunOutcome]) -> dict[str, int]:
    """How many runs are safe and how many have each outcome (:data:`COUNT_COLUMNS`)."""
    verdicts = [run_outcome(r) for r in runs]
    found = {name: verdicts.count(name) for name in COUNT_COLUMNS if name != "safe"}
    return {"safe": sum(run_is_safe(r) for r in runs), **found}


def _clearance(run: RunOutcome) -> float:
    return min_clearance(run.metrics) if run.metrics else math.nan


def _worst_first(runs: Sequence[RunOutcome]) -> list[RunOutcome]:
    """Runs that are not arrived-and-safe, by :data:`SEVERITY`, then lowest clearance."""
    bad = [r for r in runs if run_outcome(r) in SEVERITY]
    return sorted(bad, key=lambda r: (SEVERITY.index(run_outcome(r)),
                                      _clearance(r) if r.metrics else 0.0, r.spec.run_id))


def rerun_command(run: RunOutcome) -> str:
    """The command that re-flies one run on its own, with log and figures."""
    command = "kinematic" if _mode(run) == "kinematic" else "fly"
    flag = {GUIDANCE_PAPER_EXACT: " --paper-exact", GUIDANCE_NO_ESCAPE: " --no-escape"}.get(
        str(run.spec.columns.get("guidance")), "")
    return (f"mjsim {command} {run.spec.columns['scenario_file']}{flag} "
            f"--out out/{run.spec.run_id}")


def _number(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a" if value is None or math.isnan(value) else str(value)
    return format(value, fmt)


def summary_text(outcomes: Sequence[RunOutcome], code: dict[str, str], guidance: str,
                 durations: Sequence[float]) -> str:
    """Markdown: counts per mode, worst clearance, worst cases with re-run commands."""
    scenarios = {str(r.spec.columns["scenario"]) for r in outcomes}
    law = {GUIDANCE_PAPER_EXACT: "eq. (19) exactly as printed (--paper-exact)",
           GUIDANCE_NO_ESCAPE: "default without the escape layer (--no-escape)"}.get(
        guidance, "default (sampled-data rows, the escape layer, and the scenario's safety "
                  "settings in physics runs)")
    lines = [
        f"# Campaign: {len(scenarios)} scenarios, {len(outcomes)} runs", "",
        f"Guidance: {law}. {', '.join(f'{d:g}' for d in durations)} s simulated per run; "
        f"mjsim {code.get('mjsim_version')}, source {code.get('source_sha256', '')[:12]}, "
        f"flight kernel {code.get('flight_kernel', 'numpy')}.", "",
        "Verdicts are `mjsim.metrics`': **safe** (`is_safe`): stable, no contact onset "
        "between a vehicle or boom and an obstacle, every payload clearance > 0, every "
        f"hardpoint within {ALTITUDE_LOSS_M:g} m of its altitude. Each run has one "
        "**outcome** (`outcome`), the first that applies of: unstable, unsafe, deadlock "
        "(at rest short of the standoff circle), arrived (centroid and standoff errors "
        f"below {CONVERGENCE_TOL_M:g} m at the end), not arrived; `failed` runs raised an "
        "exception (see the error column of results.csv).", "",
        "| mode | runs | " + " | ".join(c.replace("_", " ") for c in COUNT_COLUMNS)
        + " | worst clearance [m] |",
        "|---|" + "---:|" * (len(COUNT_COLUMNS) + 2),
    ]
    modes = by_mode(outcomes)
    for mode, runs in modes.items():
        found = counts(runs)
        measured = [r for r in runs if r.metrics]
        worst = min(measured, key=_clearance) if measured else None
        cell = ("n/a" if worst is None else
                f"{_number(_clearance(worst), '+.3f')} ({worst.spec.columns['scenario']})")
        lines.append(f"| {mode} | {len(runs)} | "
                     + " | ".join(str(found[c]) for c in COUNT_COLUMNS) + f" | {cell} |")
    for mode, runs in modes.items():
        bad = _worst_first(runs)
        lines += ["", f"## {mode}: worst cases", ""]
        if not bad:
            lines.append("Every run arrived safely.")
            continue
        lines += [f"{len(bad)} runs did not arrive safely; worst first (by outcome, then "
                  "lowest clearance)"
                  + (f", the first {MAX_WORST_CASES} shown:" if len(bad) > MAX_WORST_CASES
                     else ":"), "",
                  "| scenario | outcome | min clearance [m] | collisions | deadlock at [s] "
                  "| final centroid error [m] | re-run |",
                  "|---|---|---:|---:|---:|---:|---|"]
        for run in bad[:MAX_WORST_CASES]:
            m = run.metrics or {}
            lines.append(
                f"| {run.spec.columns['scenario']} | {run_outcome(run).replace('_', ' ')} | "
                f"{_number(_clearance(run), '+.3f')} | {_number(m.get('collisions'), 'd')} | "
                f"{_number(m.get('deadlock_time_s'), '.1f')} | "
                f"{_number(m.get('final_centroid_error_m'), '.2f')} | `{rerun_command(run)}` |")
    lines += ["", "Exit status of `mjsim campaign` for this folder: 1 if any run failed, "
              "else 3 if any is unsafe or unstable, else 4 if any deadlocked or did not "
              "arrive, else 0.", ""]
    return "\n".join(lines)


def write_summary(outcomes: Sequence[RunOutcome], folder: BatchFolder, code: dict[str, str],
                  guidance: str, durations: Sequence[float]) -> None:
    """``DIR/summary.md`` (atomic)."""
    text = summary_text(outcomes, code, guidance, durations)
    atomic_write_bytes(folder.out / "summary.md", text.encode())


# ---------------------------------------------------------------- report.png


def _thumbnail(ax: Any, run: RunOutcome, folder: BatchFolder) -> bool:
    """Obstacles, standoff circle, start and final polygon, UAV paths; False if no files."""
    from matplotlib.patches import Circle, Polygon

    from mjsim.scenario import ScenarioError, load_scenario

    run_dir = folder.run_folder(run.spec.run_id)
    try:
        scenario = load_scenario(run_dir / "scenario.toml")
        _, p = read_trajectory(run_dir / "trajectory.npz")
    except (OSError, ValueError, KeyError, ScenarioError):
        return False
    for obstacle in scenario.obstacles:
        ax.add_patch(Circle(obstacle.center, obstacle.radius, color="0.55"))
    for polygon in scenario.polygon_obstacles:
        ax.add_patch(Polygon(polygon.vertices, closed=True, color="0.55"))
    target = scenario.target
    ax.add_patch(Circle(target.position, target.standoff_radius, fill=False, ls="--",
                        color="0.3", lw=0.8))
    ax.plot(*target.position, "k+", ms=5)
    for k in range(4):
        ax.plot(p[:, k, 0], p[:, k, 1], color=UAV_COLORS[k], lw=0.7)
    ax.add_patch(Polygon(scenario.formation.array, closed=True, fill=False, color="k", lw=1.0))
    ax.add_patch(Polygon(p[-1], closed=True, fill=False, color="red", lw=1.2))
    points = np.concatenate([p.reshape(-1, 2), scenario.formation.array,
                             [np.add(target.position, target.standoff_radius),
                              np.subtract(target.position, target.standoff_radius)]]
                            + [[np.add(o.center, o.radius), np.subtract(o.center, o.radius)]
                               for o in scenario.obstacles]
                            + [np.array(o.vertices) for o in scenario.polygon_obstacles])
    low, high = points.min(axis=0) - 0.3, points.max(axis=0) + 0.3
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    contacts = (run.metrics or {}).get("collisions")
    ax.set_title(f"{run.spec.run_id}\n{run_outcome(run).replace('_', ' ')}, "
                 f"min clearance {_number(_clearance(run), '+.2f')} m"
                 + (f", {contacts} contacts" if contacts else ""), fontsize=7)
    return True


def write_report(outcomes: Sequence[RunOutcome], folder: BatchFolder, guidance: str) -> None:
    """``DIR/report.png``: per mode the histograms of the minimum clearance and of
    the arrival time, then thumbnails of the worst runs (black: start polygon,
    red: final polygon, coloured: the UAVs' paths, dashed: the standoff circle)."""
    from matplotlib.figure import Figure  # no pyplot: no global figure state

    modes = by_mode(outcomes)
    bad = sorted((r for runs in modes.values() for r in _worst_first(runs) if r.metrics),
                 key=lambda r: SEVERITY.index(run_outcome(r)))
    shown = bad[:MAX_THUMBNAILS]
    thumb_rows = math.ceil(len(shown) / THUMBNAIL_COLUMNS)
    fig = Figure(figsize=(15, 3.2 + 2.3 * thumb_rows), layout="constrained")
    top, bottom = (fig.subfigures(2, 1, height_ratios=[3.2, 2.3 * thumb_rows])
                   if thumb_rows else (fig, None))
    histograms = np.atleast_1d(top.subplots(1, 2 * len(modes)))
    for i, (mode, runs) in enumerate(modes.items()):
        measured = [r.metrics for r in runs if r.metrics]
        clear = np.array([min_clearance(m) for m in measured], dtype=float)
        clear = clear[np.isfinite(clear)]
        arrival = [m["arrival_time_s"] for m in measured if m.get("arrival_time_s") is not None]
        ax = histograms[2 * i]
        ax.hist(clear, bins=30, color="tab:blue")
        ax.axvline(0.0, color="red", lw=1.0)
        ax.set_title(f"{mode}: min clearance ({len(clear)} runs)", fontsize=9)
        ax.set_xlabel("[m]")
        ax = histograms[2 * i + 1]
        ax.hist(arrival, bins=30, color="tab:green")
        ax.set_title(f"{mode}: arrival time ({len(arrival)} of {len(runs)} arrived)",
                     fontsize=9)
        ax.set_xlabel("[s]")
    if bottom is not None:
        thumbs = np.atleast_1d(bottom.subplots(thumb_rows, THUMBNAIL_COLUMNS)).ravel()
        for ax in thumbs:
            ax.set_axis_off()
        for ax, run in zip(thumbs, shown):
            if _thumbnail(ax, run, folder):
                ax.set_axis_on()
    law = {GUIDANCE_PAPER_EXACT: "paper-exact eq. (19)",
           GUIDANCE_NO_ESCAPE: "default guidance, no escape"}.get(guidance, "default guidance")
    fig.suptitle(f"campaign ({law}): {len(outcomes)} runs; "
                 + (f"{len(shown)} of the {len(bad)} runs that did not arrive safely shown, "
                    "worst first" if bad else "every run arrived safely"), fontsize=11)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    atomic_write_bytes(folder.out / "report.png", buffer.getvalue())
