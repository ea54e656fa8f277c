"""``report.png`` and ``summary.md`` of a payload sweep (see :mod:`mjsim.sweep`).

Reads outcomes of :mod:`mjsim.batch` whose spec columns are ``payload_mass_kg``
and ``compensation``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mjsim.metrics import ALTITUDE_LOSS_M, is_safe
from mjsim.runlog import atomic_write_bytes

if TYPE_CHECKING:
    from mjsim.batch_store import RunOutcome

DPI = 110
TABLE_HEADER = ("| mass [kg] | status | safe | min clearance [m] | collisions "
                "| edge drift max [m] | tracking rms [m/s] | standoff error [m] "
                "| rotor saturation [%] | altitude error max [m] |")


def run_is_safe(outcome: RunOutcome) -> bool:
    """Finished and :func:`mjsim.metrics.is_safe` (stable, no collision,
    every clearance > 0, altitude held)."""
    return outcome.status == "ok" and outcome.metrics is not None and is_safe(outcome.metrics)


def _mass(outcome: RunOutcome) -> float:
    return float(outcome.spec.columns["payload_mass_kg"])


def _mode(outcome: RunOutcome) -> str:
    return str(outcome.spec.columns["compensation"])


def _min_clearance(m: dict[str, Any]) -> float:
    values = m.get("obstacle_clearance_min_m") or []
    return min(values) if values else math.nan


def _key(name: str, scale: float = 1.0) -> Callable[[dict[str, Any]], float]:
    def value(m: dict[str, Any]) -> float:
        v = m.get(name)
        return math.nan if v is None else scale * float(v)
    return value


PANELS: tuple[tuple[str, str, Callable[[dict[str, Any]], float]], ...] = (
    ("min obstacle clearance", "[m]", _min_clearance),
    ("max edge drift", "[m]", _key("edge_length_drift_max_m")),
    ("velocity tracking error (rms)", "[m/s]", _key("tracking_error_rms_mps")),
    ("final standoff error", "[m]", _key("final_standoff_error_m")),
    ("rotor saturation", "[% of rotor-steps]", _key("rotor_saturation_fraction", 100.0)),
    ("collisions", "[count]", _key("collisions")),
)


def _by_mode(outcomes: Sequence[RunOutcome]) -> dict[str, list[RunOutcome]]:
    modes: dict[str, list[RunOutcome]] = {}
    for o in sorted(outcomes, key=_mass):
        modes.setdefault(_mode(o), []).append(o)
    return modes


def write_report(outcomes: Sequence[RunOutcome], path: Path, title: str) -> Path:
    """Metrics vs requested payload mass, one line per compensation mode.

    Unsafe or unstable runs are ringed in red; failed runs have no point.
    """
    from matplotlib.figure import Figure  # no pyplot: no global figure state

    fig = Figure(figsize=(13, 7.5))
    axes = fig.subplots(2, 3).ravel()
    modes = _by_mode(outcomes)
    for ax, (name, unit, value) in zip(axes, PANELS):
        for mode, runs in modes.items():
            ok = [o for o in runs if o.status == "ok" and o.metrics is not None]
            x = [_mass(o) for o in ok]
            y = [float(value(o.metrics)) for o in ok]  # type: ignore[arg-type]
            ax.plot(x, y, "o-", ms=4, label=f"compensation = {mode}")
            bad = [(xi, yi) for xi, yi, o in zip(x, y, ok) if not run_is_safe(o)]
            if bad:
                ax.plot(*zip(*bad), "o", ms=9, mfc="none", mec="red", mew=1.5)
        if name == "min obstacle clearance":
            ax.axhline(0.0, color="k", lw=1.0, ls="--")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("payload mass [kg]")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].plot([], [], "o", ms=9, mfc="none", mec="red", mew=1.5, label="unsafe / unstable")
    axes[0].legend(fontsize=8)
    failed = sum(o.status != "ok" for o in outcomes)
    fig.suptitle(f"payload sweep '{title}': {len(outcomes)} runs"
                 + (f", {failed} failed (not plotted)" if failed else ""))
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def largest_safe_mass(runs: Sequence[RunOutcome]) -> float | None:
    """Largest requested payload mass [kg] among the safe runs, or None."""
    safe = [_mass(o) for o in runs if run_is_safe(o)]
    return max(safe) if safe else None


def _cell(value: float | None, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return format(value, fmt)


def summary_text(outcomes: Sequence[RunOutcome], title: str, duration_s: float,
                 code: dict[str, str]) -> str:
    """Markdown: per mode the largest safe mass and a table of the runs."""
    failed = sum(o.status != "ok" for o in outcomes)
    header = (f"{len(outcomes)} runs ({failed} failed), {duration_s:g} s simulated each; "
              f"mjsim {code.get('mjsim_version')}, source {code.get('source_sha256', '')[:12]}, "
              f"flight kernel {code.get('flight_kernel', 'numpy')}.")
    rule = ("Safe: the run finished, stayed stable, had zero collisions, every "
            "obstacle clearance > 0, and every hardpoint stayed within "
            f"{ALTITUDE_LOSS_M:g} m of its altitude (it carried the payload).")
    lines = [f"# Payload sweep: {title}", "", header, "", rule, ""]
    for mode, runs in _by_mode(outcomes).items():
        best = largest_safe_mass(runs)
        lines += [f"## compensation = {mode}", ""]
        if best is None:
            lines.append("Largest safe payload mass: **none** (no run was safe).")
        else:
            lines.append(f"Largest safe payload mass: **{best:g} kg**.")
            below = [_mass(o) for o in runs
                     if _mass(o) < best and not run_is_safe(o)]
            if below:
                lines.append("Not monotone: unsafe or failed below it at "
                             + ", ".join(f"{m:g}" for m in below) + " kg.")
        lines += ["", TABLE_HEADER, "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|"]
        for o in runs:
            m = o.metrics
            if o.status != "ok" or m is None:
                error = str(o.error).replace("|", "\\|")
                lines.append(f"| {_mass(o):g} | failed: {error} | no | | | | | | | |")
                continue
            status = "unstable" if m.get("unstable") else "ok"
            cells = [f"{_mass(o):g}", status, "yes" if run_is_safe(o) else "no",
                     _cell(_min_clearance(m), "+.3f"), _cell(_key("collisions")(m), ".0f")]
            cells += [_cell(_key(name, scale)(m), fmt) for name, scale, fmt in (
                ("edge_length_drift_max_m", 1.0, ".2e"), ("tracking_error_rms_mps", 1.0, ".3f"),
                ("final_standoff_error_m", 1.0, ".3f"),
                ("rotor_saturation_fraction", 100.0, ".2f"), ("altitude_error_max_m", 1.0, ".3f"))]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_summary(outcomes: Sequence[RunOutcome], path: Path, title: str, duration_s: float,
                  code: dict[str, str]) -> Path:
    atomic_write_bytes(path, summary_text(outcomes, title, duration_s, code).encode())
    return path
