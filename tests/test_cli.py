"""The command line: bad input is one line naming the field, exit 2, no
traceback; run-time failures are visible; deadlock is not a success."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers.cbf_qp import CbfQp
from controllers.osqp_session import OsqpSolution
from mjsim.cli import EXIT_INPUT, main
from mjsim.guidance import qp_params
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics
from mjsim.scenario import default_scenario_path, load_scenario

PAPER = default_scenario_path().read_text()


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _replace(old: str, new: str) -> str:
    assert old in PAPER, old
    return PAPER.replace(old, new, 1)


# (command builder, fragment the one-line message must contain)
OPTION_CASES = [
    ("duration-negative", ["kinematic", "--duration", "-1"], "--duration"),
    ("duration-nan", ["kinematic", "--duration", "nan"], "--duration"),
    ("duration-text", ["kinematic", "--duration", "ten"], "'ten'"),
    ("payload-negative", ["fly", "--payload-mass", "-0.5"], "--payload-mass"),
    ("payload-inf", ["fly", "--payload-mass", "inf"], "--payload-mass"),
    ("compensation", ["fly", "--compensation", "magic"], "--compensation"),
    ("flight-kernel", ["fly", "--flight-kernel", "cuda"], "--flight-kernel"),
    ("unknown-command", ["hover"], "invalid choice: 'hover'"),
    ("missing-out", ["kinematic"], "--out"),
]


@pytest.mark.parametrize("argv, fragment", [c[1:] for c in OPTION_CASES],
                         ids=[c[0] for c in OPTION_CASES])
def test_bad_options(tmp_path: Path, capsys, argv: list[str], fragment: str) -> None:
    if "--out" not in argv and argv[0] in ("kinematic", "fly") and fragment != "--out":
        argv = argv + ["--out", str(tmp_path / "out")]
    assert main(argv) == EXIT_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert fragment in err


SCENARIO_CASES = [
    ("missing-file", None, "file not found"),
    ("not-toml", "name = [", "not valid TOML"),
    ("unknown-key", PAPER + "\nbogus = 1\n", "bogus: unknown key"),
    ("wrong-type", _replace("eta = 5.0", 'eta = "five"'), "guidance.eta: expected a number"),
    ("nan", _replace("gamma = 10.0", "gamma = nan"), "guidance.gamma: must be finite"),
    ("non-convex", _replace("[3.0, 3.0]", "[1.5, 4.0]"), "formation.positions"),
    ("obstacle-overlap", _replace("center = [6.0, 5.6]", "center = [3.2, 4.0]"),
     "obstacles[0]: start not in the safe set"),
    ("target-in-obstacle", _replace("position = [10.0, 4.0]", "position = [7.5, 4.1]"),
     "lies inside this obstacle"),
    ("delta-order", _replace("delta_min = 1.0", "delta_min = 3.9"), "guidance.delta_min"),
    ("control-period", _replace("control_rate = 100.0", "control_rate = 300.0"),
     "guidance.control_rate"),
    ("negative-payload", PAPER + "\n[payload]\nmass = -1.0\n", "payload.mass: must be >= 0"),
]


@pytest.mark.parametrize("text, fragment", [c[1:] for c in SCENARIO_CASES],
                         ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenarios_through_every_command(tmp_path: Path, capsys, text: str | None,
                                             fragment: str) -> None:
    path = str(tmp_path / "missing.toml") if text is None else _write(tmp_path, text)
    for command in (["kinematic"], ["fly"], ["model"], ["bench"]):
        out = tmp_path / "scene.xml" if command == ["model"] else tmp_path / "out"
        assert main(command + [path, "--out", str(out)]) == EXIT_INPUT, command
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and fragment in err, (command, err)


def test_unwritable_out_is_rejected_before_any_work(tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert main(["kinematic", "--out", str(blocker / "sub")]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert err.startswith("error: --out: cannot write to") and err.count("\n") == 1


def test_bad_input_in_a_real_process_prints_no_traceback(tmp_path: Path) -> None:
    path = _write(tmp_path, _replace("eta = 5.0", "eta = -5.0"))
    result = subprocess.run([sys.executable, "-m", "mjsim.cli", "kinematic", path, "--out",
                             str(tmp_path / "o")], capture_output=True, text=True, check=False,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert result.returncode == EXIT_INPUT
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert lines == ["error: guidance.eta: must be positive (got -5.0)"]


class _FailingSolver:
    """Stands in for the OSQP session and never converges: what a broken solve looks like."""

    def __init__(self, real) -> None:
        self.real = real

    def update(self, ax, lower, upper) -> bool:
        return self.real.update(ax, lower, upper)

    def solve(self, eps=None, max_iter=None) -> OsqpSolution:
        result = self.real.solve(eps=eps, max_iter=max_iter)
        return OsqpSolution(7, "maximum iterations reached",  # OSQP_MAX_ITER_REACHED
                            result.iterations, np.full_like(result.x, np.nan),
                            np.full_like(result.y, np.nan))


def test_injected_solver_failure_is_counted_logged_and_falls_back(tmp_path: Path) -> None:
    scenario = load_scenario().with_overrides(**{"sim.duration": 0.5})
    qp = CbfQp(qp_params(scenario, with_safety=False), solver="osqp")  # OSQP every step
    qp.solve(scenario.formation.array)  # create the OSQP instance
    qp._osqp.session = _FailingSolver(qp._osqp.session)
    qp._osqp.setup = lambda A, lower, upper: None  # keep it broken through the recovery steps
    log = run_kinematic(scenario, qp=qp)
    metrics = compute_metrics(log, scenario)
    # Every sample of the run failed; the warm-up solve before the swap did not.
    assert metrics["qp_failures"] == len(log.t) == qp.failures
    assert np.all(log.u == 0.0)  # fallback: hover, Theorem 4's feasible input
    assert np.all(log.p == scenario.formation.array)
    assert log.events[0].startswith("t=0.000 s: QP maximum iterations reached")
    assert "fallback u = 0" in log.events[0]
    assert log.events[-1] == f"... {metrics['qp_failures']} QP fallbacks in total"


def test_instability_stops_the_run_with_a_message_and_a_partial_log(tmp_path: Path, capsys,
                                                                     monkeypatch) -> None:
    """A state that turns non-finite mid-run (injected after 1.5 s of steps) must
    stop the run with a message, keep the log up to there, and exit 5."""
    import mujoco

    import mjsim.physics
    from mjsim.cli import EXIT_UNSTABLE
    from mjsim.runlog import RunLog

    calls = {"n": 0}

    def diverging(real_step):
        def step(model, data, *args, nstep=1):  # one step at a time, counted
            for _ in range(nstep):
                real_step(model, data, *args)
                calls["n"] += 1
                if calls["n"] == 1500:
                    data.qpos[0] = np.nan
        return step

    # The runner finishes each period's first step with mj_step2, the rest with
    # mj_step (one call per step, or one with nstep under the control callback).
    for name in ("mj_step", "mj_step2"):
        monkeypatch.setattr(mjsim.physics.mujoco, name, diverging(getattr(mujoco, name)))
    code = main(["fly", "--out", str(tmp_path / "out"), "--duration", "5"])
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    log = RunLog.load(tmp_path / "out" / "log.npz")
    assert code == EXIT_UNSTABLE
    assert metrics["unstable"] is True
    # MuJoCo's own position check (in the next mj_step1) catches the NaN and resets.
    assert "simulation unstable" in out and "mjWARN_BADQPOS" in out
    # Partial: samples up to the last good one (t = 1.49 s), all finite.
    assert log.t[-1] == pytest.approx(1.49)
    assert np.all(np.isfinite(log.extra["qpos"]))


def test_python_dash_m_mjsim_is_the_mjsim_command(tmp_path: Path) -> None:
    """``python -m mjsim`` runs the same entry point as the ``mjsim`` script:
    a bad value exits 2 with the same one line."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[formation]\npositions = 3\n[target]\nposition = [0, 0]\n"
                   "standoff_radius = 1.0\n")
    result = subprocess.run([sys.executable, "-m", "mjsim", "kinematic", str(bad), "--out",
                             str(tmp_path / "out")], check=False, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2
    assert result.stderr.startswith("error: formation.positions:") and \
        result.stderr.count("\n") == 1, result.stderr
