"""A control period as one mj_step call with the compiled law as MuJoCo's
control callback (mjsim/step_callback.py), against its independent reference:
the Python period loop (one mj_step call per step, the same compiled law
called from Python). Exact means bit for bit: the same compiled arithmetic on
the same states, in the same order.
"""

from __future__ import annotations

import ctypes
import dataclasses
import tomllib
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from kernel_params import needs_numba
from test_exit_codes import WALL
from test_polygon_runs import wedge_scenario

from controllers.flight import FlightController
from controllers.flight_compiled import CompiledFlightKernel
from mjsim import step_callback
from mjsim.control_period import ControlPeriod, resolve_period_loop
from mjsim.physics import PhysicsOptions, Plant, flight_gains, run_physics
from mjsim.scenario import Scenario, load_scenario, parse_scenario
from mjsim.step_callback import (
    CONTEXT_SIZE,
    X_CONTACT,
    X_CONTACT_GEOM,
    X_CONTACT_SIZE,
    X_NCON,
    ContactSlots,
)


def wall_scenario() -> Scenario:
    """Two discs across the route with a 0.5 m gap: the 2 m formation hits them
    (tests/test_exit_codes.py; eq. (19) as printed strikes at ~5 s)."""
    return parse_scenario(tomllib.loads(WALL))


class HeldCommandFlight:
    """The physics runner's plant, law and ControlPeriod under a held command
    (no QP), for stepping the two period loops side by side."""

    def __init__(self, scenario: Scenario, loop: str, record_ctrl: bool,
                 periods: int) -> None:
        self.plant = plant = Plant(scenario, scenario.payload.mass)
        model, ids = plant.model, plant.ids
        controller = FlightController(plant.params, flight_gains(scenario, "none"),
                                      payload_share=plant.payload_mass / 4)
        self.kernel = CompiledFlightKernel(controller)
        self.z_ref = np.full(4, scenario.formation.altitude + plant.params.hardpoint_offset)
        self.kernel.set_reference(np.zeros((4, 2)), self.z_ref)
        qpos_rows = (ids.qpos_adr[:, None] + np.arange(7)).T.copy()
        qvel_rows = (ids.qvel_adr[:, None] + np.arange(6)).T.copy()
        bound = (plant.data.qpos, plant.data.qvel, qpos_rows, qvel_rows, plant.rotor_ctrl_view())
        substeps = scenario.control_substeps
        self.ctrl_log = np.zeros((periods * substeps, model.nu)) if record_ctrl else None
        moving = {int(g) for g in np.concatenate([ids.vehicle_geoms.ravel(), ids.boom_geoms])}
        self.period = ControlPeriod(
            model, plant.data, substeps, self.kernel.bind(*bound),
            np.asarray(ids.hardpoint_sites), {int(g) for g in ids.obstacle_geoms}, moving,
            ctrl_log=self.ctrl_log,
            compiled_law=self.kernel.law_arguments(*bound) if loop == "callback" else None)
        assert (self.period.callback is not None) == (loop == "callback")
        self.xy = np.zeros((substeps, 4, 2))
        mujoco.mj_step1(model, plant.data)

    def run(self, v_ref: np.ndarray) -> None:
        self.kernel.set_reference(v_ref, self.z_ref)
        self.period.run(self.xy)


@needs_numba
@pytest.mark.parametrize("record_ctrl", [False, True])
def test_callback_periods_match_the_python_loop_step_by_step_through_contacts(
        record_ctrl: bool) -> None:
    """The wall scenario's plant flown into the discs under a held 1.5 m/s command,
    backed off and flown in again (so pairs touch, let go and touch again): after
    every period the state, ctrl, every step's hardpoint xy, the clip and
    contact-onset counts and the ctrl log agree bit for bit."""
    scenario = wall_scenario()
    periods = 400
    python, callback = (HeldCommandFlight(scenario, loop, record_ctrl, periods)
                        for loop in ("python", "callback"))
    forward, back = np.tile([1.5, 0.0], (4, 1)), np.tile([-1.0, 0.0], (4, 1))
    with step_callback.installed():
        for k in range(periods):
            v_ref = back if 250 <= k < 300 else forward
            python.run(v_ref)
            callback.run(v_ref)
            a, b = python.plant.data, callback.plant.data
            np.testing.assert_array_equal(b.qpos, a.qpos, err_msg=f"period {k}")
            np.testing.assert_array_equal(b.qvel, a.qvel, err_msg=f"period {k}")
            np.testing.assert_array_equal(b.ctrl, a.ctrl, err_msg=f"period {k}")
            np.testing.assert_array_equal(callback.xy, python.xy, err_msg=f"period {k}")
            assert (callback.period.saturated, callback.period.contact_events,
                    callback.period.steps) == (python.period.saturated,
                                               python.period.contact_events, python.period.steps)
    # The comparison had something to compare: contacts made and broken, rotors clipped.
    assert python.period.contact_events >= 2
    assert python.period.saturated > 0
    if record_ctrl:
        np.testing.assert_array_equal(callback.ctrl_log, python.ctrl_log)
        assert np.all(python.ctrl_log.any(axis=1))  # every row written


@needs_numba
@pytest.mark.parametrize(("name", "with_safety", "duration"),
                         [("paper", True, 1.5), ("wall", False, 6.0), ("wedge", False, 8.0)])
def test_callback_run_is_bit_identical_to_the_python_loop(name: str, with_safety: bool,
                                                          duration: float) -> None:
    """Whole runs, every logged array (per-step clearances, collisions, saturation,
    the ctrl log and final state included): the default paper run (no contact) and
    eq. (19) as printed on the wall scenario (rotors strike the discs, 20 onsets)
    and on the wedge of tests/test_polygon_runs.py (a boom grazes it: 194 onsets,
    34 steps where a pair has two contacts)."""
    scenario = {"paper": load_scenario, "wall": wall_scenario,
                "wedge": lambda: wedge_scenario(duration)}[name]()
    logs = [run_physics(scenario, PhysicsOptions(duration=duration, with_safety=with_safety,
                                                 record_ctrl=True, period_loop=loop))
            for loop in ("python", "callback")]
    a, b = logs[0].arrays(), logs[1].arrays()
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(b[key], a[key], err_msg=key, strict=True)
    assert (int(a["collisions"]) > 0) == (name != "paper")
    assert a["ctrl"].shape == (int(round(duration * 1000)), 16)


@needs_numba
def test_callback_is_installed_for_the_loop_only_and_restored_after_an_exception(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A callback set before the run (a ctypes one: MuJoCo's model compiler calls it
    too) is back after a run that fails inside a period, and is not called while
    the run's is set. During a period the compiled callback steers only the run's
    own mjData: a second MjData stepped there keeps its ctrl; installed but idle
    (outside a period), it does nothing to any."""
    calls = []
    previous = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(
        lambda model, data: calls.append(data))
    other = Plant(load_scenario(), 0.0)
    other_ctrl = other.data.ctrl.copy()
    periods = []
    real_step = mujoco.mj_step

    def failing_step(model, data, nstep=1):
        assert mujoco.get_mjcb_control() is step_callback.compiled_callback()
        assert step_callback._ACTIVE[0] != 0
        real_step(model, data, nstep=nstep)
        real_step(other.model, other.data, nstep=3)  # not the period's mjData
        periods.append(len(calls))
        if len(periods) == 3:
            raise RuntimeError("boom")

    mujoco.set_mjcb_control(previous)
    try:
        monkeypatch.setattr(mujoco, "mj_step", failing_step)
        with pytest.raises(RuntimeError, match="boom"):
            run_physics(load_scenario(), PhysicsOptions(duration=1.0, period_loop="callback"))
        monkeypatch.undo()
        assert mujoco.get_mjcb_control() is previous
        assert step_callback._ACTIVE[0] == 0
        assert len(periods) == 3 and len(set(periods)) == 1  # no call during the loop
        np.testing.assert_array_equal(other.data.ctrl, other_ctrl)
        before = len(calls)
        mujoco.mj_forward(other.model, other.data)
        assert len(calls) == before + 1
    finally:
        mujoco.set_mjcb_control(None)
    with step_callback.installed():
        mujoco.mj_step(other.model, other.data, nstep=2)
    np.testing.assert_array_equal(other.data.ctrl, other_ctrl)
    assert mujoco.get_mjcb_control() is None


@needs_numba
def test_a_period_refuses_to_run_without_the_callback_installed() -> None:
    flight = HeldCommandFlight(load_scenario(), "callback", record_ctrl=False, periods=1)
    with pytest.raises(RuntimeError, match="not installed"):
        flight.run(np.zeros((4, 2)))
    assert flight.period.steps == 0 and step_callback._ACTIVE[0] == 0


@needs_numba
def test_mjdata_layout_reads_ncon_and_the_contacts_of_a_run() -> None:
    """The offsets read MuJoCo's own ncon, contact array and time on the wall
    run's plant at states with 0 and several contacts; a layout one field off
    is refused."""
    scenario = wall_scenario()
    flight = HeldCommandFlight(scenario, "python", record_ctrl=False, periods=0)
    layout = step_callback.mjdata_layout()
    data = flight.plant.data
    layout.check(data)
    assert data.ncon == 0
    for _ in range(300):  # to the first state with two or more contacts
        flight.run(np.tile([1.5, 0.0], (4, 1)))
        layout.check(data)
        if data.ncon >= 2:
            break
    assert data.ncon >= 2
    assert data.time > 0.0
    for field, shift, message in (("ncon_offset", 4, "ncon"), ("contact_offset", 8,
                                                                "contact pointer"),
                                  ("time_offset", 8, "time")):
        wrong = dataclasses.replace(layout, **{field: getattr(layout, field) + shift})
        with pytest.raises(RuntimeError, match=message):
            wrong.check(data)


@needs_numba
def test_contact_onsets_in_c_match_the_python_counter() -> None:
    """The compiled counter on contact arrays laid out as MuJoCo's (mjdata_layout),
    against ControlPeriod's Python counter on the same pairs: 3000 random steps
    from a pool of counted and uncounted pairs, either geom order, flex (-1)
    geoms, up to three contacts per pair, pairs that let go for one step."""
    layout = step_callback.mjdata_layout()
    obstacles, moving = {1, 2, 3}, {5, 6, 7, 8}
    pool = [(1, 5), (6, 2), (3, 7), (8, 1), (2, 5),  # counted, either order
            (5, 6), (1, 2), (0, 5), (-1, 3), (9, 10)]  # uncounted
    ctx = np.zeros(CONTEXT_SIZE, dtype=np.int64)
    slots = ContactSlots(12, obstacles, moving)
    slots.fill(ctx)
    most = 3 * len(pool)
    memory = np.zeros(most * layout.contact_size // 4, dtype=np.int32)  # mjContact[most]
    ncon = np.zeros(1, dtype=np.int32)
    pointer = np.array([memory.ctypes.data], dtype=np.int64)  # mjData's contact field
    ctx[X_NCON], ctx[X_CONTACT] = ncon.ctypes.data, pointer.ctypes.data
    ctx[X_CONTACT_SIZE], ctx[X_CONTACT_GEOM] = layout.contact_size, layout.contact_geom_offset
    reference = SimpleNamespace(obstacle_geoms=obstacles, moving_geoms=moving, touching=set(),
                                data=SimpleNamespace(ncon=0, contact=[]))
    rng = np.random.default_rng(3)
    present = rng.random(len(pool)) < 0.5
    compiled = python = duplicates = 0
    for step in range(3000):
        present ^= rng.random(len(pool)) < 0.3  # toggles: some pairs let go for one step
        contacts = [pool[i][::rng.choice([1, -1])] for i in np.flatnonzero(present)
                    for _ in range(rng.integers(1, 4))]
        duplicates += len(contacts) > len(set(contacts))
        rng.shuffle(contacts)
        ncon[0] = len(contacts)
        for c, (a, b) in enumerate(contacts):
            first = (c * layout.contact_size + layout.contact_geom_offset) // 4
            memory[first:first + 2] = a, b
        reference.data.ncon = len(contacts)
        reference.data.contact = [SimpleNamespace(geom=pair) for pair in contacts]
        if contacts:  # as ControlPeriod.run does after every step
            python += ControlPeriod._new_contacts(reference)
        else:
            reference.touching.clear()
        compiled += step_callback._contact_onsets(ctx, step)
        assert compiled == python, f"step {step}"
    assert python > 500 and duplicates > 500


def test_period_loop_names_resolve() -> None:
    assert resolve_period_loop("auto", "numpy", disturbed=False) == "python"
    assert resolve_period_loop("python", "compiled", disturbed=False) == "python"
    assert resolve_period_loop("auto", "compiled", disturbed=True) == "python"
    expected = "fused" if step_callback.callback_unsupported() is None else "python"
    assert resolve_period_loop("auto", "compiled", disturbed=False) == expected
    if expected == "fused":
        assert resolve_period_loop("callback", "compiled", disturbed=False) == "callback"
        assert resolve_period_loop("fused", "compiled", disturbed=False) == "fused"
    for kernel, disturbed in (("numpy", False), ("compiled", True)):
        for name in ("callback", "fused"):
            with pytest.raises(ValueError, match=f"period_loop: '{name}' needs"):
                resolve_period_loop(name, kernel, disturbed)
    with pytest.raises(ValueError, match="period_loop: .*'cuda'"):
        PhysicsOptions(period_loop="cuda")


def test_numpy_kernel_flies_the_python_loop_and_refuses_the_callback() -> None:
    """The numpy kernel under "auto" takes the Python loop, bit for bit as asked
    for explicitly, and never sets a control callback."""
    scenario = load_scenario()
    logs = [run_physics(scenario, PhysicsOptions(duration=0.3, flight_kernel="numpy",
                                                 period_loop=loop))
            for loop in ("auto", "python")]
    a, b = logs[0].arrays(), logs[1].arrays()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key, strict=True)
    assert str(a["flight_kernel"]) == "numpy"
    assert mujoco.get_mjcb_control() is None
    with pytest.raises(ValueError, match="needs the compiled flight law"):
        run_physics(scenario, PhysicsOptions(duration=0.3, flight_kernel="numpy",
                                             period_loop="callback"))
