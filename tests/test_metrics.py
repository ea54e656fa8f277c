"""metrics.json against independent computations from the log, at every sample.

Each metric of mjsim/metrics.py (and the twin deviation of mjsim/jobs.py) is
recomputed here by a reference written in this file: point-to-segment
distances and a winding-number point-in-polygon test in plain Python loops,
loops over samples, vehicles and edges for the extrema and rms values, and,
for what the log cannot show directly, a replay:

- the rotor saturation fraction is recounted by replaying the logged rotor
  commands (``PhysicsOptions(record_ctrl=True)``) on a fresh plant, which
  reproduces the run's final state bit for bit, and evaluating the flight
  law of controllers/flight.py's docstring (written out below from the
  MuJoCo model's masses, inertias and actuator geometry) on every physics
  step's state: a rotor-step is saturated when its exact allocation B^-1 w
  leaves the actuator's ctrlrange. The same law must reproduce the logged
  commands of the unsaturated vehicles to rounding, so the count is of the
  law that flew;
- contact onsets are recounted on the same replay from MuJoCo's contact
  list (obstacles found as the world body's cylinders).

Two short flights through the first squeeze of the paper scenario are
written by the real job (``fly_job``; figures skipped, they do not enter
the metrics): the default guidance (safe, 0 contacts) and ``--paper-exact``
(UAV 2's rotors strike O3 from t = 5.759 s, UAV 4's O2 from 6.264 s).
Synthetic logs cover what the flights do not reach: obstacle centres inside
the polygon, deadlocks, convergence.
"""

from __future__ import annotations

import json
import math
from typing import Any, NamedTuple

import mujoco
import numpy as np
import pytest

from mjsim.assembly import compile_scene
from mjsim.jobs import fly_job
from mjsim.kinematic import run_kinematic
from mjsim.metrics import compute_metrics
from mjsim.physics import PhysicsOptions
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario, load_scenario, parse_scenario

RING = ((0, 1), (1, 2), (2, 3), (3, 0))
"""Ring edges 1-2, 2-3, 3-4, 4-1, zero-based (written out, not imported)."""

GRAVITY = 9.81
"""[m/s^2], MuJoCo's default gravity, which the scene uses."""

DEFAULT_RUN_S = 8.0
"""Default guidance through the first squeeze: the payload's closest
approaches to O1 and O2 (t = 3.5 s, 4.9 s) and the hardpoints' to O1 (3.4 s)."""

PAPER_EXACT_RUN_S = 6.5
"""``--paper-exact``: 13 contact onsets, UAV 2's rotors on O3 at t = 5.759, 5.799,
6.136 s, ..., UAV 4's on O2 from 6.264 s."""

LENGTH_TOL_M = 1e-12
"""Two computations of a distance of ~10 m from the same floats [m]."""

THRUST_TOL_N = 1e-12
"""Two evaluations of the flight law in a different order of operations, on
thrusts of ~10 N (measured 6e-15 N)."""

BOUND_AMBIGUITY_N = 1e-9
"""A rotor-step whose exact allocation lies this close to a bound may be
classified either way by two roundings; the recount may differ only by those."""


class Flight(NamedTuple):
    scenario: Scenario
    with_safety: bool
    log: RunLog
    metrics: dict[str, Any]


@pytest.fixture(scope="session")
def flights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Flight]:
    """Both flights, written by ``fly_job`` and read back from its files."""
    import mjsim.jobs

    scenario = load_scenario()
    out: dict[str, Flight] = {}
    with pytest.MonkeyPatch.context() as patch:
        for name in ("write_paper_figures", "fig_edge_drift", "fig_paths_overlay"):
            patch.setattr(mjsim.jobs, name, lambda *args, **kwargs: None)
        for name, with_safety, duration in (("default", True, DEFAULT_RUN_S),
                                            ("paper_exact", False, PAPER_EXACT_RUN_S)):
            folder = tmp_path_factory.mktemp(name)
            fly_job(scenario, folder, PhysicsOptions(duration=duration, with_safety=with_safety,
                                                     record_ctrl=True), quiet=True)
            metrics = json.loads((folder / "metrics.json").read_text())
            out[name] = Flight(scenario, with_safety, RunLog.load(folder / "log.npz"), metrics)
    return out


FLIGHTS = ["default", "paper_exact"]


# ---------------------------------------------------------------- plain-loop geometry


def point_segment_distance(px: float, py: float, ax: float, ay: float,
                           bx: float, by: float) -> float:
    """Distance from point (px, py) to segment a-b [m]."""
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = ((px - ax) * dx + (py - ay) * dy) / length2 if length2 > 0 else 0.0
    t = min(1.0, max(0.0, t))
    return math.hypot(ax + t * dx - px, ay + t * dy - py)


def winding_number(px: float, py: float, polygon: np.ndarray) -> int:
    """Winding number of the closed polygon (N, 2) about (px, py) (Sunday's
    crossing rule: +1 for an upward edge with the point on its left, -1 for a
    downward edge with the point on its right)."""
    winding = 0
    n = len(polygon)
    for k in range(n):
        (ax, ay), (bx, by) = polygon[k], polygon[(k + 1) % n]
        left = (bx - ax) * (py - ay) - (px - ax) * (by - ay)
        if ay <= py < by and left > 0:
            winding += 1
        elif by <= py < ay and left < 0:
            winding -= 1
    return winding


def boundary_distance(p: np.ndarray, cx: float, cy: float) -> float:
    """Distance from (cx, cy) to the ring's boundary [m]."""
    return min(point_segment_distance(cx, cy, *p[i], *p[j]) for i, j in RING)


def signed_clearance(p: np.ndarray, cx: float, cy: float, radius: float) -> float:
    """Signed distance from the centre to the filled polygon, minus the radius [m]."""
    distance = boundary_distance(p, cx, cy)
    return (-distance if winding_number(cx, cy, p) != 0 else distance) - radius


CONVERGENCE_M = 0.1
"""README: "converged: both final errors below 0.1 m"."""


def core_metrics_by_loops(log: RunLog, scenario: Scenario) -> dict[str, Any]:
    """The keys both runners write, from the log by loops (README, "Metrics schema")."""
    p, target, radius = log.p, scenario.target.position, scenario.target.standoff_radius
    diag13 = [math.dist(q[0], q[2]) for q in p]
    diag24 = [math.dist(q[1], q[3]) for q in p]
    final = p[-1]
    centroid = (sum(x for x, _ in final) / 4, sum(y for _, y in final) / 4)
    distances = [math.dist(q, target) for q in final]
    centroid_error = math.dist(centroid, target)
    standoff_error = max(abs(r - radius) for r in distances)
    g = scenario.guidance
    expected = {
        "mode": log.mode, "scenario": scenario.name, "duration_s": float(log.t[-1]),
        "wall_time_s": log.wall_time_s,
        "diag13_min_m": min(diag13), "diag13_max_m": max(diag13),
        "diag24_min_m": min(diag24), "diag24_max_m": max(diag24),
        "obstacle_clearance_min_m": [
            min(signed_clearance(q, *o.center, o.radius) for q in p) for o in scenario.obstacles],
        "control_inf_norm_max_mps": max(abs(c) for u in log.u for v in u for c in v),
        "final_centroid_m": list(centroid), "final_target_distance_m": distances,
        "final_centroid_error_m": centroid_error, "final_standoff_error_m": standoff_error,
        "qp_failures": sum(bool(f) for f in log.qp_fallback),
        "shape_in_bounds": g.delta_min <= min(diag13) and max(diag13) <= g.delta_max,
        "converged": centroid_error < CONVERGENCE_M and standoff_error < CONVERGENCE_M,
    }
    if "edge_projection_m" in log.extra:
        expected["edge_projection_max_m"] = max(log.extra["edge_projection_m"])
    return expected


def assert_metrics_match(metrics: dict[str, Any], expected: dict[str, Any]) -> None:
    """Floats (and lists of them) to LENGTH_TOL_M, everything else exactly."""
    for key, value in expected.items():
        if isinstance(value, bool) or isinstance(value, (int, str)):
            assert metrics[key] == value and type(metrics[key]) is type(value), key
        elif isinstance(value, list):
            np.testing.assert_allclose(metrics[key], value, rtol=0, atol=LENGTH_TOL_M,
                                       err_msg=key)
            assert len(metrics[key]) == len(value), key
        else:
            assert metrics[key] == pytest.approx(value, abs=LENGTH_TOL_M), key


# ---------------------------------------------------------------- replay of the rotor commands


class Replay(NamedTuple):
    qpos: np.ndarray  # (S, nq): the state each physics step started from
    qvel: np.ndarray  # (S, nv)
    final_qpos: np.ndarray  # (nq,)
    contact_onsets: int
    model: mujoco.MjModel


def replay(flight: Flight) -> Replay:
    """Step a freshly compiled plant with the logged rotor commands, the only input."""
    log = flight.log
    model, _ = compile_scene(flight.scenario, float(log.extra["payload_mass_kg"]))
    data = mujoco.MjData(model)
    ctrl = log.extra["ctrl"]
    # Obstacles: the world's colliding cylinders, one per scenario obstacle.
    obstacles = {g for g in range(model.ngeom) if model.geom_bodyid[g] == 0
                 and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER
                 and model.geom_conaffinity[g] | model.geom_contype[g]}
    assert sorted((round(model.geom_pos[g, 0], 9), round(model.geom_pos[g, 1], 9),
                   round(model.geom_size[g, 0], 9)) for g in obstacles) == sorted(
        (*o.center, o.radius) for o in flight.scenario.obstacles)
    qpos, qvel = np.empty((len(ctrl), model.nq)), np.empty((len(ctrl), model.nv))
    touching: set[tuple[int, int]] = set()
    onsets = 0
    for step in range(len(ctrl)):
        qpos[step], qvel[step] = data.qpos, data.qvel
        data.ctrl[:] = ctrl[step]
        mujoco.mj_step(model, data)
        now = set()
        if data.ncon:  # contacts found on the state the step started from
            for a, b in data.contact.geom[:data.ncon].tolist():
                for obstacle, other in ((a, b), (b, a)):
                    if obstacle in obstacles and model.geom_bodyid[other] != 0:
                        now.add((other, obstacle))
        onsets += len(now - touching)
        touching = now
    return Replay(qpos, qvel, data.qpos.copy(), onsets, model)


@pytest.fixture(scope="session")
def replays(flights: dict[str, Flight]) -> dict[str, Replay]:
    return {name: replay(flight) for name, flight in flights.items()}


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def rotation_matrices(quat: np.ndarray) -> np.ndarray:
    """Body -> world rotations of unit quaternions [w, x, y, z], (..., 3, 3)."""
    w, x, y, z = np.moveaxis(quat, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def exact_allocations(flight: Flight, played: Replay) -> tuple[np.ndarray, np.ndarray]:
    """The flight law's unsaturated rotor thrusts B^-1 w at every physics step.

    Steps 1-5 of controllers/flight.py's docstring, heading 0, written out:
    f = m_ff (k_v (v_ref - v)_xy, k_pz (z_ref - z) - k_dz v_z + g), f_z raised to
    0.1 m_ff g, |f_xy| cut to tan(max_tilt) f_z; b3 = f / |f|, b2 = b3 x e_x
    normalized, b1 = b2 x b3; e_R = 1/2 vee(R_d^T R - R^T R_d); tau = J (-K_R
    e_R - K_w w) + w x J w; T = f . R e_z. m_ff is the airframe mass plus a
    quarter of the payload with feedforward compensation. B comes from the
    model: each rotor actuator's gear on its site.

    Returns:
        thrusts (S, 4 vehicles, 4 rotors) [N] and the actuator ids (4, 4).
    """
    model, scenario, log = played.model, flight.scenario, flight.log
    gains = scenario.flight
    site_body = model.site_bodyid[model.actuator_trnid[:, 0]]
    airframes = sorted(set(site_body.tolist()))
    actuators = np.array([np.flatnonzero(site_body == body) for body in airframes])
    joints = [model.body_jntadr[model.body_parentid[body]] for body in airframes]
    assert all(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in joints)
    # The airframe is welded to the free joint's frame at its centre of mass.
    assert all(np.all(model.body_pos[b] == 0) and np.all(model.body_ipos[b] == 0)
               and np.all(model.body_quat[b] == [1, 0, 0, 0]) for b in airframes)
    allocation_inverse = []
    for rotors in actuators:
        columns = []
        for a in rotors:
            site = model.actuator_trnid[a, 0]
            assert np.all(model.site_quat[site] == [1, 0, 0, 0])
            r, gear = model.site_pos[site], model.actuator_gear[a]
            torque = cross(r, gear[:3]) + gear[3:]
            columns.append([gear[2], *torque])
        allocation_inverse.append(np.linalg.inv(np.array(columns).T))
    allocation_inverse = np.array(allocation_inverse)  # (4, 4, 4)

    qpos_adr = np.array([model.jnt_qposadr[j] for j in joints])
    qvel_adr = np.array([model.jnt_dofadr[j] for j in joints])
    pos = played.qpos[:, qpos_adr[:, None] + np.arange(3)]  # (S, 4, 3)
    quat = played.qpos[:, qpos_adr[:, None] + 3 + np.arange(4)]
    vel = played.qvel[:, qvel_adr[:, None] + np.arange(3)]
    rate = played.qvel[:, qvel_adr[:, None] + 3 + np.arange(3)]
    steps = len(pos)
    v_ref = log.extra["v_cmd"][np.arange(steps) // scenario.control_substeps]  # held per period
    # The law holds the airframe's centre at the altitude that puts the hardpoint
    # site (below it in the airframe) at formation.altitude.
    hardpoint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "uav1/hardpoint")
    assert model.site_bodyid[hardpoint] == airframes[0]
    z_ref = scenario.formation.altitude - model.site_pos[hardpoint, 2]

    mass = model.body_mass[airframes]
    inertia = model.body_inertia[airframes]  # principal axes = body axes (iquat asserted)
    assert np.all(model.body_iquat[airframes] == [1, 0, 0, 0])
    share = scenario.payload.mass / 4 if scenario.flight.compensation == "feedforward" else 0.0
    m_ff = (mass + share)[None, :]
    force = np.stack([m_ff * gains.velocity_gain * (v_ref[..., 0] - vel[..., 0]),
                      m_ff * gains.velocity_gain * (v_ref[..., 1] - vel[..., 1]),
                      m_ff * (gains.altitude_kp * (z_ref - pos[..., 2])
                              - gains.altitude_kd * vel[..., 2] + GRAVITY)], axis=-1)
    force[..., 2] = np.maximum(force[..., 2], 0.1 * m_ff * GRAVITY)
    horizontal = np.hypot(force[..., 0], force[..., 1])
    limit = math.tan(gains.max_tilt) * force[..., 2]
    force[..., :2] *= np.where(horizontal > limit, limit / np.maximum(horizontal, 1e-300),
                               1.0)[..., None]
    b3 = force / np.linalg.norm(force, axis=-1, keepdims=True)
    b2 = cross(b3, np.broadcast_to([1.0, 0.0, 0.0], b3.shape))
    b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
    b1 = cross(b2, b3)
    desired = np.stack([b1, b2, b3], axis=-1)  # columns b1 b2 b3
    rotation = rotation_matrices(quat)
    error = np.einsum("svji,svjk->svik", desired, rotation)
    error = error - np.swapaxes(error, -1, -2)
    e_r = 0.5 * np.stack([error[..., 2, 1], error[..., 0, 2], error[..., 1, 0]], axis=-1)
    k_r = np.array([gains.attitude_kp, gains.attitude_kp, gains.yaw_kp])
    k_w = np.array([gains.attitude_kd, gains.attitude_kd, gains.yaw_kd])
    torque = inertia * (-k_r * e_r - k_w * rate) + cross(rate, inertia * rate)
    collective = np.einsum("svi,svi->sv", force, rotation[..., :, 2])
    wrench = np.concatenate([collective[..., None], torque], axis=-1)
    return np.einsum("vij,svj->svi", allocation_inverse, wrench), actuators


# ---------------------------------------------------------------- physics metrics, every sample


@pytest.mark.parametrize("name", FLIGHTS)
def test_payload_clearance_matches_a_brute_force_at_every_sample(flights, name: str) -> None:
    flight = flights[name]
    log, scenario = flight.log, flight.scenario
    worst = [math.inf] * len(scenario.obstacles)
    for k, p in enumerate(log.p):
        for m, obstacle in enumerate(scenario.obstacles):
            cx, cy = obstacle.center
            worst[m] = min(worst[m], signed_clearance(p, cx, cy, obstacle.radius))
            # The log's paper barrier h is the unsigned boundary distance minus the radius.
            assert log.h_obstacle[k, m] == pytest.approx(
                boundary_distance(p, cx, cy) - obstacle.radius, abs=LENGTH_TOL_M)
    np.testing.assert_allclose(flight.metrics["obstacle_clearance_min_m"], worst, rtol=0,
                               atol=LENGTH_TOL_M)
    assert min(worst) > 0  # the polygon itself stays clear in both flights (README)


@pytest.mark.parametrize("name", FLIGHTS)
def test_hardpoint_clearance_matches_a_loop_at_every_sample(flights, name: str) -> None:
    flight = flights[name]
    hardpoints = flight.log.extra["hardpoints"]
    worst = []
    for obstacle in flight.scenario.obstacles:
        cx, cy = obstacle.center
        worst.append(min(math.hypot(x - cx, y - cy) - obstacle.radius
                         for sample in hardpoints for x, y, _ in sample))
    np.testing.assert_allclose(flight.metrics["hardpoint_clearance_min_m"], worst, rtol=0,
                               atol=LENGTH_TOL_M)


@pytest.mark.parametrize("name", FLIGHTS)
def test_altitude_error_matches_a_loop_at_every_sample(flights, name: str) -> None:
    flight = flights[name]
    altitude = flight.scenario.formation.altitude
    worst = max(abs(z - altitude) for sample in flight.log.extra["hardpoints"]
                for _, _, z in sample)
    assert flight.metrics["altitude_error_max_m"] == pytest.approx(worst, abs=LENGTH_TOL_M)
    assert worst > 1e-3  # the formation does move in altitude: the check is not of zeros


@pytest.mark.parametrize("name", FLIGHTS)
def test_tracking_error_matches_a_loop_at_every_sample(flights, name: str) -> None:
    """rms over samples and vehicles of |v_xy - v_cmd|: the hardpoint velocity at
    a sample against the velocity command issued at that sample."""
    log = flights[name].log
    total, count = 0.0, 0
    for velocity, command in zip(log.extra["velocity"], log.extra["v_cmd"], strict=True):
        for (vx, vy, _), (cx, cy) in zip(velocity, command, strict=True):
            total += (vx - cx) ** 2 + (vy - cy) ** 2
            count += 1
    assert count == 4 * len(log.t)
    assert flights[name].metrics["tracking_error_rms_mps"] == pytest.approx(
        math.sqrt(total / count), rel=1e-12)


@pytest.mark.parametrize("name", FLIGHTS)
def test_edge_drift_matches_a_loop_at_every_sample(flights, name: str) -> None:
    """3-D drift between the ball-joint anchors (max and rms) and its xy part."""
    flight = flights[name]
    d = flight.scenario.edge_length
    drift_3d, drift_xy = [], []
    for sample in flight.log.extra["hardpoints"]:
        for i, j in RING:
            (xi, yi, zi), (xj, yj, zj) = sample[i], sample[j]
            drift_3d.append(abs(math.sqrt((xi - xj) ** 2 + (yi - yj) ** 2 + (zi - zj) ** 2) - d))
            drift_xy.append(abs(math.hypot(xi - xj, yi - yj) - d))
    metrics = flight.metrics
    assert metrics["edge_length_drift_max_m"] == pytest.approx(max(drift_3d), abs=LENGTH_TOL_M)
    assert metrics["edge_length_drift_rms_m"] == pytest.approx(
        math.sqrt(sum(e * e for e in drift_3d) / len(drift_3d)), rel=1e-9)
    assert metrics["edge_length_drift_xy_max_m"] == pytest.approx(max(drift_xy),
                                                                 abs=LENGTH_TOL_M)
    # The QP sees the xy projection, which shortens an edge whose ends differ in
    # height: the xy drift is the larger one (README: 1.7e-4 vs 6.1e-6 m).
    assert max(drift_xy) > max(drift_3d) > 0


@pytest.mark.parametrize("name", FLIGHTS)
def test_shape_control_and_final_state_match_loops(flights, name: str) -> None:
    flight = flights[name]
    expected = core_metrics_by_loops(flight.log, flight.scenario)
    del expected["wall_time_s"]  # not kept in log.npz (RunLog.load gives 0.0)
    assert flight.metrics["wall_time_s"] > 0
    assert_metrics_match(flight.metrics, expected)
    assert expected["qp_failures"] == 0
    assert expected["duration_s"] == pytest.approx(
        DEFAULT_RUN_S if flight.with_safety else PAPER_EXACT_RUN_S, abs=1e-9)
    assert expected["converged"] is False and flight.metrics["deadlock"] is False  # en route
    assert expected["shape_in_bounds"] is True


@pytest.mark.parametrize("name", FLIGHTS)
def test_rotor_saturation_is_recounted_from_the_rotor_commands(flights, replays,
                                                               name: str) -> None:
    flight, played = flights[name], replays[name]
    ctrl = flight.log.extra["ctrl"]
    # The replay is the run: its final state equals the run's bit for bit.
    np.testing.assert_array_equal(played.final_qpos, flight.log.extra["final_qpos"])
    thrusts, actuators = exact_allocations(flight, played)
    low = played.model.actuator_ctrlrange[actuators, 0][None]  # (1, 4, 4)
    high = played.model.actuator_ctrlrange[actuators, 1][None]
    outside = (thrusts < low) | (thrusts > high)
    vehicle_saturated = outside.any(axis=2)
    commands = ctrl[:, actuators]  # (S, 4, 4)
    # The law written above is the law that flew: unsaturated vehicles got exactly
    # B^-1 w, saturated ones a re-allocation inside the range.
    np.testing.assert_allclose(commands[~vehicle_saturated], thrusts[~vehicle_saturated],
                               rtol=0, atol=THRUST_TOL_N)
    assert np.all((commands >= low) & (commands <= high))
    count = int(outside.sum())
    borderline = int((np.minimum(np.abs(thrusts - low), np.abs(thrusts - high))
                      < BOUND_AMBIGUITY_N).sum())
    reported = flight.metrics["rotor_saturation_fraction"] * ctrl.size
    assert abs(reported - count) <= borderline + 1e-6, (reported, count, borderline)
    assert count > 100  # the relay phase saturates rotors: the count is not of zeros
    assert ctrl.shape == (round(flight.metrics["duration_s"]
                                / flight.scenario.sim.timestep), 16)


@pytest.mark.parametrize("name", FLIGHTS)
def test_collisions_are_recounted_from_mujocos_contacts(flights, replays, name: str) -> None:
    flight, played = flights[name], replays[name]
    assert flight.metrics["collisions"] == played.contact_onsets
    if flight.with_safety:
        assert played.contact_onsets == 0
    else:
        assert played.contact_onsets >= 2  # rotor strikes on O3 at 5.759 and 5.799 s


@pytest.mark.parametrize("name", FLIGHTS)
def test_deviation_from_the_kinematic_twin_matches_a_loop(flights, name: str) -> None:
    """The twin is the kinematic model under the same guidance from the scenario's start,
    sampled at the same times; the deviation is the largest xy distance of a vehicle."""
    flight = flights[name]
    twin = run_kinematic(flight.scenario, duration=flight.metrics["duration_s"],
                         with_safety=flight.with_safety)
    np.testing.assert_allclose(twin.t, flight.log.t, rtol=0, atol=1e-9)
    worst = max(math.dist(a, b) for pa, pb in zip(flight.log.p, twin.p, strict=True)
                for a, b in zip(pa, pb, strict=True))
    assert flight.metrics["deviation_from_kinematic_max_m"] == pytest.approx(worst,
                                                                             abs=LENGTH_TOL_M)
    assert worst > 1e-3


@pytest.mark.parametrize("name", FLIGHTS)
def test_what_was_flown_is_recorded(flights, name: str) -> None:
    flight = flights[name]
    metrics = flight.metrics
    assert metrics["mode"] == "physics" and metrics["scenario"] == "paper"
    assert metrics["payload_mass_kg"] == flight.scenario.payload.mass == 1.0
    assert metrics["compensation"] == "feedforward"
    assert metrics["safety_margins"] is flight.with_safety
    assert metrics["guidance_input"] == "measured"
    assert metrics["unstable"] is False
    # Measured guidance: the QP saw the measured formation itself.
    assert metrics["reference_deviation_max_m"] == 0.0


# ---------------------------------------------------------------- synthetic logs

SYNTHETIC = {
    "name": "synthetic",
    "formation": {"positions": [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]},
    "target": {"position": [10.0, 4.0], "standoff_radius": math.sqrt(2.0)},
    "obstacles": [{"center": [6.0, 4.0], "radius": 0.4}, {"center": [8.0, 7.0], "radius": 0.3},
                  {"center": [4.5, 0.5], "radius": 0.6}],
    "sim": {"deadlock_time": 2.0, "deadlock_speed": 0.02},
}
"""Obstacle 1 lies on the synthetic formation's path, so its centre passes
through the polygon; the others are passed at a distance."""


def synthetic_scenario() -> Scenario:
    return parse_scenario(SYNTHETIC)


def synthetic_log(p: np.ndarray, rate: float = 100.0, seed: int = 0,
                  physics: bool = False) -> RunLog:
    """A RunLog with the given positions (T, 4, 2) and random other series."""
    rng = np.random.default_rng(seed)
    n = len(p)
    t = np.arange(n) / rate
    log = RunLog(mode="physics" if physics else "kinematic", t=t, p=p,
                 u=rng.uniform(-1, 1, (n, 4, 2)), h_obstacle=np.zeros((n, 3)),
                 h_shape=np.zeros(n), lambda_point=np.zeros((n, 3, 2)), slack=np.zeros((n, 2)),
                 qp_fallback=rng.random(n) < 0.05, wall_time_s=float(rng.uniform(1, 2)))
    if physics:
        z = 1.5 + rng.normal(0.0, 0.05, (n, 4, 1))
        log.extra.update({
            "hardpoints": np.concatenate([p + rng.normal(0, 0.01, p.shape), z], axis=2),
            "velocity": rng.normal(0, 0.5, (n, 4, 3)), "v_cmd": rng.uniform(-1, 1, (n, 4, 2)),
            "reference": p + rng.normal(0, 0.05, p.shape),
            "rotor_saturation_fraction": np.array(0.125), "collisions": np.array(3),
            "unstable": np.array(0), "payload_mass_kg": np.array(2.5),
            "altitude_ref_m": np.array(1.5), "compensation": np.array("none"),
            "with_safety": np.array(1), "guidance_input": np.array("reference"),
            "flight_kernel": np.array("compiled"),
        })
    return log


def sweeping_formation(n: int, seed: int) -> np.ndarray:
    """A rhombus of side 2 m (the scenario's d) that moves along y ~ 4 from x = 2 to
    10 m, over obstacle 1, shearing, turning and jittering by 1 cm, (n, 4, 2) [m]."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n)
    centre = np.stack([2.0 + 8.0 * s, 4.0 + 0.3 * np.sin(6 * s)], axis=1)
    half13 = 1.0 + 0.4 * np.sin(3 * s + seed)
    half24 = np.sqrt(4.0 - half13 ** 2)
    angle = 0.5 * np.sin(2 * s + seed)
    local = np.stack([np.stack([-half13, 0 * s], 1), np.stack([0 * s, -half24], 1),
                      np.stack([half13, 0 * s], 1), np.stack([0 * s, half24], 1)], axis=1)
    c, sn = np.cos(angle)[:, None], np.sin(angle)[:, None]
    rotated = np.stack([c * local[..., 0] - sn * local[..., 1],
                        sn * local[..., 0] + c * local[..., 1]], axis=2)
    return rotated + centre[:, None, :] + rng.normal(0.0, 0.01, (n, 4, 2))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("clockwise", [False, True])
def test_synthetic_clearances_at_every_sample_with_centres_inside(seed: int,
                                                                  clockwise: bool) -> None:
    """Every sample's signed clearance, both ring orientations, centres deep inside,
    near the boundary inside and outside; and every other common key."""
    from mjsim.metrics import obstacle_clearances

    scenario = synthetic_scenario()
    p = sweeping_formation(400, seed)
    if clockwise:
        p = p[:, ::-1].copy()
    log = synthetic_log(p, seed=seed)
    series = obstacle_clearances(p, scenario)
    assert series.shape == (len(p), len(scenario.obstacles))
    inside_near_boundary = 0
    for k, q in enumerate(p):
        for m, obstacle in enumerate(scenario.obstacles):
            cx, cy = obstacle.center
            expected = signed_clearance(q, cx, cy, obstacle.radius)
            assert series[k, m] == pytest.approx(expected, abs=LENGTH_TOL_M), (k, m)
            inside = winding_number(cx, cy, q) != 0
            inside_near_boundary += inside and boundary_distance(q, cx, cy) < 0.2
    assert inside_near_boundary > 5
    assert_metrics_match(compute_metrics(log, scenario), core_metrics_by_loops(log, scenario))
    worst = [min(series[:, m]) for m in range(3)]
    assert worst[0] < -0.5 and worst[1] > 0 and worst[2] > 0


def test_synthetic_run_without_obstacles() -> None:
    from mjsim.metrics import min_clearance, obstacle_clearances

    scenario = parse_scenario({k: v for k, v in SYNTHETIC.items() if k != "obstacles"})
    p = sweeping_formation(50, 3)
    assert obstacle_clearances(p, scenario).shape == (50, 0)
    for physics in (False, True):
        metrics = compute_metrics(synthetic_log(p, seed=3, physics=physics), scenario)
        assert metrics["obstacle_clearance_min_m"] == []
        assert min_clearance(metrics) == math.inf
        if physics:
            assert metrics["hardpoint_clearance_min_m"] == []


def test_synthetic_kinematic_log_reports_its_edge_projection() -> None:
    scenario = synthetic_scenario()
    p = sweeping_formation(120, 6)
    log = synthetic_log(p, seed=6)
    log.extra["edge_projection_m"] = np.random.default_rng(6).uniform(0, 1e-4, len(p))
    metrics = compute_metrics(log, scenario)
    assert_metrics_match(metrics, core_metrics_by_loops(log, scenario))
    assert metrics["edge_projection_max_m"] == max(log.extra["edge_projection_m"])


def test_convergence_needs_both_errors_strictly_below_the_tolerance() -> None:
    """README: "both final errors below 0.1 m". Built so that the centroid error is
    exactly the float 0.1 (x-coordinates sum to exactly 0.4, y to ~0) while every
    vehicle is within 0.09 m of the standoff circle of radius 1 about the origin."""
    mapping = {**SYNTHETIC, "target": {"position": [0.0, 0.0], "standoff_radius": 1.0},
               "obstacles": []}
    mapping["formation"] = {"positions": [[3.0, 1.0], [3.0, -1.0], [5.0, -1.0], [5.0, 1.0]]}
    scenario = parse_scenario(mapping)
    y = math.sqrt(1 - 0.4**2)
    final = np.array([[0.4, y], [0.0, -1.0], [0.0, 1.0], [0.0, -y]])
    p = np.repeat(final[None], 20, axis=0)
    metrics = compute_metrics(synthetic_log(p), scenario)
    assert metrics["final_centroid_error_m"] == 0.1
    assert metrics["final_standoff_error_m"] < 0.09
    assert metrics["converged"] is False
    inside = p - [1e-9, 0.0]
    inside[:-1] += 1.0  # converged at the last sample only
    metrics = compute_metrics(synthetic_log(inside), scenario)
    assert metrics["final_centroid_error_m"] < 0.1 and metrics["converged"] is True
    # The standoff error exactly 0.1 (0.25 - 0.15 is exact in binary) with the
    # centroid on the target: not converged; a hair inside: converged.
    scenario = parse_scenario({**mapping, "target": {"position": [0.0, 0.0],
                                                     "standoff_radius": 0.15}})
    cross = np.array([[0.25, 0.0], [0.0, -0.25], [-0.25, 0.0], [0.0, 0.25]])
    metrics = compute_metrics(synthetic_log(np.repeat(cross[None], 20, axis=0)), scenario)
    assert metrics["final_standoff_error_m"] == 0.1 and metrics["final_centroid_error_m"] == 0
    assert metrics["converged"] is False
    closer = np.repeat(cross[None] * (1 - 2**-30), 20, axis=0)
    assert compute_metrics(synthetic_log(closer), scenario)["converged"] is True


def test_shape_in_bounds_includes_its_bounds_and_needs_both() -> None:
    """shape_in_bounds: delta_min <= |p_13| <= delta_max over the whole run
    (README, guidance.delta_min / delta_max = 1.0 / 3.87 m), at both bounds exactly."""
    scenario = synthetic_scenario()
    g = scenario.guidance

    def ring(diag13: float) -> np.ndarray:  # |p_0 - p_2| exactly diag13 (on the x axis)
        return np.array([[0.0, 4.0], [diag13 / 2, 3.0], [diag13, 4.0], [diag13 / 2, 5.0]])

    assert math.dist(ring(g.delta_min)[0], ring(g.delta_min)[2]) == g.delta_min
    assert math.dist(ring(g.delta_max)[0], ring(g.delta_max)[2]) == g.delta_max
    for diags, inside in (((g.delta_min, g.delta_max), True), ((0.9, 2.0), False),
                          ((2.0, 3.9), False), ((0.9, 3.9), False), ((1.5, 2.5), True)):
        p = np.stack([ring(diags[0]), ring(diags[1])])
        metrics = compute_metrics(synthetic_log(p), scenario)
        assert metrics["shape_in_bounds"] is inside, diags
        assert (metrics["diag13_min_m"], metrics["diag13_max_m"]) == diags


def test_synthetic_physics_metrics_match_loops() -> None:
    scenario = synthetic_scenario()
    p = sweeping_formation(300, 4)
    log = synthetic_log(p, seed=4, physics=True)
    metrics = compute_metrics(log, scenario)
    hard = log.extra["hardpoints"]
    for m, obstacle in enumerate(scenario.obstacles):
        cx, cy = obstacle.center
        expected = min(math.hypot(x - cx, y - cy) - obstacle.radius
                       for sample in hard for x, y, _ in sample)
        assert metrics["hardpoint_clearance_min_m"][m] == pytest.approx(expected,
                                                                        abs=LENGTH_TOL_M)
    assert metrics["hardpoint_clearance_min_m"][0] < 0  # hardpoints inside obstacle 1
    assert metrics["altitude_error_max_m"] == pytest.approx(
        max(abs(z - 1.5) for sample in hard for _, _, z in sample), abs=LENGTH_TOL_M)
    squares = [(v[0] - c[0]) ** 2 + (v[1] - c[1]) ** 2
               for vs, cs in zip(log.extra["velocity"], log.extra["v_cmd"], strict=True)
               for v, c in zip(vs, cs, strict=True)]
    assert metrics["tracking_error_rms_mps"] == pytest.approx(
        math.sqrt(sum(squares) / len(squares)), rel=1e-12)
    assert metrics["reference_deviation_max_m"] == pytest.approx(
        max(math.dist(a, b) for pa, pb in zip(p, log.extra["reference"], strict=True)
            for a, b in zip(pa, pb, strict=True)), abs=LENGTH_TOL_M)
    d = scenario.edge_length
    drift = [abs(math.dist(s[i], s[j]) - d) for s in hard for i, j in RING]
    assert metrics["edge_length_drift_max_m"] == pytest.approx(max(drift), abs=LENGTH_TOL_M)
    assert metrics["edge_length_drift_rms_m"] == pytest.approx(
        math.sqrt(sum(e * e for e in drift) / len(drift)), rel=1e-9)
    drift_xy = [abs(math.dist(s[i], s[j]) - d) for s in p for i, j in RING]
    assert metrics["edge_length_drift_xy_max_m"] == pytest.approx(max(drift_xy),
                                                                 abs=LENGTH_TOL_M)
    # What was flown is passed through as logged.
    assert metrics["collisions"] == 3 and metrics["rotor_saturation_fraction"] == 0.125
    assert metrics["payload_mass_kg"] == 2.5 and metrics["compensation"] == "none"
    assert metrics["guidance_input"] == "reference" and metrics["flight_kernel"] == "compiled"
    assert metrics["safety_margins"] is True and metrics["unstable"] is False
    assert metrics["qp_failures"] == int(np.count_nonzero(log.qp_fallback)) > 0
    assert metrics["control_inf_norm_max_mps"] == max(abs(c) for u in log.u for v in u
                                                      for c in v)


def test_synthetic_kinematic_edge_drift_is_the_xy_drift() -> None:
    scenario = synthetic_scenario()
    p = sweeping_formation(200, 5)
    metrics = compute_metrics(synthetic_log(p, seed=5), scenario)
    d = scenario.edge_length
    drift = [abs(math.dist(s[i], s[j]) - d) for s in p for i, j in RING]
    assert metrics["edge_length_drift_max_m"] == pytest.approx(max(drift), abs=LENGTH_TOL_M)
    assert metrics["edge_length_drift_xy_max_m"] == metrics["edge_length_drift_max_m"]
    assert metrics["edge_length_drift_rms_m"] == pytest.approx(
        math.sqrt(sum(e * e for e in drift) / len(drift)), rel=1e-9)
    assert "collisions" not in metrics and metrics["mode"] == "kinematic"


def first_deadlock(t: np.ndarray, p: np.ndarray, target: tuple[float, float],
                   radius: float, hold: float, speed: float) -> float | None:
    """The deadlock definition of the README by loops: the first sample at which
    every UAV is within speed * hold of where it was hold earlier, the centroid
    being farther than R from the target then and hold earlier."""
    lag = next((k for k in range(len(t)) if t[k] >= t[0] + hold), None)
    if lag is None or lag == 0:
        return None

    def short(k: int) -> bool:
        cx, cy = sum(q[0] for q in p[k]) / 4, sum(q[1] for q in p[k]) / 4
        return math.dist((cx, cy), target) > radius

    for k in range(lag, len(t)):
        if short(k) and short(k - lag) and all(
                math.dist(p[k][i], p[k - lag][i]) < speed * hold for i in range(4)):
            return float(t[k])
    return None


def formation_path(stops: list[tuple[float, float, float]], n: int, rate: float,
                   seed: int) -> np.ndarray:
    """The square translated along x: piecewise (t_start, t_end, speed) legs, at rest
    elsewhere, plus 1 mm jitter, (n, 4, 2) [m]."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    velocity = np.zeros(n)
    for start, end, speed in stops:
        velocity[(t >= start) & (t < end)] = speed
    x = np.concatenate([[0.0], np.cumsum(velocity[:-1]) / rate])
    square = np.array([[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]])
    return square[None] + np.stack([x, 0 * x], axis=1)[:, None, :] \
        + rng.normal(0, 1e-3, (n, 4, 2))


@pytest.mark.parametrize("legs, expect_deadlock", [
    ([(0.0, 3.0, 0.5)], True),  # at rest from 3 s on, far from the target
    ([(0.0, 3.0, 0.5), (4.5, 20.0, 0.3)], False),  # a 1.5 s pause is shorter than the hold
    ([(0.0, 20.0, 0.01)], True),  # creeping below deadlock_speed (0.02 m/s) counts as rest
    ([(0.0, 20.0, 0.05)], False),  # creeping above it does not
    ([(0.0, 20.0, 0.3)], False),  # always moving
])
def test_deadlock_detection_matches_the_definition(legs, expect_deadlock: bool) -> None:
    scenario = synthetic_scenario()
    rate, n = 100.0, 1500
    p = formation_path(legs, n, rate, seed=len(legs))
    log = synthetic_log(p, rate=rate)
    metrics = compute_metrics(log, scenario)
    sim = scenario.sim
    expected = first_deadlock(log.t, p, scenario.target.position,
                              scenario.target.standoff_radius, sim.deadlock_time,
                              sim.deadlock_speed)
    assert (expected is not None) is expect_deadlock
    assert metrics["deadlock"] is expect_deadlock
    if expect_deadlock:
        assert metrics["deadlock_time_s"] == pytest.approx(expected, abs=1e-12)
    else:
        assert metrics["deadlock_time_s"] is None


def test_no_deadlock_inside_the_standoff_circle_and_convergence() -> None:
    """A formation that rests on the standoff circle is converged, not deadlocked."""
    scenario = synthetic_scenario()
    target = np.array(scenario.target.position)
    square = np.array([[-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [1.0, 1.0]])
    n = 600
    rng = np.random.default_rng(9)
    p = target + square[None] + rng.normal(0, 1e-4, (n, 4, 2))
    metrics = compute_metrics(synthetic_log(p), scenario)
    assert metrics["deadlock"] is False and metrics["deadlock_time_s"] is None
    assert metrics["converged"] is True
    assert metrics["final_centroid_error_m"] == pytest.approx(
        math.dist(p[-1].mean(axis=0), target), abs=LENGTH_TOL_M)
    # Off the circle by 0.15 m, the standoff error exceeds the 0.1 m tolerance.
    metrics = compute_metrics(synthetic_log(np.repeat(target + 1.15 * square[None], n, axis=0)),
                              scenario)
    assert metrics["final_standoff_error_m"] == pytest.approx(0.15 * math.sqrt(2), rel=1e-12)
    assert metrics["converged"] is False


def test_synthetic_physics_log_flags_and_old_logs() -> None:
    """An unstable log is reported unstable; a log written before the compiled
    kernel existed (no ``flight_kernel``) was flown by numpy."""
    scenario = synthetic_scenario()
    log = synthetic_log(sweeping_formation(40, 7), seed=7, physics=True)
    log.extra["unstable"] = np.array(1)
    del log.extra["flight_kernel"]
    metrics = compute_metrics(log, scenario)
    assert metrics["unstable"] is True and metrics["flight_kernel"] == "numpy"
    assert_metrics_match(metrics, core_metrics_by_loops(log, scenario))


def test_deadlock_on_a_one_sample_hold_and_the_strict_threshold() -> None:
    """detect_deadlock at its edges: a hold of one sample still detects a formation
    at rest; "moved less than speed x time" is strict (a displacement of exactly
    0.25 m against 0.125 m/s x 2 s is motion); a hold longer than the run is never
    detected."""
    from mjsim.metrics import detect_deadlock

    t = np.arange(11) * 0.5  # [s], exact binary fractions
    p = np.repeat(np.array([[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]])[None], 11, axis=0)
    short = np.ones(11, dtype=bool)
    assert detect_deadlock(t, p, short, 0.5, 0.01) == 0.5
    assert detect_deadlock(t, p, short, 5.0, 0.01) == 5.0
    assert detect_deadlock(t, p, short, 5.5, 0.01) is None  # longer than the run
    moving = p + (0.125 * t)[:, None, None] * np.array([1.0, 0.0])  # 0.25 m per 2 s
    assert detect_deadlock(t, moving, short, 2.0, 0.125) is None
    assert detect_deadlock(t, moving, short, 2.0, 0.125 + 2**-20) == 2.0
    assert detect_deadlock(t, p, ~short, 2.0, 0.01) is None  # at the target: not a deadlock
    half = short.copy()
    half[:3] = False  # short from t = 1.5 s on: the window must be short at both ends
    assert detect_deadlock(t, p, half, 2.0, 0.01) == 3.5

    # Through compute_metrics, "short" is: centroid farther than R from the target,
    # strictly. The square centred exactly R = 1 m from the target is not short.
    mapping = {**SYNTHETIC, "target": {"position": [0.0, 0.0], "standoff_radius": 1.0},
               "obstacles": []}
    mapping["formation"] = {"positions": [[3.0, 1.0], [3.0, -1.0], [5.0, -1.0], [5.0, 1.0]]}
    scenario = parse_scenario(mapping)
    at_rest = np.repeat(np.array([[0.0, 1.0], [0.0, -1.0], [2.0, -1.0], [2.0, 1.0]])[None],
                        500, axis=0)
    metrics = compute_metrics(synthetic_log(at_rest), scenario)
    assert metrics["final_centroid_error_m"] == 1.0 and metrics["deadlock"] is False
    metrics = compute_metrics(synthetic_log(at_rest + [2**-20, 0.0]), scenario)
    assert metrics["deadlock"] is True and metrics["deadlock_time_s"] == pytest.approx(2.0)


SAFE = {"unstable": False, "collisions": 0, "obstacle_clearance_min_m": [0.1],
        "altitude_error_max_m": 0.02, "deadlock": False, "converged": True}
"""A physics run's safety-relevant keys of a safe, arrived run."""


@pytest.mark.parametrize("changes, safe, verdict", [
    ({}, True, "arrived"),
    ({"converged": False}, True, "not_arrived"),
    ({"deadlock": True, "converged": False}, True, "deadlock"),
    ({"collisions": 1}, False, "unsafe"),
    ({"collisions": 1, "deadlock": True}, False, "unsafe"),
    ({"obstacle_clearance_min_m": [0.1, 0.0]}, False, "unsafe"),
    ({"intersample_clearance_min_m": [-1e-6]}, False, "unsafe"),
    ({"intersample_clearance_min_m": [0.05]}, True, "arrived"),
    ({"altitude_error_max_m": 0.2501}, False, "unsafe"),
    ({"altitude_error_max_m": 0.25}, True, "arrived"),
    ({"unstable": True}, False, "unstable"),
    ({"unstable": True, "collisions": 3, "deadlock": True}, False, "unstable"),
])
def test_is_safe_and_outcome_follow_their_definitions(changes: dict[str, Any], safe: bool,
                                                      verdict: str) -> None:
    """is_safe: stable, no contact onset, every clearance > 0 at and between samples,
    altitude held to ALTITUDE_LOSS_M = 0.25 m; outcome: unstable, else unsafe, else
    deadlock, else arrived / not_arrived (mjsim/metrics.py docstrings)."""
    from mjsim.metrics import OUTCOMES, is_safe, outcome

    metrics = {**SAFE, **changes}
    assert is_safe(metrics) is safe
    assert outcome(metrics) == verdict and verdict in OUTCOMES
    kinematic = {k: v for k, v in metrics.items()
                 if k not in ("unstable", "collisions", "altitude_error_max_m")}
    if not changes.keys() & {"unstable", "collisions", "altitude_error_max_m"}:
        # A kinematic run has none of the physics keys: it is stable and contact-free.
        assert is_safe(kinematic) is safe
        assert outcome(kinematic) == verdict


def test_summary_lines_print_the_metrics_they_name() -> None:
    """The stdout summary, parsed back: every number it prints is the metric its
    label names, to the printed precision."""
    import re

    from mjsim.metrics import summary_lines

    scenario = synthetic_scenario()
    log = synthetic_log(formation_path([(0.0, 3.0, 0.5)], 600, 100.0, seed=1), physics=True)
    metrics = compute_metrics(log, scenario)
    metrics["deviation_from_kinematic_max_m"] = 0.4321  # written by the job
    assert metrics["deadlock"] is True
    text = "\n".join(summary_lines(metrics))

    def number(pattern: str) -> list[float]:
        found = re.search(pattern, text)
        assert found, pattern
        return [float(v) for v in found.groups()]

    duration, wall = number(r"physics run 'synthetic': ([\d.]+) s simulated in ([\d.]+) s")
    assert duration == pytest.approx(metrics["duration_s"], abs=0.05)  # printed .1f
    assert wall == pytest.approx(metrics["wall_time_s"], abs=0.005)  # .2f
    clear = re.search(r"  obstacle clearance min \[m\]: (.*)\n", text).group(1).split(", ")
    np.testing.assert_allclose([float(c) for c in clear], metrics["obstacle_clearance_min_m"],
                               rtol=0, atol=5e-4)
    assert all(c[0] in "+-" for c in clear)
    assert number(r"  diag13 \[m\]: ([\d.]+) \.\. ([\d.]+); edge drift max: ([\d.e+-]+) m") \
        == pytest.approx([metrics["diag13_min_m"], metrics["diag13_max_m"],
                          metrics["edge_length_drift_max_m"]], rel=5e-3, abs=5e-4)
    assert number(r"  \|u\|_inf max: ([\d.]+) m/s; QP failures: (\d+)") == pytest.approx(
        [metrics["control_inf_norm_max_mps"], metrics["qp_failures"]], abs=5e-7)
    assert number(r"  final centroid error: ([\d.]+) m; standoff error: ([\d.]+) m") == \
        pytest.approx([metrics["final_centroid_error_m"], metrics["final_standoff_error_m"]],
                      abs=5e-4)
    assert number(r"  collisions: (\d+); tracking error rms: ([\d.]+) m/s; deviation from "
                  r"kinematic: ([\d.]+) m; rotor saturation: ([\d.]+) %") == pytest.approx(
        [metrics["collisions"], metrics["tracking_error_rms_mps"], 0.4321,
         100 * metrics["rotor_saturation_fraction"]], abs=5e-3)
    assert number(r"  DEADLOCK: formation at rest short of the standoff circle "
                  r"\(detected at t = ([\d.]+) s\)") == pytest.approx(
        [metrics["deadlock_time_s"]], abs=0.05)
    assert len(text.splitlines()) == 7
    # A kinematic run without obstacles and without a deadlock: no physics or deadlock line.
    plain = compute_metrics(synthetic_log(sweeping_formation(30, 1)), parse_scenario(
        {k: v for k, v in SYNTHETIC.items() if k != "obstacles"}))
    lines = summary_lines(plain)
    assert len(lines) == 5 and lines[0].startswith("kinematic run 'synthetic'")
    assert lines[1] == "  obstacle clearance min [m]: none"
