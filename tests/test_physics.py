"""Closed-loop physics: flight controller on MuJoCo, and the full runner.

Every check compares the simulation with a number computed independently of
it: the reference altitude, the step's final value, the kinematic bounds of
the paper, or a second identical run.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
from kernel_params import KERNELS, needs_numba

from controllers.cbf_qp import CbfQp
from controllers.flight import FlightController
from controllers.geometry import EDGES
from controllers.vehicle import QuadrotorParams
from mjsim.guidance import qp_params
from mjsim.metrics import compute_metrics
from mjsim.physics import PhysicsOptions, flight_gains, run_physics
from mjsim.scenario import load_scenario

SCENE = Path(__file__).resolve().parents[1] / "models" / "quadrotor" / "scene.xml"


class SingleVehicle:
    """One quadrotor from models/quadrotor/scene.xml under the flight controller."""

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(SCENE))
        self.data = mujoco.MjData(self.model)
        key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, "hover")
        mujoco.mj_resetDataKeyframe(self.model, self.data, key)
        mujoco.mj_forward(self.model, self.data)
        self.body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "quadrotor")
        joint = self.model.body_jntadr[self.body]
        self.qpos_adr = self.model.jnt_qposadr[joint]
        self.qvel_adr = self.model.jnt_dofadr[joint]
        self.actuators = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR,
                                            f"thrust{r}") for r in range(4)]
        scenario = load_scenario()
        self.controller = FlightController(QuadrotorParams(),
                                           flight_gains(scenario, "none"), n_vehicles=1)

    def run(self, seconds: float, v_ref: np.ndarray, z_ref: float) -> tuple[np.ndarray, ...]:
        """Step for ``seconds``; return t (T,), position (T, 3), velocity (T, 3)."""
        d = self.data
        steps = int(round(seconds / self.model.opt.timestep))
        t, pos, vel = np.zeros(steps), np.zeros((steps, 3)), np.zeros((steps, 3))
        for i in range(steps):
            q = d.qpos[self.qpos_adr:self.qpos_adr + 3][None]
            v = d.qvel[self.qvel_adr:self.qvel_adr + 6][None]
            out = self.controller.compute(q, v[:, :3], d.xmat[self.body].reshape(1, 3, 3),
                                          v[:, 3:], v_ref[None], np.array([z_ref]), np.zeros(1))
            d.ctrl[self.actuators] = out.thrusts[0]
            mujoco.mj_step(self.model, d)
            t[i], pos[i], vel[i] = d.time, d.qpos[self.qpos_adr:self.qpos_adr + 3], \
                d.qvel[self.qvel_adr:self.qvel_adr + 3]
        return t, pos, vel

    def warnings(self) -> int:
        return int(sum(w.number for w in self.data.warning))


def test_single_quadrotor_hover_holds_altitude_to_1cm() -> None:
    vehicle = SingleVehicle()
    z0 = float(vehicle.data.qpos[vehicle.qpos_adr + 2])
    _, pos, _ = vehicle.run(5.0, np.zeros(2), z0)
    # Requirement of the issue: altitude held to 1 cm over the whole hover.
    assert np.max(np.abs(pos[:, 2] - z0)) < 0.01
    assert np.max(np.linalg.norm(pos[:, :2] - pos[0, :2], axis=1)) < 0.01
    assert vehicle.warnings() == 0


RISE_TIME_BOUND_S = 0.40
"""10-90 % rise time bound of a 1 m/s velocity step. The small-signal model
k_v k_p / (s^3 + k_d s^2 + k_p s + k_v k_p) of the default gains (12, 900, 60)
rises in 0.11 s; a 1 m/s step is large enough to hit the 0.6 rad tilt limit
(a <= g tan 0.6 = 6.7 m/s^2), so 0.40 s bounds the saturated response."""

OVERSHOOT_BOUND = 0.18
"""Overshoot bound of the same step (fraction of the step): the small-signal
model above overshoots by 0.173 (checked below with scipy); the tilt limit
only removes energy from the transient."""


def test_velocity_step_response_meets_rise_time_and_overshoot() -> None:
    from scipy import signal

    gains = load_scenario().flight
    model = signal.lti([gains.velocity_gain * gains.attitude_kp],
                       [1.0, gains.attitude_kd, gains.attitude_kp,
                        gains.velocity_gain * gains.attitude_kp])
    _, y = model.step(T=np.linspace(0.0, 3.0, 30001))
    assert y.max() - 1.0 <= OVERSHOOT_BOUND  # the bound is the model's, not a fit
    vehicle = SingleVehicle()
    z0 = float(vehicle.data.qpos[vehicle.qpos_adr + 2])
    t, pos, vel = vehicle.run(3.0, np.array([1.0, 0.0]), z0)
    vx = vel[:, 0]
    t10 = t[np.argmax(vx >= 0.1)]
    t90 = t[np.argmax(vx >= 0.9)]
    assert vx.max() >= 0.9, "never reached 90 % of the step"
    assert t90 - t10 <= RISE_TIME_BOUND_S
    assert vx.max() - 1.0 <= OVERSHOOT_BOUND
    # The step settles: final velocity within 2 % of the reference, no lateral drift.
    assert abs(vx[-1] - 1.0) < 0.02
    assert np.max(np.abs(vel[:, 1])) < 0.02
    # Altitude is held through the manoeuvre (thrust vector keeps its vertical part).
    assert np.max(np.abs(pos[:, 2] - z0)) < 0.02
    assert vehicle.warnings() == 0


SHORT_RUN_S = 12.0
"""Covers the squeeze between the obstacles (t ~ 4-9 s in the paper)."""


@pytest.fixture(scope="module")
def paper_short_run():
    scenario = load_scenario()
    log = run_physics(scenario, PhysicsOptions(duration=SHORT_RUN_S))
    return scenario, log, compute_metrics(log, scenario)


def assert_safe_on_the_mujoco_state(scenario, log, metrics) -> None:
    """The issue's invariants for the default configuration."""
    assert not metrics["unstable"], log.events
    assert metrics["collisions"] == 0
    assert min(metrics["obstacle_clearance_min_m"]) > 0
    # 3-D edge drift between the ball-joint anchors (the 1e-3 m budget).
    assert metrics["edge_length_drift_max_m"] <= 1e-3
    assert scenario.guidance.delta_min <= metrics["diag13_min_m"]
    assert metrics["diag13_max_m"] <= scenario.guidance.delta_max
    assert metrics["qp_failures"] == 0


def test_paper_short_run_is_safe_on_the_mujoco_state(paper_short_run) -> None:
    assert_safe_on_the_mujoco_state(*paper_short_run)


def test_clearance_metric_matches_an_independent_brute_force(paper_short_run) -> None:
    """Clearance recomputed by sampling the polygon boundary densely."""
    scenario, log, metrics = paper_short_run
    s = np.linspace(0.0, 1.0, 2001)
    worst = np.full(len(scenario.obstacles), np.inf)
    for p in log.p[::10]:
        a, b = p[EDGES[:, 0]], p[EDGES[:, 1]]
        boundary = (a[:, None] + s[None, :, None] * (b - a)[:, None]).reshape(-1, 2)
        for m, obstacle in enumerate(scenario.obstacles):
            dist = np.min(np.linalg.norm(boundary - np.array(obstacle.center), axis=1))
            worst[m] = min(worst[m], dist - obstacle.radius)
    # Sub-sampled in time (every 10th sample) and 1 mm boundary spacing: the
    # brute force can only be larger than the metric, by at most the motion in
    # 0.1 s (u_max * 0.1 s) plus the sampling spacing.
    metric = np.array(metrics["obstacle_clearance_min_m"])
    assert np.all(worst >= metric - 1e-9)
    assert np.all(worst - metric <= 0.1 * 1.2 + 1e-3)


def test_thrust_only_through_rotor_actuators(paper_short_run) -> None:
    """No mocap bodies, and the scene has one actuator per rotor and no other."""
    from mjsim.physics import Plant

    scenario, _, _ = paper_short_run
    plant = Plant(scenario, scenario.payload.mass)
    assert plant.model.nmocap == 0
    assert plant.model.nu == 16
    assert np.all(plant.model.actuator_trntype == mujoco.mjtTrn.mjTRN_SITE)
    assert not np.any(plant.data.xfrc_applied)


@pytest.mark.parametrize("kernel", KERNELS)
def test_physics_run_is_bit_identical_when_repeated(kernel: str) -> None:
    scenario = load_scenario()
    first = run_physics(scenario, PhysicsOptions(duration=1.0, flight_kernel=kernel))
    second = run_physics(scenario, PhysicsOptions(duration=1.0, flight_kernel=kernel))
    a, b = first.arrays(), second.arrays()
    assert a.keys() == b.keys()
    for name in a:  # bit for bit; NaN (e.g. escape_gave_up_s: never) equals NaN
        np.testing.assert_array_equal(a[name], b[name], err_msg=name, strict=True)
    assert str(first.extra["flight_kernel"]) == kernel


@needs_numba
def test_flight_kernels_fly_the_same_run_to_rounding() -> None:
    """The numpy kernel and the compiled law in the MuJoCo loop: per call they
    agree to ~1e-15 relative (tests/test_flight.py); the closed loop amplifies
    that through the QP (its output chatters between box corners in places),
    measured 3.9e-9 m in qpos after 2 s (4e-5 m at most over the 100 s run).
    A wrong state address, rotor order or held reference gives O(0.1) m."""
    scenario = load_scenario()
    runs = [run_physics(scenario, PhysicsOptions(duration=2.0, flight_kernel=kernel))
            for kernel in ("numpy", "compiled")]
    np.testing.assert_allclose(runs[1].extra["qpos"], runs[0].extra["qpos"], rtol=0, atol=1e-7)
    assert [str(r.extra["flight_kernel"]) for r in runs] == ["numpy", "compiled"]
    assert int(runs[0].extra["collisions"]) == int(runs[1].extra["collisions"]) == 0


def test_physics_options_reject_an_unknown_flight_kernel() -> None:
    with pytest.raises(ValueError, match="flight_kernel: .*'cuda'"):
        PhysicsOptions(flight_kernel="cuda")


@pytest.mark.parametrize("with_safety", [True, False])
def test_default_and_paper_exact_run_the_qp_on_the_measured_state(with_safety: bool) -> None:
    """By default and with --paper-exact the QP sees the MuJoCo hardpoints (by default
    predicted safety.lag_compensation ahead by their measured velocity), and the command
    is the QP output plus the velocity integral, z_k+1 = z_k + k_I T (u_k - v)."""
    scenario = load_scenario()
    log = run_physics(scenario, PhysicsOptions(duration=0.5, with_safety=with_safety))
    assert str(log.extra["guidance_input"]) == "measured"
    # The QP's inputs were the measured hardpoints: a fresh QP re-solved on the logged
    # hardpoint xy (plus tau v by default), in order, gives the logged outputs bit for bit.
    tau = scenario.safety.lag_compensation if with_safety else 0.0
    assert tau > 0 or not with_safety
    qp = CbfQp(qp_params(scenario, with_safety, sampled_data=with_safety,
                         projection_allowance=False))
    for k in range(len(log.t)):
        state = log.extra["hardpoints"][k, :, :2] + tau * log.extra["velocity"][k, :, :2]
        np.testing.assert_array_equal(qp.solve(state).u, log.u[k])
    # Independent re-integration of z from the logged u and hardpoint velocities.
    step = scenario.flight.velocity_integral_gain / scenario.guidance.control_rate
    limit, u_max = scenario.flight.velocity_integral_limit, scenario.guidance.u_max
    z = np.zeros((4, 2))
    np.testing.assert_array_equal(log.extra["v_cmd"][0], np.clip(log.u[0], -u_max, u_max))
    for k in range(1, len(log.t)):
        z = np.clip(z + step * (log.u[k - 1] - log.extra["velocity"][k, :, :2]), -limit, limit)
        command = np.clip(log.u[k] + z, -u_max, u_max)
        z = command - log.u[k]
        np.testing.assert_allclose(log.extra["v_cmd"][k], command, atol=1e-15)
    assert np.abs(z).max() > 0
    assert np.abs(log.extra["v_cmd"]).max() <= u_max


def test_velocity_integral_breaks_the_tendon_deadlock_in_front_of_o2() -> None:
    """Without integral action the 2-4 tendon's steady force holds the formation in front
    of O2 (centroid x < 7 m at 35 s, at rest since ~10 s); with the default k_I = 2 1/s it
    passes the obstacle and nears the target (README, "Why the measured realization
    needs integral action"). Both without the escape layer, which would leave that
    equilibrium by a route round O2 instead."""
    scenario = load_scenario().with_overrides(**{"escape.mode": "off"})
    with_integral = run_physics(scenario, PhysicsOptions(duration=35.0, record_state=False))
    without = run_physics(scenario.with_overrides(**{"flight.velocity_integral_gain": 0.0}),
                          PhysicsOptions(duration=35.0, record_state=False))
    c_with, c_without = with_integral.p.mean(axis=1), without.p.mean(axis=1)
    assert c_without[-1, 0] < 7.0
    assert np.abs(c_without[-1] - c_without[-1001]).max() < 1e-3  # at rest over 10 s
    assert np.linalg.norm(c_with[-1] - np.array(scenario.target.position)) < 0.2
    for log in (with_integral, without):
        assert int(log.extra["collisions"]) == 0 and log.h_obstacle.min() > 0


@pytest.mark.slow
def test_paper_full_run_meets_every_invariant() -> None:
    scenario = load_scenario()
    log = run_physics(scenario, PhysicsOptions(record_state=False))
    metrics = compute_metrics(log, scenario)
    assert_safe_on_the_mujoco_state(scenario, log, metrics)
    assert metrics["final_centroid_error_m"] <= 0.1
    assert metrics["final_standoff_error_m"] <= 0.1


def refresh_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Positions and com-based velocities of the current qpos, qvel, by the
    explicit passes (the reference the runner's mj_step1 reading is checked against)."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_comVel(model, data)


def test_hardpoint_velocity_matches_rigid_body_formula_and_finite_differences() -> None:
    """Plant.hardpoint_velocities (mj_objectVelocity on cvel) against v_com + (R w_body) x r
    from the free joints, and against a central difference of the site positions along
    qvel, after steps and a kinematics refresh; and the runner's
    reading after mj_step1 gives the same values."""
    from mjsim.physics import Plant

    scenario = load_scenario()
    plant = Plant(scenario, scenario.payload.mass)
    model, data, ids = plant.model, plant.data, plant.ids
    rng = np.random.default_rng(3)
    for k in range(4):  # spin and move every vehicle
        data.qvel[ids.qvel_adr[k]:ids.qvel_adr[k] + 6] = rng.normal(size=6)
    for _ in range(3):
        mujoco.mj_step(model, data)
    refresh_kinematics(model, data)
    measured = plant.hardpoint_velocities()

    formula = np.zeros((4, 3))
    for k in range(4):
        v = data.qvel[ids.qvel_adr[k]:ids.qvel_adr[k] + 6]
        rotation = data.xmat[ids.vehicle_bodies[k]].reshape(3, 3)
        r = data.site_xpos[ids.hardpoint_sites[k]] - data.xipos[ids.vehicle_bodies[k]]
        formula[k] = v[:3] + np.cross(rotation @ v[3:], r)
    np.testing.assert_allclose(measured, formula, atol=1e-12)

    h = 1e-6  # [s]
    positions = []
    for sign in (1.0, -1.0):
        probe = mujoco.MjData(model)
        probe.qpos[:] = data.qpos
        mujoco.mj_integratePos(model, probe.qpos, data.qvel, sign * h)
        mujoco.mj_kinematics(model, probe)
        positions.append(probe.site_xpos[ids.hardpoint_sites].copy())
    np.testing.assert_allclose(measured, (positions[0] - positions[1]) / (2 * h), atol=1e-7)

    # The runner reads them between mj_step1 and mj_step2 instead. After mj_step they
    # are one step stale; mj_step1 must bring them to the current state, exactly as
    # the explicit refresh does on a copy.
    for _ in range(2):
        mujoco.mj_step(model, data)
    fresh = Plant(scenario, scenario.payload.mass)
    fresh.data.qpos[:], fresh.data.qvel[:] = data.qpos, data.qvel
    refresh_kinematics(fresh.model, fresh.data)
    current = fresh.hardpoints().copy(), fresh.hardpoint_velocities()
    assert np.abs(plant.hardpoints() - current[0]).max() > 1e-6  # stale after mj_step
    mujoco.mj_step1(model, data)
    np.testing.assert_array_equal(plant.hardpoints(), current[0])
    np.testing.assert_array_equal(plant.hardpoint_velocities(), current[1])


def test_reference_realization_integrates_the_kinematic_model_and_is_tracked() -> None:
    """guidance_input = "reference": the QP's input r obeys r_k+1 = r_k + T u_k up to the
    edge projection (~1e-5 m per step), and the vehicles stay near it without contacts."""
    scenario = load_scenario().with_overrides(**{"safety.guidance_input": "reference"})
    log = run_physics(scenario, PhysicsOptions(duration=5.0, record_state=False))
    assert str(log.extra["guidance_input"]) == "reference"
    reference = log.extra["reference"]
    period = 1.0 / scenario.guidance.control_rate
    step_error = reference[1:] - (reference[:-1] + period * log.u[:-1])
    assert np.abs(step_error).max() < 1e-4
    np.testing.assert_array_equal(reference[0], log.p[0])
    assert np.linalg.norm(reference - log.p, axis=2).max() < 0.3
    assert int(log.extra["collisions"]) == 0


def test_open_loop_replay_of_the_rotor_commands_reproduces_the_run() -> None:
    """Replaying the logged data.ctrl open loop on a fresh plant gives bit for bit the
    closed-loop run's final state: nothing but the rotor actuators drove the vehicles
    (no xfrc_applied, mocap or state writes), and it is the bench's bare loop. The
    replay calls mj_step only, the run splits each period's first step into mj_step1 and
    mj_step2, so this also checks that the split changes nothing."""
    from mjsim.bench import replay_seconds

    scenario = load_scenario()
    log = run_physics(scenario, PhysicsOptions(duration=2.0, record_state=False,
                                               record_ctrl=True))
    ctrl = log.extra["ctrl"]
    assert ctrl.shape == (2000, 16) and np.all(ctrl >= 0.0)
    _, final_qpos = replay_seconds(scenario, ctrl)
    np.testing.assert_array_equal(final_qpos, log.extra["final_qpos"])
    # And the commands matter: a perturbed replay diverges.
    _, perturbed = replay_seconds(scenario, ctrl * (1.0 + 1e-3))
    assert np.abs(perturbed - log.extra["final_qpos"]).max() > 1e-6


def test_qp_fallback_in_the_measured_loop_sends_hover_and_holds_the_integral(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A fallback step's velocity reference is exactly 0 (the documented hover input),
    not 0 + z, and the integral resumes from where it was."""
    from controllers.guidance_compiled import CompiledSample
    from controllers.guidance_input import GuidanceInput
    from controllers.qp_result import QpResult

    real_solve, real_step, real_compiled = CbfQp.solve, GuidanceInput.step, CompiledSample.step
    sample = {"k": -1}

    def counted(self, *args):
        sample["k"] += 1
        return real_step(self, *args)

    def layered_at_150_to_154(self, *args):  # those samples go through CbfQp.solve
        return None if 150 <= sample["k"] <= 154 else real_compiled(self, *args)

    def failing_at_150_to_154(self, p):
        result = real_solve(self, p)
        if 150 <= sample["k"] <= 154:
            result = QpResult(u=np.zeros((4, 2)), slack=np.zeros(2), status="injected",
                              fallback=True, iterations=0, block=result.block,
                              h_shape=result.h_shape)
        return result

    monkeypatch.setattr(GuidanceInput, "step", counted)
    monkeypatch.setattr(CompiledSample, "step", layered_at_150_to_154)
    monkeypatch.setattr(CbfQp, "solve", failing_at_150_to_154)
    # The Python samples (the "fused" loop's compiled calls would bypass the injection).
    log = run_physics(load_scenario(), PhysicsOptions(duration=2.0, record_state=False,
                                                      period_loop="callback"))
    assert np.flatnonzero(log.qp_fallback).tolist() == [150, 151, 152, 153, 154]
    np.testing.assert_array_equal(log.extra["v_cmd"][150:155], 0.0)
    # Before the gap the command carried a non-zero integral, after it resumes.
    assert np.abs(log.extra["v_cmd"][149] - log.u[149]).max() > 0
    assert np.abs(log.extra["v_cmd"][155] - log.u[155]).max() > 0


# ---------------------------------------------------------------- payload compensation and
# flight metrics on the MuJoCo plant (the feedforward is what carries the payload here)

HOVER_AT_TARGET = {
    "name": "hover",
    "formation": {"positions": [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]},
    # The square already on its standoff circle: the QP asks for (almost) nothing.
    # 1 um off the centroid, because the scene's chase camera looks from the start
    # towards the target and has no direction when the two coincide.
    "target": {"position": [2.0, 4.000001], "standoff_radius": 2 ** 0.5},
    "obstacles": [],
}
HOVER_S = 4.0
"""Long enough for the altitude loop to settle: with "none" its poles are the
roots of s^2 + m / (m + m_s) (k_dz s + k_pz), -4 +- 2j 1/s at 1 kg and
-3.3 +- 2.4j 1/s at 2 kg, so the transient is below 1e-5 of the sag at 4 s."""

SAG_TOL_M = 1e-6
"""The formation hangs symmetrically (each vehicle carries exactly a quarter
of the ring, its hardpoint below its centre of mass), so the steady sag is
the analytic one up to the residual transient (~1e-8 m) and the
soft loop-closure constraints' compliance (measured 2e-8 m at 1 kg)."""


@pytest.mark.parametrize("payload_mass", [1.0, 2.0])
def test_payload_feedforward_cancels_the_analytic_sag(payload_mass: float) -> None:
    """Without compensation the altitude loop meets each vehicle's payload share m_s =
    M / 4 with a steady error m_s g / (m k_pz) (controllers/flight.py: m_ff = m); with
    feedforward m_ff = m + m_s and the error vanishes. Both on the MuJoCo plant, where
    the share is carried through the booms and ball joints."""
    from mjsim.scenario import parse_scenario

    scenario = parse_scenario(HOVER_AT_TARGET)
    k_pz = scenario.flight.altitude_kp
    sag = payload_mass / 4 * 9.81 / (QuadrotorParams().mass * k_pz)  # 0.098 m per kg
    altitude = scenario.formation.altitude
    runs = {}
    for compensation in ("none", "feedforward"):
        log = run_physics(scenario, PhysicsOptions(duration=HOVER_S, payload_mass=payload_mass,
                                                   compensation=compensation,
                                                   record_state=False))
        runs[compensation] = (log, compute_metrics(log, scenario))
    log, metrics = runs["none"]
    np.testing.assert_allclose(log.extra["hardpoints"][-1, :, 2], altitude - sag, rtol=0,
                               atol=SAG_TOL_M)
    # The weight is a step at t = 0 into s^2 + r (k_dz s + k_pz), r = m / (m + m_s):
    # the worst error is the sag times the second-order peak 1 + exp(-pi z / sqrt(1 - z^2))
    # (0.19 % overshoot at 1 kg, 1.2 % at 2 kg). The swinging booms add ~1e-4 of it.
    r = QuadrotorParams().mass / (QuadrotorParams().mass + payload_mass / 4)
    zeta = r * scenario.flight.altitude_kd / (2 * np.sqrt(r * k_pz))
    peak = sag * (1 + np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)))
    assert metrics["altitude_error_max_m"] == pytest.approx(peak, rel=2e-3)
    log, metrics = runs["feedforward"]
    assert metrics["altitude_error_max_m"] <= SAG_TOL_M
    for log, metrics in runs.values():
        assert np.abs(log.p - log.p[0]).max() < 1e-4  # it really hovered in place
        assert metrics["collisions"] == 0 and metrics["rotor_saturation_fraction"] == 0.0


def test_the_payload_share_enters_the_flight_law_as_documented() -> None:
    """FlightController: m_ff = m + m_s with feedforward, m without; a negative or
    non-finite share is refused with a message naming the value."""
    params = QuadrotorParams()
    gains = flight_gains(load_scenario(), "feedforward")
    assert FlightController(params, gains, payload_share=0.3).feedforward_mass == \
        params.mass + 0.3
    assert FlightController(params, gains, payload_share=0.0).feedforward_mass == params.mass
    assert FlightController(params, flight_gains(load_scenario(), "none"),
                            payload_share=0.3).feedforward_mass == params.mass
    for bad in (-0.25, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=f"payload_share must be >= 0 kg, got {bad!r}"):
            FlightController(params, gains, payload_share=bad)


ALTITUDE_ERROR_BOUND_M = 0.049
"""Default paper run, 1 kg, feedforward: half the analytic sag of an
uncompensated share, 0.25 kg x 9.81 / (1 kg x 25 1/s^2) / 2. The feedforward
cancels the static share; what is left is the boom forces' vertical part in
manoeuvres (measured 0.024 m over 12 s). Without the feedforward the sag alone
(0.098 m) breaks it (measured 0.121 m)."""

TRACKING_RMS_BOUND_MPS = 0.85
"""rms of |v - v_cmd| over the 12 s run, measured 0.78 m/s. The QP is a relay
for the first ~4 s (README): its y-command switches between +-u_max every
~0.5 s, a 2 m/s step that takes the tilt-limited vehicle (g tan 0.6 =
6.7 m/s^2) ~0.3 s and an overshoot to follow, so that phase contributes
1.1-1.35 m/s; afterwards 0.27-0.43 m/s. The bound sits below 0.88 m/s, the
rms of the command itself (the error of vehicles that did not follow at all)."""

SATURATION_BOUND = 0.02
"""Fraction of rotor-steps whose exact allocation left [0, 10.5] N, measured
1.34 % over 12 s with the default lag compensation (0.49 % without it, whose
QP state does not carry the measured velocity): a few milliseconds at each switch of the relay, where the
attitude loop asks for a tilt reversal (a torque of J k_p 0.6 rad = 1.1 N m,
more than the hover thrust of 3.1 N per rotor can give on the 0.053 m arms
without a rotor going below 0). Outside the relay phase nothing saturates."""

ROTOR_REACH_AT_TILT_LIMIT_M = 0.14
"""Rotor tips reach 0.12 m from the hardpoint's vertical, 0.14 m at the tilt
limit: a hardpoint clearance above this means no rotor can touch."""


def test_paper_short_run_flight_metrics_meet_their_bounds(paper_short_run) -> None:
    scenario, log, metrics = paper_short_run
    assert metrics["compensation"] == "feedforward" and metrics["payload_mass_kg"] == 1.0
    assert metrics["altitude_error_max_m"] <= ALTITUDE_ERROR_BOUND_M
    assert metrics["tracking_error_rms_mps"] <= TRACKING_RMS_BOUND_MPS
    command_rms = float(np.sqrt(np.mean(np.sum(log.extra["v_cmd"] ** 2, axis=2))))
    assert metrics["tracking_error_rms_mps"] < command_rms
    assert 0.0 < metrics["rotor_saturation_fraction"] <= SATURATION_BOUND
    assert min(metrics["hardpoint_clearance_min_m"]) >= ROTOR_REACH_AT_TILT_LIMIT_M
    assert len(metrics["hardpoint_clearance_min_m"]) == len(scenario.obstacles)


def test_site_index_as_slice_selects_the_same_rows() -> None:
    """run_physics reads the hardpoints through a slice when their site ids are an
    increasing arithmetic progression; it must select exactly the rows the index does."""
    from mjsim.physics import _as_slice

    table = np.arange(120.0).reshape(40, 3)
    for index in ([4, 11, 18, 25], [3], [0, 1, 2, 3], [5, 2], [1, 2, 4], [7, 7], []):
        index = np.array(index, dtype=int)
        np.testing.assert_array_equal(table[_as_slice(index), :2], table[index, :2])
    assert isinstance(_as_slice(np.array([4, 11, 18, 25])), slice)
    assert not isinstance(_as_slice(np.array([1, 2, 4])), slice)
