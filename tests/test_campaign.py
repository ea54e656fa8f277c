"""mjsim campaign end to end (both modes, short runs): tables vs summary counts
recomputed here, light trajectories, resume after SIGKILL, --scenarios, bad
input, foreign folders, the exit status, and the arrival_time_s metric."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from batch_helpers import kill_after_first_commit, snapshot

from mjsim import batch, cli
from mjsim.batch import BatchResult, RunOutcome, RunSpec
from mjsim.batch_store import read_results_csv
from mjsim.campaign import exit_status, read_trajectory
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario, load_scenario, scenario_to_toml

SESSION_CODE = batch.code_version()
DURATION = 1.0
ROOT2 = math.sqrt(2.0)


@pytest.fixture(autouse=True)
def one_code_version(monkeypatch: pytest.MonkeyPatch) -> None:
    """One code version in this process even if the tree changes under the tests."""
    monkeypatch.setattr(batch, "code_version", lambda: dict(SESSION_CODE))


def _arrived_scenario(paper: Scenario) -> Scenario:
    """The paper's start square already on the standoff circle: the target 0.03 m
    from its centre (centroid error 0.03 m, standoff errors <= 0.022 m), not at it
    (the chase camera of mjsim.assembly looks from the start toward the target)."""
    return paper.with_overrides(**{"name": "arrive", "target.position": [2.03, 4.0],
                                   "target.standoff_radius": ROOT2})


def _scenario_folder(paper: Scenario, folder: Path) -> Path:
    """Three scenarios whose outcome is known without a simulation:
    ``arrive`` (converged from t = 0), ``stall`` (any motion under 10 m/s
    counts as rest, so the deadlock test fires after 0.3 s) and ``paper``
    (on its way: 8 m to go after 1 s at <= 1 m/s)."""
    folder.mkdir()
    stall = paper.with_overrides(**{"name": "stall", "sim.deadlock_time": 0.3,
                                    "sim.deadlock_speed": 10.0})
    for scenario in (_arrived_scenario(paper), stall, paper):
        (folder / f"{scenario.name}.toml").write_text(scenario_to_toml(scenario))
    return folder


def _true(cell: str) -> bool:
    return cell == "True"


def _verdicts_from_table(rows: list[dict[str, str]]) -> dict[str, tuple[bool | None, str]]:
    """(safe, outcome) per run id, from the table's metric columns alone."""
    found = {}
    for r in rows:
        if r["status"] == "failed":
            found[r["run_id"]] = (None, "failed")
            continue
        clearances = [float(v) for k, v in r.items() if v and (
            k.startswith("obstacle_clearance_min_m_")
            or k.startswith("intersample_clearance_min_m_"))]
        unstable = _true(r.get("unstable", "False"))
        safe = (not unstable and int(float(r.get("collisions") or 0)) == 0
                and min(clearances) > 0 and float(r.get("altitude_error_max_m") or 0) <= 0.25)
        verdict = ("unstable" if unstable else "unsafe" if not safe else
                   "deadlock" if _true(r["deadlock"]) else
                   "arrived" if _true(r["converged"]) else "not_arrived")
        found[r["run_id"]] = (safe, verdict)
    return found


def _summary_counts(text: str) -> dict[str, dict[str, int]]:
    """The summary's count table: mode -> column -> count."""
    header = next(line for line in text.splitlines() if line.startswith("| mode |"))
    names = [c.strip().replace(" ", "_") for c in header.strip("|").split("|")][1:-1]
    table = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| ") and cells[0] in ("kinematic", "fly"):
            table[cells[0]] = dict(zip(names, (int(c) for c in cells[1:-1])))
    return table


def test_campaign_on_a_folder_both_modes(paper: Scenario, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    folder = _scenario_folder(paper, tmp_path / "mine")
    out = tmp_path / "out"
    status = cli.main(["campaign", "--scenarios", str(folder), "--duration", str(DURATION),
                       "--workers", "1", "--out", str(out)])
    captured = capsys.readouterr()
    assert status == 4, captured.err  # a deadlock and a run on its way, nothing unsafe
    assert "error: 2 runs deadlocked and 2 did not arrive of 6;" in captured.err

    rows = read_results_csv(out / "results.csv")
    assert [r["run_id"] for r in rows] == [f"{name}.{mode}" for name in ("arrive", "paper",
                                                                          "stall")
                                           for mode in ("kinematic", "fly")]
    assert {r["guidance"] for r in rows} == {"default"}
    assert all(r["scenario_file"] == str(folder / f"{r['scenario']}.toml") for r in rows)
    verdicts = _verdicts_from_table(rows)
    expected = {"arrive": "arrived", "stall": "deadlock", "paper": "not_arrived"}
    for r in rows:
        assert verdicts[r["run_id"]] == (True, expected[r["scenario"]]), r["run_id"]
        assert r["outcome"] == verdicts[r["run_id"]][1] and r["safe"] == "True"
        assert float(r["duration_s"]) == pytest.approx(DURATION)
    assert {r["run_id"]: r["arrival_time_s"] for r in rows if r["scenario"] == "arrive"} \
        == {"arrive.kinematic": "0.0", "arrive.fly": "0.0"}
    assert all(r["arrival_time_s"] == "" for r in rows if r["scenario"] != "arrive")

    summary = (out / "summary.md").read_text()
    recomputed = {mode: {"runs": 0, "safe": 0, "arrived": 0, "deadlock": 0, "not_arrived": 0,
                         "unsafe": 0, "unstable": 0, "failed": 0} for mode in ("kinematic", "fly")}
    for r in rows:
        safe, verdict = verdicts[r["run_id"]]
        counts = recomputed[r["mode"]]
        counts["runs"] += 1
        counts["safe"] += bool(safe)
        counts[verdict] += 1
    assert _summary_counts(summary) == recomputed
    worst = {mode: min((float(r["min_clearance_m"]), r["scenario"]) for r in rows
                       if r["mode"] == mode) for mode in ("kinematic", "fly")}
    for mode, (value, name) in worst.items():
        assert re.search(rf"\| {mode} \|.*\| {re.escape(f'{value:+.3f} ({name})')} \|", summary)
    assert f"`mjsim fly {folder / 'stall.toml'} --out out/stall.fly`" in summary
    assert (out / "report.png").stat().st_size > 20_000


def test_light_trajectory_is_the_run_at_5_hz(paper: Scenario, tmp_path: Path) -> None:
    folder = _scenario_folder(paper, tmp_path / "mine")
    out = tmp_path / "out"
    assert cli.main(["campaign", "--scenarios", str(folder), "--mode", "kinematic",
                     "--duration", str(DURATION), "--workers", "1", "--out", str(out)]) == 4
    run = out / "runs" / "paper.kinematic"
    t, p = read_trajectory(run / "trajectory.npz")
    np.testing.assert_allclose(t, np.arange(0.0, DURATION + 1e-9, 0.2), atol=1e-12)
    flown = load_scenario(run / "scenario.toml")
    assert flown.sim.duration == DURATION and flown.obstacles == paper.obstacles
    log = run_kinematic(paper, duration=DURATION)
    np.testing.assert_array_equal(p, log.p[::20])
    metrics = json.loads((run / "metrics.json").read_text())
    reference = compute_metrics(log, paper)
    metrics.pop("wall_time_s"), reference.pop("wall_time_s")
    assert metrics == reference


def test_generated_campaign_grows_and_refuses_other_settings(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    common = ["campaign", "--mode", "kinematic", "--duration", "0.3", "--workers", "1",
              "--out", str(out)]
    assert cli.main([*common, "--n", "1", "--seed", "4"]) == 4
    first = (out / "runs" / "seed4-0000.kinematic" / "run.json").stat().st_mtime_ns
    assert sorted(p.name for p in (out / "scenarios").iterdir()) == ["seed4-0000.toml"]
    capsys.readouterr()

    assert cli.main([*common, "--n", "2", "--seed", "4"]) == 4  # a prefix: one more run
    assert "campaign: 2 runs, 1 already done, 1 to run" in capsys.readouterr().out
    assert (out / "runs" / "seed4-0000.kinematic" / "run.json").stat().st_mtime_ns == first
    assert [r["run_id"] for r in read_results_csv(out / "results.csv")] == [
        "seed4-0000.kinematic", "seed4-0001.kinematic"]
    flown = load_scenario(out / "scenarios" / "seed4-0001.toml")
    assert flown.sim.duration == 0.3

    before = (out / "scenarios" / "seed4-0000.toml").read_text()
    assert cli.main([*common, "--n", "1", "--seed", "5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --out: ")
    assert "of different settings (campaign.seed: 4 -> 5)" in err
    assert err.count("\n") == 1
    assert (out / "scenarios" / "seed4-0000.toml").read_text() == before  # untouched


def test_bad_scenario_folder_exits_2_naming_file_and_key(
        paper: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _scenario_folder(paper, tmp_path / "mine")
    bad = folder / "zz_bad.toml"
    bad.write_text(scenario_to_toml(paper).replace("radius = 0.5", "radius = -0.5", 1))
    out = tmp_path / "out"
    argv = ["campaign", "--scenarios", str(folder), "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err == (f"error: --scenarios: '{bad}': obstacles[0].radius: must be positive "
                   "(got -0.5)\n")
    bad.write_text(scenario_to_toml(paper).replace("[sim]", "[sim]\nspeed = 3.0"))
    assert cli.main(argv) == 2
    assert "sim.speed: unknown key" in capsys.readouterr().err
    assert not out.exists()

    for extra, option in ((["--n", "3"], "--n"), (["--obstacles", "1,2"], "--obstacles"),
                          (["--duration", "-1"], "--duration"), (["--workers", "0"], "--workers"),
                          (["--mode", "fast"], "argument --mode")):
        assert cli.main(["campaign", "--scenarios", str(tmp_path / "mine"), *extra,
                         "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {option}") and err.count("\n") == 1, err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["campaign", "--scenarios", str(empty), "--out", str(out)]) == 2
    assert "no *.toml files" in capsys.readouterr().err
    assert not out.exists()


# ---------------------------------------------------------------- resume after SIGKILL


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_killed_campaign_resumes_with_one_row_per_run(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    argv = [sys.executable, "-m", "mjsim.campaign", "--n", "3", "--seed", "2", "--mode", "both",
            "--duration", str(DURATION), "--out", str(out)]
    src = snapshot(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(src)}
    done = kill_after_first_commit([*argv, "--workers", "2"], src, out, 6)
    stamps = {i: (out / "runs" / i / "run.json").stat().st_mtime_ns for i in done}

    resume = subprocess.run([*argv, "--workers", "1"], cwd=src, env=env, capture_output=True,
                            text=True, timeout=300, check=False)
    assert resume.returncode in (0, 3, 4), resume.stderr
    assert f"campaign: 6 runs, {len(done)} already done" in resume.stdout
    rows = read_results_csv(out / "results.csv")
    assert [r["run_id"] for r in rows] == [f"seed2-000{i}.{m}" for i in range(3)
                                           for m in ("kinematic", "fly")]
    assert all(r["status"] == "ok" for r in rows)
    assert {i: (out / "runs" / i / "run.json").stat().st_mtime_ns for i in done} == stamps
    assert all((out / "runs" / r["run_id"] / "trajectory.npz").is_file() for r in rows)
    assert not list(out.rglob("*.tmp"))
    assert "Campaign: 3 scenarios, 6 runs" in (out / "summary.md").read_text()


# ---------------------------------------------------------------- exit status


def _result(*verdicts: str, aborted: str | None = None) -> BatchResult:
    """Committed runs with the given verdicts (metrics built to have them)."""
    outcomes = []
    for k, verdict in enumerate(verdicts):
        spec = RunSpec(f"s{k}.kinematic", {"scenario": f"s{k}", "mode": "kinematic"})
        if verdict == "failed":
            outcomes.append(RunOutcome(spec, "failed", error="RuntimeError: boom"))
            continue
        metrics = {"obstacle_clearance_min_m": [-0.01 if verdict == "unsafe" else 0.2],
                   "unstable": verdict == "unstable", "deadlock": verdict == "deadlock",
                   "converged": verdict == "arrived"}
        outcomes.append(RunOutcome(spec, "ok", metrics=metrics))
    return BatchResult(Path("."), len(verdicts), len(verdicts), 0, 0, tuple(outcomes), {},
                       aborted)


@pytest.mark.parametrize("verdicts, status", [
    (("arrived", "arrived"), 0),
    (("arrived", "not_arrived"), 4),
    (("deadlock", "arrived"), 4),
    (("deadlock", "unsafe", "arrived"), 3),
    (("unstable", "not_arrived"), 3),
    (("unsafe", "failed", "deadlock"), 1),
])
def test_exit_status_order(verdicts: tuple[str, ...], status: int) -> None:
    assert exit_status(_result(*verdicts)) == status
    assert exit_status(_result(*verdicts, aborted="a pool worker died")) == 1


# ---------------------------------------------------------------- arrival_time_s


def _log_of(p: np.ndarray, dt: float = 0.01) -> RunLog:
    steps = p.shape[0]
    return RunLog(mode="kinematic", t=np.arange(steps) * dt, p=p, u=np.zeros_like(p),
                  h_obstacle=np.zeros((steps, 3)), h_shape=np.zeros(steps),
                  lambda_point=np.zeros((steps, 3, 2)), slack=np.zeros((steps, 2)),
                  qp_fallback=np.zeros(steps, dtype=bool))


def test_arrival_time_is_the_last_entry_into_the_converged_set(paper: Scenario) -> None:
    """Errors of the formation as it starts are below 0.03 m; a 0.5 m shift
    takes the centroid error above the 0.1 m tolerance."""
    scenario = _arrived_scenario(paper)
    on_circle = np.repeat(scenario.formation.array[None], 100, axis=0)
    shifted = on_circle + np.array([0.5, 0.0])
    p = on_circle.copy()
    p[:30], p[50:60] = shifted[:30], shifted[50:60]  # away, in at 30, out 50..59, in at 60
    metrics = compute_metrics(_log_of(p), scenario)
    assert metrics["converged"] and metrics["arrival_time_s"] == pytest.approx(0.60)
    assert compute_metrics(_log_of(on_circle), scenario)["arrival_time_s"] == 0.0
    p[95:] = shifted[95:]  # leaves again before the end: not arrived
    metrics = compute_metrics(_log_of(p), scenario)
    assert not metrics["converged"] and metrics["arrival_time_s"] is None
