"""``mjsim sweep``: physics runs over a payload mass x compensation grid.

Each run is the flight of ``mjsim fly`` (same runs, same metric set including
``deviation_from_kinematic_max_m``) without its log, figures or video. Runs,
executors (local process pool or Dask cluster), the atomic store and resume
are :mod:`mjsim.batch`'s; this module is the grid and its command.

Layout of ``DIR``: see :mod:`mjsim.batch_store`, with manifest ``sweep.json``
(settings: the resolved scenario TOML; plus the grid), run ids such as
``m0.5-feedforward``, and ``report.png``, ``summary.md`` (plots and per-mode
largest safe mass, :mod:`mjsim.sweep_report`). A folder of another scenario
or code version is refused unless ``--force``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mjsim.batch import (
    STATUS_FAILED,
    BatchFolder,
    BatchInputError,
    BatchResult,
    RunOutcome,
    RunSpec,
    RunTask,
    add_batch_arguments,
    batch_options,
    check_duration,
    main_guard,
    prepare_folder,
    report_failures,
    resolve_workers,
    run_batch,
)
from mjsim.batch_store import sha256_text
from mjsim.scenario import (
    COMPENSATION_MODES,
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_to_toml,
)

MAX_RUNS = 10_000
"""Largest grid a --payload-mass SPEC may expand to (guards typos like 0:100:1e-6)."""
RANGE_TOLERANCE = 1e-9
"""A range includes ``stop`` when it lies within this fraction of a step of a grid point."""
EXIT_OK, EXIT_RUNS_FAILED, EXIT_INPUT = 0, 1, 2

SweepInputError = BatchInputError
"""A bad sweep option or output directory (one error type for every batch command)."""


# ---------------------------------------------------------------- the grid


def _number(text: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SweepInputError(f"--payload-mass: {text.strip()!r} is not a number "
                              f"(in {spec!r})") from None
    if not math.isfinite(value):
        raise SweepInputError(f"--payload-mass: {text.strip()!r} is not a finite number "
                              f"(in {spec!r})")
    return value


def _mass(text: str, spec: str) -> float:
    value = _number(text, spec)
    if value < 0:
        raise SweepInputError(f"--payload-mass: mass must be >= 0 kg, got {text.strip()!r} "
                              f"(in {spec!r})")
    return value


def _normalized(value: float) -> float:
    """12 significant digits: 0:1:0.1 gives 0.3, not 0.30000000000000004."""
    return float(f"{value:.12g}")


def parse_mass_spec(spec: str) -> tuple[float, ...]:
    """``--payload-mass`` SPEC -> sorted, distinct masses [kg].

    SPEC is a comma-separated list whose items are masses (``0,0.5,1``) or
    ranges ``start:stop:step``; a range includes ``stop`` when a step lands on it
    within :data:`RANGE_TOLERANCE` of a step.

    Raises:
        SweepInputError: empty SPEC or item, text that is not a finite number,
            a negative mass, step <= 0, start > stop, or more than
            :data:`MAX_RUNS` masses.
    """
    if not spec.strip():
        raise SweepInputError(f"--payload-mass: empty value {spec!r}")
    masses: list[float] = []
    for item in spec.split(","):
        if not item.strip():
            raise SweepInputError(f"--payload-mass: empty item in {spec!r}")
        if ":" not in item:
            masses.append(_mass(item, spec))
            continue
        parts = item.split(":")
        if len(parts) != 3:
            raise SweepInputError(f"--payload-mass: range {item.strip()!r} must be "
                                  f"start:stop:step (in {spec!r})")
        start, stop = _mass(parts[0], spec), _mass(parts[1], spec)
        step = _number(parts[2], spec)
        if step <= 0:
            raise SweepInputError(f"--payload-mass: step must be > 0, got {parts[2].strip()!r} "
                                  f"(in {spec!r})")
        if start > stop:
            raise SweepInputError(f"--payload-mass: start {parts[0].strip()!r} is greater than "
                                  f"stop {parts[1].strip()!r} (in {spec!r})")
        count = math.floor((stop - start) / step + RANGE_TOLERANCE) + 1
        if count + len(masses) > MAX_RUNS:
            raise SweepInputError(f"--payload-mass: {item.strip()!r} gives {count} masses, "
                                  f"more than {MAX_RUNS} (in {spec!r})")
        masses.extend(min(start + i * step, stop) for i in range(count))
    distinct = sorted({_normalized(m) for m in masses})
    if len(distinct) > MAX_RUNS:
        raise SweepInputError(f"--payload-mass: {len(distinct)} masses, more than {MAX_RUNS} "
                              f"(in {spec!r})")
    return tuple(distinct)


def parse_modes(text: str) -> tuple[str, ...]:
    """``--compensation`` list -> distinct modes in the order given."""
    modes: list[str] = []
    for item in text.split(","):
        mode = item.strip()
        if mode not in COMPENSATION_MODES:
            raise SweepInputError(f"--compensation: unknown mode {mode!r} in {text!r} "
                                  f"(valid: {', '.join(COMPENSATION_MODES)})")
        if mode not in modes:
            modes.append(mode)
    return tuple(modes)


def run_id(payload_mass_kg: float, compensation: str) -> str:
    """Folder name of a grid point, e.g. ``m0.5-feedforward``."""
    return f"m{_normalized(payload_mass_kg):.12g}-{compensation}"


def grid_point(payload_mass_kg: float, compensation: str) -> RunSpec:
    """The run spec of one grid point; its columns are mass [kg] and compensation."""
    mass = _normalized(payload_mass_kg)
    return RunSpec(run_id(mass, compensation),
                   {"payload_mass_kg": mass, "compensation": compensation})


def spec_mass(spec: RunSpec) -> float:
    """Requested payload mass of a grid point [kg]."""
    return float(spec.columns["payload_mass_kg"])


def spec_compensation(spec: RunSpec) -> str:
    """Compensation mode of a grid point."""
    return str(spec.columns["compensation"])


def make_grid(masses: Sequence[float], modes: Sequence[str]) -> tuple[RunSpec, ...]:
    """The cartesian product masses x modes, in table order."""
    for m in masses:
        if not (math.isfinite(m) and m >= 0):
            raise SweepInputError(f"--payload-mass: mass must be a finite number >= 0 kg, "
                                  f"got {m!r}")
    modes = parse_modes(",".join(modes))
    if not masses:
        raise SweepInputError("--payload-mass: no masses given")
    specs = {s.run_id: s for s in (grid_point(m, c) for m in masses for c in modes)}
    return tuple(sorted(specs.values(), key=table_order))


def table_order(spec: RunSpec) -> tuple[float, int, str]:
    """Mass, then compensation in :data:`COMPENSATION_MODES` order."""
    mode = spec_compensation(spec)
    rank = COMPENSATION_MODES.index(mode) if mode in COMPENSATION_MODES else len(COMPENSATION_MODES)
    return (spec_mass(spec), rank, mode)


def _grid_summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The manifest's ``grid``: every mass and mode its runs cover."""
    return {"grid": {"payload_mass_kg": sorted({float(r["payload_mass_kg"]) for r in runs}),
                     "compensation": [c for c in COMPENSATION_MODES
                                      if any(r["compensation"] == c for r in runs)]}}


# ---------------------------------------------------------------- one run


def simulate(scenario: Scenario) -> dict[str, Any]:
    """One ``mjsim fly`` run of ``scenario`` -> its metrics.json payload.

    ``scenario`` already carries the run's payload mass, compensation and
    duration. The runs and the metric set are those of
    :func:`mjsim.jobs.fly_job` with default options (safety margins on),
    through the same :func:`mjsim.jobs.fly_with_twin`; only its files are
    skipped, and the state is not recorded since nothing is re-rendered.
    """
    from mjsim.jobs import fly_with_twin
    from mjsim.physics import PhysicsOptions

    return fly_with_twin(scenario, PhysicsOptions(record_state=False))[2]


# ---------------------------------------------------------------- the sweep


def run_sweep(scenario: Scenario, out: Path, masses: Sequence[float],
              modes: Sequence[str] = COMPENSATION_MODES, *, duration: float | None = None,
              workers: int | None = None, scheduler: str | None = None, force: bool = False,
              progress: bool = True, report: bool = True,
              echo: Callable[[str], None] | None = print) -> BatchResult:
    """Fly every (mass, mode) of the grid not yet committed in ``out``.

    Args:
        scenario: Validated base scenario.
        out: Output folder (created).
        masses: Payload masses [kg], >= 0.
        modes: Compensation modes of the flight controller.
        duration: Simulated time per run [s]; None keeps the scenario's.
        workers: Local worker processes (1: serial in this process);
            default ``os.cpu_count()``. Ignored with ``scheduler``.
        scheduler: Dask scheduler address (``tcp://host:port``).
        force: Sweep into a folder of another scenario or code version; its
            runs are then not reused and leave the table until re-run.
        progress: tqdm bar on stderr (shown on a terminal only).
        report: Write ``report.png`` and ``summary.md`` at the end.
        echo: Where one-line status messages go (None: nowhere).

    Raises:
        SweepInputError: bad grid, unwritable or foreign folder, unreachable
            scheduler.
    """
    say = echo or (lambda _message: None)
    check_duration(duration)
    if duration is not None:
        scenario = scenario.with_overrides(**{"sim.duration": float(duration)})
    workers = resolve_workers(workers)
    grid = make_grid(masses, modes)
    tasks = []
    for spec in grid:
        run_scenario = scenario.with_overrides(**{"payload.mass": spec_mass(spec),
                                                  "flight.compensation": spec_compensation(spec)})
        spec = RunSpec(spec.run_id, spec.columns, sha256_text(scenario_to_toml(run_scenario)))
        tasks.append(RunTask(spec, simulate, (run_scenario,)))
    folder = BatchFolder(prepare_folder(out), "sweep", table_order)

    def write_report(outcomes: tuple[RunOutcome, ...], version: dict[str, str]) -> None:
        from mjsim.sweep_report import write_report, write_summary

        if not outcomes:
            return

        write_report(outcomes, folder.out / "report.png", scenario.name)
        write_summary(outcomes, folder.out / "summary.md", scenario.name,
                      scenario.sim.duration, version)

    result = run_batch(
        folder, tasks, settings_toml=scenario_to_toml(scenario),
        settings_name="a different scenario",
        manifest_extra={"scenario_name": scenario.name,
                        "options": {"with_safety": True, "duration_s": scenario.sim.duration}},
        summarize=_grid_summary, workers=workers, scheduler=scheduler, force=force,
        progress=progress, report=write_report if report else None, echo=echo)
    outcomes = result.outcomes
    bad = sum(o.status == STATUS_FAILED for o in outcomes)
    say(f"wrote {folder.out}/results.csv ({len(outcomes)} runs, {bad} failed)"
        + (", report.png, summary.md" if report and outcomes else ""))
    if outcomes:
        from mjsim.sweep_report import largest_safe_mass

        best = {c: largest_safe_mass([o for o in outcomes if spec_compensation(o.spec) == c])
                for c in dict.fromkeys(spec_compensation(o.spec) for o in outcomes)}
        say("largest safe payload mass: " + "; ".join(
            f"{'none' if m is None else f'{m:g} kg'} (compensation {c})"
            for c, m in best.items()))
    return result


# ---------------------------------------------------------------- command line


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mjsim sweep``; sets ``func=sweep_command``."""
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario TOML (default: the paper's Section IV)")
    parser.add_argument("--payload-mass", required=True, metavar="SPEC",
                        help="payload masses [kg]: a list 0,0.5,1 or a range start:stop:step "
                             "(stop included when a step lands on it)")
    parser.add_argument("--compensation", default=",".join(COMPENSATION_MODES), metavar="MODES",
                        help="comma-separated compensation modes "
                             f"(default: {','.join(COMPENSATION_MODES)})")
    add_batch_arguments(parser, "sweep")
    parser.set_defaults(func=sweep_command)


def sweep_command(args: argparse.Namespace) -> int:
    """``mjsim sweep``. Exit status: 0 all runs ok (safe or not), 1 some runs
    failed or the sweep was cut short, 2 bad input (message on stderr)."""
    try:
        masses = parse_mass_spec(args.payload_mass)
        modes = parse_modes(args.compensation)
        duration, workers = batch_options(args)
        scenario = load_scenario(args.scenario)
        result = run_sweep(scenario, Path(args.out), masses, modes, duration=duration,
                           workers=workers, scheduler=args.scheduler, force=args.force)
    except ScenarioError as err:  # SweepInputError included
        print(f"error: {err}", file=sys.stderr)
        return EXIT_INPUT
    return EXIT_RUNS_FAILED if report_failures(result) else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mjsim.sweep``: the same options as ``mjsim sweep``."""
    parser = argparse.ArgumentParser(prog="mjsim sweep", description=__doc__.splitlines()[0])
    add_cli_arguments(parser)
    return main_guard(sweep_command, parser.parse_args(argv))


# ---------------------------------------------------------------- benchmark


def bench_workers(scenario: Scenario, runs: int = 8, duration: float = 10.0,
                  workers: int = 2, repeats: int = 1) -> dict[str, float]:
    """Wall time of one ``runs``-run sweep with ``workers`` processes vs serially.

    Both sweeps run side by side in this process, each into a fresh folder, end
    to end (pool start-up and the workers' imports included; the physics
    modules are imported here before timing, so the serial sweep does not pay
    for them). With ``repeats`` > 1 the two are interleaved and the fastest of
    each is kept, which filters out other load on the machine. ``ratio`` =
    parallel / serial (target <= 0.6 with 2 workers on 2 cores). The fixed
    start-up of about a second per pool means short runs cannot reach it.

    Call it under ``if __name__ == "__main__":`` in a script (spawned workers
    re-import the main module).
    """
    import mjsim.physics  # noqa: F401  (import cost out of the serial timing)

    masses = [0.25 * k for k in range(runs)]
    best = {1: math.inf, workers: math.inf}
    for _ in range(repeats):
        for n in (1, workers):
            with tempfile.TemporaryDirectory(prefix="mjsim-bench-sweep-") as folder:
                start = time.perf_counter()
                result = run_sweep(scenario, Path(folder), masses, ("feedforward",),
                                   duration=duration, workers=n, progress=False, report=False,
                                   echo=None)
                best[n] = min(best[n], time.perf_counter() - start)
            if result.executed != runs or result.failed:
                raise RuntimeError(f"bench sweep with {n} workers: {result.executed} of {runs} "
                                   f"runs, {result.failed} failed ({result.aborted})")
    return {"runs": float(runs), "duration_s": float(duration), "workers": float(workers),
            "repeats": float(repeats), "serial_s": best[1], "parallel_s": best[workers],
            "ratio": best[workers] / best[1]}


if __name__ == "__main__":
    # Run the imported module, not this __main__ copy, so pickled tasks and
    # outcomes refer to mjsim.sweep in every process.
    from mjsim import sweep as _sweep  # noqa: PLW0406

    sys.exit(_sweep.main())
