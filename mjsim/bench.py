"""``mjsim bench``: speed as ratios measured side by side in one process.

* QP: :func:`mjsim.bench_qp.bench_qp` on the states of the paper kinematic run
  (CbfQp vs the same QP in cvxpy).
* Physics: the whole physics run (no video) vs bare ``mj_step`` on the same
  compiled model for the same number of steps, replaying the run's rotor
  commands open loop (:func:`replay_seconds`), so both visit the same states.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjsim.bench_qp import bench_qp
from mjsim.kinematic import run_kinematic
from mjsim.physics import PhysicsOptions, Plant, run_physics
from mjsim.runlog import atomic_write_json
from mjsim.scenario import Scenario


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


def run_bench(scenario: Scenario, out: Path, physics: bool = True) -> dict[str, Any]:
    """Write ``out/bench.json`` and print it."""
    start = time.perf_counter()
    kinematic = run_kinematic(scenario)
    results: dict[str, Any] = {"scenario": scenario.name,
                               "kinematic_run_wall_s": time.perf_counter() - start}
    results.update(bench_qp(kinematic.p, scenario))
    if physics:
        # The run logs data.ctrl at every step for the replay (one row copy
        # per step, counted against the run).
        log = run_physics(scenario, PhysicsOptions(record_state=False, record_ctrl=True))
        bare, final_qpos = replay_seconds(scenario, log.extra["ctrl"])
        results.update({
            "physics_run_wall_s": log.wall_time_s,
            "bare_step_wall_s": bare,
            "physics_steps": int(len(log.extra["ctrl"])),
            "bare_replay_max_qpos_diff": float(np.max(np.abs(final_qpos
                                                             - log.extra["final_qpos"]))),
            "physics_overhead_ratio": log.wall_time_s / bare,
            "physics_overhead_us_per_step": (log.wall_time_s - bare) / len(log.extra["ctrl"]) * 1e6,
            "real_time_factor": float(log.t[-1]) / log.wall_time_s,
            "qp_failures": int(log.qp_fallback.sum()),
        })
    atomic_write_json(out / "bench.json", results)
    for key, value in results.items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    return results
