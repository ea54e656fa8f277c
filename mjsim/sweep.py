"""``mjsim sweep``: physics runs over a payload mass x compensation grid.

Each run is the flight of ``mjsim fly`` (same runs, same metric set including
``deviation_from_kinematic_max_m``) without its log, figures or video. Runs go
to a local process pool or a Dask cluster. Only the parent process writes:
each finished run is committed atomically under ``DIR/runs/<run-id>/`` and the
tables are rebuilt from the committed runs after every completion, so a
killed sweep resumes where it stopped and never lists a run twice.

Layout of ``DIR``::

    sweep.json               manifest: scenario (resolved TOML + hash), code version, grid
    runs/<id>/metrics.json   the run's metrics (status ok)
    runs/<id>/error.json     message and traceback (status failed)
    runs/<id>/run.json       parameters, status, fingerprint; written last (commit marker)
    results.csv              one row per committed run; results.parquet if pyarrow is there
    report.png, summary.md   plots and per-mode largest safe mass (mjsim.sweep_report)

Re-running skips committed ``ok`` runs and retries the rest (failed runs
included). A run counts as committed only if its ``run.json`` carries the
manifest's scenario and source hashes.

Ctrl-C with a pool stops at once (runs in flight are dropped; the workers
never see the signal). Serially (``--workers 1``) a Ctrl-C that lands inside
an OSQP solve is taken by OSQP ("Solver interrupted"), the QP recovers and
the run goes on; press again.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mjsim.runlog import atomic_write_bytes, atomic_write_json, ensure_writable_dir
from mjsim.scenario import (
    COMPENSATION_MODES,
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_to_toml,
)

MANIFEST_FORMAT = 1
MAX_RUNS = 10_000
"""Largest grid a --payload-mass SPEC may expand to (guards typos like 0:100:1e-6)."""
RANGE_TOLERANCE = 1e-9
"""A range includes ``stop`` when it lies within this fraction of a step of a grid point."""
PARAM_COLUMNS = ("run_id", "payload_mass_kg", "compensation", "status", "error")
STATUS_OK, STATUS_FAILED = "ok", "failed"
EXIT_OK, EXIT_RUNS_FAILED, EXIT_INPUT = 0, 1, 2


class SweepInputError(ScenarioError):
    """A bad sweep option or output directory; ``str(err)`` is one line naming the option.

    Subclasses :class:`ScenarioError` so the ``mjsim`` CLI reports it like any
    other input error (exit status 2).
    """


class SweepAborted(RuntimeError):
    """The executor broke down (e.g. a pool worker died); unfinished runs stay pending."""


# ---------------------------------------------------------------- the grid


@dataclass(frozen=True)
class RunSpec:
    """One grid point. ``run_id`` names its folder under ``DIR/runs``."""

    run_id: str
    payload_mass_kg: float
    compensation: str


@dataclass(frozen=True)
class RunTask:
    """What a worker needs: the grid point and the scenario with its overrides applied."""

    spec: RunSpec
    scenario: Scenario


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: ``metrics`` (metrics.json payload) when ok, ``error`` when failed."""

    spec: RunSpec
    status: str
    metrics: dict[str, Any] | None = None
    error: str | None = None
    traceback: str | None = None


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


def make_grid(masses: Sequence[float], modes: Sequence[str]) -> tuple[RunSpec, ...]:
    """The cartesian product masses x modes, in table order."""
    for m in masses:
        if not (math.isfinite(m) and m >= 0):
            raise SweepInputError(f"--payload-mass: mass must be a finite number >= 0 kg, "
                                  f"got {m!r}")
    modes = parse_modes(",".join(modes))
    if not masses:
        raise SweepInputError("--payload-mass: no masses given")
    specs = {run_id(m, c): RunSpec(run_id(m, c), _normalized(m), c)
             for m in masses for c in modes}
    return tuple(sorted(specs.values(), key=_table_order))


def _table_order(spec: RunSpec) -> tuple[float, int, str]:
    mode = (COMPENSATION_MODES.index(spec.compensation)
            if spec.compensation in COMPENSATION_MODES else len(COMPENSATION_MODES))
    return (spec.payload_mass_kg, mode, spec.compensation)


# ---------------------------------------------------------------- one run


def simulate(scenario: Scenario) -> dict[str, Any]:
    """One ``mjsim fly`` run of ``scenario`` -> its metrics.json payload.

    ``scenario`` already carries the run's payload mass, compensation and
    duration. The runs and the metric set are those of
    :func:`mjsim.jobs.fly_job` with default options (safety margins on);
    only its files are skipped, and the state is not recorded since nothing
    is re-rendered.
    """
    import numpy as np

    from mjsim.kinematic import run_kinematic
    from mjsim.metrics import compute_metrics
    from mjsim.physics import PhysicsOptions, run_physics

    log = run_physics(scenario, PhysicsOptions(record_state=False))
    twin = run_kinematic(scenario, duration=float(log.t[-1]), with_safety=True)
    metrics = compute_metrics(log, scenario)
    n = min(len(log.t), len(twin.t))
    metrics["deviation_from_kinematic_max_m"] = float(
        np.linalg.norm(log.p[:n] - twin.p[:n], axis=2).max())
    return metrics


def _one_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {' '.join(str(err).split())}".rstrip(": ")


def execute_run(task: RunTask) -> RunOutcome:
    """Worker entry point: never raises for a failing run, the outcome carries the error."""
    try:
        return RunOutcome(task.spec, STATUS_OK, metrics=simulate(task.scenario))
    except Exception as err:  # noqa: BLE001  (a failing run is data; the sweep goes on)
        return RunOutcome(task.spec, STATUS_FAILED, error=_one_line(err),
                          traceback=traceback.format_exc())


# ---------------------------------------------------------------- fingerprints


def _source_files() -> list[tuple[str, Path]]:
    import controllers
    import mjsim

    roots = [Path(mjsim.__file__).resolve().parent, Path(controllers.__file__).resolve().parent]
    files = [p for root in roots for p in root.rglob("*.py")]
    models = roots[0].parent / "models"
    if models.is_dir():
        files += models.rglob("*.xml")
    base = roots[0].parent
    return sorted((p.relative_to(base).as_posix(), p) for p in files
                  if "__pycache__" not in p.parts)


def source_digest() -> str:
    """sha256 over the source of ``mjsim/``, ``controllers/`` and ``models/*.xml`` (as on
    disk) and the flight kernel the runs use (numpy, or numba and its version: the two
    agree only to rounding, so their runs are not mixed in one table)."""
    from controllers.flight_compiled import flight_kernel_build

    digest = hashlib.sha256()
    for name, path in _source_files():
        digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    digest.update(b"flight_kernel\0" + flight_kernel_build().encode())
    return digest.hexdigest()


def code_version() -> dict[str, str]:
    """Package version and source hash, as recorded in ``sweep.json``."""
    from importlib import metadata

    try:
        version = metadata.version("mjsim")
    except metadata.PackageNotFoundError:
        version = "unknown"
    from controllers.flight_compiled import flight_kernel_build

    return {"mjsim_version": version, "source_sha256": source_digest(),
            "flight_kernel": flight_kernel_build()}


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _first_difference(old: str, new: str) -> str:
    """``section.key: old -> new`` for the first differing TOML line."""
    section = ""
    old_lines, new_lines = old.splitlines(), new.splitlines()
    for k in range(max(len(old_lines), len(new_lines))):
        a = old_lines[k] if k < len(old_lines) else "<end>"
        b = new_lines[k] if k < len(new_lines) else "<end>"
        if a != b:
            if " = " in a and " = " in b and a.split(" = ")[0] == b.split(" = ")[0]:
                key = f"{section}{a.split(' = ')[0]}"
                return f"{key}: {a.split(' = ', 1)[1]} -> {b.split(' = ', 1)[1]}"
            return f"{a!r} -> {b!r}"
        if a.startswith("["):
            section = a.strip("[]") + "."
    return "no textual difference"


# ---------------------------------------------------------------- the output folder


@dataclass(frozen=True)
class Fingerprint:
    """What makes committed runs comparable: the scenario and the code."""

    scenario_sha256: str
    source_sha256: str


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def check_manifest(out: Path, scenario_toml: str, grid: Sequence[RunSpec], force: bool,
                   version: dict[str, str], extra: dict[str, Any]) -> Fingerprint:
    """Write ``sweep.json``, refusing (unless ``force``) a folder of another scenario or code.

    The recorded grid is the union with the previous one, so the table may
    also hold committed runs of earlier invocations.
    """
    fingerprint = Fingerprint(_sha256(scenario_toml), version["source_sha256"])
    path = out / "sweep.json"
    old = _read_json(path) if path.exists() else None
    previous: list[dict[str, Any]] = []
    if path.exists() and not isinstance(old, dict):
        if not force:
            raise SweepInputError(f"--out: '{path}' is not a readable sweep manifest; "
                                  "pass --force to replace it")
    elif isinstance(old, dict):
        old_code = old.get("code", {})
        if old.get("scenario_sha256") != fingerprint.scenario_sha256 and not force:
            change = _first_difference(str(old.get("scenario_toml", "")), scenario_toml)
            raise SweepInputError(
                f"--out: '{out}' holds a sweep of a different scenario ({change}); "
                "use another --out or pass --force")
        if old_code.get("source_sha256") != fingerprint.source_sha256 and not force:
            raise SweepInputError(
                f"--out: '{out}' was swept with other code (mjsim "
                f"{old_code.get('mjsim_version')}, source {str(old_code.get('source_sha256'))[:12]}"
                f"; now {version['mjsim_version']}, {fingerprint.source_sha256[:12]}); "
                "use another --out or pass --force")
        same = (old.get("scenario_sha256") == fingerprint.scenario_sha256
                and old_code.get("source_sha256") == fingerprint.source_sha256)
        if same:
            previous = [r for r in old.get("runs", []) if isinstance(r, dict)]
    runs = {r.get("run_id"): r for r in previous}
    runs.update({s.run_id: {"run_id": s.run_id, "payload_mass_kg": s.payload_mass_kg,
                            "compensation": s.compensation} for s in grid})
    ordered = sorted(runs.values(), key=lambda r: _table_order(
        RunSpec(str(r["run_id"]), float(r["payload_mass_kg"]), str(r["compensation"]))))
    manifest = {
        "format": MANIFEST_FORMAT,
        "scenario_name": extra.get("scenario_name"),
        "scenario_sha256": fingerprint.scenario_sha256,
        "scenario_toml": scenario_toml,
        "code": version,
        "options": extra.get("options", {}),
        "grid": {"payload_mass_kg": sorted({float(r["payload_mass_kg"]) for r in ordered}),
                 "compensation": [c for c in COMPENSATION_MODES
                                  if any(r["compensation"] == c for r in ordered)]},
        "runs": ordered,
    }
    atomic_write_json(path, manifest)
    return fingerprint


def load_committed(out: Path, fingerprint: Fingerprint) -> dict[str, RunOutcome]:
    """Committed runs under ``DIR/runs`` whose fingerprint matches, by run id."""
    found: dict[str, RunOutcome] = {}
    runs = out / "runs"
    if not runs.is_dir():
        return found
    for folder in sorted(runs.iterdir()):
        record = _read_json(folder / "run.json")
        if not isinstance(record, dict):
            continue
        if (record.get("scenario_sha256") != fingerprint.scenario_sha256
                or record.get("source_sha256") != fingerprint.source_sha256):
            continue
        try:
            spec = RunSpec(str(record["run_id"]), float(record["payload_mass_kg"]),
                           str(record["compensation"]))
        except (KeyError, TypeError, ValueError):
            continue
        if spec.run_id != folder.name:
            continue
        if record.get("status") == STATUS_OK:
            metrics = _read_json(folder / "metrics.json")
            if isinstance(metrics, dict):
                found[spec.run_id] = RunOutcome(spec, STATUS_OK, metrics=metrics)
        elif record.get("status") == STATUS_FAILED:
            found[spec.run_id] = RunOutcome(spec, STATUS_FAILED, error=str(record.get("error")))
    return found


def commit_run(out: Path, outcome: RunOutcome, fingerprint: Fingerprint) -> None:
    """Write one run's files; ``run.json`` goes last, so a kill leaves it uncommitted."""
    folder = out / "runs" / outcome.spec.run_id
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "run.json").unlink(missing_ok=True)
    if outcome.status == STATUS_OK:
        (folder / "error.json").unlink(missing_ok=True)
        atomic_write_json(folder / "metrics.json", outcome.metrics)
    else:
        (folder / "metrics.json").unlink(missing_ok=True)
        atomic_write_json(folder / "error.json", {"error": outcome.error,
                                                  "traceback": outcome.traceback})
    atomic_write_json(folder / "run.json", {
        "run_id": outcome.spec.run_id,
        "payload_mass_kg": outcome.spec.payload_mass_kg,
        "compensation": outcome.spec.compensation,
        "status": outcome.status,
        "error": outcome.error,
        "scenario_sha256": fingerprint.scenario_sha256,
        "source_sha256": fingerprint.source_sha256,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })


def _remove_temp_files(out: Path) -> None:
    """Leftovers of writes cut short by a kill (the folder lock rules out a live writer)."""
    for pattern in (".*.tmp", "runs/*/.*.tmp"):
        for path in out.glob(pattern):
            path.unlink(missing_ok=True)


@contextmanager
def _folder_lock(out: Path) -> Iterator[None]:
    """One sweep per folder at a time; the kernel drops the lock if the process dies."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(out / ".sweep.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepInputError(f"--out: another sweep is running in '{out}'") from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


# ---------------------------------------------------------------- tables


def _flatten(metrics: dict[str, Any]) -> dict[str, Any]:
    """List metrics spread into ``key_1, key_2, ...``; keys that clash with a
    parameter column get a ``metric_`` prefix (the effective payload mass, for one)."""
    flat: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"metric_{key}" if key in PARAM_COLUMNS else key
        if isinstance(value, (list, tuple)):
            for k, item in enumerate(value, start=1):
                flat[f"{name}_{k}"] = item
        else:
            flat[name] = value
    return flat


def result_table(outcomes: Sequence[RunOutcome]) -> tuple[list[str], list[dict[str, Any]]]:
    """Columns and rows of ``results.csv``, in grid order whatever the completion order."""
    rows: list[dict[str, Any]] = []
    columns = list(PARAM_COLUMNS)
    seen = set(columns)
    for outcome in sorted(outcomes, key=lambda o: _table_order(o.spec)):
        row: dict[str, Any] = {"run_id": outcome.spec.run_id,
                               "payload_mass_kg": outcome.spec.payload_mass_kg,
                               "compensation": outcome.spec.compensation,
                               "status": outcome.status, "error": outcome.error}
        flat = _flatten(outcome.metrics or {})
        for key in flat:
            if key not in seen:
                seen.add(key)
                columns.append(key)
        row.update(flat)
        rows.append(row)
    return columns, rows


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # round-trips exactly
    return str(value)


def write_tables(out: Path, outcomes: Sequence[RunOutcome]) -> None:
    """``results.csv`` (and ``results.parquet`` when pyarrow imports), atomically."""
    columns, rows = result_table(outcomes)
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_csv_cell(row.get(c)) for c in columns])
    atomic_write_bytes(out / "results.csv", text.getvalue().encode())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return
    arrays = {}
    text_columns = {"run_id", "compensation", "status", "error"}
    for c in columns:
        values = [row.get(c) for row in rows]
        if all(v is None for v in values):  # a stable schema: not pyarrow's null type
            arrays[c] = pa.array(values, type=pa.string() if c in text_columns else pa.float64())
            continue
        try:
            arrays[c] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed types: keep them as text
            arrays[c] = pa.array([None if v is None else str(v) for v in values])
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(arrays), sink)
    atomic_write_bytes(out / "results.parquet", sink.getvalue().to_pybytes())


def read_results_csv(path: Path) -> list[dict[str, str]]:
    """``results.csv`` as a list of rows (text cells)."""
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


# ---------------------------------------------------------------- executors


def _exit_when_orphaned(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def _pool_worker_init() -> None:
    """Pool workers would outlive a SIGKILLed parent, blocked on the task queue."""
    threading.Thread(target=_exit_when_orphaned, args=(os.getppid(),), daemon=True).start()


@contextmanager
def _sigint_blocked() -> Iterator[None]:
    """Block Ctrl-C in this thread; processes spawned meanwhile inherit the block.

    Pool workers must never see SIGINT: OSQP catches it during a solve, the QP
    recovers and the run goes on, no longer bit-identical to an undisturbed
    one. The mask survives exec, so every thread of a spawned worker has it
    from the start. Ctrl-C stays the parent's business (see :func:`_executor`).
    """
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)  # a pending Ctrl-C raises here


def _check_worker_code(client: Any, scheduler: str) -> None:
    """Refuse a cluster whose workers run other code than this process (stale installs)."""
    here = source_digest()
    try:
        digests = client.run(source_digest)
    except Exception as err:  # noqa: BLE001  (e.g. mjsim missing on a worker)
        raise SweepInputError(f"--scheduler: cannot run mjsim on the workers of {scheduler!r} "
                              f"({_one_line(err)})") from None
    for worker, digest in sorted(digests.items()):
        if digest != here:
            raise SweepInputError(f"--scheduler: worker {worker} of {scheduler!r} runs other "
                                  f"code or another flight-kernel build (source {digest[:12]}, "
                                  f"here {here[:12]}); install the same mjsim, with or without "
                                  "the [fast] extra as here, on every worker")


@contextmanager
def _executor(workers: int, scheduler: str | None) -> Iterator[Executor | None]:
    """None (serial, in this process), a spawn process pool, or a Dask client's executor."""
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:
            raise SweepInputError("--scheduler: dask.distributed is not installed "
                                  "(pip install 'mjsim[cluster]')") from None
        try:
            client = Client(scheduler, timeout="20s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as err:
            raise SweepInputError(f"--scheduler: cannot connect to {scheduler!r} "
                                  f"({_one_line(err)})") from None
        try:
            _check_worker_code(client, scheduler)
            yield client.get_executor()
        finally:
            client.close()
        return
    if workers <= 1:
        yield None
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn: no MuJoCo/OpenGL state forked from the parent.
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_pool_worker_init)
    try:
        yield pool
    except KeyboardInterrupt:
        # Runs in flight are not committed, so stop them now rather than wait.
        # No public API for this before Python 3.14 (terminate_workers).
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _outcomes(tasks: Sequence[RunTask], executor: Executor | None) -> Iterator[RunOutcome]:
    """Outcomes in completion order."""
    if executor is None:
        for task in tasks:
            yield execute_run(task)
        return
    from concurrent.futures.process import BrokenProcessPool

    with _sigint_blocked():  # the pool spawns its workers on submit
        futures: dict[Future[RunOutcome], RunTask] = {
            executor.submit(execute_run, task): task for task in tasks}
    try:
        for future in as_completed(futures):
            try:
                yield future.result()
            except BrokenProcessPool as err:
                raise SweepAborted(f"a pool worker died ({_one_line(err)})") from None
            except Exception as err:  # noqa: BLE001  (e.g. Dask's KilledWorker: this run only)
                yield RunOutcome(futures[future].spec, STATUS_FAILED, error=_one_line(err),
                                 traceback=traceback.format_exc())
    finally:
        for future in futures:
            future.cancel()


# ---------------------------------------------------------------- the sweep


@dataclass(frozen=True)
class SweepResult:
    """What one invocation did. ``outcomes`` are all committed runs, in table order."""

    out_dir: Path
    runs_total: int
    executed: int
    skipped: int
    failed: int
    outcomes: tuple[RunOutcome, ...]
    aborted: str | None = None

    @property
    def table(self) -> Path:
        return self.out_dir / "results.csv"


def run_sweep(scenario: Scenario, out: Path, masses: Sequence[float],
              modes: Sequence[str] = COMPENSATION_MODES, *, duration: float | None = None,
              workers: int | None = None, scheduler: str | None = None, force: bool = False,
              progress: bool = True, report: bool = True,
              echo: Callable[[str], None] | None = print) -> SweepResult:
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
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise SweepInputError(f"--duration: must be a positive finite number, "
                                  f"got {duration!r}")
        scenario = scenario.with_overrides(**{"sim.duration": float(duration)})
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise SweepInputError(f"--workers: must be >= 1, got {workers!r}")
    grid = make_grid(masses, modes)
    run_scenarios = {s.run_id: scenario.with_overrides(**{"payload.mass": s.payload_mass_kg,
                                                          "flight.compensation": s.compensation})
                     for s in grid}
    out = Path(out)
    try:
        ensure_writable_dir(out)
    except OSError as err:
        raise SweepInputError(f"--out: cannot write to '{out}' ({err.strerror or err})") from None

    with _folder_lock(out):
        _remove_temp_files(out)
        version = code_version()
        fingerprint = check_manifest(out, scenario_to_toml(scenario), grid, force, version, {
            "scenario_name": scenario.name,
            "options": {"with_safety": True, "duration_s": scenario.sim.duration}})
        committed = load_committed(out, fingerprint)
        pending = [s for s in grid if not (s.run_id in committed
                                           and committed[s.run_id].status == STATUS_OK)]
        write_tables(out, list(committed.values()))
        where = (f"on Dask cluster {scheduler}" if scheduler else
                 "in this process" if min(workers, len(pending)) <= 1 else
                 f"on {min(workers, len(pending))} local worker processes")
        say(f"sweep: {len(grid)} runs, {len(grid) - len(pending)} already done, "
            + (f"{len(pending)} to run {where}" if pending else "nothing to run"))
        tasks = [RunTask(s, run_scenarios[s.run_id]) for s in pending]
        executed = failed = 0
        aborted = None
        if tasks:
            from tqdm import tqdm

            bar = tqdm(total=len(grid), initial=len(grid) - len(pending), unit="run",
                       desc="sweep", disable=None if progress else True, file=sys.stderr,
                       dynamic_ncols=True)
            try:
                with _executor(min(workers, len(tasks)), scheduler) as executor:
                    for outcome in _outcomes(tasks, executor):
                        commit_run(out, outcome, fingerprint)
                        committed[outcome.spec.run_id] = outcome
                        write_tables(out, list(committed.values()))
                        executed += 1
                        failed += outcome.status == STATUS_FAILED
                        bar.update(1)
                        if failed:
                            bar.set_postfix(failed=failed)
            except SweepAborted as err:
                aborted = f"{err}; {len(tasks) - executed} runs unfinished, re-run to resume"
            finally:
                bar.close()
        outcomes = tuple(sorted(committed.values(), key=lambda o: _table_order(o.spec)))
        if report and outcomes:
            from mjsim.sweep_report import write_report, write_summary

            write_report(outcomes, out / "report.png", scenario.name)
            write_summary(outcomes, out / "summary.md", scenario.name,
                          scenario.sim.duration, version)
    result = SweepResult(out, len(grid), executed, len(grid) - len(pending), failed,
                         outcomes, aborted)
    bad = sum(o.status == STATUS_FAILED for o in outcomes)
    say(f"wrote {out}/results.csv ({len(outcomes)} runs, {bad} failed)"
        + (", report.png, summary.md" if report and outcomes else ""))
    if outcomes:
        from mjsim.sweep_report import largest_safe_mass

        best = {c: largest_safe_mass([o for o in outcomes if o.spec.compensation == c])
                for c in dict.fromkeys(o.spec.compensation for o in outcomes)}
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
    parser.add_argument("--duration", metavar="S", help="simulated time per run [s]")
    parser.add_argument("--workers", metavar="N",
                        help="local worker processes (default: all cores; 1: serial)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on a Dask cluster, e.g. tcp://host:8786 (--workers ignored)")
    parser.add_argument("--force", action="store_true",
                        help="sweep into a folder made with another scenario or code version")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.set_defaults(func=sweep_command)


def _positive(text: str | None, option: str, kind: type) -> Any:
    if text is None:
        return None
    try:
        value = kind(text)
    except ValueError:
        raise SweepInputError(f"{option}: expected {'an integer' if kind is int else 'a number'}"
                              f", got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise SweepInputError(f"{option}: must be positive and finite, got {text!r}")
    return value


def sweep_command(args: argparse.Namespace) -> int:
    """``mjsim sweep``. Exit status: 0 all runs ok (safe or not), 1 some runs
    failed or the sweep was cut short, 2 bad input (message on stderr)."""
    try:
        masses = parse_mass_spec(args.payload_mass)
        modes = parse_modes(args.compensation)
        duration = _positive(args.duration, "--duration", float)
        workers = _positive(args.workers, "--workers", int)
        scenario = load_scenario(args.scenario)
        result = run_sweep(scenario, Path(args.out), masses, modes, duration=duration,
                           workers=workers, scheduler=args.scheduler, force=args.force)
    except ScenarioError as err:  # SweepInputError included
        print(f"error: {err}", file=sys.stderr)
        return EXIT_INPUT
    if result.aborted:
        print(f"error: {result.aborted}", file=sys.stderr)
    bad = [o.spec.run_id for o in result.outcomes if o.status == STATUS_FAILED]
    if bad:
        print(f"error: {len(bad)} of {result.runs_total} runs failed ({', '.join(bad[:5])}"
              f"{', ...' if len(bad) > 5 else ''}); see the error column of "
              f"{result.table}", file=sys.stderr)
    return EXIT_RUNS_FAILED if bad or result.aborted else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mjsim.sweep``: the same options as ``mjsim sweep``."""
    parser = argparse.ArgumentParser(prog="mjsim sweep", description=__doc__.splitlines()[0])
    add_cli_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return sweep_command(args)
    except KeyboardInterrupt:
        print("error: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130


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
