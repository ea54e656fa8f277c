"""The exit-status matrix of ``mjsim kinematic`` and ``mjsim fly`` (README,
"Errors and exit codes"), each status from a run that really earns it.

Every case runs the real command in-process (``mjsim.cli.main``) on a
scenario chosen so that the physics or the guidance produces the outcome,
and asserts the metrics that justify the status next to the status itself:
an unsafe run has a contact onset or a negative clearance, a stalled one a
detected deadlock far from the target, an unstable one MuJoCo's own warning.

The figure writers of the jobs are replaced by no-ops here (the status is a
function of metrics.json alone; each figure set costs seconds); everything
else, run, log, model and metrics files, is the shipped job.

Unsafe cases run eq. (19) as printed (``--paper-exact``): the default
guidance is being replaced by a sampled-data-safe barrier for both runners,
so only the printed QP is guaranteed to keep leaking where it leaks now.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mjsim.cli import EXIT_INPUT, EXIT_OK, EXIT_STUCK, EXIT_UNSAFE, EXIT_UNSTABLE, main
from mjsim.runlog import RunLog
from mjsim.scenario import default_scenario_path

PAPER = default_scenario_path().read_text()

ROTOR_REACH_AT_TILT_LIMIT_M = 0.14
"""Rotor tips reach 0.12 m from the hardpoint's vertical, 0.14 m at the
0.6 rad tilt limit (README, "The vehicles are not points"): a rotor can
only touch an obstacle whose surface is closer than this to a hardpoint."""

PAPER_EXACT_STRIKE_S = 6.0
"""``mjsim fly --paper-exact``: the first rotor strike (UAV 2 on O3) is at
t = 5.759 s, so 5.76 s is the shortest --duration that exits 3 (5.75 s
exits 0); 6.0 s leaves a margin for rounding-level changes of the flight."""

WALL = """
name = "wall"
[formation]
positions = [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]
[target]
position = [10.0, 4.0]
standoff_radius = 1.4142135623730951
[[obstacles]]
center = [6.0, 2.7]
radius = 1.05
[[obstacles]]
center = [6.0, 5.3]
radius = 1.05
[[obstacles]]
center = [6.0, 0.6]
radius = 1.05
[[obstacles]]
center = [6.0, 7.4]
radius = 1.05
[sim]
duration = 13.0
deadlock_time = 3.0
"""
"""Four discs leave 0.5 m gaps, narrower than the payload can shear to
(Section V): the plain QP (``--no-escape``) stops in front of them. At rest
from ~7 s, the deadlock is reported ~3 s later (sim.deadlock_time shortened
from 10 s) or earlier by the KKT detector of the escape layer."""

SAFE_WALL = WALL.replace("[sim]", "[safety]\nobstacle_margin = 0.3\n[sim]")
"""The wall with a 0.3 m obstacle margin: the physics formation stops 0.22 m
short of the discs (with the default 0.1 m it presses to 0.013 m, and the
booms, 0.015 m thick, touch them: 38 contact onsets, exit 3)."""

TOUCHING_PAIR = """
name = "touching-pair"
[formation]
positions = [[1.0, 4.0], [2.0, 2.267949192431123], [3.0, 4.0], [2.0, 5.732050807568877]]
[target]
position = [8.0, 1.0]
standoff_radius = 1.4142135623730951
[[obstacles]]
center = [5.0, 1.0]
radius = 1.0
[[obstacles]]
center = [5.0, 3.0]
radius = 1.0
[guidance]
eta = 1.0
gamma = 3.0
beta_T = 1.0
beta_c = 1.0
w1 = 2.0
w2 = 1.0
u_max = 2.0
[sim]
duration = 15.0
"""
"""tests/test_kinematic.py's counterexample (two touching unit discs, target
behind them): at 100 Hz the QP output chatters and the zero-order hold
leaks through the barrier, clearance -0.024 m by 15 s (from t = 13.42 s),
while the formation still creeps (no deadlock within the run)."""

CHATTER = """
name = "chatter"
[formation]
positions = [[1.6096330906001115, 3.340151664442213], [3.589836897437136, 3.0594509637160545],
             [2.3903669093998885, 4.659848335557787], [0.41016310256286403, 4.9405490362839455]]
[target]
position = [9.033611639792333, 6.798956049991022]
standoff_radius = 1.4142135623730951
[[obstacles]]
center = [7.42923918418356, 4.769351913567827]
radius = 0.3575499114909777
[[obstacles]]
center = [7.863700439502238, 6.388548038569772]
radius = 0.5007485381383519
[[obstacles]]
center = [7.345988503880949, 6.842834924462035]
radius = 0.7920717796720367
[guidance]
eta = 4.078675395661422
gamma = 16.65984637574966
beta_T = 2.083811165032226
beta_c = 3.264186467712231
w1 = 3.723229359457622
w2 = 7.2704250043370875
u_max = 1.7069036909814008
[sim]
duration = 20.0
deadlock_time = 3.0
"""
"""tests/test_kinematic.py's CHATTER_1: at 100 Hz the barrier leaks (clearance
-0.065 m from t = 11.9 s) and the formation comes to rest in front of the
obstacles (deadlock reported at 16.8 s with a 3 s hold)."""

UNSTABLE = PAPER.replace("[sim]", "[flight]\nattitude_kp = 1e7\nattitude_kd = 1e4\n"
                                  "[safety]\nlag_compensation = 0.0\n[sim]")
"""Attitude gains 10^4 times the default: the rotors saturate bang-bang at
every step, the vehicles tumble into each other and the floor, and MuJoCo
reports a bad acceleration (mjWARN_BADQACC) at t = 0.95 s, with every
rotor command finite and inside [0, 10.5] N. (At 1e9 / 1e6 the same
happens; sim.timestep is not used: the plant ignores it, see the report.)
Without the lag compensation: with it (the default 0.08 s) the same gains
fly the first 3 s without a warning (measured 2026-12-17)."""


@pytest.fixture(autouse=True)
def no_figures(monkeypatch: pytest.MonkeyPatch) -> None:
    import mjsim.jobs

    for name in ("write_paper_figures", "fig_edge_drift", "fig_paths_overlay"):
        monkeypatch.setattr(mjsim.jobs, name, lambda *args, **kwargs: None)


def scenario_file(tmp_path: Path, text: str, name: str = "scenario.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def run(argv: list[str], out: Path, capsys: pytest.CaptureFixture[str]
        ) -> tuple[int, dict[str, Any], str, str]:
    """(exit status, metrics.json, stdout, stderr) of one command."""
    code = main([*argv, "--out", str(out)])
    captured = capsys.readouterr()
    return code, json.loads((out / "metrics.json").read_text()), captured.out, captured.err


def assert_stalled(metrics: dict[str, Any], hold: float, duration: float,
                   short_by: float = 3.0) -> None:
    """A deadlock reported after at least one hold time, the centroid still more
    than ``short_by`` [m] from the target at the end."""
    assert metrics["deadlock"] is True
    assert hold <= metrics["deadlock_time_s"] <= duration
    assert metrics["final_centroid_error_m"] > short_by
    assert metrics["converged"] is False


# ---------------------------------------------------------------- mjsim kinematic


def test_kinematic_converged_safe_run_exits_0(tmp_path: Path, capsys) -> None:
    """The baseline: the paper's square with no obstacles reaches its standoff circle."""
    text = PAPER.split("[[obstacles]]")[0] + "[sim]\nduration = 30.0\n"
    code, metrics, _, err = run(["kinematic", scenario_file(tmp_path, text)], tmp_path / "o",
                                capsys)
    assert metrics["converged"] is True and metrics["obstacle_clearance_min_m"] == []
    assert code == EXIT_OK
    assert err == ""


def test_kinematic_leak_through_the_barrier_exits_3_unless_allowed(tmp_path: Path,
                                                                   capsys) -> None:
    path = scenario_file(tmp_path, TOUCHING_PAIR)
    code, metrics, _, err = run(["kinematic", path, "--paper-exact"], tmp_path / "a", capsys)
    assert min(metrics["obstacle_clearance_min_m"]) < -0.01  # a real leak, not rounding
    assert metrics["deadlock"] is False
    assert code == EXIT_UNSAFE
    assert err.startswith("error: safety violated") and "--allow-unsafe" in err

    code, metrics, _, err = run(["kinematic", path, "--paper-exact", "--allow-unsafe"],
                                tmp_path / "b", capsys)
    assert min(metrics["obstacle_clearance_min_m"]) < -0.01
    assert code == EXIT_OK
    assert "has not reached the standoff circle" in err  # said, but not a failure


def test_kinematic_deadlock_exits_4(tmp_path: Path, capsys) -> None:
    # The plain QP (--no-escape): the escape layer would go round the wall's ends.
    code, metrics, out, err = run(["kinematic", scenario_file(tmp_path, WALL), "--no-escape"],
                                  tmp_path / "o", capsys)
    assert_stalled(metrics, hold=3.0, duration=13.0)
    assert min(metrics["obstacle_clearance_min_m"]) > 0  # stalled, but safe
    assert code == EXIT_STUCK
    assert f"deadlock detected at t = {metrics['deadlock_time_s']:.2f} s" in err
    assert "DEADLOCK" in out


def test_kinematic_unsafe_and_stalled_exits_3_and_4_when_unsafe_is_allowed(
        tmp_path: Path, capsys) -> None:
    path = scenario_file(tmp_path, CHATTER)
    code, metrics, _, _ = run(["kinematic", path, "--paper-exact"], tmp_path / "a", capsys)
    assert min(metrics["obstacle_clearance_min_m"]) < -0.01
    assert_stalled(metrics, hold=3.0, duration=20.0, short_by=2.0)
    assert code == EXIT_UNSAFE  # unsafe outranks stalled
    code, metrics, _, err = run(["kinematic", path, "--paper-exact", "--allow-unsafe"],
                                tmp_path / "b", capsys)
    assert metrics["deadlock"] is True
    assert code == EXIT_STUCK  # accepting the leak does not make a deadlock a success
    assert "deadlock detected" in err


# ---------------------------------------------------------------- mjsim fly


def test_fly_paper_exact_rotor_strike_exits_3_unless_allowed(tmp_path: Path, capsys) -> None:
    """Eq. (19) as printed on the plant: the payload polygon clears O3, the rotors do not."""
    argv = ["fly", "--paper-exact", "--duration", str(PAPER_EXACT_STRIKE_S)]
    code, metrics, _, err = run(argv, tmp_path / "a", capsys)
    assert metrics["collisions"] >= 1
    assert min(metrics["hardpoint_clearance_min_m"]) < ROTOR_REACH_AT_TILT_LIMIT_M
    assert min(metrics["obstacle_clearance_min_m"]) > 0  # not the polygon: the rotors
    assert metrics["unstable"] is False
    assert code == EXIT_UNSAFE
    assert err.startswith("error: safety violated")

    code, metrics, _, _ = run([*argv, "--allow-unsafe"], tmp_path / "b", capsys)
    assert metrics["collisions"] >= 1
    assert code == EXIT_OK


def test_fly_deadlock_exits_4(tmp_path: Path, capsys) -> None:
    code, metrics, out, err = run(["fly", scenario_file(tmp_path, SAFE_WALL), "--no-escape"],
                                  tmp_path / "o", capsys)
    assert_stalled(metrics, hold=3.0, duration=13.0)
    assert metrics["collisions"] == 0 and min(metrics["obstacle_clearance_min_m"]) > 0
    assert min(metrics["hardpoint_clearance_min_m"]) > ROTOR_REACH_AT_TILT_LIMIT_M
    assert metrics["altitude_error_max_m"] < 0.1
    assert code == EXIT_STUCK
    assert "deadlock detected" in err and "DEADLOCK" in out


def test_fly_unsafe_and_stalled_exits_3_and_4_when_unsafe_is_allowed(tmp_path: Path,
                                                                      capsys) -> None:
    path = scenario_file(tmp_path, WALL)
    code, metrics, _, _ = run(["fly", path, "--paper-exact"], tmp_path / "a", capsys)
    assert metrics["collisions"] > 0
    assert_stalled(metrics, hold=3.0, duration=13.0)
    assert code == EXIT_UNSAFE
    code, metrics, _, _ = run(["fly", path, "--paper-exact", "--allow-unsafe"], tmp_path / "b",
                              capsys)
    assert metrics["collisions"] > 0 and metrics["deadlock"] is True
    assert code == EXIT_STUCK


@pytest.mark.parametrize("allow_unsafe", [False, True])
def test_fly_physics_blow_up_exits_5(tmp_path: Path, capsys, allow_unsafe: bool) -> None:
    """MuJoCo's own check stops the run; the partial log is kept; --allow-unsafe
    does not accept an unstable run."""
    argv = ["fly", scenario_file(tmp_path, UNSTABLE), "--duration", "3"]
    code, metrics, out, _ = run(argv + ["--allow-unsafe"] * allow_unsafe, tmp_path / "o", capsys)
    assert metrics["unstable"] is True
    assert "simulation unstable" in out and "mjWARN_BADQACC" in out
    assert metrics["duration_s"] < 3.0 - 0.5  # stopped early
    log = RunLog.load(tmp_path / "o" / "log.npz")
    assert math.isclose(log.t[-1], metrics["duration_s"])
    assert np.all(np.isfinite(log.extra["qpos"])) and np.all(np.isfinite(log.p))
    assert code == EXIT_UNSTABLE


# ---------------------------------------------------------------- bad input

BAD_INPUT = [
    ("unknown-key", PAPER.replace("[sim]", "[sim]\ndeadlock_tme = 3.0"), [],
     "error: sim.deadlock_tme: unknown key (got 3.0)"),
    ("bad-value", PAPER.replace("[sim]", "[sim]\ndeadlock_time = -3.0"), [],
     "error: sim.deadlock_time: must be positive (got -3.0)"),
    ("bad-gain", PAPER.replace("[sim]", "[flight]\nattitude_kp = 0.0\n[sim]"), [],
     "error: flight.attitude_kp: must be positive (got 0.0)"),
    ("bad-duration", None, ["--duration", "0"],
     "error: argument --duration: must be a positive finite number, got '0'"),
    ("flag-with-value", None, ["--allow-unsafe=yes"],
     "error: argument --allow-unsafe: ignored explicit argument 'yes'"),
]


@pytest.mark.parametrize("command", ["kinematic", "fly"])
@pytest.mark.parametrize("text, options, message", [c[1:] for c in BAD_INPUT],
                         ids=[c[0] for c in BAD_INPUT])
def test_bad_input_exits_2_with_one_line_before_any_work(tmp_path: Path, capsys, command: str,
                                                         text: str | None, options: list[str],
                                                         message: str) -> None:
    scenario = [] if text is None else [scenario_file(tmp_path, text)]
    out = tmp_path / "out"
    code = main([command, *scenario, *options, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == EXIT_INPUT
    assert captured.err == message + "\n"
    assert captured.out == ""
    assert not (out / "metrics.json").exists() and not (out / "log.npz").exists()


# ---------------------------------------------------------------- the decision table

SAFE_FINISHED = {"unstable": False, "collisions": 0, "obstacle_clearance_min_m": [0.1, 0.2],
                 "altitude_error_max_m": 0.02, "deadlock": False, "deadlock_time_s": None,
                 "converged": True}


def outcome(**changes: Any) -> dict[str, Any]:
    return {**SAFE_FINISHED, **changes}


# (case, metrics, status, status with --allow-unsafe): the README's table, worst first:
# unstable (5) before unsafe (3) before deadlock (4); --allow-unsafe only waives 3.
DECISIONS = [
    ("arrived", outcome(), EXIT_OK, EXIT_OK),
    ("not-arrived", outcome(converged=False), EXIT_OK, EXIT_OK),
    ("no-obstacles", outcome(obstacle_clearance_min_m=[]), EXIT_OK, EXIT_OK),
    ("one-contact", outcome(collisions=1), EXIT_UNSAFE, EXIT_OK),
    ("negative-clearance", outcome(obstacle_clearance_min_m=[0.3, -1e-9]), EXIT_UNSAFE,
     EXIT_OK),
    ("zero-clearance", outcome(obstacle_clearance_min_m=[0.0]), EXIT_UNSAFE, EXIT_OK),
    ("between-samples", outcome(intersample_clearance_min_m=[-0.01]), EXIT_UNSAFE, EXIT_OK),
    ("altitude-lost", outcome(altitude_error_max_m=0.26), EXIT_UNSAFE, EXIT_OK),
    ("altitude-held", outcome(altitude_error_max_m=0.25), EXIT_OK, EXIT_OK),
    ("deadlock", outcome(deadlock=True, deadlock_time_s=12.345, converged=False), EXIT_STUCK,
     EXIT_STUCK),
    ("unsafe-deadlock", outcome(deadlock=True, deadlock_time_s=12.0, collisions=4),
     EXIT_UNSAFE, EXIT_STUCK),
    ("unstable", outcome(unstable=True), EXIT_UNSTABLE, EXIT_UNSTABLE),
    ("unstable-unsafe-deadlock", outcome(unstable=True, collisions=2, deadlock=True,
                                         deadlock_time_s=3.0), EXIT_UNSTABLE, EXIT_UNSTABLE),
    ("kinematic-keys-only", {k: v for k, v in outcome().items()
                             if k not in ("unstable", "collisions", "altitude_error_max_m")},
     EXIT_OK, EXIT_OK),
]


@pytest.mark.parametrize("metrics, status, allowed", [c[1:] for c in DECISIONS],
                         ids=[c[0] for c in DECISIONS])
def test_decision_table(capsys, metrics: dict[str, Any], status: int, allowed: int) -> None:
    """``_exit_status`` on metrics dicts against the README's table, and what it says."""
    from mjsim.cli import _exit_status

    assert _exit_status(dict(metrics), allow_unsafe=False) == status
    err = capsys.readouterr().err
    assert _exit_status(dict(metrics), allow_unsafe=True) == allowed
    err_allowed = capsys.readouterr().err
    unsafe_line = ("error: safety violated (collision or negative obstacle clearance); "
                   "pass --allow-unsafe to accept\n")
    deadlock_line = ("error: run not successful: deadlock detected at t = "
                     f"{metrics['deadlock_time_s'] or 0:.2f} s\n")
    note_line = ("note: the formation has not reached the standoff circle within the run "
                 "(no deadlock detected; try a longer --duration)\n")
    expected = {EXIT_UNSAFE: unsafe_line, EXIT_STUCK: deadlock_line, EXIT_UNSTABLE: ""}
    for code, text in ((status, err), (allowed, err_allowed)):
        if code == EXIT_OK:
            assert text == ("" if metrics["converged"] else note_line)
        else:
            assert text == expected[code]
