"""The folder of a batch command (``mjsim sweep``, ``mjsim campaign``): runs
committed atomically, a manifest that refuses foreign folders, the tables.

Only the parent process writes here. Layout of ``DIR`` (KIND is the command)::

    KIND.json                manifest: the settings (text + hash), code version, runs
    .batch.lock              held by the process writing the folder
    runs/<id>/<files>        the run's own files (e.g. trajectory.npz), written first
    runs/<id>/metrics.json   the run's metrics (status ok)
    runs/<id>/error.json     message and traceback (status failed)
    runs/<id>/run.json       spec, status, fingerprint; written last (commit marker)
    results.csv              one row per committed run; results.parquet if pyarrow is there

A run counts as committed only if its ``run.json`` carries the manifest's
settings and source hashes; it is reused for a requested run only if its
inputs hash is that run's too. A kill leaves at worst a run folder without
``run.json`` (not committed) and temporary files, removed on the next start.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjsim.runlog import atomic_write_bytes, atomic_write_json
from mjsim.scenario import ScenarioError

MANIFEST_FORMAT = 2
STATUS_OK, STATUS_FAILED = "ok", "failed"
RECORD_FILES = ("run.json", "metrics.json", "error.json")
"""Files of a run folder the store writes itself; a run's own files come on top."""


class BatchInputError(ScenarioError):
    """A bad batch option or output directory; ``str(err)`` is one line naming the option.

    Subclasses :class:`ScenarioError` so the ``mjsim`` CLI reports it like any
    other input error (exit status 2).
    """


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch.

    Attributes:
        run_id: Folder name under ``DIR/runs`` and the table's first column.
        columns: The run's parameter columns of ``results.csv``, in order
            (e.g. ``payload_mass_kg``, ``compensation``); JSON values.
        inputs_sha256: Hash of everything the run's result depends on besides
            the code; a committed run with another hash is run again.
    """

    run_id: str
    columns: dict[str, Any]
    inputs_sha256: str = ""


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: ``metrics`` (metrics.json payload) when ok, ``error`` when failed.

    ``files`` (name -> content) are the run's own files, written into its
    folder on commit; outcomes read back from the folder have none.
    """

    spec: RunSpec
    status: str
    metrics: dict[str, Any] | None = None
    error: str | None = None
    traceback: str | None = None
    files: dict[str, bytes] = field(default_factory=dict)


# ---------------------------------------------------------------- fingerprints


def _source_files() -> list[tuple[str, Any]]:
    """(name, file) of every source the runs depend on: the ``.py`` files of
    ``mjsim/`` and ``controllers/``, and the MJCF files shipped as
    ``mjsim.models`` (found through the package, so a wheel hashes them too)."""
    import controllers
    import mjsim
    from mjsim.models import model_file, model_files

    roots = [Path(mjsim.__file__).resolve().parent, Path(controllers.__file__).resolve().parent]
    base = roots[0].parent
    files: list[tuple[str, Any]] = [(p.relative_to(base).as_posix(), p)
                                    for root in roots for p in root.rglob("*.py")
                                    if "__pycache__" not in p.parts]
    files += [(f"models/{name}", model_file(name)) for name in model_files()]
    return sorted(files, key=lambda item: item[0])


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
    """Package version and source hash, as recorded in the manifest."""
    from importlib import metadata

    try:
        version = metadata.version("mjsim")
    except metadata.PackageNotFoundError:
        version = "unknown"
    from controllers.flight_compiled import flight_kernel_build

    return {"mjsim_version": version, "source_sha256": source_digest(),
            "flight_kernel": flight_kernel_build()}


def sha256_text(text: str) -> str:
    """Hex sha256 of ``text`` (UTF-8)."""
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


@dataclass(frozen=True)
class Fingerprint:
    """What makes committed runs comparable: the batch's settings and the code."""

    settings_sha256: str
    source_sha256: str


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------- the folder


@dataclass(frozen=True)
class BatchFolder:
    """``DIR`` of one batch command.

    Attributes:
        out: The folder (must exist and be writable).
        kind: The command, ``sweep`` or ``campaign``: manifest ``KIND.json``
            and the wording of messages.
        order: Sort key of a run in the tables and the manifest.
        derived_columns: Columns computed from an outcome (e.g. its verdict),
            placed after ``status`` and ``error``.
    """

    out: Path
    kind: str
    order: Callable[[RunSpec], Any]
    derived_columns: Callable[[RunOutcome], dict[str, Any]] | None = None

    @property
    def manifest_path(self) -> Path:
        return self.out / f"{self.kind}.json"

    @contextmanager
    def lock(self) -> Iterator[None]:
        """One writer per folder at a time; the kernel drops the lock if the process dies."""
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            yield
            return
        with open(self.out / ".batch.lock", "w") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise BatchInputError(f"--out: another {self.kind} is running in "
                                      f"'{self.out}'") from None
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def remove_temp_files(self) -> None:
        """Leftovers of writes cut short by a kill (the folder lock rules out a live writer)."""
        for pattern in (".*.tmp", "runs/*/.*.tmp"):
            for path in self.out.glob(pattern):
                path.unlink(missing_ok=True)

    def check_manifest(self, settings_toml: str, settings_name: str, specs: Sequence[RunSpec],
                       force: bool, version: dict[str, str], extra: dict[str, Any],
                       summarize: Callable[[list[dict[str, Any]]], dict[str, Any]] | None = None,
                       ) -> Fingerprint:
        """Write the manifest, refusing (unless ``force``) a folder of other settings or code.

        Args:
            settings_toml: What all runs share, as TOML (the sweep's scenario,
                the campaign's options); its first differing line is named
                when a folder is refused.
            settings_name: How that message names settings that differ, e.g.
                "a different scenario".
            specs: The runs requested now. The manifest lists the union with
                the runs recorded before, so the table may also hold
                committed runs of earlier invocations.
            extra: Further manifest keys (name, options).
            summarize: Further manifest keys computed from the union of run
                records (``run_id`` plus the columns), e.g. the sweep's grid.
        """
        fingerprint = Fingerprint(sha256_text(settings_toml), version["source_sha256"])
        path = self.manifest_path
        old = _read_json(path) if path.exists() else None
        previous: list[dict[str, Any]] = []
        if path.exists() and not isinstance(old, dict):
            if not force:
                raise BatchInputError(f"--out: '{path}' is not a readable {self.kind} manifest; "
                                      "pass --force to replace it")
        elif isinstance(old, dict):
            old_code = old.get("code", {})
            if old.get("settings_sha256") != fingerprint.settings_sha256 and not force:
                change = _first_difference(str(old.get("settings_toml", "")), settings_toml)
                raise BatchInputError(
                    f"--out: '{self.out}' holds a {self.kind} of {settings_name} "
                    f"({change}); use another --out or pass --force")
            if old_code.get("source_sha256") != fingerprint.source_sha256 and not force:
                raise BatchInputError(
                    f"--out: '{self.out}' holds a {self.kind} run with other code (mjsim "
                    f"{old_code.get('mjsim_version')}, source "
                    f"{str(old_code.get('source_sha256'))[:12]}; now {version['mjsim_version']}, "
                    f"{fingerprint.source_sha256[:12]}); use another --out or pass --force")
            same = (old.get("settings_sha256") == fingerprint.settings_sha256
                    and old_code.get("source_sha256") == fingerprint.source_sha256)
            if same:
                previous = [r for r in old.get("runs", []) if isinstance(r, dict)]
        runs = {str(r.get("run_id")): r for r in previous}
        runs.update({s.run_id: {"run_id": s.run_id, **s.columns} for s in specs})
        ordered = sorted(runs.values(), key=lambda r: self.order(_spec_of_record(r)))
        manifest = {
            "format": MANIFEST_FORMAT,
            "kind": self.kind,
            **{k: v for k, v in extra.items() if k != "options"},
            "settings_sha256": fingerprint.settings_sha256,
            "settings_toml": settings_toml,
            "code": version,
            "options": extra.get("options", {}),
            **(summarize(ordered) if summarize else {}),
            "runs": ordered,
        }
        atomic_write_json(path, manifest)
        return fingerprint

    def load_committed(self, fingerprint: Fingerprint) -> dict[str, RunOutcome]:
        """Committed runs under ``DIR/runs`` whose fingerprint matches, by run id."""
        found: dict[str, RunOutcome] = {}
        runs = self.out / "runs"
        if not runs.is_dir():
            return found
        for folder in sorted(runs.iterdir()):
            record = _read_json(folder / "run.json")
            if not isinstance(record, dict):
                continue
            if (record.get("settings_sha256") != fingerprint.settings_sha256
                    or record.get("source_sha256") != fingerprint.source_sha256):
                continue
            columns = record.get("columns")
            if record.get("run_id") != folder.name or not isinstance(columns, dict):
                continue
            spec = RunSpec(folder.name, columns, str(record.get("inputs_sha256", "")))
            if record.get("status") == STATUS_OK:
                metrics = _read_json(folder / "metrics.json")
                if isinstance(metrics, dict):
                    found[spec.run_id] = RunOutcome(spec, STATUS_OK, metrics=metrics)
            elif record.get("status") == STATUS_FAILED:
                found[spec.run_id] = RunOutcome(spec, STATUS_FAILED,
                                                error=str(record.get("error")))
        return found

    def commit(self, outcome: RunOutcome, fingerprint: Fingerprint) -> None:
        """Write one run's files; ``run.json`` goes last, so a kill leaves it uncommitted.

        Files of an earlier attempt of the same run are removed first.
        """
        folder = self.out / "runs" / outcome.spec.run_id
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "run.json").unlink(missing_ok=True)
        for stale in folder.iterdir():
            if stale.is_file():
                stale.unlink()
        for name, content in outcome.files.items():
            if name in RECORD_FILES or Path(name).name != name:
                raise ValueError(f"run file name {name!r} is reserved or not a plain name")
            atomic_write_bytes(folder / name, content)
        if outcome.status == STATUS_OK:
            atomic_write_json(folder / "metrics.json", outcome.metrics)
        else:
            atomic_write_json(folder / "error.json", {"error": outcome.error,
                                                      "traceback": outcome.traceback})
        atomic_write_json(folder / "run.json", {
            "run_id": outcome.spec.run_id,
            "columns": outcome.spec.columns,
            "status": outcome.status,
            "error": outcome.error,
            "files": sorted(outcome.files),
            "inputs_sha256": outcome.spec.inputs_sha256,
            "settings_sha256": fingerprint.settings_sha256,
            "source_sha256": fingerprint.source_sha256,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        })

    def run_folder(self, run_id: str) -> Path:
        """Where a run's files are."""
        return self.out / "runs" / run_id

    # ------------------------------------------------------------ tables

    def result_table(self, outcomes: Sequence[RunOutcome]
                     ) -> tuple[list[str], list[dict[str, Any]]]:
        """Columns and rows of ``results.csv``, in table order whatever the completion order.

        Columns: ``run_id``, the spec's columns, ``status``, ``error``, the
        derived columns, then the metrics flattened (:func:`flatten_metrics`).
        """
        rows: list[dict[str, Any]] = []
        columns: list[str] = []
        for outcome in sorted(outcomes, key=lambda o: self.order(o.spec)):
            row: dict[str, Any] = {"run_id": outcome.spec.run_id, **outcome.spec.columns,
                                   "status": outcome.status, "error": outcome.error}
            if self.derived_columns is not None:
                row.update(self.derived_columns(outcome))
            row.update(flatten_metrics(outcome.metrics or {}, set(row)))
            for key in row:
                if key not in columns:
                    columns.append(key)
            rows.append(row)
        return columns, rows

    def write_tables(self, outcomes: Sequence[RunOutcome]) -> None:
        """``results.csv`` (and ``results.parquet`` when pyarrow imports), atomically."""
        columns, rows = self.result_table(outcomes)
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_csv_cell(row.get(c)) for c in columns])
        atomic_write_bytes(self.out / "results.csv", text.getvalue().encode())
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            return
        arrays = {}
        for c in columns:
            values = [row.get(c) for row in rows]
            if all(v is None for v in values):  # a stable schema: not pyarrow's null type
                number = c.endswith(_UNIT_SUFFIXES)
                arrays[c] = pa.array(values, type=pa.float64() if number else pa.string())
                continue
            try:
                arrays[c] = pa.array(values)
            except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed types: keep them as text
                arrays[c] = pa.array([None if v is None else str(v) for v in values])
        sink = pa.BufferOutputStream()
        pq.write_table(pa.table(arrays), sink)
        atomic_write_bytes(self.out / "results.parquet", sink.getvalue().to_pybytes())


_UNIT_SUFFIXES = ("_m", "_s", "_kg", "_mps", "_fraction")
"""A column without any value is typed float64 if its name ends in a unit, else text."""


def _spec_of_record(record: dict[str, Any]) -> RunSpec:
    columns = {k: v for k, v in record.items() if k != "run_id"}
    return RunSpec(str(record.get("run_id")), columns)


def flatten_metrics(metrics: dict[str, Any], taken: set[str]) -> dict[str, Any]:
    """List metrics spread into ``key_1, key_2, ...``; keys that clash with a
    column in ``taken`` get a ``metric_`` prefix (e.g. the effective payload mass)."""
    flat: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"metric_{key}" if key in taken else key
        if isinstance(value, (list, tuple)):
            for k, item in enumerate(value, start=1):
                flat[f"{name}_{k}"] = item
        else:
            flat[name] = value
    return flat


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # round-trips exactly
    return str(value)


def read_results_csv(path: Path) -> list[dict[str, str]]:
    """``results.csv`` as a list of rows (text cells)."""
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))
