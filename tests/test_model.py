"""The MJCF plant: single quadrotor, assembled four-UAV scene, read-back check.

Each test compares the simulation against a number computed independently
(from QuadrotorParams, the scenario geometry, or Newton's laws) and states why
its tolerance is what it is.
"""

from __future__ import annotations

import math
from dataclasses import replace
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np
import pytest
from mjsim.models import QUADROTOR, QUADROTOR_SCENE, model_file

from controllers.vehicle import GRAVITY, QuadrotorParams
from mjsim import assembly
from mjsim.assembly import (
    ModelMismatchError,
    SceneIds,
    build_scene,
    check_model_matches,
    compile_scene,
    count_obstacle_contacts,
    export_scene,
    hardpoint_positions,
    loop_closure_errors,
    read_vehicle_params,
)
from mjsim.scenario import Scenario, load_scenario

PARAMS = QuadrotorParams()
HEAVIEST_PAYLOAD = 4.0  # [kg] total, 1.0 kg per vehicle: the top of the payload sweep

# Round-off only: quantities that the model stores exactly as configured, or
# that involve a handful of double-precision operations on O(1) numbers.
EXACT = 1e-9


# ---------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario()


@pytest.fixture(scope="module")
def paper_model(paper: Scenario) -> tuple[mujoco.MjModel, SceneIds]:
    return compile_scene(paper)


def shipped_model(name: str) -> mujoco.MjModel:
    """Compile a model file as the installed package ships it (mjsim.models)."""
    with resources.as_file(model_file(name)) as path:
        return mujoco.MjModel.from_xml_path(str(path))


def assert_no_warnings(data: mujoco.MjData) -> None:
    counts = {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning)}
    assert not any(counts.values()), f"MuJoCo warnings: { {k: v for k, v in counts.items() if v} }"


def allocation_inverse(params: QuadrotorParams) -> np.ndarray:
    """Inverse of [total thrust; tau_x; tau_y; tau_z] = B T for rotor thrusts T,
    built from the rotor geometry and spin convention (tau_z = -spin c T)."""
    xy = params.rotor_positions
    spin = np.array(params.spin_directions, dtype=float)
    b = np.vstack([np.ones(4), xy[:, 1], -xy[:, 0], -spin * params.yaw_moment_coefficient])
    return np.linalg.inv(b)


def level_hold(data: mujoco.MjData, ids: SceneIds, base_thrust: float,
               b_inv: np.ndarray) -> None:
    """Test-only attitude PD (kp 900 1/s^2, kd 60 1/s) on top of a constant
    per-rotor thrust. The ring pins each vehicle's hardpoint, 0.05 m below
    its centre of mass, so an open-loop vehicle is an inverted pendulum with
    growth rate sqrt(m g h / (I + m h^2)) = 10.4 1/s and tips over within
    about a second; this loop (kp well above m g h / I = 245 1/s^2) only
    keeps the bodies level."""
    inertia = np.array(PARAMS.inertia)
    for k in range(4):
        q = data.qpos[ids.qpos_adr[k] + 3: ids.qpos_adr[k] + 7]
        tilt = 2.0 * q[1:] * np.sign(q[0])  # small-angle rotation vector [rad]
        omega = data.qvel[ids.qvel_adr[k] + 3: ids.qvel_adr[k] + 6]
        torque = -inertia * (900.0 * tilt + 60.0 * omega)
        data.ctrl[ids.actuators[k]] = base_thrust + b_inv @ np.r_[0.0, torque]


def free_dynamics(model: mujoco.MjModel) -> None:
    """Gravity and contacts off (in place)."""
    model.opt.gravity[:] = 0.0
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT


def consistent_boom_velocities(model: mujoco.MjModel, data: mujoco.MjData,
                               ids: SceneIds) -> None:
    """Set the booms' ball-joint velocities so that the loop-closure constraints
    have zero velocity error for the given vehicle velocities (least squares:
    no spin about the boom axes)."""
    mujoco.mj_forward(model, data)
    rows = data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    jac = data.efc_J[: data.nefc * model.nv].reshape(data.nefc, model.nv)[rows]
    dofs = np.concatenate([model.jnt_dofadr[j] + np.arange(3) for j in ids.boom_joints])
    qvel = data.qvel.copy()
    qvel[dofs] = 0.0
    data.qvel[dofs] = -np.linalg.pinv(jac[:, dofs]) @ (jac @ qvel)
    mujoco.mj_forward(model, data)


def ring_edges_3d(data: mujoco.MjData, ids: SceneIds) -> np.ndarray:
    p = hardpoint_positions(data, ids)
    return np.linalg.norm(p[ids.edges[:, 0]] - p[ids.edges[:, 1]], axis=1)


def sheared_scenario(paper: Scenario, d24: float) -> Scenario:
    """The paper's ring as a rhombus of the same side d with diagonal 2-4 = d24."""
    d = paper.edge_length
    p = paper.formation.array
    centre = p.mean(axis=0)
    u24 = (p[3] - p[1]) / np.linalg.norm(p[3] - p[1])
    u13 = (p[2] - p[0]) / np.linalg.norm(p[2] - p[0])
    half13 = math.sqrt(d * d - (d24 / 2) ** 2)
    ring = [centre - half13 * u13, centre - d24 / 2 * u24, centre + half13 * u13,
            centre + d24 / 2 * u24]
    positions = tuple((float(q[0]), float(q[1])) for q in ring)
    return paper.with_overrides(**{"formation.positions": positions})


# ---------------------------------------------------------------- compile and step


@pytest.mark.parametrize("file_name", [QUADROTOR, QUADROTOR_SCENE])
def test_standalone_models_step_without_warnings(file_name: str) -> None:
    model = shipped_model(file_name)
    data = mujoco.MjData(model)
    # Zero thrust: free fall (quadrotor.xml) or a crash onto the floor (scene.xml).
    while data.time < 2.0:
        mujoco.mj_step(model, data)
    assert_no_warnings(data)
    assert np.all(np.isfinite(data.qpos))


def test_assembled_scene_steps_without_warnings(paper_model) -> None:
    model, _ = paper_model
    data = mujoco.MjData(model)
    # Zero thrust: the whole ring falls 1.5 m onto the floor and lands.
    while data.time < 2.0:
        mujoco.mj_step(model, data)
    assert_no_warnings(data)
    assert data.ncon > 0  # it did land
    assert model.opt.timestep <= 1e-3
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_exported_scene_loads_and_matches(paper: Scenario, paper_model, tmp_path: Path) -> None:
    model, _ = paper_model
    out = export_scene(paper, tmp_path / "paper" / "scene.xml")
    loaded = mujoco.MjModel.from_xml_path(str(out))
    assert (loaded.nq, loaded.nv, loaded.nu, loaded.neq, loaded.ntendon) == (
        model.nq, model.nv, model.nu, model.neq, model.ntendon)
    # Same numbers survive the XML round trip (dm_control writes 17 digits).
    np.testing.assert_allclose(loaded.body_mass, model.body_mass, rtol=0, atol=EXACT)
    data = mujoco.MjData(loaded)
    for _ in range(200):
        mujoco.mj_step(loaded, data)
    assert_no_warnings(data)


def test_deterministic(paper_model) -> None:
    model, _ = paper_model
    runs = []
    for _ in range(2):
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
        for _ in range(300):
            mujoco.mj_step(model, data)
        runs.append(data.qpos.copy())
    np.testing.assert_array_equal(runs[0], runs[1])


# ---------------------------------------------------------------- masses and thrust


@pytest.mark.parametrize("payload, expected", [
    (0.0, assembly.PAYLOAD_MASS_FLOOR),
    (1.0, 1.0),
    (HEAVIEST_PAYLOAD, HEAVIEST_PAYLOAD),
])
def test_total_mass(paper: Scenario, payload: float, expected: float) -> None:
    model, ids = compile_scene(paper, payload_mass=payload)
    # Masses are stored as given; the sum of 13 numbers is exact to round-off.
    assert abs(model.body_mass.sum() - (4 * PARAMS.mass + expected)) < EXACT
    np.testing.assert_allclose(model.body_mass[ids.boom_bodies], expected / 4, rtol=0, atol=EXACT)
    vehicles = read_vehicle_params(model, ids)
    np.testing.assert_allclose([v.mass for v in vehicles], PARAMS.mass, rtol=0, atol=EXACT)


def test_thrust_to_weight_at_heaviest_payload(paper: Scenario) -> None:
    model, ids = compile_scene(paper, payload_mass=HEAVIEST_PAYLOAD)
    max_thrust = model.actuator_ctrlrange[ids.actuators[0], 1].sum()
    carried = read_vehicle_params(model, ids)[0].mass + HEAVIEST_PAYLOAD / 4
    assert max_thrust / (carried * GRAVITY) >= 2.0


def test_boom_inertia_is_a_thin_walled_tube(paper: Scenario) -> None:
    model, ids = compile_scene(paper, payload_mass=2.0)
    m, r, d = 0.5, assembly.BOOM_RADIUS, paper.edge_length
    expected = [m * r * r, m * (r * r / 2 + d * d / 12), m * (r * r / 2 + d * d / 12)]
    for b in ids.boom_bodies:
        np.testing.assert_allclose(np.sort(model.body_inertia[b]), np.sort(expected), rtol=EXACT)
        np.testing.assert_allclose(model.body_ipos[b], [d / 2, 0, 0], atol=EXACT)


# ---------------------------------------------------------------- single vehicle


def test_hover_keyframe_holds_single_quadrotor() -> None:
    model = shipped_model(QUADROTOR_SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    np.testing.assert_allclose(data.ctrl, PARAMS.mass * GRAVITY / 4, rtol=EXACT)
    z0 = data.qpos[2]
    while data.time < 1.0:
        mujoco.mj_step(model, data)
    # Thrust balances weight exactly, so any drift is round-off; 1 mm is the spec.
    assert abs(data.qpos[2] - z0) < 1e-3
    assert_no_warnings(data)


def test_yaw_sign_and_angular_acceleration() -> None:
    model = shipped_model(QUADROTOR_SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    spin = np.array(PARAMS.spin_directions)
    delta = 0.5  # [N] more on the CCW (spin +1) rotors, less on the CW ones
    thrust = PARAMS.mass * GRAVITY / 4 + delta * spin
    data.ctrl[:] = thrust
    tau_z = float(-np.sum(spin * PARAMS.yaw_moment_coefficient * thrust))  # = -4 c delta
    assert tau_z < 0
    alpha = tau_z / PARAMS.inertia[2]

    mujoco.mj_forward(model, data)
    # At rest and level there is no gyroscopic or gravity torque, so qacc is
    # tau / I to round-off. The freejoint's angular dofs are in the body frame.
    np.testing.assert_allclose(data.qacc[3:6], [0.0, 0.0, alpha], rtol=EXACT, atol=EXACT)
    while data.time < 0.5 - 1e-12:
        mujoco.mj_step(model, data)
    yaw_rate = data.qvel[5]
    assert yaw_rate < 0  # clockwise seen from above
    # Constant torque about a principal axis: w = alpha t exactly; 1e-6 covers
    # the accumulated round-off of 500 steps.
    np.testing.assert_allclose(yaw_rate, alpha * data.time, rtol=1e-6)
    np.testing.assert_allclose(data.qvel[3:5], 0.0, atol=1e-9)


# ---------------------------------------------------------------- ring geometry


def test_booms_at_build_time(paper: Scenario, paper_model) -> None:
    model, ids = paper_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    d = paper.edge_length
    hp = hardpoint_positions(data, ids)
    i, j = ids.edges[:, 0], ids.edges[:, 1]
    # Hardpoints at the scenario's xy and altitude.
    np.testing.assert_allclose(hp[:, :2], paper.formation.array, atol=EXACT)
    np.testing.assert_allclose(hp[:, 2], paper.formation.altitude, atol=EXACT)
    # Capsule length, joint anchor at hardpoint i, tip on hardpoint j.
    np.testing.assert_allclose(2 * model.geom_size[ids.boom_geoms, 1], d, atol=EXACT)
    np.testing.assert_allclose(data.xanchor[ids.boom_joints], hp[i], atol=EXACT)
    tips = data.site_xpos[ids.boom_tip_sites]
    np.testing.assert_allclose(np.linalg.norm(tips - hp[i], axis=1), d, atol=EXACT)
    np.testing.assert_allclose(tips, hp[j], atol=EXACT)
    np.testing.assert_allclose(loop_closure_errors(model, data, ids), 0.0, atol=EXACT)
    # The connects join exactly those sites.
    assert np.all(model.eq_type[ids.connects] == mujoco.mjtEq.mjEQ_CONNECT)
    assert np.all(model.eq_objtype[ids.connects] == mujoco.mjtObj.mjOBJ_SITE)
    np.testing.assert_array_equal(model.eq_obj1id[ids.connects], ids.boom_tip_sites)
    np.testing.assert_array_equal(model.eq_obj2id[ids.connects], ids.hardpoint_sites[j])


@pytest.mark.parametrize("payload", [0.0, 1.0, HEAVIEST_PAYLOAD])
def test_loop_closure_in_hover(paper: Scenario, payload: float) -> None:
    model, ids = compile_scene(paper, payload_mass=payload)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    share = PARAMS.mass + assembly.effective_payload_mass(payload) / 4  # [kg] per vehicle
    base = share * GRAVITY / 4
    np.testing.assert_allclose(data.ctrl, base, rtol=EXACT)  # the scene's hover key
    b_inv = allocation_inverse(PARAMS)
    mujoco.mj_forward(model, data)
    start = hardpoint_positions(data, ids)
    worst = 0.0
    while data.time < 2.0:
        level_hold(data, ids, base, b_inv)
        mujoco.mj_step(model, data)
        worst = max(worst, float(loop_closure_errors(model, data, ids).max()))
    assert_no_warnings(data)
    assert worst <= 1e-4  # spec; measured 7e-7 m at 4.0 kg (soft-constraint sag)
    # Weight share balances exactly, so the ring stays put (1 mm is generous).
    assert np.abs(hardpoint_positions(data, ids) - start).max() < 1e-3


def test_diagonal_tendon_restores_a_compressed_diagonal(paper: Scenario) -> None:
    d = paper.edge_length
    model, ids = compile_scene(sheared_scenario(paper, d24=2.4))
    t = ids.diagonal_tendon
    assert model.tendon_stiffness[t] == assembly.DIAGONAL_STIFFNESS
    assert model.tendon_damping[t] == assembly.DIAGONAL_DAMPING
    np.testing.assert_allclose(model.tendon_lengthspring[t], d * math.sqrt(2), atol=EXACT)
    # End stops: rhombus identity d13^2 + d24^2 = 4 d^2 at the delta bounds.
    g = paper.guidance
    low, high = model.tendon_range[t]
    assert model.tendon_limited[t]
    assert low <= math.sqrt(4 * d * d - g.delta_max**2)
    assert high >= math.sqrt(4 * d * d - g.delta_min**2)
    assert high <= 2 * d

    free_dynamics(model)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    length = data.ten_length[t]
    np.testing.assert_allclose(length, 2.4, atol=EXACT)
    hp = hardpoint_positions(data, ids)
    a, b = assembly.DIAGONAL
    outward = (hp[a] - hp[b]) / np.linalg.norm(hp[a] - hp[b])
    # Hooke's law on UAV 2's translational dofs: k (L0 - L) along 4 -> 2.
    push = assembly.DIAGONAL_STIFFNESS * (d * math.sqrt(2) - length)
    adr = ids.qvel_adr[a]
    np.testing.assert_allclose(data.qfrc_passive[adr:adr + 3], push * outward, atol=EXACT)
    assert push > 0
    while data.time < 0.5:
        mujoco.mj_step(model, data)
    # 0.86 N on the ~1.25 kg shear mode for 0.5 s: ~0.09 m by translation alone,
    # more as the vehicles also pitch about their centres; measured 0.14 m.
    assert data.ten_length[t] > length + 0.05
    assert_no_warnings(data)


def test_ring_is_semi_flexible(paper: Scenario) -> None:
    model, ids = compile_scene(paper)
    free_dynamics(model)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    hp = hardpoint_positions(data, ids)
    u24 = (hp[1] - hp[3]) / np.linalg.norm(hp[1] - hp[3])
    u13 = (hp[0] - hp[2]) / np.linalg.norm(hp[0] - hp[2])
    speed = 0.5  # [m/s]
    # UAVs 2 and 4 fly apart along their diagonal. With rigid edges that forces
    # 1 and 3 together along theirs (d13 d13' + d24 d24' = 0, and d13 = d24),
    # so they get the matching velocity; the booms get the rates that keep the
    # loop closed. An initial condition only, no applied forces afterwards.
    for k, v in enumerate([-speed * u13, speed * u24, speed * u13, -speed * u24]):
        data.qvel[ids.qvel_adr[k]: ids.qvel_adr[k] + 3] = v
    consistent_boom_velocities(model, data, ids)
    d24_start = data.ten_length[ids.diagonal_tendon]
    worst_edge = 0.0
    while data.time < 0.5:
        mujoco.mj_step(model, data)
        edge_error = np.abs(ring_edges_3d(data, ids) - paper.edge_length).max()
        worst_edge = max(worst_edge, float(edge_error))
    change = data.ten_length[ids.diagonal_tendon] - d24_start
    assert change > 0.1  # ~1 m/s opening rate, slowed by the spring: ~0.3 m
    # Spec 1e-3 m; measured ~1e-6 m. The booms are rigid to solver accuracy.
    assert worst_edge < 1e-3
    assert_no_warnings(data)


# ---------------------------------------------------------------- collisions and cameras


def test_collision_filtering(paper_model) -> None:
    model, ids = paper_model
    airframe = np.concatenate([ids.vehicle_geoms.ravel(), ids.boom_geoms])
    environment = np.r_[ids.obstacle_geoms, ids.floor_geom]

    def can_touch(g1: int, g2: int) -> bool:  # MuJoCo's contype/conaffinity rule
        return bool((model.geom_contype[g1] & model.geom_conaffinity[g2])
                    or (model.geom_contype[g2] & model.geom_conaffinity[g1]))

    assert ids.vehicle_geoms.shape == (4, 6)  # hull, mount, 4 rotor discs
    assert not any(can_touch(a, b) for a in airframe for b in airframe)
    assert all(can_touch(a, e) for a in airframe for e in environment)
    # Everything else (visual geoms, markers) touches nothing.
    others = np.setdiff1d(np.arange(model.ngeom), np.r_[airframe, environment])
    assert np.all(model.geom_contype[others] == 0) and np.all(model.geom_conaffinity[others] == 0)


def test_obstacle_contact_is_counted(paper: Scenario, paper_model) -> None:
    model, ids = paper_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert count_obstacle_contacts(model, data, ids) == 0
    # Teleport UAV 1 onto the first obstacle's axis at flight height.
    adr = ids.qpos_adr[0]
    data.qpos[adr:adr + 2] = paper.obstacles[0].center
    mujoco.mj_forward(model, data)
    assert count_obstacle_contacts(model, data, ids) > 0


def test_collision_footprint_is_arm_plus_rotor_radius(paper_model) -> None:
    """The collision geoms reach exactly footprint_radius from the body axis,
    and only the four rotor discs reach it."""
    model, ids = paper_model
    for k in range(4):
        reach = {}
        for g in ids.vehicle_geoms[k]:
            # Every airframe collision geom is axis-aligned in the body frame, so
            # its horizontal reach follows from position and size alone.
            np.testing.assert_allclose(model.geom_quat[g], [1, 0, 0, 0], atol=EXACT)
            pos, size = model.geom_pos[g], model.geom_size[g]
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                reach[g] = float(np.hypot(abs(pos[0]) + size[0], abs(pos[1]) + size[1]))
            else:  # cylinder or vertical capsule: a disc of radius size[0]
                reach[g] = float(np.hypot(pos[0], pos[1]) + size[0])
        prefix = assembly.uav_prefix(k)
        props = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{prefix}prop{r}")
                 for r in range(4)]
        assert set(props) <= set(reach)
        assert np.all(model.geom_type[props] == mujoco.mjtGeom.mjGEOM_CYLINDER)
        np.testing.assert_allclose(model.geom_size[props, 0], PARAMS.rotor_radius, rtol=EXACT)
        # Disc centres on the thrust sites (same body, same frame).
        np.testing.assert_allclose(model.geom_pos[props], model.site_pos[ids.rotor_sites[k]],
                                   atol=EXACT)
        np.testing.assert_allclose([reach[g] for g in props], PARAMS.footprint_radius, rtol=EXACT)
        others = [reach[g] for g in reach if g not in props]
        assert max(others) < PARAMS.footprint_radius


@pytest.mark.parametrize("gap, touches", [(-0.005, True), (0.005, False)])
def test_rotor_disc_touching_an_obstacle_is_a_collision(paper: Scenario, paper_model,
                                                        gap: float, touches: bool) -> None:
    """Only rotor 0's disc edge reaches the obstacle (5 mm in / 5 mm short)."""
    model, ids = paper_model
    data = mujoco.MjData(model)
    obstacle = paper.obstacles[0]
    toward = np.array([1.0, 1.0]) / math.sqrt(2)  # rotor 0's azimuth at zero yaw
    adr = ids.qpos_adr[0]
    data.qpos[adr:adr + 2] = (np.array(obstacle.center)
                              - (obstacle.radius + PARAMS.footprint_radius + gap) * toward)
    mujoco.mj_forward(model, data)
    assert (count_obstacle_contacts(model, data, ids) > 0) == touches
    if touches:
        prop0 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "uav1/prop0")
        assert prop0 in data.contact.geom[: data.ncon]


def test_top_camera_sees_the_scenario(paper: Scenario, paper_model) -> None:
    model, _ = paper_model
    cam = model.camera("top").id
    assert model.cam_projection[cam] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
    pos = model.cam_pos[cam]
    half_y = model.cam_fovy[cam] / 2  # orthographic: fovy is the vertical extent [m]
    half_x = half_y * assembly.TOP_CAMERA_ASPECT
    corners = [(x + sx * r, y + sy * r)
               for (x, y), r in [*[(p, 0.0) for p in paper.formation.positions],
                                 (paper.target.position, paper.target.standoff_radius),
                                 *[(o.center, o.radius) for o in paper.obstacles]]
               for sx in (-1, 1) for sy in (-1, 1)]
    for x, y in corners:
        assert abs(x - pos[0]) < half_x and abs(y - pos[1]) < half_y
    assert pos[2] > max(o.height for o in paper.obstacles)  # looks down from above them
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "chase") >= 0


# ---------------------------------------------------------------- read-back


def test_readback_matches_nominal(paper_model) -> None:
    model, ids = paper_model
    for vehicle in read_vehicle_params(model, ids):
        for name in ("mass", "arm_length", "rotor_max_thrust", "yaw_moment_coefficient",
                     "rotor_radius", "hardpoint_offset"):
            assert getattr(vehicle, name) == pytest.approx(getattr(PARAMS, name), rel=EXACT)
        assert vehicle.spin_directions == PARAMS.spin_directions
        np.testing.assert_allclose(vehicle.inertia, PARAMS.inertia, rtol=EXACT)


def test_vehicle_fits_the_gap_between_o2_and_o3(paper: Scenario) -> None:
    # The payload squeezes between O2 and O3 (Section IV). The rhombus is narrowest
    # at |p_13| = delta_max (eq. (7)), where its other diagonal is
    # sqrt(4 d^2 - delta_max^2) (d13^2 + d24^2 = 4 d^2): 1.01 m against a 1.415 m gap.
    # A margin on both radii narrows the gap by twice itself, so any polygon margin
    # must stay below half the difference (0.20 m; kinematic runs: 0.19 m passes,
    # 0.20 m deadlocks). The footprint plus the boom radius is such a margin and must
    # leave at least 1 cm of it for tracking error.
    o2, o3 = paper.obstacles[1], paper.obstacles[2]
    gap = math.dist(o2.center, o3.center) - o2.radius - o3.radius
    d, delta_max = paper.edge_length, paper.guidance.delta_max
    margin_limit = (gap - math.sqrt(4 * d * d - delta_max**2)) / 2
    assert PARAMS.footprint_radius + assembly.BOOM_RADIUS <= margin_limit - 0.01


@pytest.mark.parametrize("field, value", [
    ("mass", 1.3),
    ("inertia", (0.011, 0.011, 0.02)),
    ("arm_length", 0.12),
    ("rotor_max_thrust", 10.0),
    ("yaw_moment_coefficient", 0.02),
    ("spin_directions", (-1, 1, -1, 1)),
    ("hardpoint_offset", 0.1),
])
def test_readback_mismatch_names_the_field(paper_model, field: str, value) -> None:
    model, ids = paper_model
    wrong = replace(PARAMS, **{field: value})
    with pytest.raises(ModelMismatchError) as err:
        check_model_matches(model, ids, wrong)
    message = str(err.value)
    assert field in message and "model value" in message and repr(value) in message


def test_compile_scene_runs_the_check(paper: Scenario) -> None:
    with pytest.raises(ModelMismatchError, match="arm_length"):
        compile_scene(paper, params=replace(PARAMS, arm_length=0.2))


@pytest.mark.parametrize("timestep", [0.0005, 0.001, 0.002])
def test_the_scene_steps_at_the_scenarios_timestep(timestep) -> None:
    """sim.timestep reaches the compiled model (the vehicle file's own
    <option timestep="0.001"> used to win when the vehicles were attached)."""
    from mjsim.assembly import compile_scene
    from mjsim.scenario import load_scenario

    scenario = load_scenario().with_overrides(**{"sim.timestep": timestep})
    model, _ = compile_scene(scenario, 1.0)
    assert model.opt.timestep == timestep


# ---------------------------------------------------------------- box and polygon obstacles


def polygon_scene() -> Scenario:
    """A disc, a yawed box, a box typed as a polygon and a pentagon, with heights."""
    from mjsim.scenario import parse_scenario

    return parse_scenario({
        "name": "polygons",
        "formation": {"positions": [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]},
        "target": {"position": [10.0, 4.0], "standoff_radius": math.sqrt(2.0)},
        "obstacles": [
            {"type": "box", "center": [6.0, 1.5], "size": [1.2, 0.5], "yaw": 0.4, "height": 3.0},
            {"center": [6.0, 6.0], "radius": 0.5},
            {"type": "polygon", "vertices": [[7.0, 3.0], [7.0, 3.6], [8.0, 3.6], [8.0, 3.0]]},
            {"type": "polygon", "height": 2.5,
             "vertices": [[7.2, 5.0], [8.0, 4.6], [8.6, 5.1], [8.3, 6.0], [7.4, 5.9]]},
        ]})


def box_corners(center, size, yaw, height) -> np.ndarray:
    """The 8 corners of a yawed box standing on the floor, written out (8, 3) [m]."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for z in (0.0, height):
        for u in (-0.5, 0.5):
            for v in (-0.5, 0.5):
                x, y = u * size[0], v * size[1]
                out.append((center[0] + c * x - s * y, center[1] + s * x + c * y, z))
    return np.array(out)


def geom_box_corners(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> np.ndarray:
    half = model.geom_size[g]
    local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    return data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T


def mesh_world_vertices(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> np.ndarray:
    mesh = model.geom_dataid[g]
    first, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    return data.geom_xpos[g] + model.mesh_vert[first:first + count] @ data.geom_xmat[g].reshape(3, 3).T


def same_points(a: np.ndarray, b: np.ndarray, atol: float = 1e-6) -> bool:
    """Equal as sets of points (each point of one within atol of one of the other)."""
    dist = np.linalg.norm(a[:, None] - b[None], axis=2)
    return a.shape == b.shape and bool((dist.min(1) < atol).all() and (dist.min(0) < atol).all())


def test_boxes_compile_to_box_geoms_and_polygons_to_prism_meshes() -> None:
    s = polygon_scene()
    model, ids = compile_scene(s)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # Discs first, then boxes and polygons in file order.
    assert ids.obstacle_geoms.shape == (4,)
    types = model.geom_type[ids.obstacle_geoms].tolist()
    assert types == [mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX,
                     mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH]
    _, box, rect, pentagon = ids.obstacle_geoms
    # The box: corners of the file's centre, size and yaw, z from 0 to its height.
    assert same_points(geom_box_corners(model, data, box),
                       box_corners((6.0, 1.5), (1.2, 0.5), 0.4, 3.0))
    # The rectangle typed as vertices: a box too (default height 4 m).
    assert same_points(geom_box_corners(model, data, rect),
                       box_corners((7.5, 3.3), (1.0, 0.6), 0.0, 4.0))
    # The pentagon: a mesh whose vertices are the typed ones at z = 0 and z = 2.5.
    typed = np.array([[7.2, 5.0], [8.0, 4.6], [8.6, 5.1], [8.3, 6.0], [7.4, 5.9]])
    expected = np.concatenate([np.c_[typed, np.zeros(5)], np.c_[typed, np.full(5, 2.5)]])
    assert same_points(mesh_world_vertices(model, data, pentagon), expected)
    # Collision setup, group and material exactly as the disc cylinder's.
    cylinder = ids.obstacle_geoms[0]
    for g in ids.obstacle_geoms[1:]:
        for table in (model.geom_contype, model.geom_conaffinity, model.geom_group,
                      model.geom_matid):
            assert table[g] == table[cylinder]


@pytest.mark.parametrize("kind", ["box", "pentagon"])
@pytest.mark.parametrize("gap, touches", [(-0.005, True), (0.005, False)])
def test_rotor_disc_touching_a_polygon_obstacle_is_a_collision(kind: str, gap: float,
                                                               touches: bool) -> None:
    """UAV 1 turned so that rotor 0 faces a face of the box or the pentagon (the
    only obstacle), its disc edge 5 mm into or 5 mm short of the face's midpoint;
    face and outward normal from the typed vertices."""
    full = polygon_scene()
    keep = full.polygon_obstacles[0 if kind == "box" else 2]
    s = replace(full, obstacles=(), polygon_obstacles=(keep,))
    model, ids = compile_scene(s)
    data = mujoco.MjData(model)
    vertices = np.array(keep.vertices)
    a, b = vertices[0], vertices[1]  # counter-clockwise, so outward is to the right
    tangent = (b - a) / np.linalg.norm(b - a)
    outward = np.array([tangent[1], -tangent[0]])
    yaw = math.atan2(-outward[1], -outward[0]) - math.pi / 4  # rotor 0 is at +45 deg
    toward = -outward
    rim = (a + b) / 2 + gap * outward  # the disc edge nearest the face
    body_xy = rim - (PARAMS.arm_length + PARAMS.rotor_radius) * toward
    adr = ids.qpos_adr[0]
    data.qpos[adr:adr + 2] = body_xy
    data.qpos[adr + 3:adr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    mujoco.mj_forward(model, data)
    assert (count_obstacle_contacts(model, data, ids) > 0) == touches
    if touches:
        prop0 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "uav1/prop0")
        assert prop0 in data.contact.geom[: data.ncon]


def test_chase_camera_is_finite_when_the_target_is_the_start_centroid(paper: Scenario) -> None:
    """No start -> target direction: the chase camera looks along +x, from behind
    and above the start, level (its x axis horizontal)."""
    centred = paper.with_overrides(**{"target.position": [2.0, 4.0], "obstacles": []})
    model, _ = compile_scene(centred)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = model.camera("chase").id
    assert np.all(np.isfinite(model.cam_pos[cam])) and np.all(np.isfinite(model.cam_quat[cam]))
    axes = data.cam_xmat[cam].reshape(3, 3)  # columns: camera x, y, z (looks along -z)
    forward = -axes[:, 2]
    assert forward[0] > 0.5 and abs(forward[1]) < 1e-9 and forward[2] < 0
    assert abs(axes[2, 0]) < 1e-9
    np.testing.assert_allclose(model.cam_pos[cam][:2], [2.0 - 5.0, 4.0], atol=1e-9)


def _saved(model: mujoco.MjModel) -> bytes:
    """The model as MuJoCo saves it (mj_saveModel): every array and name."""
    buffer = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


def test_simulation_scene_without_visual_geoms_has_the_same_dynamics() -> None:
    """compile_scene(visual=False), the physics plant's model, drops only the
    geoms that neither collide nor weigh anything: the same bodies, masses and
    inertias, the same collision geoms in the same order, and, replaying the
    rotor commands of eq. (19) as printed on the box-wedge scenario (a boom
    grazes the wedge: contacts on many steps), the same state at every step
    as the full scene, bit for bit."""
    from mjsim.physics import PhysicsOptions, run_physics

    scenario = load_scenario(Path(__file__).parent / "data" / "box_gap_wedge.toml")
    full, full_ids = compile_scene(scenario)
    lean, lean_ids = compile_scene(scenario, visual=False)
    visual = (full.geom_contype == 0) & (full.geom_conaffinity == 0)
    assert lean.ngeom == full.ngeom - visual.sum() and visual.sum() > 100
    for name in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos",
                 "dof_damping", "dof_armature", "jnt_qposadr", "actuator_gear", "eq_data"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name), err_msg=name)
    for name in ("geom_type", "geom_size", "geom_pos", "geom_quat", "geom_bodyid",
                 "geom_contype", "geom_conaffinity", "geom_friction", "geom_margin"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name)[~visual],
                                      err_msg=name)
    np.testing.assert_array_equal(lean_ids.hardpoint_sites, full_ids.hardpoint_sites)
    # build_scene(visual=False) leaves those geoms out; the model is the one
    # made by deleting every such geom from the full scene's spec, byte for byte.
    root = build_scene(scenario)
    spec = mujoco.MjSpec.from_string(root.to_xml_string(), assets=root.get_assets())
    for geom in list(spec.geoms):
        if geom.contype == 0 and geom.conaffinity == 0:
            spec.delete(geom)
    assert _saved(spec.compile()) == _saved(lean)

    log = run_physics(scenario, PhysicsOptions(duration=8.0, with_safety=False,
                                               record_state=False, record_ctrl=True))
    datas = [mujoco.MjData(model) for model in (full, lean)]
    for model, data in zip((full, lean), datas):
        data.act[:] = 0.0
        mujoco.mj_forward(model, data)
    touching = 0
    for row in log.extra["ctrl"]:
        for model, data in zip((full, lean), datas):
            data.ctrl[:] = row
            mujoco.mj_step(model, data)
        np.testing.assert_array_equal(datas[1].qpos, datas[0].qpos)
        np.testing.assert_array_equal(datas[1].qvel, datas[0].qvel)
        assert datas[1].ncon == datas[0].ncon
        touching += datas[0].ncon > 0
    assert touching > 50
