"""Helpers of the batch-command tests (test_sweep, test_campaign): a frozen copy
of the code for subprocesses, and a batch process killed after its first commit."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def snapshot(tmp_path: Path) -> Path:
    """A frozen copy of the code, so two batch processes see the same source hash
    while the working tree may change. The copy keeps the files' times and
    numba's caches (``__pycache__/*.nbi``, ``*.nbc``): numba checks a cache
    against its source file's time and size, so a worker process loads the
    kernels this checkout has compiled instead of compiling them again
    (about 10 s per process)."""
    root = tmp_path / "src"
    for name in ("mjsim", "controllers", "models"):
        shutil.copytree(REPO / name, root / name, ignore=shutil.ignore_patterns("*.pyc"))
    return root


def live_group_members(pgid: int) -> list[int]:
    """Processes of group ``pgid`` that are not zombies (Linux /proc)."""
    live = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(stat.parent.name))
    return live


def committed_runs(out: Path) -> set[str]:
    """Run ids with a commit marker in the batch folder ``out``."""
    return {p.parent.name for p in out.glob("runs/*/run.json")}


def kill_after_first_commit(argv: list[str], src: Path, out: Path, total: int) -> set[str]:
    """Start ``argv`` on the snapshot ``src``, SIGKILL the parent once a run is
    committed in ``out``, check that its orphaned pool workers exit, and return
    the committed run ids (between 1 and ``total`` - 1 of them)."""
    proc = subprocess.Popen(argv, cwd=src, env={**os.environ, "PYTHONPATH": str(src)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not committed_runs(out) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)  # the parent only; its pool workers are orphaned
        proc.wait(10)
        stderr = proc.stderr.read().decode(errors="replace")  # type: ignore[union-attr]
        done = committed_runs(out)
        assert 1 <= len(done) < total, f"kill missed the window ({len(done)} of {total} " \
                                       f"done); stderr: {stderr}"
        # Orphaned pool workers notice and exit (they poll their parent every 0.5 s).
        deadline = time.monotonic() + 10
        while live_group_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not live_group_members(proc.pid)
    finally:
        if live_group_members(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()  # type: ignore[union-attr]
    return done
