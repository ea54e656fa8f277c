"""The period loop "fused" (mjsim/fused_sample.py) against its reference, the
"callback" loop (itself held to the Python loop, tests/test_control_period.py):
the clean control samples taken in one compiled call each, with their
period's first step, give the same run bit for bit -- every logged array,
the events, and the guidance layers' own state afterwards -- through the
samples that go back to Python (QP pending, stall candidates, commands near a
barrier row), replans of the escape layer, and a run that blows up.
"""

from __future__ import annotations

import ctypes
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest
from kernel_params import needs_numba
from test_exit_codes import UNSTABLE

import mjsim.fused_sample as fused_module
import mjsim.physics
from controllers.cbf_qp import CbfQp
from controllers.escape import EscapeGuidance
from controllers.guidance_compiled import COMMAND_PENDING, QP_PENDING, STALL
from mjsim import step_callback
from mjsim.guidance import qp_params
from mjsim.physics import PhysicsOptions, Plant, run_physics
from mjsim.scenario import Scenario, load_scenario, parse_scenario

DATA = Path(__file__).parent / "data"


def scenarios() -> dict[str, tuple[Scenario, float]]:
    """(scenario, duration [s]) per case: the paper's run; a campaign field
    (seed 1, scenario 8) whose escape layer finds an equilibrium at t = 4.95 s
    from a stall candidate the compiled sample flagged, and replans; the
    paper's run without the lag compensation (the QP's state is then the
    measured view itself); and a run whose attitude gains make MuJoCo warn
    at t = 0.95 s."""
    paper = load_scenario()
    return {
        "paper": (paper, 6.0),
        "field": (load_scenario(DATA / "seed1-0008.toml"), 7.0),
        "no_lag": (paper.with_overrides(**{"safety.lag_compensation": 0.0}), 4.0),
        "unstable": (parse_scenario(tomllib.loads(UNSTABLE)), 3.0),
    }


class Counted:
    """FusedSamples' samples: how many the compiled calls took, and the codes
    they handed back to Python."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.taken, self.codes, self.instances = 0, [], []
        real_run, real_finish = fused_module.FusedSamples.run, fused_module.FusedSamples.finish
        counted = self

        def run(self, k, stop, after_period):
            if self not in counted.instances:
                counted.instances.append(self)
            first = k
            k, code = real_run(self, k, stop, after_period)
            counted.taken += k - first
            return k, code

        def finish(self, k, code, time):
            counted.codes.append(code)
            return real_finish(self, k, code, time)

        monkeypatch.setattr(fused_module.FusedSamples, "run", run)
        monkeypatch.setattr(fused_module.FusedSamples, "finish", finish)


def fly(scenario: Scenario, duration: float, loop: str, monkeypatch: pytest.MonkeyPatch
        ) -> tuple:
    """(the log, the guidance layers' state after the run) of a run."""
    options = PhysicsOptions(duration=duration, period_loop=loop, record_ctrl=True)
    qp = CbfQp(qp_params(scenario, True, sampled_data=True, projection_allowance=False))
    guides: list[EscapeGuidance] = []

    class Recorded(EscapeGuidance):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            guides.append(self)

    monkeypatch.setattr(mjsim.physics, "EscapeGuidance", Recorded)
    log = run_physics(scenario, options, qp=qp)
    (guide,) = guides
    state = (qp.solves, qp.osqp_fallbacks, qp.relaxations, qp.failures, qp._lower_changed,
             qp._rows_finite, qp._kernel.nearest_h, guide.goal, guide._clf.target,
             guide._flown)
    return log, state


@needs_numba
@pytest.mark.parametrize("name", ["paper", "field", "no_lag", "unstable"])
def test_fused_run_is_bit_identical_to_the_callback_loop(name: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    scenario, duration = scenarios()[name]
    reference, reference_state = fly(scenario, duration, "callback", monkeypatch)
    counted = Counted(monkeypatch)
    log, state = fly(scenario, duration, "fused", monkeypatch)
    a, b = reference.arrays(), log.arrays()
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(b[key], a[key], err_msg=key, strict=True)
    assert log.events == reference.events
    # The layers' state the compiled calls hand over in sum: the QP's counters
    # and flags, the goal, and the flown path point by point.
    assert len(state[-1]) >= 5
    assert state == reference_state
    samples = len(log.t)
    assert len(counted.instances) == 1
    # The comparison covered the compiled calls and the samples they hand back.
    assert counted.taken > 0.75 * samples, (counted.taken, samples)
    pending = set(counted.codes)
    if name == "field":
        assert any(code & STALL for code in pending)
        assert log.extra["escape_detections_s"].size >= 1  # and a replan
    if name in ("paper", "field"):
        assert any(code & QP_PENDING for code in pending)
        assert any(code & COMMAND_PENDING for code in pending)
    if name == "unstable":
        assert int(log.extra["unstable"]) == 1 and "simulation unstable" in " ".join(log.events)
    else:
        assert int(log.extra["unstable"]) == 0


@needs_numba
def test_fused_run_with_state_recorded_matches_the_python_loop() -> None:
    """qpos at every sample (written by the compiled call) and the rest of the
    log, against the Python period loop."""
    scenario = load_scenario()
    logs = [run_physics(scenario, PhysicsOptions(duration=2.0, period_loop=loop,
                                                 record_state=True))
            for loop in ("python", "fused")]
    a, b = logs[0].arrays(), logs[1].arrays()
    for key in a:
        np.testing.assert_array_equal(b[key], a[key], err_msg=key, strict=True)
    assert np.all(np.any(b["qpos"] != 0.0, axis=1))  # every sample's row written


@needs_numba
def test_period_hook_sees_every_period_once_in_order_and_an_exception_leaves_nothing_active(
        ) -> None:
    """``period_hook(k)`` after each period k, as the Python loop calls it; an
    exception raised in it mid-run (inside a run of compiled samples) clears
    the active period and restores the previous control callback."""
    scenario = load_scenario()
    seen: list[int] = []
    run_physics(scenario, PhysicsOptions(duration=1.0, period_loop="fused"),
                period_hook=seen.append)
    assert seen == list(range(100))

    def hook(k: int) -> None:
        if k == 40:
            raise KeyboardInterrupt

    previous = mujoco.get_mjcb_control()
    with pytest.raises(KeyboardInterrupt):
        run_physics(scenario, PhysicsOptions(duration=1.0, period_loop="fused"),
                    period_hook=hook)
    assert step_callback.active_slot()[0] == 0
    assert mujoco.get_mjcb_control() is previous


@needs_numba
def test_the_layout_reads_the_simulation_time() -> None:
    """The double at ``time_offset`` is ``data.time`` as the plant steps."""
    plant = Plant(load_scenario(), 0.5)
    offset = step_callback.mjdata_layout().time_offset
    for _ in range(3):
        mujoco.mj_step(plant.model, plant.data, nstep=7)
        value = ctypes.c_double.from_address(plant.data._address + offset).value
        assert value == plant.data.time > 0.0


@needs_numba
def test_fused_samples_refuse_arrays_they_could_not_read() -> None:
    """The context is built from checked arrays: a strided log row is refused."""
    with pytest.raises(ValueError, match="FusedSamples: t must be C-contiguous"):
        fused_module._address(np.zeros(10)[::2], "t", (5,))
