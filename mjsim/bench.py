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


def bare_step_seconds(scenario: Scenario, steps: int, gravity: bool = True) -> float:
    """Wall time of ``steps`` calls of mj_step on the compiled scene.

    With gravity the rotors hold the ``hover`` key open loop: the ring is an
    unstable equilibrium, the vehicles tumble within a second and the rest of
    the steps are taken with floor contacts. Without gravity (and zero ctrl)
    the formation floats where it started, contact-free like a good flight,
    which is the fairer lower bound for the per-step cost.
    """
    plant = Plant(scenario, scenario.payload.mass)
    model, data = plant.model, plant.data
    if gravity:
        key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "hover")
        data.ctrl[:] = model.key_ctrl[key]
    else:
        model.opt.gravity[:] = 0.0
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
        floating = bare_step_seconds(scenario, steps, gravity=False)
        results.update({
            "physics_run_wall_s": log.wall_time_s,
            "bare_step_wall_s": bare,
            "bare_step_contact_free_wall_s": floating,
            "physics_steps": steps,
            "physics_overhead_ratio": log.wall_time_s / bare,
            "physics_overhead_ratio_contact_free": log.wall_time_s / floating,
            "real_time_factor": float(log.t[-1]) / log.wall_time_s,
        })
    atomic_write_json(out / "bench.json", results)
    for key, value in results.items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    return results
