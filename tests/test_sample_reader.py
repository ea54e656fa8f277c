"""mjsim.sample_reader against MuJoCo's own mj_objectVelocity, bit for bit,
and its soundness flag against the warnings and states that must raise it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjsim.physics import Plant
from mjsim.sample_reader import WATCHED_WARNINGS, SampleReader, _read_compiled
from mjsim.scenario import load_scenario

READERS = [False] + ([True] if _read_compiled is not None else [])


@pytest.fixture(scope="module")
def plant() -> Plant:
    scenario = load_scenario()
    return Plant(scenario, scenario.payload.mass)


def _random_states(plant: Plant, count: int, seed: int):
    """Random positions (perturbed from the assembled ring) and large random
    velocities, each made current by mj_step1 or mj_forward in turn."""
    model, data = plant.model, plant.data
    rng = np.random.default_rng(seed)
    start = data.qpos.copy()
    for trial in range(count):
        data.qpos[:] = start + rng.normal(size=model.nq) * 0.05
        mujoco.mj_normalizeQuat(model, data.qpos)
        data.qvel[:] = rng.normal(size=model.nv) * 3.0
        (mujoco.mj_step1 if trial % 2 else mujoco.mj_forward)(model, data)
        yield trial
    data.qpos[:] = start
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)


@pytest.mark.parametrize("compiled", READERS)
def test_hardpoint_state_is_mujocos_bit_for_bit(plant: Plant, compiled: bool) -> None:
    """Position and velocity of every hardpoint equal site_xpos and
    mj_objectVelocity(mjOBJ_SITE, world frame) exactly, on 200 random states
    with angular rates of several rad/s (the lever-arm term is large)."""
    reader = SampleReader(plant.model, plant.data, plant.ids.hardpoint_sites, compiled=compiled)
    assert reader.compiled is compiled
    position, velocity = np.zeros((4, 3)), np.zeros((4, 3))
    lever = 0.0
    for _ in _random_states(plant, 200, seed=3):
        assert reader.read(position, velocity)
        expected = plant.hardpoint_velocities()
        np.testing.assert_array_equal(position, plant.hardpoints())
        np.testing.assert_array_equal(velocity, expected)
        # The rotation about the root's centre of mass contributes (not only v_c).
        bodies = plant.model.site_bodyid[plant.ids.hardpoint_sites]
        lever = max(lever, float(np.abs(expected - plant.data.cvel[bodies, 3:]).max()))
    assert lever > 0.1


@pytest.mark.parametrize("compiled", READERS)
def test_soundness_flag(plant: Plant, compiled: bool) -> None:
    """False for each watched warning counted and for a NaN or inf qpos; True
    for an unwatched warning (a bad ctrl, which MuJoCo zeroes) and a sound state."""
    model, data = plant.model, plant.data
    reader = SampleReader(model, data, plant.ids.hardpoint_sites, compiled=compiled)
    position, velocity = np.zeros((4, 3)), np.zeros((4, 3))
    mujoco.mj_forward(model, data)
    assert reader.read(position, velocity) and reader.warnings() == []
    for warning in WATCHED_WARNINGS:
        data.warning[int(warning)].number = 2
        assert not reader.read(position, velocity)
        assert reader.warnings() == [f"MuJoCo warning {warning.name} (2x)"]
        data.warning[int(warning)].number = 0
    data.warning[int(mujoco.mjtWarning.mjWARN_BADCTRL)].number = 1
    assert reader.read(position, velocity)
    data.warning[int(mujoco.mjtWarning.mjWARN_BADCTRL)].number = 0
    for bad in (np.nan, np.inf, -np.inf):
        saved = data.qpos[5]
        data.qpos[5] = bad
        assert not reader.read(position, velocity)
        data.qpos[5] = saved
    assert reader.read(position, velocity)
