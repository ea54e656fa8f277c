"""Physics runner: the CBF-QP and the flight controller on the MuJoCo plant.

Per physics step (dt = ``sim.timestep``) the flight controller maps the
held velocity command to rotor thrusts, which enter MuJoCo only through the
rotor actuators (``data.ctrl``); the law runs as the numpy kernel or, with
numba installed, compiled (``PhysicsOptions.flight_kernel``; the two agree
to rounding, and the log records which one flew). Every
``control_substeps`` steps the QP is solved and its output held
(zero-order hold), either on the hardpoints' xy
(``safety.guidance_input = "measured"``, the default, and ``--paper-exact``;
the command is then the QP output plus the velocity integral of
controllers/velocity_integral.py) or on a kinematic reference formation
started on them, which the vehicles then track (``"reference"``; see README).
The physics steps of a period are :class:`mjsim.control_period.ControlPeriod`;
with the ``"fused"`` period loop (the default where the control callback
runs), a sample that needs no Python is one compiled call with its period's
first step (:mod:`mjsim.fused_sample`), and the loop below takes the others.
Nothing else touches the state, except the ``[disturbance]`` table's drag,
an external force through ``xfrc_applied`` (logged); its sensing keys change
only what the controllers read (:mod:`mjsim.disturbance`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from controllers.cbf_qp import CbfQp
from controllers.escape import EscapeGuidance, PlainGuidance
from controllers.flight import FlightController, FlightGains
from controllers.flight_compiled import make_flight_kernel, resolve_flight_kernel
from controllers.guidance_input import GuidanceInput
from controllers.vehicle import GRAVITY, QuadrotorParams
from controllers.velocity_integral import VelocityIntegral
from mjsim import step_callback
from mjsim.assembly import SceneIds, compile_scene, effective_payload_mass
from mjsim.control_period import PERIOD_LOOPS, ControlPeriod, resolve_period_loop
from mjsim.disturbance import Air, Sensors, hover_activation, random_streams
from mjsim.fused_sample import FusedSamples, compile_fused_sample
from mjsim.guidance import escape_extra, escape_params, guidance_name, qp_params
from mjsim.kinematic import MAX_LOGGED_EVENTS
from mjsim.physics_log import PhysicsSamples
from mjsim.runlog import RunLog
from mjsim.sample_reader import SampleReader, site_velocities
from mjsim.scenario import Scenario


@dataclass(frozen=True)
class PhysicsOptions:
    """What a physics run may override on top of the scenario.

    Attributes:
        payload_mass: Total ring mass [kg]; None keeps the scenario's.
        compensation: "none" / "feedforward"; None keeps the scenario's.
        duration: Simulated time [s]; None keeps the scenario's.
        with_safety: Apply the scenario's [safety] margins (False: eq. (19)
            exactly as printed, "paper-exact").
        record_state: Log qpos at the control rate (needed to re-render).
        record_ctrl: Log data.ctrl at every physics step (``extra["ctrl"]``,
            (steps, nu)), so that ``mjsim bench`` can replay the run open loop.
        flight_kernel: Implementation of the flight law at every physics
            step: "numpy" (``FastFlightKernel``), "compiled" (numba, the
            ``[fast]`` extra) or "auto" (compiled when numba is installed).
            The two agree to rounding; the log records which one ran.
        period_loop: How a control period's physics steps run
            (:data:`mjsim.control_period.PERIOD_LOOPS`): "python" (one mj_step
            call per step), "callback" (one mj_step call per period, the
            compiled law as MuJoCo's control callback; needs the compiled
            kernel and no ``[disturbance]`` air or sensing), "fused" (the
            callback, and each control sample that needs no Python one
            compiled call with its period's first step,
            :mod:`mjsim.fused_sample`) or "auto" ("fused" where the callback
            can run). Bit for bit the same run.
    """

    payload_mass: float | None = None
    compensation: str | None = None
    duration: float | None = None
    with_safety: bool = True
    record_state: bool = True
    record_ctrl: bool = False
    flight_kernel: str = "auto"
    period_loop: str = "auto"

    def __post_init__(self) -> None:
        resolve_flight_kernel(self.flight_kernel)  # one-line ValueError naming the value
        if self.period_loop not in PERIOD_LOOPS:
            raise ValueError(f"period_loop: must be one of {PERIOD_LOOPS}, "
                             f"got {self.period_loop!r}")


class Plant:
    """Compiled scene plus the index arrays that gather the controller's state.

    Args:
        scenario: Validated scenario.
        payload_mass: Requested total ring mass [kg] (0 maps to the floor).
    """

    def __init__(self, scenario: Scenario, payload_mass: float) -> None:
        self.params = QuadrotorParams()
        # Without the geoms that only show: the same dynamics, a faster step.
        self.model, self.ids = compile_scene(scenario, payload_mass, self.params, visual=False)
        self.data = mujoco.MjData(self.model)
        ids: SceneIds = self.ids
        self.actuator_index = ids.actuators.ravel()
        self._hardpoint_site_ids = [int(site) for site in ids.hardpoint_sites]
        self._velocity_buffer = np.zeros(6)
        self.payload_mass = effective_payload_mass(payload_mass)
        if self.model.na:  # motor lag: the rotors start at the hover thrust
            hover = (self.params.mass + self.payload_mass / 4) * GRAVITY / 4
            self.data.act[:] = hover_activation(self.model, ids.actuators, hover)
        mujoco.mj_forward(self.model, self.data)

    def rotor_ctrl_view(self) -> np.ndarray:
        """data.ctrl as (4 vehicles, 4 rotors): a view when the actuators are
        contiguous in rotor order (they are, as assembled), else a copy that
        would silently drop writes, so that case is refused."""
        first = int(self.actuator_index[0])
        if not np.array_equal(self.actuator_index, np.arange(first, first + 16)):
            raise RuntimeError("rotor actuators are not contiguous in data.ctrl")
        return self.data.ctrl[first:first + 16].reshape(4, 4)

    def hardpoints(self) -> np.ndarray:
        """(4, 3) [m]."""
        return self.data.site_xpos[self.ids.hardpoint_sites]

    def hardpoint_velocities(self, out: np.ndarray | None = None) -> np.ndarray:
        """World linear velocity of each hardpoint, (4, 3) [m/s], written to
        ``out`` or a fresh array (MuJoCo's mj_objectVelocity on cvel; current
        after mj_step1 or mj_forward; mj_step leaves those of the state
        before its integration)."""
        out = np.empty((4, 3)) if out is None else out
        return site_velocities(self.model, self.data, self._hardpoint_site_ids, out,
                               self._velocity_buffer)


def flight_gains(scenario: Scenario, compensation: str) -> FlightGains:
    f = scenario.flight
    return FlightGains(compensation=compensation, velocity_gain=f.velocity_gain,
                       altitude_kp=f.altitude_kp, altitude_kd=f.altitude_kd,
                       attitude_kp=f.attitude_kp, attitude_kd=f.attitude_kd,
                       yaw_kp=f.yaw_kp, yaw_kd=f.yaw_kd, max_tilt=f.max_tilt)


def run_physics(scenario: Scenario, options: PhysicsOptions = PhysicsOptions(),
                qp: CbfQp | None = None, *,
                period_hook: Callable[[int], None] | None = None) -> RunLog:
    """Fly ``scenario`` on the MuJoCo plant.

    ``period_hook(k)``, when given, is called after the steps of control
    period k, and the time it takes is left out of ``wall_time_s``
    (``mjsim bench`` times bare MuJoCo steps there, side by side with the
    run's periods). It must not touch this run's model or data.

    Returns the log sampled at the control rate; every barrier in it is
    measured on the MuJoCo state. If MuJoCo warns or the state turns
    non-finite the run stops there; the partial log is returned with
    ``extra["unstable"] = 1`` and the reason in ``events``.
    """
    duration = scenario.sim.duration if options.duration is None else options.duration
    payload_mass = scenario.payload.mass if options.payload_mass is None else options.payload_mass
    compensation = options.compensation or scenario.flight.compensation
    safety = scenario.safety
    use_reference = options.with_safety and safety.guidance_input == "reference"
    plant = Plant(scenario, payload_mass)
    model, data, ids = plant.model, plant.data, plant.ids

    qp = CbfQp(qp_params(scenario, options.with_safety, sampled_data=options.with_safety,
                         projection_allowance=False)) if qp is None else qp
    escape = escape_params(scenario, paper_exact=not options.with_safety)
    guide = (EscapeGuidance(qp, escape, 1.0 / scenario.guidance.control_rate)
             if options.with_safety else PlainGuidance(qp))
    controller = FlightController(plant.params, flight_gains(scenario, compensation),
                                  payload_share=plant.payload_mass / 4)

    substeps = scenario.control_substeps
    period = 1.0 / scenario.guidance.control_rate
    samples = int(round(duration * scenario.guidance.control_rate)) + 1
    d = scenario.edge_length
    g = scenario.guidance
    z_ref = np.full(4, scenario.formation.altitude + plant.params.hardpoint_offset)
    anchor = safety.anchor_bandwidth * period
    lag = safety.lag_compensation if options.with_safety else 0.0
    tracking = safety.tracking_gain
    # Integral action on u - v (measured-state QP only; the reference
    # realization has position feedback instead).
    integral = VelocityIntegral(0.0 if use_reference else scenario.flight.velocity_integral_gain,
                                scenario.flight.velocity_integral_limit, period,
                                command_limit=g.u_max)

    hardpoint_sites = _as_slice(np.asarray(ids.hardpoint_sites))  # a view per step, not a copy
    reader = SampleReader(model, data, ids.hardpoint_sites)
    events: list[str] = []
    unstable = False
    qpos, qvel = data.qpos, data.qvel
    kernel_name = resolve_flight_kernel(options.flight_kernel)
    kernel = make_flight_kernel(controller, kernel_name, yaw_ref=0.0)
    # Transposed gathers: one fancy index each, rows = state components.
    qpos_rows = (ids.qpos_adr[:, None] + np.arange(7)).T.copy()  # pos xyz + quat wxyz
    qvel_rows = (ids.qvel_adr[:, None] + np.arange(6)).T.copy()  # lin. world + ang. body
    air, sensors = _disturbances(scenario, plant, qpos_rows, qvel_rows)
    log = PhysicsSamples.allocate(samples, substeps, model.nq, model.nu,
                                  record_state=options.record_state,
                                  record_ctrl=options.record_ctrl, sensing=sensors is not None,
                                  air=air is not None)
    control_period: ControlPeriod | None = None  # bound after the first set_reference
    records: list[tuple] = []  # (k, QpResult, v_cmd, goal) per Python sample: PhysicsSamples.record
    rotor_ctrl = plant.rotor_ctrl_view()
    command = GuidanceInput(guide, period, d, plant.hardpoints()[:, :2], use_reference=use_reference,
                            lag=lag, anchor=anchor, tracking=tracking, integral=integral,
                            barrier_rows=qp.barrier_views if options.with_safety else None)

    period_loop = resolve_period_loop(options.period_loop, kernel_name,
                                      disturbed=air is not None or sensors is not None)
    callback_loop = period_loop in ("callback", "fused")
    fused_samples = period_loop == "fused" and command.compiled_sample is not None
    if callback_loop:  # compiled once per process (or loaded), not in the run's time
        step_callback.compiled_callback()
        if fused_samples:
            compile_fused_sample()
    hooked = [0.0]  # [s] spent in period_hook

    def after_period(k: int) -> None:
        hook_start = time.perf_counter()
        period_hook(k)
        hooked[0] += time.perf_counter() - hook_start

    fused: FusedSamples | None = None  # the clean samples' compiled calls, from sample 1 on
    scope = step_callback.installed() if callback_loop else contextlib.nullcontext()
    with scope:  # the control callback, when it runs, is set for the loop only
        start = time.perf_counter()
        n = samples
        mujoco.mj_step1(model, data)  # the first period's first half (see mjsim.control_period)
        k = 0
        while k < samples:
            pending = 0
            if fused is not None:  # samples that need no Python, then the one that does
                k, pending = fused.run(k, samples - 1,
                                       None if period_hook is None else after_period)
            hard, velocity = log.hardpoints[k], log.velocity[k]
            if pending:  # read (sound) and sampled in compiled code; its Python follows
                result, v_cmd = fused.finish(k, pending, data.time)
            else:
                sound = reader.read(hard, velocity)  # the state after the last mj_step1
                if k and not sound:  # MuJoCo warned, or the state is not finite, in period k - 1
                    unstable = True
                    problems = reader.warnings()
                    # MuJoCo resets data after a bad acceleration, so name the period instead.
                    t_last = float(log.t[k - 1])
                    events.append(f"t={t_last:.3f}..{t_last + period:.3f} s: simulation "
                                  "unstable: " + ("; ".join(problems) or "non-finite state"))
                    n = k  # samples 0..k-1 were logged before the bad steps
                    break
                if sensors is not None:  # the controllers see the measurement, the log the truth
                    sensors.update()
                    sensors.kinematics()
                    log.measured[k] = sensors.hardpoints()
                    navigation = log.navigation[k]  # true pos, true vel, seen pos, seen vel
                    navigation[0], navigation[1] = qpos[qpos_rows[:3]].T, qvel[qvel_rows[:3]].T
                    navigation[2], navigation[3] = sensors.position.T, sensors.velocity.T
                    velocity = sensors.hardpoint_velocities(out=log.measured_velocity[k])
                    measured = log.measured[k, :, :2]
                else:
                    measured = hard[:, :2]  # a view into the log; nothing below writes it
                result, v_cmd = command.step(measured, velocity, data.time)
            log.t[k] = data.time
            records.append((k, result, v_cmd, guide.goal))  # into log after the loop
            if use_reference:
                log.reference[k] = command.reference
            if options.record_state:
                log.qpos[k] = qpos
            if result.fallback:
                log.fallback[k] = True
                if len(events) < MAX_LOGGED_EVENTS:
                    events.append(f"t={data.time:.3f} s: QP {result.status}; fallback u = 0")
            if k == samples - 1:
                break
            kernel.set_reference(v_cmd, z_ref)
            if control_period is None:
                state = (qpos, qvel) if sensors is None else (sensors.qpos, sensors.qvel)
                bound = (*state, qpos_rows, qvel_rows, rotor_ctrl)
                moving = np.concatenate([ids.vehicle_geoms.ravel(), ids.boom_geoms])
                control_period = ControlPeriod(
                    model, data, substeps, kernel.bind(*bound), hardpoint_sites,
                    {int(g_) for g_ in ids.obstacle_geoms}, {int(g_) for g_ in moving},
                    air=air, sensors=sensors, ctrl_log=log.ctrl,
                    compiled_law=kernel.law_arguments(*bound) if callback_loop else None)
                if fused_samples:
                    fused = FusedSamples(model, data, reader, log, control_period.callback,
                                         command, kernel, z_ref, options.record_state)
            control_period.run(log.step_xy[k])
            if air is not None:
                log.air[k], log.drag[k] = control_period.mean_air, control_period.mean_force
            if period_hook is not None:
                after_period(k)
            k += 1
    wall = time.perf_counter() - start - hooked[0]
    log.record(records)
    fallbacks = int(log.fallback[:n].sum())
    if fallbacks > len([e for e in events if "QP" in e]):
        events.append(f"... {fallbacks} QP fallbacks in total")
    escape_record, escape_events = escape_extra(guide, escape is not None)
    events += escape_events
    steps_done = max(1, (n - 1) * substeps)
    saturated = control_period.saturated if control_period is not None else 0
    extra = {
        "rotor_saturation_fraction": np.array(saturated / (steps_done * 16.0)),
        "collisions": np.array(control_period.contact_events if control_period else 0),
        "unstable": np.array(int(unstable)),
        "payload_mass_kg": np.array(plant.payload_mass),
        "altitude_ref_m": np.array(scenario.formation.altitude),
        "compensation": np.array(compensation),
        "with_safety": np.array(int(options.with_safety)),
        "guidance": np.array(guidance_name(paper_exact=not options.with_safety)),
        "guidance_input": np.array("reference" if use_reference else "measured"),
        "flight_kernel": np.array(kernel_name),
        **escape_record,
    }
    if options.record_ctrl:
        extra["final_qpos"] = qpos.copy()
    return log.run_log(n, scenario, use_reference=use_reference, extra=extra, events=events,
                       ctrl_steps=control_period.steps if control_period is not None else 0,
                       wall_time_s=wall)


def _disturbances(scenario: Scenario, plant: Plant, qpos_rows: np.ndarray,
                  qvel_rows: np.ndarray) -> tuple[Air | None, Sensors | None]:
    """The ``[disturbance]`` table's air and sensors for this plant (None
    when off, so that a run without them takes exactly the old path)."""
    table = scenario.disturbance
    if not (table.air or table.sensing):
        return None, None
    streams = random_streams(int(table.seed))
    dt = scenario.sim.timestep
    ids = plant.ids
    air = (Air(table, plant.data, ids.vehicle_bodies, qvel_rows[:3], dt, streams["gust"])
           if table.air else None)
    sensors = (Sensors(table, plant.model, plant.data, qpos_rows[:3], qvel_rows[:3],
                       ids.hardpoint_sites, dt, streams) if table.sensing else None)
    return air, sensors


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as an equivalent slice when it is an increasing arithmetic
    progression (the hardpoint sites are), else unchanged: basic indexing of
    site_xpos makes a view, fancy indexing a new array (about 3x the cost at
    every physics step)."""
    step = int(index[1] - index[0]) if index.size > 1 else 1
    if index.size and step > 0 and np.array_equal(
            index, np.arange(index[0], index[0] + step * index.size, step)):
        return slice(int(index[0]), int(index[0]) + step * (index.size - 1) + 1, step)
    return index
