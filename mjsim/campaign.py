"""``mjsim campaign``: one guidance law over many scenarios, kinematic and/or physics.

Scenarios come from the seeded generator (:mod:`mjsim.generator`, ``--n``,
``--seed`` and its options; written to ``DIR/scenarios/<name>.toml``) or from
a folder of the user's TOMLs (``--scenarios``; every file is validated before
any run starts). Each scenario flies ``--duration`` seconds (default 60) in
each requested mode:

- ``kinematic``: :func:`mjsim.kinematic.run_kinematic` (``paper_exact`` as
  given), then :func:`mjsim.metrics.compute_metrics`;
- ``fly``: :func:`mjsim.physics.run_physics` with ``PhysicsOptions(with_safety=
  not paper_exact, record_state=False)`` and the same metrics (no kinematic
  twin).

``--paper-exact`` runs eq. (19) as printed in both modes. Runs, executors,
the atomic store and resume are :mod:`mjsim.batch`'s (layout in
:mod:`mjsim.batch_store`, manifest ``campaign.json``). On top, ``DIR`` holds::

    scenarios/<name>.toml          generated scenarios (re-fly: mjsim fly DIR/scenarios/<name>.toml)
    runs/<id>/scenario.toml        the scenario as flown (duration included)
    runs/<id>/trajectory.npz       t (K,) [s], p (K, 4, 2) [m]: the formation at 5 Hz
    results.csv, results.parquet   one row per run: scenario, mode, guidance, outcome, metrics
    summary.md, report.png         counts per mode, worst cases, thumbnails, histograms

Run ids are ``<scenario>.<mode>``. One folder is one campaign: its settings
(scenario source and generator options, duration, guidance) are fixed, and a
folder of other settings or code is refused unless ``--force``; further
scenarios (a larger ``--n``) or modes are added to it, and the summary, the
tables and the exit status cover every committed run in it.

Verdicts are :mod:`mjsim.metrics`' (``is_safe``, ``outcome``,
``min_clearance``). Exit status: 2 bad input (before any run); else 1 if any
run failed (an exception) or the batch was cut short; else 3 if any run is
unsafe (or unstable); else 4 if any run did not arrive (deadlock or not
arrived); else 0. ``summary.md`` is written in every case but 2.
"""

from __future__ import annotations

import argparse
import io
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjsim.batch import (
    STATUS_FAILED,
    BatchFolder,
    BatchInputError,
    BatchResult,
    RunOutcome,
    RunOutput,
    RunSpec,
    RunTask,
    add_batch_arguments,
    batch_options,
    main_guard,
    prepare_folder,
    report_failures,
    resolve_workers,
    run_batch,
)
from mjsim.batch_store import sha256_text
from mjsim.metrics import is_safe, min_clearance, outcome
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario, ScenarioError, load_scenario, scenario_to_toml

MODES = ("kinematic", "fly")
GUIDANCE_DEFAULT, GUIDANCE_PAPER_EXACT, GUIDANCE_NO_ESCAPE = "default", "paper_exact", "no_escape"
DEFAULT_DURATION_S = 60.0
TRAJECTORY_RATE_HZ = 5.0
"""Sample rate of the light trajectory stored per run [Hz]."""
EXIT_OK, EXIT_RUNS_FAILED, EXIT_INPUT, EXIT_UNSAFE, EXIT_NOT_ARRIVED = 0, 1, 2, 3, 4
FAILED = "failed"
"""The ``outcome`` column of a run that raised (it has no metrics)."""

EXIT_HELP = ("2 bad input (before any run); else 1 if any run failed or the "
             "campaign was cut short; else 3 if any run is unsafe or unstable; else 4 if any "
             "run deadlocked or did not arrive; else 0. summary.md is always written.")


@dataclass(frozen=True)
class CampaignScenario:
    """One scenario of a campaign.

    Attributes:
        name: Its id in run ids and tables (generated: the scenario's name;
            from a folder: the file stem).
        path: The TOML to re-fly it from.
        scenario: Validated, with the campaign's duration.
    """

    name: str
    path: Path
    scenario: Scenario


# ---------------------------------------------------------------- one run


def light_trajectory(log: RunLog, rate_hz: float = TRAJECTORY_RATE_HZ) -> bytes:
    """``trajectory.npz`` of a run: ``t`` (K,) [s] and ``p`` (K, 4, 2) [m] every
    1/rate_hz seconds (the log's samples nearest that rate), last sample included."""
    period = float(log.t[1] - log.t[0]) if len(log.t) > 1 else 1.0
    stride = max(1, int(round(1.0 / (rate_hz * period))))
    keep = np.unique(np.append(np.arange(0, len(log.t), stride), len(log.t) - 1))
    buffer = io.BytesIO()
    np.savez_compressed(buffer, t=log.t[keep], p=log.p[keep])
    return buffer.getvalue()


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (K,) [s], p (K, 4, 2) [m]) of a ``trajectory.npz``."""
    with np.load(path, allow_pickle=False) as data:
        return data["t"], data["p"]


def simulate_run(scenario: Scenario, mode: str, paper_exact: bool) -> RunOutput:
    """Worker function: one run of ``scenario`` (its ``sim.duration``) in ``mode``.

    Returns:
        The metrics, the light trajectory and the scenario as flown.
    """
    from mjsim.metrics import compute_metrics

    duration = scenario.sim.duration
    if mode == "kinematic":
        from mjsim.kinematic import run_kinematic

        log = run_kinematic(scenario, duration=duration, paper_exact=paper_exact)
    elif mode == "fly":
        from mjsim.physics import PhysicsOptions, run_physics

        log = run_physics(scenario, PhysicsOptions(with_safety=not paper_exact,
                                                   record_state=False, duration=duration))
    else:
        raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {mode!r}")
    return RunOutput(compute_metrics(log, scenario), {
        "trajectory.npz": light_trajectory(log),
        "scenario.toml": scenario_to_toml(scenario).encode()})


# ---------------------------------------------------------------- verdicts


def run_outcome(run: RunOutcome) -> str:
    """:func:`mjsim.metrics.outcome` of a finished run, ``failed`` for one that raised."""
    return outcome(run.metrics) if run.status != STATUS_FAILED and run.metrics else FAILED


def run_is_safe(run: RunOutcome) -> bool:
    """Finished and :func:`mjsim.metrics.is_safe`."""
    return run.status != STATUS_FAILED and run.metrics is not None and is_safe(run.metrics)


def _verdict_columns(run: RunOutcome) -> dict[str, Any]:
    ok = run.status != STATUS_FAILED and run.metrics is not None
    return {"outcome": run_outcome(run), "safe": run_is_safe(run) if ok else None,
            "min_clearance_m": min_clearance(run.metrics) if ok else None}  # type: ignore[arg-type]


def exit_status(result: BatchResult) -> int:
    """The campaign's exit status (see the module docstring) over all committed runs."""
    outcomes = [run_outcome(r) for r in result.outcomes]
    if result.aborted or FAILED in outcomes:
        return EXIT_RUNS_FAILED
    if any(o in ("unsafe", "unstable") for o in outcomes):
        return EXIT_UNSAFE
    if any(o in ("deadlock", "not_arrived") for o in outcomes):
        return EXIT_NOT_ARRIVED
    return EXIT_OK


# ---------------------------------------------------------------- the campaign


def table_order(spec: RunSpec) -> tuple[str, int]:
    """Scenario name, then kinematic before fly."""
    mode = str(spec.columns["mode"])
    return (str(spec.columns["scenario"]), MODES.index(mode) if mode in MODES else len(MODES))


def _tasks(scenarios: Sequence[CampaignScenario], modes: Sequence[str],
           guidance: str) -> list[RunTask]:
    tasks = []
    for entry in scenarios:
        toml = scenario_to_toml(entry.scenario)
        for mode in modes:
            spec = RunSpec(f"{entry.name}.{mode}",
                           {"scenario": entry.name, "mode": mode, "guidance": guidance,
                            "scenario_file": str(entry.path)},
                           sha256_text(f"{toml}\nmode = {mode}\nguidance = {guidance}\n"))
            tasks.append(RunTask(spec, simulate_run,
                                 (entry.scenario, mode, guidance == GUIDANCE_PAPER_EXACT)))
    return tasks


def run_campaign(scenarios: Sequence[CampaignScenario], out: Path, *,
                 modes: Sequence[str] = MODES, paper_exact: bool = False,
                 no_escape: bool = False,
                 source_settings: str = "", prepare: Callable[[], None] | None = None,
                 workers: int | None = None, scheduler: str | None = None,
                 force: bool = False, progress: bool = True, report: bool = True,
                 echo: Callable[[str], None] | None = print) -> BatchResult:
    """Fly every (scenario, mode) not yet committed in ``out``; write tables and summary.

    Args:
        scenarios: Distinct names; each scenario carries the duration to fly.
        out: Output folder (created).
        modes: Subset of :data:`MODES`.
        paper_exact: Eq. (19) as printed in both modes.
        no_escape: The scenarios fly without the escape layer (their
            ``escape.mode`` is "off"; this only labels the campaign).
        source_settings: TOML naming where the scenarios come from (generator
            options and seed, or a folder); part of the campaign's settings.
        prepare: Called once the folder is accepted, before any run (writes
            the generated scenarios).
        workers, scheduler, force, progress, echo: as in :func:`mjsim.batch.run_batch`.
        report: Write ``summary.md`` and ``report.png``.

    Raises:
        BatchInputError: bad modes, duplicate names, or a foreign, busy or
            unwritable folder, an unreachable scheduler.
    """
    say = echo or (lambda _message: None)
    if not modes or any(m not in MODES for m in modes):
        raise BatchInputError(f"--mode: must be among {', '.join(MODES)}, got {list(modes)}")
    names = [s.name for s in scenarios]
    if not names:
        raise BatchInputError("--scenarios: no scenarios to run")
    duplicate = next((n for n in names if names.count(n) > 1), None)
    if duplicate is not None:
        raise BatchInputError(f"--scenarios: two scenarios are named {duplicate!r}")
    durations = {s.scenario.sim.duration for s in scenarios}
    guidance = (GUIDANCE_PAPER_EXACT if paper_exact
                else GUIDANCE_NO_ESCAPE if no_escape else GUIDANCE_DEFAULT)
    settings = (f"[campaign]\nguidance = \"{guidance}\"\n"
                f"duration_s = {', '.join(repr(d) for d in sorted(durations))}\n"
                + source_settings)
    folder = BatchFolder(prepare_folder(out), "campaign", table_order, _verdict_columns)

    def write_report(outcomes: tuple[RunOutcome, ...], version: dict[str, str]) -> None:
        from mjsim.campaign_report import write_report, write_summary

        write_summary(outcomes, folder, version, guidance, sorted(durations))
        if outcomes:
            write_report(outcomes, folder, guidance)

    result = run_batch(
        folder, _tasks(scenarios, modes, guidance), settings_toml=settings,
        settings_name="different settings",
        manifest_extra={"options": {"guidance": guidance, "duration_s": sorted(durations),
                                    "modes": list(modes)}},
        workers=resolve_workers(workers), scheduler=scheduler, force=force, progress=progress,
        prepare=prepare, report=write_report if report else None, echo=echo)
    counts: dict[str, int] = {}
    for run in result.outcomes:
        counts[run_outcome(run)] = counts.get(run_outcome(run), 0) + 1
    say(f"wrote {folder.out}/results.csv ({len(result.outcomes)} runs: "
        + ", ".join(f"{n} {o.replace('_', ' ')}" for o, n in sorted(counts.items()))
        + ")" + (", summary.md, report.png" if report else ""))
    return result


# ---------------------------------------------------------------- scenario sources


def load_scenario_folder(folder: Path, duration: float,
                         overrides: dict[str, Any] | None = None) -> list[CampaignScenario]:
    """Every ``*.toml`` of ``folder`` (sorted), validated, with ``sim.duration`` = duration
    and ``overrides`` (``section.key``: value) applied.

    Raises:
        BatchInputError: not a folder, no TOML in it, or a bad file (one line
            naming the file and the key).
    """
    if not folder.is_dir():
        raise BatchInputError(f"--scenarios: '{folder}' is not a folder")
    paths = sorted(folder.glob("*.toml"))
    if not paths:
        raise BatchInputError(f"--scenarios: no *.toml files in '{folder}'")
    entries = []
    for path in paths:
        try:
            scenario = load_scenario(path).with_overrides(
                **{"sim.duration": duration, **(overrides or {})})
        except ScenarioError as err:
            raise BatchInputError(f"--scenarios: '{path}': {err}") from None
        entries.append(CampaignScenario(path.stem, path, scenario))
    return entries


def generated_scenarios(args: argparse.Namespace, out: Path, duration: float,
                        overrides: dict[str, Any] | None = None
                        ) -> tuple[list[CampaignScenario], str, Callable[[], None]]:
    """The generator's scenarios for the command line: entries, settings TOML, and
    the writer of ``DIR/scenarios`` (called once the folder is accepted)."""
    from mjsim.generator import generate_scenarios, options_from_args, write_scenarios

    options = options_from_args(args)
    n = _whole(args.n, "--n", minimum=1)
    seed = 0 if args.seed is None else _whole(args.seed, "--seed", minimum=0)
    try:
        base = load_scenario(args.base).with_overrides(
            **{"sim.duration": duration, **(overrides or {})})
    except ScenarioError as err:
        raise BatchInputError(f"--base: {err}") from None
    scenarios = generate_scenarios(base, options, n, seed)
    folder = Path(out) / "scenarios"
    entries = [CampaignScenario(s.name, folder / f"{s.name}.toml", s) for s in scenarios]
    settings = (f"seed = {seed}\nbase_sha256 = \"{sha256_text(scenario_to_toml(base))}\"\n"
                + options.to_toml())

    def write() -> None:
        write_scenarios(scenarios, folder)

    return entries, settings, write


def _whole(text: str | None, option: str, minimum: int) -> int:
    try:
        value = int(str(text))
    except ValueError:
        raise BatchInputError(f"{option}: expected a whole number, got {text!r}") from None
    if value < minimum:
        raise BatchInputError(f"{option}: must be >= {minimum}, got {text!r}")
    return value


# ---------------------------------------------------------------- command line


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mjsim campaign``; sets ``func=campaign_command``."""
    from mjsim.generator import add_cli_arguments as add_generator_arguments

    parser.description = ("Fly a guidance law over many scenarios (generated, or a folder "
                          "of TOMLs) in kinematic and/or physics mode. Exit status: "
                          + EXIT_HELP)
    for flag, metavar, text in (
            ("--n", "N", "number of generated scenarios"),
            ("--seed", "S", "generator seed (default 0); --n 100 is a prefix of --n 200"),
            ("--scenarios", "FOLDER", "run every *.toml in FOLDER instead of generating"),
            ("--base", "SCENARIO", "scenario whose non-geometric settings the generated ones "
                                   "keep (default: the paper's)")):
        parser.add_argument(flag, metavar=metavar, help=text)
    parser.add_argument("--mode", choices=("kinematic", "fly", "both"), default="both",
                        help="kinematic model, MuJoCo physics, or both (default)")
    parser.add_argument("--paper-exact", action="store_true",
                        help="eq. (19) exactly as printed, in both modes")
    parser.add_argument("--no-escape", action="store_true",
                        help="the plain QP: every scenario with escape.mode = \"off\"")
    add_batch_arguments(parser, "campaign", f"{DEFAULT_DURATION_S:g}")
    add_generator_arguments(parser)
    parser.set_defaults(func=campaign_command)


def _scenario_source(args: argparse.Namespace, duration: float
                     ) -> tuple[list[CampaignScenario], str, Callable[[], None] | None]:
    from mjsim.generator import given_options

    overrides = {"escape.mode": "off"} if args.no_escape else {}
    if args.scenarios is not None:
        extra = [o for o, v in (("--n", args.n), ("--seed", args.seed), ("--base", args.base))
                 if v is not None] + given_options(args)
        if extra:
            raise BatchInputError(f"{extra[0]}: not used with --scenarios "
                                  f"(got {extra[0]} with --scenarios {args.scenarios})")
        entries = load_scenario_folder(Path(args.scenarios), duration, overrides)
        return entries, "[scenarios]\nsource = \"folder\"\n", None
    if args.n is None:
        raise BatchInputError("--n: required (or --scenarios FOLDER)")
    return generated_scenarios(args, Path(args.out), duration, overrides)


def campaign_command(args: argparse.Namespace) -> int:
    """``mjsim campaign`` (exit status: see :data:`EXIT_HELP`)."""
    try:
        duration, workers = batch_options(args)
        duration = DEFAULT_DURATION_S if duration is None else duration
        workers = resolve_workers(workers)
        entries, source, prepare = _scenario_source(args, duration)
        modes = MODES if args.mode == "both" else (args.mode,)
        result = run_campaign(entries, Path(args.out), modes=modes,
                              paper_exact=args.paper_exact, no_escape=args.no_escape,
                              source_settings=source,
                              prepare=prepare, workers=workers, scheduler=args.scheduler,
                              force=args.force)
    except ScenarioError as err:  # BatchInputError and GeneratorError included
        print(f"error: {err}", file=sys.stderr)
        return EXIT_INPUT
    status = exit_status(result)
    if report_failures(result):
        return status
    verdicts = [run_outcome(r) for r in result.outcomes]
    if status == EXIT_UNSAFE:
        unsafe = [r.spec.run_id for r, v in zip(result.outcomes, verdicts)
                  if v in ("unsafe", "unstable")]
        print(f"error: {len(unsafe)} of {len(verdicts)} runs unsafe ({', '.join(unsafe[:5])}"
              f"{', ...' if len(unsafe) > 5 else ''}); see {result.out_dir}/summary.md",
              file=sys.stderr)
    elif status == EXIT_NOT_ARRIVED:
        print(f"error: {verdicts.count('deadlock')} runs deadlocked and "
              f"{verdicts.count('not_arrived')} did not arrive of {len(verdicts)}; see "
              f"{result.out_dir}/summary.md", file=sys.stderr)
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mjsim.campaign``: the same options as ``mjsim campaign``."""
    parser = argparse.ArgumentParser(prog="mjsim campaign", description=__doc__.splitlines()[0])
    add_cli_arguments(parser)
    return main_guard(campaign_command, parser.parse_args(argv))


if __name__ == "__main__":
    # Run the imported module, not this __main__ copy, so pickled tasks and
    # outcomes refer to mjsim.campaign in every process.
    from mjsim import campaign as _campaign  # noqa: PLW0406

    sys.exit(_campaign.main())
