"""Scenario -> MuJoCo plant: four quadrotors, the boom ring, the diagonal tendon, obstacles.

The scene is composed with ``dm_control.mjcf`` from ``models/quadrotor/quadrotor.xml``
(shipped as :data:`mjsim.models.QUADROTOR`; one copy per UAV, name prefixes ``uav1/`` ..
``uav4/``) and compiled to a plain :class:`mujoco.MjModel`, so runners can call
``mujoco.mj_step`` directly.

Topology (UAVs 1..4 in ring order, zero-based index k = 0..3 below):

* ``uav{k+1}/`` is the attachment frame that carries the free joint; the
  airframe body ``uav{k+1}/quadrotor`` is welded to it.
* Boom k (body ``uav{k+1}/boom``) joins ring edge ``EDGES[k] = (k, k+1 mod 4)``.
  It hangs from UAV k's hardpoint by a ball joint (``uav{k+1}/ball``) and its
  far end (site ``uav{k+1}/boom_tip``) is held on UAV k+1's hardpoint by the
  equality ``connect`` named ``loop{k}``.
* The spatial tendon ``diagonal24`` joins the hardpoints of UAVs 2 and 4: the
  compliant diagonal of the paper's Fig. 1.

After compiling, :func:`compile_scene` reads the vehicle parameters back from
the model and raises :class:`ModelMismatchError` if they differ from the
:class:`~controllers.vehicle.QuadrotorParams` the controllers assume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np
from dm_control import mjcf

from controllers.geometry import EDGES
from controllers.vehicle import GRAVITY, QuadrotorParams
from mjsim.disturbance import motor_lag
from mjsim.models import QUADROTOR, model_file
from mjsim.scenario import PolygonObstacle, Scenario

N_UAVS = 4
ROTORS_PER_UAV = 4

BOOM_RADIUS = 0.015
"""Outer radius of a boom tube [m] (30 mm carbon tube)."""

PAYLOAD_MASS_FLOOR = 0.02
"""Smallest total ring mass that is simulated [kg] (5 g per boom); 0 maps to this.

MuJoCo regularizes each constraint row in proportion to its diagonal of
J M^-1 J^T. A boom's rows carry 3 / m_boom from its swing about the ball joint,
so for very light booms the regularization swamps the part of the row that
holds the vehicles d apart and the ring stretches: in the semi-flexible shear
test (README) the worst edge error is 3.5e-6 m at this floor, 1.2e-5 m at
5 g total and 6.5e-5 m at 1 g, growing as 1 / m.
"""

BALL_DAMPING = 2e-3
"""Viscous damping of each boom's ball joint [N m s/rad]. Bleeds off the
otherwise undamped spin of a boom about its own axis."""

BALL_ARMATURE = 1e-5
"""Armature of each boom's ball joint [kg m^2]. Bounds the effective inertia of
a boom's spin about its own axis (m r^2 = 1.1e-6 kg m^2 at the mass floor)."""

CONNECT_SOLREF = (0.003, 1.0)
"""solref (time constant [s], damping ratio) of the loop-closure ``connect``s.
MuJoCo's default (0.02 s, with the default solimp) gives 1.8e-4 m of hover
loop-closure error at 1 kg; this gives < 1e-6 m. 3 physics steps at dt = 1 ms;
MuJoCo's refsafe raises it to 2 dt for larger dt."""

CONNECT_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
"""solimp of the loop-closure ``connect``s: impedance 0.99..0.999 (hard)."""

DIAGONAL = (1, 3)
"""Zero-based UAV indices joined by the compliant diagonal (UAVs 2 and 4)."""

DIAGONAL_STIFFNESS = 2.0
"""Spring rate of the 2-4 diagonal [N/m]."""

DIAGONAL_DAMPING = 1.0
"""Damping of the 2-4 diagonal [N s/m]."""

DIAGONAL_STOP_MARGIN = 0.05
"""Slack of the diagonal's end stops beyond the delta bounds [m]."""

AIRFRAME_CONTYPE, AIRFRAME_CONAFFINITY = 1, 0
"""Vehicle and boom collision geoms: they touch the environment, never each other."""

ENVIRONMENT_CONTYPE, ENVIRONMENT_CONAFFINITY = 0, 1
"""Floor and obstacle geoms: collide with every airframe geom."""

MARKER_GROUP = 2
"""Geom group of visual-only markers (target, standoff circle)."""

_STANDOFF_SEGMENTS = 48
TOP_CAMERA_ASPECT = 4.0 / 3.0
"""Width / height of the frame the ``top`` camera is sized for (e.g. 640 x 480)."""
_SCENE_PADDING = 1.0  # [m] around start, obstacles and target


class ModelMismatchError(RuntimeError):
    """The compiled plant disagrees with the parameters the controllers assume."""


@dataclass(frozen=True)
class SceneIds:
    """Every name of the assembled scene resolved to MuJoCo ids, once.

    Index k runs over UAVs 1..4 in ring order; boom k joins ``edges[k]``.

    Attributes:
        actuators: Rotor actuator ids, shape (4, 4) [uav, rotor].
        vehicle_bodies: Airframe body ids (carry mass, sites), shape (4,).
        freejoints: Free joint ids, shape (4,).
        qpos_adr: First qpos index of each free joint (pos xyz, quat wxyz), (4,).
        qvel_adr: First qvel index of each free joint (lin. vel. world,
            ang. vel. body), shape (4,).
        hardpoint_sites: Payload hardpoint site ids, shape (4,).
        rotor_sites: Rotor site ids, shape (4, 4).
        imu_sites: IMU site ids, shape (4,).
        vehicle_geoms: Collision geom ids of each airframe, shape (4, G).
        boom_bodies: Boom body ids, shape (4,).
        boom_geoms: Boom capsule geom ids, shape (4,).
        boom_joints: Ball joint ids, shape (4,).
        boom_tip_sites: Far-end site of each boom, shape (4,).
        edges: Ring edges (i, j), zero-based, shape (4, 2); boom k hangs from
            UAV edges[k, 0] and is closed on UAV edges[k, 1].
        connects: Loop-closure equality ids, shape (4,).
        diagonal_tendon: Tendon id of the 2-4 diagonal.
        obstacle_geoms: Obstacle geom ids, shape (M,): the disc cylinders, then
            the box and polygon obstacles (box geoms / convex prism meshes),
            in the order of ``scenario.obstacles + scenario.polygon_obstacles``.
        floor_geom: Floor plane geom id.
    """

    actuators: np.ndarray
    vehicle_bodies: np.ndarray
    freejoints: np.ndarray
    qpos_adr: np.ndarray
    qvel_adr: np.ndarray
    hardpoint_sites: np.ndarray
    rotor_sites: np.ndarray
    imu_sites: np.ndarray
    vehicle_geoms: np.ndarray
    boom_bodies: np.ndarray
    boom_geoms: np.ndarray
    boom_joints: np.ndarray
    boom_tip_sites: np.ndarray
    edges: np.ndarray
    connects: np.ndarray
    diagonal_tendon: int
    obstacle_geoms: np.ndarray
    floor_geom: int

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> SceneIds:
        """Resolve the names :func:`build_scene` gives; raise ``KeyError`` listing
        the valid names of that kind if one is missing."""

        def one(kind: mujoco.mjtObj, name: str) -> int:
            index = mujoco.mj_name2id(model, kind, name)
            if index < 0:
                raise KeyError(f"no {kind.name[6:].lower()} named {name!r}; valid names: "
                               f"{_names(model, kind)}")
            return int(index)

        body, site, geom, joint = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE,
                                   mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_JOINT)
        uavs = [uav_prefix(k) for k in range(N_UAVS)]
        vehicle_bodies = np.array([one(body, f"{u}quadrotor") for u in uavs])
        freejoints = np.array([one(joint, u) for u in uavs])
        collision = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
        vehicle_geoms = np.array([np.flatnonzero((model.geom_bodyid == b) & collision)
                                  for b in vehicle_bodies])
        n_obstacles = sum(1 for g in range(model.ngeom)
                          if (model.geom(g).name or "").startswith("obstacle"))
        return cls(
            actuators=np.array([[one(mujoco.mjtObj.mjOBJ_ACTUATOR, f"{u}thrust{r}")
                                 for r in range(ROTORS_PER_UAV)] for u in uavs]),
            vehicle_bodies=vehicle_bodies,
            freejoints=freejoints,
            qpos_adr=model.jnt_qposadr[freejoints].copy(),
            qvel_adr=model.jnt_dofadr[freejoints].copy(),
            hardpoint_sites=np.array([one(site, f"{u}hardpoint") for u in uavs]),
            rotor_sites=np.array([[one(site, f"{u}rotor{r}") for r in range(ROTORS_PER_UAV)]
                                  for u in uavs]),
            imu_sites=np.array([one(site, f"{u}imu") for u in uavs]),
            vehicle_geoms=vehicle_geoms,
            boom_bodies=np.array([one(body, f"{u}boom") for u in uavs]),
            boom_geoms=np.array([one(geom, f"{u}boom") for u in uavs]),
            boom_joints=np.array([one(joint, f"{u}ball") for u in uavs]),
            boom_tip_sites=np.array([one(site, f"{u}boom_tip") for u in uavs]),
            edges=EDGES.copy(),
            connects=np.array([one(mujoco.mjtObj.mjOBJ_EQUALITY, f"loop{k}")
                               for k in range(N_UAVS)]),
            diagonal_tendon=one(mujoco.mjtObj.mjOBJ_TENDON, "diagonal24"),
            obstacle_geoms=np.array([one(geom, f"obstacle{m}") for m in range(n_obstacles)],
                                    dtype=int),
            floor_geom=one(geom, "floor"),
        )


def uav_prefix(k: int) -> str:
    """Name prefix of zero-based UAV k, e.g. ``'uav1/'``."""
    return f"uav{k + 1}/"


def effective_payload_mass(mass: float) -> float:
    """Total boom-ring mass that is simulated for a requested ``mass`` [kg]:
    ``max(mass, PAYLOAD_MASS_FLOOR)``."""
    if mass < 0 or not math.isfinite(mass):
        raise ValueError(f"payload_mass: must be finite and >= 0 (got {mass!r})")
    return max(float(mass), PAYLOAD_MASS_FLOOR)


def diagonal_range(scenario: Scenario) -> tuple[float, float]:
    """End stops of the 2-4 diagonal [m].

    A rhombus of side d has d13^2 + d24^2 = 4 d^2, so delta_min <= d13 <=
    delta_max maps to d24 in [sqrt(4d^2 - delta_max^2), sqrt(4d^2 - delta_min^2)];
    widened by ``DIAGONAL_STOP_MARGIN`` on each side.
    """
    d, g = scenario.edge_length, scenario.guidance
    low = math.sqrt(4 * d * d - g.delta_max**2) - DIAGONAL_STOP_MARGIN
    high = math.sqrt(4 * d * d - g.delta_min**2) + DIAGONAL_STOP_MARGIN
    return max(low, 0.0), min(high, 2 * d)


# ---------------------------------------------------------------- building


def build_scene(scenario: Scenario, payload_mass: float | None = None, *,
                visual: bool = True) -> mjcf.RootElement:
    """Compose the full scene as MJCF.

    Args:
        scenario: Validated scenario (formation, obstacles, target, timestep).
        payload_mass: Total ring mass [kg], overriding ``scenario.payload.mass``;
            values below ``PAYLOAD_MASS_FLOOR`` (incl. 0) use the floor.
        visual: False leaves out the vehicles' ``visual``-class geoms and the
            target and standoff markers (all with contype = conaffinity = 0):
            :func:`compile_scene`'s simulation scene, built without them
            instead of deleting them from the compiled spec one by one
            (0.1 s a scene).

    Returns:
        The root element; compile with :func:`compile_scene` or export with
        :func:`export_scene`.
    """
    mass = effective_payload_mass(scenario.payload.mass if payload_mass is None else payload_mass)
    root = mjcf.RootElement(model=f"{scenario.name}_formation")
    _set_options(root, scenario)
    _add_environment(root, scenario, markers=visual)

    p = scenario.formation.array
    d = scenario.edge_length
    hardpoints, tips = [], []
    for k in range(N_UAVS):
        vehicle = _vehicle_mjcf()
        vehicle.model = uav_prefix(k)[:-1]
        if scenario.disturbance.motor_time_constant > 0:
            motor_lag(vehicle, scenario.disturbance.motor_time_constant)
        # The vehicle file's own <option timestep> would win over the scene's
        # when attached (dm_control merges child options last).
        vehicle.option.timestep = scenario.sim.timestep
        vehicle.worldbody.body["quadrotor"].freejoint.remove()
        for key in list(vehicle.keyframe.key):
            key.remove()  # sized for one vehicle; the scene gets its own "hover"
        airframe = vehicle.find("body", "quadrotor")
        airframe.pos = [0.0, 0.0, 0.0]
        if not visual:
            for geom in vehicle.find_all("geom"):
                if geom.dclass is not None and geom.dclass.dclass == "visual":
                    geom.remove()
        airframe_mass = float(airframe.inertial.mass)
        for geom in vehicle.find_all("geom"):
            if geom.dclass is not None and geom.dclass.dclass in ("collision", "rotor"):
                geom.contype, geom.conaffinity = AIRFRAME_CONTYPE, AIRFRAME_CONAFFINITY
        hardpoint = vehicle.find("site", "hardpoint")
        i, j = EDGES[k]
        tips.append(_add_boom(airframe, hardpoint.pos, p[j] - p[i], d, mass / N_UAVS))
        hardpoints.append(hardpoint)

        frame = root.worldbody.attach(vehicle)
        frame.pos = [p[k, 0], p[k, 1], scenario.formation.altitude - hardpoint.pos[2]]
        frame.add("freejoint")

    for k, j in enumerate(EDGES[:, 1]):
        root.equality.add("connect", name=f"loop{k}", site1=tips[k], site2=hardpoints[j],
                          solref=list(CONNECT_SOLREF), solimp=list(CONNECT_SOLIMP))

    a, b = DIAGONAL
    diagonal = root.tendon.add(
        "spatial", name="diagonal24", stiffness=DIAGONAL_STIFFNESS, damping=DIAGONAL_DAMPING,
        springlength=[d * math.sqrt(2.0), d * math.sqrt(2.0)], limited="true",
        range=list(diagonal_range(scenario)), width=0.006, rgba=[0.3, 0.9, 0.4, 1.0])
    diagonal.add("site", site=hardpoints[a])
    diagonal.add("site", site=hardpoints[b])

    # Open loop this equilibrium is unstable (each vehicle is an inverted
    # pendulum about its pinned hardpoint, ~10 1/s); it needs attitude control.
    root.keyframe.add("key", name="hover",
                      ctrl=[hover_thrust(airframe_mass, mass)] * (N_UAVS * ROTORS_PER_UAV))
    return root


def _vehicle_mjcf() -> mjcf.RootElement:
    """A fresh, editable copy of the single-vehicle MJCF (Menagerie style)."""
    with resources.as_file(model_file(QUADROTOR)) as path:  # mjcf resolves files from a path
        return mjcf.from_path(str(path))


def hover_thrust(vehicle_mass: float, payload_mass: float) -> float:
    """Per-rotor thrust that carries one vehicle and its share of the ring [N]:
    (m_uav + m_payload / 4) g / 4."""
    return (vehicle_mass + payload_mass / N_UAVS) * GRAVITY / ROTORS_PER_UAV


def _add_boom(airframe: mjcf.Element, hardpoint: np.ndarray, direction_xy: np.ndarray,
              length: float, mass: float) -> mjcf.Element:
    """Add one boom body under ``airframe``; return its far-end site.

    The boom frame has its origin at the hardpoint and its x axis along the
    edge. Mass is spread uniformly along a thin-walled tube of radius
    ``BOOM_RADIUS``: I_axial = m r^2, I_transverse = m (r^2 / 2 + L^2 / 12).
    """
    yaw = math.atan2(direction_xy[1], direction_xy[0])
    boom = airframe.add("body", name="boom", pos=list(hardpoint),
                        quat=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    boom.add("joint", name="ball", type="ball", damping=BALL_DAMPING, armature=BALL_ARMATURE)
    r = BOOM_RADIUS
    transverse = mass * (r * r / 2 + length * length / 12)
    boom.add("inertial", pos=[length / 2, 0.0, 0.0], mass=mass,
             diaginertia=[mass * r * r, transverse, transverse])
    boom.add("geom", name="boom", type="capsule", fromto=[0, 0, 0, length, 0, 0], size=[r],
             mass=0, group=1, contype=AIRFRAME_CONTYPE, conaffinity=AIRFRAME_CONAFFINITY,
             rgba=[0.15, 0.15, 0.16, 1.0])
    return boom.add("site", name="boom_tip", pos=[length, 0.0, 0.0], size=[0.012], group=5)


def _set_options(root: mjcf.RootElement, scenario: Scenario) -> None:
    # implicitfast: joint/tendon damping is integrated implicitly at the cost of
    # one extra factorization; RK4 would cost 4 evaluations per step and does
    # not treat damping implicitly.
    root.option.timestep = scenario.sim.timestep
    root.option.integrator = "implicitfast"
    root.option.gravity = [0.0, 0.0, -GRAVITY]
    root.option.solver = "Newton"
    root.visual.headlight.ambient = [0.35, 0.35, 0.35]
    root.visual.headlight.diffuse = [0.6, 0.6, 0.6]
    root.visual.headlight.specular = [0.0, 0.0, 0.0]
    root.visual.quality.shadowsize = 4096
    getattr(root.visual, "global").offwidth = 1920
    getattr(root.visual, "global").offheight = 1080


def _scene_bounds(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(xy min, xy max) covering start, obstacles and target, padded [m]."""
    points = [scenario.formation.array]
    for o in scenario.obstacles:
        points.append(np.array(o.center)[None] + o.radius * np.array([[-1, -1], [1, 1]]))
    for polygon in scenario.polygon_obstacles:
        points.append(np.array(polygon.vertices, dtype=float))
    t, radius = np.array(scenario.target.position), scenario.target.standoff_radius
    points.append(t[None] + radius * np.array([[-1, -1], [1, 1]]))
    allp = np.concatenate(points)
    return allp.min(axis=0) - _SCENE_PADDING, allp.max(axis=0) + _SCENE_PADDING


def _add_environment(root: mjcf.RootElement, scenario: Scenario, markers: bool = True) -> None:
    low, high = _scene_bounds(scenario)
    centre, half = (low + high) / 2, (high - low) / 2

    root.asset.add("texture", type="skybox", builtin="gradient", rgb1=[0.3, 0.5, 0.7],
                   rgb2=[0, 0, 0], width=512, height=3072)
    grid = root.asset.add("texture", name="grid", type="2d", builtin="checker", mark="edge",
                          rgb1=[0.2, 0.3, 0.4], rgb2=[0.1, 0.2, 0.3], markrgb=[0.8, 0.8, 0.8],
                          width=300, height=300)
    floor_mat = root.asset.add("material", name="floor", texture=grid, texuniform="true",
                               texrepeat=[1, 1], reflectance=0.1)
    obstacle_mat = root.asset.add("material", name="obstacle", rgba=[0.75, 0.3, 0.25, 1.0])

    world = root.worldbody
    world.add("light", name="sun", pos=[centre[0], centre[1], 15.0], dir=[0, 0, -1],
              directional="true", diffuse=[0.6, 0.6, 0.6], castshadow="true")
    world.add("light", name="fill", pos=[low[0], low[1], 8.0], dir=[1, 1, -1.5],
              directional="true", diffuse=[0.25, 0.25, 0.25], castshadow="false")
    world.add("geom", name="floor", type="plane", pos=[centre[0], centre[1], 0.0],
              size=[half[0] + 5.0, half[1] + 5.0, 0.05], material=floor_mat,
              contype=ENVIRONMENT_CONTYPE, conaffinity=ENVIRONMENT_CONAFFINITY)

    collision = {"material": obstacle_mat, "contype": ENVIRONMENT_CONTYPE,
                 "conaffinity": ENVIRONMENT_CONAFFINITY}
    for m, o in enumerate(scenario.obstacles):
        world.add("geom", name=f"obstacle{m}", type="cylinder",
                  pos=[o.center[0], o.center[1], o.height / 2], size=[o.radius, o.height / 2],
                  **collision)
    for m, polygon in enumerate(scenario.polygon_obstacles, start=len(scenario.obstacles)):
        _add_polygon_obstacle(root, f"obstacle{m}", polygon, collision)

    tx, ty = scenario.target.position
    if markers:  # the target and the standoff circle: seen, never touched
        marker = {"contype": 0, "conaffinity": 0, "group": MARKER_GROUP}
        world.add("geom", name="target", type="cylinder", pos=[tx, ty, 0.01], size=[0.08, 0.01],
                  rgba=[0.1, 0.8, 0.2, 1.0], **marker)
        world.add("geom", name="target_pole", type="capsule", fromto=[tx, ty, 0, tx, ty, 2.0],
                  size=[0.02], rgba=[0.1, 0.8, 0.2, 0.6], **marker)
        radius = scenario.target.standoff_radius
        angles = np.linspace(0.0, 2 * np.pi, _STANDOFF_SEGMENTS + 1)
        ring = np.stack([tx + radius * np.cos(angles), ty + radius * np.sin(angles)], axis=1)
        for s in range(_STANDOFF_SEGMENTS):
            world.add("geom", name=f"standoff{s}", type="capsule",
                      fromto=[ring[s, 0], ring[s, 1], 0.01, ring[s + 1, 0], ring[s + 1, 1], 0.01],
                      size=[0.015], rgba=[0.1, 0.8, 0.2, 0.8], **marker)

    # Top-down orthographic view (a plan, like the paper's figures); for an
    # orthographic camera fovy is the vertical extent [m].
    extent = max(2 * half[1], 2 * half[0] / TOP_CAMERA_ASPECT)
    above = max([o.height for o in scenario.obstacles + scenario.polygon_obstacles],
                default=0.0) + 5.0
    world.add("camera", name="top", pos=[centre[0], centre[1], above],
              xyaxes=[1, 0, 0, 0, 1, 0], projection="orthographic", fovy=extent)

    # Chase view: behind the start, looking along start -> target; "trackcom"
    # on the world body follows the centre of mass of everything that moves.
    start = scenario.formation.array.mean(axis=0)
    ahead = np.array(scenario.target.position) - start
    distance = float(np.linalg.norm(ahead))
    # A target on the start centroid gives no direction: look along +x then
    # (the view direction must not be vertical, or "right" is undefined).
    ahead = ahead / distance if distance > 1e-9 else np.array([1.0, 0.0])
    look_at = np.array([start[0], start[1], scenario.formation.altitude])
    eye = look_at + np.array([-5.0 * ahead[0], -5.0 * ahead[1], 3.5])
    back = (eye - look_at) / np.linalg.norm(eye - look_at)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    world.add("camera", name="chase", mode="trackcom", pos=list(eye),
              xyaxes=list(right) + list(up), fovy=50.0)


RECTANGLE_TOLERANCE = 1e-9
"""Largest |cos| between adjacent sides, and relative difference of opposite
sides, of a 4-gon modelled as a box geom rather than a prism mesh [-]."""


def box_geometry(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(centre (2,) [m], half sizes (2,) [m], yaw [rad]) if the counter-clockwise
    polygon ``vertices`` (K, 2) [m] is a rectangle, else None.

    Half size 0 runs along the side from vertex 0 to vertex 1, whose direction
    is the yaw; a box obstacle of the schema comes back with its own
    centre, size / 2 and (modulo pi) yaw.
    """
    v = np.asarray(vertices, dtype=float)
    if v.shape != (4, 2):
        return None
    sides = np.roll(v, -1, axis=0) - v
    lengths = np.linalg.norm(sides, axis=1)
    unit = sides / lengths[:, None]
    square = all(abs(float(unit[k] @ unit[(k + 1) % 4])) <= RECTANGLE_TOLERANCE for k in range(4))
    parallel = all(abs(lengths[k] - lengths[k + 2]) <= RECTANGLE_TOLERANCE * lengths.max()
                   for k in range(2))
    if not (square and parallel):
        return None
    yaw = math.atan2(sides[0, 1], sides[0, 0])
    return v.mean(axis=0), lengths[:2] / 2, yaw


def prism_vertices(vertices: np.ndarray, height: float) -> np.ndarray:
    """Corners of the vertical prism over ``vertices`` (K, 2) [m] from z = 0 to
    ``height`` [m]: the K bottom corners, then the K top ones, (2K, 3) [m]."""
    v = np.asarray(vertices, dtype=float)
    k = v.shape[0]
    return np.concatenate([np.c_[v, np.zeros(k)], np.c_[v, np.full(k, float(height))]])


def _add_polygon_obstacle(root: mjcf.RootElement, name: str, polygon: PolygonObstacle,
                          collision: dict) -> None:
    """A rectangle as a box geom, any other convex polygon as a prism mesh.

    The mesh is given by its corners only: MuJoCo takes the convex hull of
    a mesh's vertices for collision (and for rendering when no faces are
    given), which for a convex footprint is the prism itself. Its vertices
    are relative to the footprint's vertex mean, where the geom is placed.
    """
    vertices = np.array(polygon.vertices, dtype=float)
    box = box_geometry(vertices)
    if box is not None:
        centre, half, yaw = box
        root.worldbody.add("geom", name=name, type="box",
                           pos=[centre[0], centre[1], polygon.height / 2],
                           size=[half[0], half[1], polygon.height / 2],
                           quat=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], **collision)
        return
    anchor = vertices.mean(axis=0)
    corners = prism_vertices(vertices - anchor, polygon.height)
    mesh = root.asset.add("mesh", name=f"{name}_prism", vertex=corners.ravel().tolist())
    root.worldbody.add("geom", name=name, type="mesh", mesh=mesh,
                       pos=[anchor[0], anchor[1], 0.0], **collision)


# ---------------------------------------------------------------- compiling


def compile_scene(scenario: Scenario, payload_mass: float | None = None,
                  params: QuadrotorParams | None = None, *, visual: bool = True
                  ) -> tuple[mujoco.MjModel, SceneIds]:
    """Build, compile and check the scene.

    Args:
        scenario: Validated scenario.
        payload_mass: Total ring mass [kg]; overrides ``scenario.payload.mass``.
        params: What the controllers assume (default ``QuadrotorParams()``).
        visual: Keep the geoms that only show (no collision type or affinity:
            airframe plates, motors, propellers, the target and standoff
            markers). False drops them, for simulation only: they carry no
            mass (every body's inertia is explicit) and collide with nothing,
            so the dynamics are unchanged (tests/test_model.py: the same
            trajectory bit for bit, contacts included), while MuJoCo places
            every geom at every step (138 of the scene's 170 geoms; mj_step
            ~15 % faster). Renders keep them.

    Returns:
        (model, ids): a plain ``mujoco.MjModel`` and its resolved names.

    Raises:
        ModelMismatchError: The compiled vehicles differ from ``params``.
    """
    root = build_scene(scenario, payload_mass, visual=visual)
    if visual:
        model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    else:  # any geom that only shows and that build_scene kept goes here
        spec = mujoco.MjSpec.from_string(root.to_xml_string(), assets=root.get_assets())
        for geom in list(spec.geoms):
            if geom.contype == 0 and geom.conaffinity == 0:
                spec.delete(geom)
        model = spec.compile()
    ids = SceneIds.from_model(model)
    check_model_matches(model, ids, params if params is not None else QuadrotorParams())
    return model, ids


def export_scene(scenario: Scenario, out_path: Path,
                 payload_mass: float | None = None) -> Path:
    """Write the assembled MJCF (and any assets) next to ``out_path``.

    The result opens with ``python -m mujoco.viewer --mjcf <out_path>``.
    Returns ``out_path``.
    """
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    mjcf.export_with_assets(build_scene(scenario, payload_mass), str(out_path.parent),
                            out_file_name=out_path.name)
    return out_path


# ---------------------------------------------------------------- read-back


def read_vehicle_params(model: mujoco.MjModel, ids: SceneIds) -> tuple[QuadrotorParams, ...]:
    """The four vehicles' parameters as the compiled model has them.

    mass: airframe subtree mass minus the booms hanging in it [kg];
    inertia: principal inertia of the airframe body [kg m^2]; arm_length:
    mean horizontal distance of the rotor sites from the body's centre of
    mass [m]; rotor_max_thrust: upper ctrlrange [N]; yaw_moment_coefficient
    and spin_directions: |gear[5]| and -sign(gear[5]); rotor_radius: radius
    of the ``prop`` collision discs [m]; hardpoint_offset: depth of the
    hardpoint site below the centre of mass [m].
    """
    out = []
    for k, body in enumerate(ids.vehicle_bodies):
        booms = [b for b in ids.boom_bodies if _is_descendant(model, int(b), int(body))]
        mass = model.body_subtreemass[body] - sum(model.body_subtreemass[b] for b in booms)
        com = model.body_ipos[body]
        rotors = model.site_pos[ids.rotor_sites[k], :2] - com[:2]
        gear = model.actuator_gear[ids.actuators[k]]
        prop = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{uav_prefix(k)}prop0")
        out.append(QuadrotorParams(
            mass=float(mass),
            inertia=tuple(float(x) for x in model.body_inertia[body]),
            arm_length=float(np.mean(np.linalg.norm(rotors, axis=1))),
            rotor_max_thrust=float(np.mean(model.actuator_ctrlrange[ids.actuators[k], 1])),
            yaw_moment_coefficient=float(np.mean(np.abs(gear[:, 5]))),
            spin_directions=tuple(int(-np.sign(g)) for g in gear[:, 5]),
            rotor_radius=float(model.geom_size[prop, 0]) if prop >= 0 else float("nan"),
            hardpoint_offset=float(com[2] - model.site_pos[ids.hardpoint_sites[k], 2]),
        ))
    return tuple(out)


def check_model_matches(model: mujoco.MjModel, ids: SceneIds, params: QuadrotorParams,
                        rtol: float = 1e-9) -> None:
    """Raise :class:`ModelMismatchError` naming the first parameter whose model
    value differs from ``params`` (relative tolerance ``rtol``).

    Besides every :class:`QuadrotorParams` field this checks, per rotor, the
    site positions against ``params.rotor_positions``, the thrust axis (gear
    = 0 0 1 ...), the per-rotor thrust limits and the gravity vector.
    """

    def close(a: object, b: object) -> bool:
        return bool(np.allclose(np.asarray(a, float), np.asarray(b, float),
                                rtol=rtol, atol=1e-12))

    def fail(where: str, name: str, model_value: object, config_value: object) -> None:
        raise ModelMismatchError(
            f"{where}: {name}: model value {model_value!r} != config value {config_value!r} "
            "(models/quadrotor/quadrotor.xml vs controllers/vehicle.py QuadrotorParams)")

    gravity = np.array([0.0, 0.0, -GRAVITY])
    if not close(model.opt.gravity, gravity):
        fail("scene", "gravity", model.opt.gravity.tolist(), gravity.tolist())
    for k, read in enumerate(read_vehicle_params(model, ids)):
        where = uav_prefix(k)[:-1]
        for f in fields(QuadrotorParams):
            got, want = getattr(read, f.name), getattr(params, f.name)
            if not close(got, want):
                fail(where, f.name, got, want)
        com = model.body_ipos[ids.vehicle_bodies[k]]
        sites = model.site_pos[ids.rotor_sites[k], :2] - com[:2]
        if not close(sites, params.rotor_positions):
            fail(where, "rotor_positions", np.round(sites, 6).tolist(),
                 np.round(params.rotor_positions, 6).tolist())
        gear = model.actuator_gear[ids.actuators[k]]
        if not close(gear[:, :5], np.tile([0.0, 0.0, 1.0, 0.0, 0.0], (ROTORS_PER_UAV, 1))):
            fail(where, "thrust axis (gear[0:5])", gear[:, :5].tolist(), [0, 0, 1, 0, 0])
        expected_yaw = -np.array(params.spin_directions) * params.yaw_moment_coefficient
        if not close(gear[:, 5], expected_yaw):
            fail(where, "yaw gear (-spin * yaw_moment_coefficient)", gear[:, 5].tolist(),
                 expected_yaw.tolist())
        ctrl = model.actuator_ctrlrange[ids.actuators[k]]
        limited = model.actuator_ctrllimited[ids.actuators[k]]
        expected_ctrl = np.tile([0.0, params.rotor_max_thrust], (ROTORS_PER_UAV, 1))
        if not (np.all(limited) and close(ctrl, expected_ctrl)):
            fail(where, "rotor_max_thrust (ctrlrange per rotor)", ctrl.tolist(),
                 expected_ctrl.tolist())


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return ancestor == 0


def _names(model: mujoco.MjModel, kind: mujoco.mjtObj) -> list[str]:
    count = {mujoco.mjtObj.mjOBJ_BODY: model.nbody, mujoco.mjtObj.mjOBJ_SITE: model.nsite,
             mujoco.mjtObj.mjOBJ_GEOM: model.ngeom, mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
             mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu, mujoco.mjtObj.mjOBJ_EQUALITY: model.neq,
             mujoco.mjtObj.mjOBJ_TENDON: model.ntendon}[kind]
    return [mujoco.mj_id2name(model, kind, i) or f"<{i}>" for i in range(count)]


# ---------------------------------------------------------------- run-time helpers


def hardpoint_positions(data: mujoco.MjData, ids: SceneIds) -> np.ndarray:
    """World positions of the four hardpoints, shape (4, 3) [m] (a copy)."""
    return data.site_xpos[ids.hardpoint_sites].copy()


def loop_closure_errors(model: mujoco.MjModel, data: mujoco.MjData,
                        ids: SceneIds) -> np.ndarray:
    """World distance between the two anchors of each loop-closure ``connect``:
    boom k's far-end site and UAV edges[k, 1]'s hardpoint, shape (4,) [m].

    ``model`` is accepted for symmetry with the MuJoCo API and not read.
    """
    del model
    partner = ids.hardpoint_sites[ids.edges[:, 1]]
    return np.linalg.norm(data.site_xpos[ids.boom_tip_sites] - data.site_xpos[partner], axis=1)


def count_obstacle_contacts(model: mujoco.MjModel, data: mujoco.MjData,
                            ids: SceneIds) -> int:
    """Number of active contacts between an airframe or boom geom and an obstacle."""
    del model
    if data.ncon == 0 or ids.obstacle_geoms.size == 0:
        return 0
    geoms = data.contact.geom[: data.ncon]
    moving = np.concatenate([ids.vehicle_geoms.ravel(), ids.boom_geoms])
    hit = (np.isin(geoms[:, 0], ids.obstacle_geoms) & np.isin(geoms[:, 1], moving)) | (
        np.isin(geoms[:, 1], ids.obstacle_geoms) & np.isin(geoms[:, 0], moving))
    return int(np.count_nonzero(hit))
