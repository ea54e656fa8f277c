"""``mjsim bench``: speed as ratios measured side by side in one process.

* QP: :func:`mjsim.bench_qp.bench_qp` on the states of the paper kinematic run
  (CbfQp vs the same QP in cvxpy).
* Physics: the whole physics run (no video) vs bare ``mj_step`` on the same
  compiled model for the same number of steps, replaying the run's rotor
  commands open loop (:func:`replay_seconds`), so both visit the same states:
  PHYSICS_REPEATS (run, replay) pairs, the two of a pair alternating every
  INTERLEAVE_CHUNK periods (:func:`interleaved_seconds`), so that the
  machine's load swings (seconds long here) fall on both, and once more
  alternating every period (``physics_overhead_ratio_interleaved``, each
  side on caches the other has just used). Until 2026-12-18 a pair ran
  back to back, a whole run then a whole replay, which this machine's load
  split by up to 1.7x (README, "Benchmarks"). With the compiled flight law (numba)
  the numpy kernel is measured too (``numpy_kernel_*``), and so are the
  period loop in Python (one mj_step call per physics step,
  ``python_loop_*``) and the callback loop (a period as one mj_step call with
  the law as MuJoCo's control callback, :mod:`mjsim.step_callback`, the
  samples in Python, ``callback_loop_*``) against the default, the callback
  loop whose clean samples are one compiled call each
  (:mod:`mjsim.fused_sample`), so all four can be compared in one run.
* How many QP steps the primary solver (DAQP) left to OSQP
  (``*_qp_osqp_fallbacks`` of ``*_qp_solves``), in the kinematic run and the
  recorded physics run.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from controllers.cbf_qp import CbfQp
from controllers.flight_compiled import flight_kernel_build, resolve_flight_kernel
from mjsim.bench_qp import bench_qp
from mjsim.control_period import resolve_period_loop
from mjsim.guidance import qp_params
from mjsim.kinematic import run_kinematic
from mjsim.physics import PhysicsOptions, Plant, run_physics
from mjsim.runlog import RunLog, atomic_write_json
from mjsim.scenario import Scenario

PHYSICS_REPEATS = 5
"""Timed (run, replay) pairs, each alternating in chunks; the machine is
shared, so medians are reported."""

_COMPARED_KEYS = ("physics_run_wall_s", "bare_step_wall_s", "physics_overhead_ratio",
                  "physics_overhead_us_per_step", "real_time_factor",
                  "bare_step_real_time_factor", "real_time_factor_vs_bare",
                  "physics_overhead_ratio_interleaved", "qp_failures")
"""The physics keys reported again for the other kernel and period loop."""


def replay_seconds(scenario: Scenario, ctrl: np.ndarray) -> tuple[float, np.ndarray]:
    """Wall time of mj_step alone, replaying a physics run's rotor commands.

    Same compiled model, same initial state, same number of steps, and
    (MuJoCo being deterministic) bit for bit the same trajectory, contacts
    and constraint work as the closed-loop run: the difference between the
    two wall times is what guidance, flight control and logging add. The
    loop body is one row copy into data.ctrl and mj_step.

    Returns:
        (seconds, final qpos) -- the caller checks the qpos against the run's.
    """
    plant = Plant(scenario, scenario.payload.mass)
    model, data = plant.model, plant.data
    ctrl_buffer = data.ctrl
    start = time.perf_counter()
    for row in ctrl:
        ctrl_buffer[:] = row
        mujoco.mj_step(model, data)
    return time.perf_counter() - start, data.qpos.copy()


def interleaved_seconds(scenario: Scenario, options: PhysicsOptions, ctrl: np.ndarray,
                        chunk: int = 1) -> tuple[RunLog, float, np.ndarray]:
    """The closed-loop run and the bare replay of its rotor commands, in
    alternation: after every ``chunk`` control periods of the run, the same
    periods' physics steps are replayed on a second plant (as
    :func:`replay_seconds` does), timed apart (``run_physics``'s
    ``period_hook``). Both then run through the same moments of the
    machine's load, which on a shared machine moves the run's and the
    replay's wall times by tens of percent from one second to the next.
    With ``chunk`` = 1 the two alternate every period, and each runs on the
    caches the other has just filled; :data:`INTERLEAVE_CHUNK` periods are
    long enough for each side to run on its own and short enough for the
    load's swings (seconds) to fall on both.

    Returns:
        (the run's log, whose ``wall_time_s`` leaves the replay out; the
        replay's seconds; the replay's final qpos).
    """
    if chunk < 1:
        raise ValueError(f"interleaved_seconds: chunk must be >= 1 period, got {chunk!r}")
    plant = Plant(scenario, scenario.payload.mass)
    model, data = plant.model, plant.data
    ctrl_buffer = data.ctrl
    substeps = scenario.control_substeps
    bare = [0.0]
    replayed = [0]  # periods replayed so far
    periods = len(ctrl) // substeps

    def replay(k: int) -> None:
        if (k + 1) % chunk and k + 1 < periods:
            return
        rows = ctrl[replayed[0] * substeps:(k + 1) * substeps]
        replayed[0] = k + 1
        start = time.perf_counter()
        for row in rows:
            ctrl_buffer[:] = row
            mujoco.mj_step(model, data)
        bare[0] += time.perf_counter() - start

    log = run_physics(scenario, options, period_hook=replay)
    return log, bare[0], data.qpos.copy()


INTERLEAVE_CHUNK = 100
"""Control periods between the alternations of :func:`interleaved_seconds`'s
chunked measure (1 s simulated, about a third of a second of wall here)."""


def physics_bench(scenario: Scenario, flight_kernel: str,
                  period_loop: str = "auto") -> dict[str, Any]:
    """The physics run against bare ``mj_step``, one flight kernel and period
    loop (``PhysicsOptions.period_loop``).

    One untimed run records data.ctrl at every step; then PHYSICS_REPEATS
    (closed-loop run, open-loop replay of those commands) pairs, the two of
    each pair alternating every :data:`INTERLEAVE_CHUNK` periods
    (:func:`interleaved_seconds`), so that both see the same machine load;
    and one more with the two alternating every period. Medians over the
    pairs are reported, with every pair's two wall times.
    """
    options = PhysicsOptions(record_state=False, flight_kernel=flight_kernel,
                             period_loop=period_loop)
    # The QP run_physics builds for these options (a different one would fly
    # another trajectory, and the replay check below would fail).
    physics_qp = CbfQp(qp_params(scenario, options.with_safety, sampled_data=options.with_safety,
                                 projection_allowance=False))
    recorded = run_physics(scenario, replace(options, record_ctrl=True), qp=physics_qp)
    ctrl = recorded.extra["ctrl"]
    runs, bares, diffs = [], [], []

    def check(log: RunLog, qpos: np.ndarray) -> None:
        if not np.array_equal(log.p, recorded.p):
            raise RuntimeError("physics run is not deterministic: replay would not match")
        diffs.append(float(np.max(np.abs(qpos - recorded.extra["final_qpos"]))))

    for _ in range(PHYSICS_REPEATS):
        log, bare, final_qpos = interleaved_seconds(scenario, options, ctrl,
                                                    chunk=INTERLEAVE_CHUNK)
        check(log, final_qpos)
        runs.append(log.wall_time_s)
        bares.append(bare)
    ratios = [run / bare for run, bare in zip(runs, bares)]
    run_median = float(np.median(runs))
    interleaved, interleaved_bare, final_qpos = interleaved_seconds(scenario, options, ctrl)
    check(interleaved, final_qpos)
    return {
        "flight_kernel": flight_kernel_build(flight_kernel),
        "period_loop": resolve_period_loop(period_loop, resolve_flight_kernel(flight_kernel),
                                           disturbed=False),
        "physics_run_wall_s": run_median,
        "bare_step_wall_s": float(np.median(bares)),
        "physics_steps": len(ctrl),
        "physics_repeats": PHYSICS_REPEATS,
        "interleave_chunk_periods": INTERLEAVE_CHUNK,
        "physics_run_wall_s_samples": runs,
        "bare_step_wall_s_samples": bares,
        "bare_replay_max_qpos_diff": max(diffs),
        "physics_overhead_ratio": float(np.median(ratios)),
        "physics_overhead_us_per_step": float(np.median(
            [(run - bare) / len(ctrl) * 1e6 for run, bare in zip(runs, bares)])),
        "physics_overhead_ratio_interleaved": interleaved.wall_time_s / interleaved_bare,
        "interleaved_run_wall_s": interleaved.wall_time_s,
        "interleaved_bare_wall_s": interleaved_bare,
        "real_time_factor": float(recorded.t[-1]) / run_median,
        "bare_step_real_time_factor": float(recorded.t[-1]) / float(np.median(bares)),
        # The pairs' median of RTF / bare RTF (= bare / run of each pair): the
        # two medians above are of different pairs.
        "real_time_factor_vs_bare": float(np.median(np.divide(bares, runs))),
        "qp_failures": int(recorded.qp_fallback.sum()),
        "physics_qp_osqp_fallbacks": physics_qp.osqp_fallbacks,
        "physics_qp_solves": physics_qp.solves,
    }


def run_bench(scenario: Scenario, out: Path, physics: bool = True,
              flight_kernel: str = "auto") -> dict[str, Any]:
    """Write ``out/bench.json`` and print it.

    The physics keys are those of ``flight_kernel`` (by default the one
    ``mjsim fly`` uses). When that is the compiled law, the numpy kernel, the
    compiled law in the Python period loop and the callback loop without the
    fused samples are measured too, in the same process, under
    ``numpy_kernel_*``, ``python_loop_*`` and ``callback_loop_*`` keys.
    """
    start = time.perf_counter()
    kinematic_qp = CbfQp(qp_params(scenario, with_safety=False))
    kinematic = run_kinematic(scenario, qp=kinematic_qp)
    results: dict[str, Any] = {"scenario": scenario.name,
                               "kinematic_run_wall_s": time.perf_counter() - start,
                               "kinematic_qp_osqp_fallbacks": kinematic_qp.osqp_fallbacks,
                               "kinematic_qp_solves": kinematic_qp.solves}
    results.update(bench_qp(kinematic.p, scenario))
    if physics:
        results.update(physics_bench(scenario, flight_kernel))
        if resolve_flight_kernel(flight_kernel) == "compiled":
            for prefix, kernel, loop in (("callback_loop", flight_kernel, "callback"),
                                         ("python_loop", flight_kernel, "python"),
                                         ("numpy_kernel", "numpy", "auto")):
                other = physics_bench(scenario, kernel, loop)
                results.update({f"{prefix}_{key}": other[key] for key in _COMPARED_KEYS})
    atomic_write_json(out / "bench.json", results)
    for key, value in results.items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    return results
