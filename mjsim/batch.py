"""One batch layer for ``mjsim sweep`` and ``mjsim campaign``: run tasks on an
executor, commit each finished run (:mod:`mjsim.batch_store`), resume.

A task names a picklable top-level worker function and its arguments. Runs go
to this process (``--workers 1``), a local spawn process pool or a Dask
cluster; the results do not depend on which. Only the parent process writes:
each finished run is committed atomically under ``DIR/runs/<run-id>/`` and the
tables are rebuilt from the committed runs after every completion, so a
killed batch resumes where it stopped and never lists a run twice.

Re-running skips committed ``ok`` runs and retries the rest (failed runs
included).

Ctrl-C with a pool stops at once (runs in flight are dropped; the workers
never see the signal). Serially (``--workers 1``) a Ctrl-C that lands inside
an OSQP solve is taken by OSQP ("Solver interrupted"), the QP recovers and
the run goes on; press again.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjsim.batch_store import (
    STATUS_FAILED,
    STATUS_OK,
    BatchFolder,
    BatchInputError,
    RunOutcome,
    RunSpec,
    code_version,
    source_digest,
)
from mjsim.runlog import ensure_writable_dir

__all__ = ["STATUS_FAILED", "STATUS_OK", "BatchAborted", "BatchFolder", "BatchInputError",
           "BatchResult", "RunOutcome", "RunOutput", "RunSpec", "RunTask", "execute_run",
           "run_batch"]


class BatchAborted(RuntimeError):
    """The executor broke down (e.g. a pool worker died); unfinished runs stay pending."""


@dataclass(frozen=True)
class RunOutput:
    """What a worker function may return instead of a bare metrics dict.

    Attributes:
        metrics: The metrics.json payload.
        files: Further files of the run (name -> content), committed into its folder.
    """

    metrics: dict[str, Any]
    files: dict[str, bytes] = field(default_factory=dict)


@dataclass(frozen=True)
class RunTask:
    """What a worker needs: the spec and ``work(*args)``.

    ``work`` is a top-level function (pickled by reference into pool and Dask
    workers) returning the run's metrics dict or a :class:`RunOutput`.
    """

    spec: RunSpec
    work: Callable[..., dict[str, Any] | RunOutput]
    args: tuple[Any, ...] = ()


def _one_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {' '.join(str(err).split())}".rstrip(": ")


def execute_run(task: RunTask) -> RunOutcome:
    """Worker entry point: never raises for a failing run, the outcome carries the error."""
    try:
        result = task.work(*task.args)
    except Exception as err:  # noqa: BLE001  (a failing run is data; the batch goes on)
        return RunOutcome(task.spec, STATUS_FAILED, error=_one_line(err),
                          traceback=traceback.format_exc())
    if isinstance(result, RunOutput):
        return RunOutcome(task.spec, STATUS_OK, metrics=result.metrics, files=result.files)
    return RunOutcome(task.spec, STATUS_OK, metrics=result)


# ---------------------------------------------------------------- executors


def _exit_when_orphaned(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def _pool_worker_init(parent: int) -> None:
    """Pool workers would outlive a SIGKILLed parent, blocked on the task queue.

    ``parent`` is the pool's process id, passed from the parent: a worker
    spawned just as its parent is killed starts already orphaned, and would
    read its new parent (init) from ``os.getppid()`` and never notice."""
    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=_exit_when_orphaned, args=(parent,), daemon=True).start()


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
        raise BatchInputError(f"--scheduler: cannot run mjsim on the workers of {scheduler!r} "
                              f"({_one_line(err)})") from None
    for worker, digest in sorted(digests.items()):
        if digest != here:
            raise BatchInputError(f"--scheduler: worker {worker} of {scheduler!r} runs other "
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
            raise BatchInputError("--scheduler: dask.distributed is not installed "
                                  "(pip install 'mjsim[cluster]')") from None
        try:
            client = Client(scheduler, timeout="20s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as err:
            raise BatchInputError(f"--scheduler: cannot connect to {scheduler!r} "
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
                               initializer=_pool_worker_init, initargs=(os.getpid(),))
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
                raise BatchAborted(f"a pool worker died ({_one_line(err)})") from None
            except Exception as err:  # noqa: BLE001  (e.g. Dask's KilledWorker: this run only)
                yield RunOutcome(futures[future].spec, STATUS_FAILED, error=_one_line(err),
                                 traceback=traceback.format_exc())
    finally:
        for future in futures:
            future.cancel()


# ---------------------------------------------------------------- one batch


@dataclass(frozen=True)
class BatchResult:
    """What one invocation did. ``outcomes`` are all committed runs, in table order;
    ``code`` is the code version recorded in the manifest."""

    out_dir: Path
    runs_total: int
    executed: int
    skipped: int
    failed: int
    outcomes: tuple[RunOutcome, ...]
    code: dict[str, str]
    aborted: str | None = None

    @property
    def table(self) -> Path:
        return self.out_dir / "results.csv"


def prepare_folder(out: Path) -> Path:
    """Create ``out`` and prove it writable, or raise :class:`BatchInputError`."""
    out = Path(out)
    try:
        ensure_writable_dir(out)
    except OSError as err:
        raise BatchInputError(f"--out: cannot write to '{out}' ({err.strerror or err})") from None
    return out


def run_batch(folder: BatchFolder, tasks: Sequence[RunTask], *, settings_toml: str,
              settings_name: str, manifest_extra: dict[str, Any],
              summarize: Callable[[list[dict[str, Any]]], dict[str, Any]] | None = None,
              workers: int = 1, scheduler: str | None = None, force: bool = False,
              progress: bool = True,
              prepare: Callable[[], None] | None = None,
              report: Callable[[tuple[RunOutcome, ...], dict[str, str]], None] | None = None,
              echo: Callable[[str], None] | None = print) -> BatchResult:
    """Run every task not yet committed in ``folder.out`` and commit each as it finishes.

    Args:
        folder: The output folder (created and checked writable by the caller,
            :func:`prepare_folder`).
        tasks: One per requested run, distinct run ids.
        settings_toml, settings_name, manifest_extra, summarize, force: see
            :meth:`BatchFolder.check_manifest`.
        workers: Local worker processes (1: serial in this process). Ignored
            with ``scheduler``.
        scheduler: Dask scheduler address (``tcp://host:port``).
        progress: tqdm bar on stderr (shown on a terminal only).
        prepare: Called under the folder lock once the manifest has accepted
            the folder, before any run (e.g. to write the run inputs there).
        report: Called with all committed outcomes (table order, possibly
            none) and the code version, still under the folder lock.
        echo: Where one-line status messages go (None: nowhere).

    Raises:
        BatchInputError: foreign or busy folder, unreachable scheduler.
    """
    say = echo or (lambda _message: None)
    specs = [t.spec for t in tasks]
    with folder.lock():
        folder.remove_temp_files()
        version = code_version()
        fingerprint = folder.check_manifest(settings_toml, settings_name, specs, force, version,
                                            manifest_extra, summarize)
        if prepare is not None:
            prepare()
        committed = folder.load_committed(fingerprint)

        def done(spec: RunSpec) -> bool:
            old = committed.get(spec.run_id)
            return (old is not None and old.status == STATUS_OK
                    and old.spec.inputs_sha256 == spec.inputs_sha256)

        pending = [t for t in tasks if not done(t.spec)]
        folder.write_tables(list(committed.values()))
        where = (f"on Dask cluster {scheduler}" if scheduler else
                 "in this process" if min(workers, len(pending)) <= 1 else
                 f"on {min(workers, len(pending))} local worker processes")
        say(f"{folder.kind}: {len(tasks)} runs, {len(tasks) - len(pending)} already done, "
            + (f"{len(pending)} to run {where}" if pending else "nothing to run"))
        executed = failed = 0
        aborted = None
        if pending:
            from tqdm import tqdm

            bar = tqdm(total=len(tasks), initial=len(tasks) - len(pending), unit="run",
                       desc=folder.kind, disable=None if progress else True, file=sys.stderr,
                       dynamic_ncols=True)
            try:
                with _executor(min(workers, len(pending)), scheduler) as executor:
                    for outcome in _outcomes(pending, executor):
                        folder.commit(outcome, fingerprint)
                        committed[outcome.spec.run_id] = RunOutcome(
                            outcome.spec, outcome.status, outcome.metrics, outcome.error)
                        folder.write_tables(list(committed.values()))
                        executed += 1
                        failed += outcome.status == STATUS_FAILED
                        bar.update(1)
                        if failed:
                            bar.set_postfix(failed=failed)
            except BatchAborted as err:
                aborted = f"{err}; {len(pending) - executed} runs unfinished, re-run to resume"
            finally:
                bar.close()
        outcomes = tuple(sorted(committed.values(), key=lambda o: folder.order(o.spec)))
        if report is not None:
            report(outcomes, version)
    return BatchResult(folder.out, len(tasks), executed, len(tasks) - len(pending), failed,
                       outcomes, version, aborted)


# ---------------------------------------------------------------- command line


def add_batch_arguments(parser: argparse.ArgumentParser, kind: str,
                        default_duration: str = "the scenario's") -> None:
    """The options every batch command has: --duration, --workers, --scheduler,
    --force, --out (all parsed by :func:`batch_options`)."""
    parser.add_argument("--duration", metavar="S",
                        help=f"simulated time per run [s] (default: {default_duration})")
    parser.add_argument("--workers", metavar="N",
                        help="local worker processes (default: all cores; 1: serial)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on a Dask cluster, e.g. tcp://host:8786 (--workers ignored)")
    parser.add_argument("--force", action="store_true",
                        help=f"{kind} into a folder made with other settings or code")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")


def positive_option(text: str | None, option: str, kind: type) -> Any:
    """``text`` as a positive finite int or float, None for None; else BatchInputError."""
    if text is None:
        return None
    try:
        value = kind(text)
    except ValueError:
        raise BatchInputError(f"{option}: expected {'an integer' if kind is int else 'a number'}"
                              f", got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise BatchInputError(f"{option}: must be positive and finite, got {text!r}")
    return value


def batch_options(args: argparse.Namespace) -> tuple[float | None, int | None]:
    """(--duration [s] or None, --workers or None), checked."""
    return (positive_option(args.duration, "--duration", float),
            positive_option(args.workers, "--workers", int))


def resolve_workers(workers: int | None) -> int:
    """``workers`` or, for None, every core; BatchInputError below 1."""
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise BatchInputError(f"--workers: must be >= 1, got {workers!r}")
    return workers


def check_duration(duration: float | None) -> None:
    """BatchInputError unless None or a positive finite number of seconds."""
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise BatchInputError(f"--duration: must be a positive finite number, got {duration!r}")


def report_failures(result: BatchResult) -> bool:
    """Print the abort reason and the failed runs to stderr; True if there were any."""
    if result.aborted:
        print(f"error: {result.aborted}", file=sys.stderr)
    bad = [o.spec.run_id for o in result.outcomes if o.status == STATUS_FAILED]
    if bad:
        print(f"error: {len(bad)} of {len(result.outcomes)} runs failed ({', '.join(bad[:5])}"
              f"{', ...' if len(bad) > 5 else ''}); see the error column of "
              f"{result.table}", file=sys.stderr)
    return bool(bad or result.aborted)


def main_guard(command: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a batch command for ``python -m``: Ctrl-C -> status 130 with a resume hint."""
    try:
        return command(args)
    except KeyboardInterrupt:
        print("error: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
