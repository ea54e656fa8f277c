"""``mjsim bench``'s physics comparison on a short run: what it reports must be
what it measured (an independent replay, its samples, its own medians)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from kernel_params import KERNELS

from controllers.flight_compiled import flight_kernel_build
from mjsim.bench import INTERLEAVE_CHUNK, PHYSICS_REPEATS, physics_bench
from mjsim.scenario import load_scenario


@pytest.mark.parametrize("kernel", KERNELS)
def test_physics_bench_replays_the_run_exactly_and_reports_its_samples(kernel: str) -> None:
    scenario = load_scenario().with_overrides(**{"sim.duration": 0.3})
    result = physics_bench(scenario, kernel)
    # The open-loop replay of the recorded rotor commands ends on the run's
    # exact state: same model, same states, rotor actuators only.
    assert result["bare_replay_max_qpos_diff"] == 0.0
    assert result["physics_steps"] == 300
    assert result["flight_kernel"] == flight_kernel_build(kernel)
    # The compiled law runs a period as one mj_step call (mjsim/step_callback.py),
    # its clean samples as one compiled call each (mjsim/fused_sample.py).
    assert result["period_loop"] == ("fused" if kernel == "compiled" else "python")
    runs, bares = result["physics_run_wall_s_samples"], result["bare_step_wall_s_samples"]
    assert len(runs) == len(bares) == PHYSICS_REPEATS
    assert result["physics_run_wall_s"] == float(np.median(runs))
    assert result["physics_overhead_ratio"] == float(np.median(np.divide(runs, bares)))
    assert result["physics_overhead_ratio_interleaved"] == (
        result["interleaved_run_wall_s"] / result["interleaved_bare_wall_s"])
    assert result["interleave_chunk_periods"] == INTERLEAVE_CHUNK
    assert result["real_time_factor"] == pytest.approx(0.3 / result["physics_run_wall_s"])
    assert result["bare_step_real_time_factor"] == pytest.approx(0.3 / result["bare_step_wall_s"])
    assert result["real_time_factor_vs_bare"] == float(np.median(np.divide(bares, runs)))
    assert result["qp_failures"] == 0
    assert result["physics_qp_solves"] == 31


@pytest.mark.parametrize("chunk", [1, 7, 100])
def test_interleaved_replay_replays_every_step_once_in_chunks(chunk: int) -> None:
    """interleaved_seconds alternates run and replay every ``chunk`` periods
    (30 periods: whole chunks and a short last one, or one chunk of all);
    the replay must end on the recorded run's exact state, which it reaches
    only by taking every recorded step once, in order."""
    from dataclasses import replace

    from mjsim.bench import interleaved_seconds
    from mjsim.physics import PhysicsOptions, run_physics

    scenario = load_scenario().with_overrides(**{"sim.duration": 0.3})
    options = PhysicsOptions(record_state=False)
    recorded = run_physics(scenario, replace(options, record_ctrl=True))
    log, bare, final_qpos = interleaved_seconds(scenario, options, recorded.extra["ctrl"],
                                                chunk=chunk)
    np.testing.assert_array_equal(final_qpos, recorded.extra["final_qpos"])
    np.testing.assert_array_equal(log.p, recorded.p)
    assert bare > 0


def test_period_hook_runs_after_each_period_and_leaves_the_run_unchanged() -> None:
    """run_physics's period_hook is called once per control period, in order,
    and a hook that steps another plant (as the bench's interleaved replay
    does) changes nothing in the run's log."""
    from mjsim.physics import PhysicsOptions, Plant, run_physics

    scenario = load_scenario().with_overrides(**{"sim.duration": 0.2})
    options = PhysicsOptions(record_state=False)
    other = Plant(scenario, scenario.payload.mass)
    calls = []

    def hook(k: int) -> None:
        calls.append(k)
        mujoco.mj_step(other.model, other.data, nstep=5)

    hooked, plain = run_physics(scenario, options, period_hook=hook), run_physics(scenario, options)
    assert calls == list(range(20))
    a, b = hooked.arrays(), plain.arrays()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_qp_bench_reports_the_least_of_its_passes_and_checks_cvxpy() -> None:
    """bench_qp on 60 states of the paper run: each side's median is the least
    of its QP_ROUNDS passes' medians, the speed-up is their ratio, and cvxpy's
    answers agree with CbfQp's optimum (an independent modelling and solver)."""
    from mjsim.bench_qp import QP_ROUNDS, bench_qp
    from mjsim.kinematic import run_kinematic

    scenario = load_scenario()
    states = run_kinematic(scenario.with_overrides(**{"sim.duration": 6.0})).p[:60]
    result = bench_qp(states, scenario, cvxpy_stride=6)
    ours, theirs = result["control_step_median_us_rounds"], result["cvxpy_step_median_us_rounds"]
    assert result["qp_rounds"] == QP_ROUNDS == len(ours) == len(theirs)
    assert result["control_step_median_us"] == min(ours) > 0
    assert result["cvxpy_step_median_us"] == min(theirs) > 0
    assert result["speedup_vs_cvxpy"] == result["cvxpy_step_median_us"] / min(ours)
    assert (result["states_cbf_qp"], result["states_cvxpy"]) == (60, 10)
    assert result["cvxpy_infeasible"] == 0 and result["qp_fallbacks_daqp"] == 0
    assert result["objective_max_rel_diff_optimal"] < 1e-3
