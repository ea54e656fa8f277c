"""``mjsim bench``: speed as ratios measured side by side in one process.

* QP: :func:`mjsim.bench_qp.bench_qp` on the states of the paper kinematic run
  (CbfQp vs the same QP in cvxpy).
* Physics: the whole physics run (no video) vs bare ``mj_step`` on the same
  compiled model for the same number of steps.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import mujoco

from mjsim.bench_qp import bench_qp
from mjsim.kinematic import run_kinematic
from mjsim.physics import PhysicsOptions, Plant, run_physics
from mjsim.runlog import atomic_write_json
from mjsim.scenario import Scenario


def bare_step_seconds(scenario: Scenario, steps: int) -> float:
    """Wall time of ``steps`` calls of mj_step on the compiled scene, hover ctrl."""
    plant = Plant(scenario, scenario.payload.mass)
    model, data = plant.model, plant.data
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "hover")
    if key >= 0:
        data.ctrl[:] = model.key_ctrl[key]
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return time.perf_counter() - start


def run_bench(scenario: Scenario, out: Path, physics: bool = True) -> dict[str, Any]:
    """Write ``out/bench.json`` and print it."""
    start = time.perf_counter()
    kinematic = run_kinematic(scenario)
    results: dict[str, Any] = {"scenario": scenario.name,
                               "kinematic_run_wall_s": time.perf_counter() - start}
    results.update(bench_qp(kinematic.p, scenario))
    if physics:
        log = run_physics(scenario, PhysicsOptions(record_state=False))
        steps = (len(log.t) - 1) * scenario.control_substeps
        bare = bare_step_seconds(scenario, steps)
        results.update({
            "physics_run_wall_s": log.wall_time_s,
            "bare_step_wall_s": bare,
            "physics_steps": steps,
            "physics_overhead_ratio": log.wall_time_s / bare,
            "real_time_factor": float(log.t[-1]) / log.wall_time_s,
        })
    atomic_write_json(out / "bench.json", results)
    for key, value in results.items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    return results
