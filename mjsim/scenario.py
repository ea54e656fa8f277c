"""Scenario files: TOML in, one frozen, validated :class:`Scenario` out.

Every check happens here, where input enters the program. An error names the
offending key and value in one line (:class:`ScenarioError`); after loading,
the rest of the code trusts the object.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from controllers.cbf_qp import QpParams
from controllers.convex import (
    ConvexObstacle,
    PolygonError,
    convex_polygon,
    point_distances,
    ring_distances,
)
from controllers.escape import EscapeParams
from controllers.flight import COMPENSATION_MODES
from controllers.geometry import EDGES, is_convex_ring, signed_distance_to_polygon

EDGE_TOLERANCE_M = 1e-3
"""Largest accepted spread of the four typed edge lengths [m]. Within it the
positions are moved onto the nearest ring with equal edges
(:func:`project_to_ring`) and the correction is reported in
``Scenario.notes``; beyond it they are refused."""

EDGE_EXACT_M = 1e-12
"""Spread of the edge lengths [m] up to which positions are kept as given:
rounding of exact input (a computed square has ~1e-16 m)."""


class ScenarioError(ValueError):
    """A scenario or option is invalid. ``str(err)`` is a one-line message."""


# ---------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Obstacle:
    """A vertical cylinder; the paper's ball O_m in the plane.

    Attributes:
        center: (x, y) [m].
        radius: R_o [m].
        height: Cylinder height for the 3-D model [m].
    """

    center: tuple[float, float]
    radius: float
    height: float = 4.0


OBSTACLE_TYPES = ("disc", "circle", "box", "polygon")
"""``type`` of an ``[[obstacles]]`` entry; "circle" is another name for the
default "disc"."""


@dataclass(frozen=True)
class PolygonObstacle:
    """A vertical prism over a convex polygon; a box is stored as its corners.

    The QP's polygon rows use its footprint (``controllers/convex.py``); the
    MuJoCo scene models a rectangle as a box geom and any other polygon as a
    convex prism mesh (``mjsim/assembly.py``).

    Attributes:
        vertices: K >= 3 corners, counter-clockwise, (x, y) [m]; strictly
            convex (no three consecutive corners collinear).
        height: Prism height for the 3-D model [m].
    """

    vertices: tuple[tuple[float, float], ...]
    height: float = 4.0

    @property
    def convex(self) -> ConvexObstacle:
        """The footprint as a :class:`~controllers.convex.ConvexObstacle` (radius 0)."""
        return ConvexObstacle(self.vertices)


def box_vertices(center: tuple[float, float], size: tuple[float, float],
                 yaw: float) -> tuple[tuple[float, float], ...]:
    """Corners of a box of full side lengths size = (l_x, l_y) [m] about
    ``center`` [m], turned by ``yaw`` [rad]: counter-clockwise from the
    corner at (-l_x/2, -l_y/2) in the box frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    cx, cy = center
    corners = []
    for u, v in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)):
        x, y = u * size[0], v * size[1]
        corners.append((cx + c * x - s * y, cy + s * x + c * y))
    return tuple(corners)


@dataclass(frozen=True)
class Formation:
    """Initial ring of UAVs 1..4 (ring order) and flight altitude.

    A file gives either ``positions`` or a square (:func:`square_positions`):
    ``center``, ``heading`` and ``edge_length``; both are stored as positions.

    Attributes:
        positions: Initial hardpoint positions, 4 x (x, y) [m], with equal
            edges (typed ones are moved onto the nearest such ring).
        altitude: Hardpoint height above the floor [m].
    """

    positions: tuple[tuple[float, float], ...]
    altitude: float = 1.5

    @property
    def array(self) -> np.ndarray:
        """Positions as a fresh (4, 2) array [m]."""
        return np.array(self.positions, dtype=float)

    @property
    def edge_length(self) -> float:
        """d: mean of the four initial edge lengths [m] (they agree to 1e-12)."""
        p = self.array
        return float(np.mean(np.linalg.norm(p[EDGES[:, 0]] - p[EDGES[:, 1]], axis=1)))


@dataclass(frozen=True)
class Target:
    """Stationary target and standoff circle: p_T [m], R [m]."""

    position: tuple[float, float]
    standoff_radius: float


@dataclass(frozen=True)
class Guidance:
    """Parameters of the CLF-CBF QP, eq. (19). Defaults are Section IV's.

    Attributes:
        eta: Shape-barrier gain, eq. (7) [1/s per m^5 .. see README].
        delta_min, delta_max: Bounds on |p_13|, eq. (5) [m].
        beta_T, beta_c: CLF rates, eqs. (8)-(9) [1/s].
        w1, w2: Slack penalties [-].
        gamma: Obstacle-barrier gain, eq. (18).
        u_max: Velocity bound per component, eq. (2) [m/s].
        control_rate: QP rate; the input is held in between [Hz].
        edge_stabilization: k in <u_i - u_j, e_ij> = -k (|p_ij| - d) [1/s];
            0 is eq. (4) as printed.
    """

    eta: float = QpParams.eta
    delta_min: float = QpParams.delta_min
    delta_max: float = QpParams.delta_max
    beta_T: float = QpParams.beta_T
    beta_c: float = QpParams.beta_c
    w1: float = QpParams.w1
    w2: float = QpParams.w2
    gamma: float = QpParams.gamma
    u_max: float = QpParams.u_max
    control_rate: float = 100.0
    edge_stabilization: float = QpParams.edge_stabilization


GUIDANCE_INPUTS = ("reference", "measured")


@dataclass(frozen=True)
class Safety:
    """How a physics run closes the gap between Assumption 1 and a real plant.

    Used by physics runs only; ``mjsim kinematic`` solves eq. (19) as printed.
    ``mjsim fly --paper-exact`` sets margins to 0 and guidance_input to
    "measured".

    Attributes:
        obstacle_margin: Added to every obstacle radius in the payload
            barrier (18) [m]; covers the vehicle footprint (rotor tips around
            each hardpoint), the boom radius and the tracking error.
        vehicle_radius: Radius of a disc around each hardpoint that gets its
            own barrier of the form (12) [m]; 0 disables those rows.
        guidance_input: What the QP is solved on. "measured" (default): the
            MuJoCo hardpoints every control period (the literal
            realization), with the velocity integral of ``[flight]``.
            "reference": a reference formation integrated from the QP's own
            output (so p_dot = u holds exactly for it) and pulled toward the
            measured hardpoints at ``anchor_bandwidth``; the vehicles track
            it with position feedback ``tracking_gain``.
        anchor_bandwidth: Rate at which the reference is pulled toward the
            measured hardpoints [1/s]; 0 (default) starts it on them and then
            lets it evolve as the kinematic model alone. On the paper
            scenario 0.1 already puts the reference in a deadlock (README).
        tracking_gain: Position feedback toward the reference [1/s].
        barrier_linear_gain: kappa of an extra linear term in the obstacle
            barriers, bound gamma h^3 + kappa h [1/s]: gives the barrier a
            non-zero slope at h = 0, so disturbances are pushed back.
        lag_compensation: tau [s]; "measured" only: the QP is solved on the
            hardpoints predicted tau ahead, p + tau v (v their measured
            velocity), where a velocity loop with time constant tau puts
            them by the time a new command acts. For a first-order loop
            v_dot = (u - v) / tau that point moves exactly with u, which is
            Assumption 1 for the state the barriers see. The default is
            about the time constant 1 / flight.velocity_gain of the default
            velocity loop (1/12 s); 0 disables.
    """

    obstacle_margin: float = 0.10
    vehicle_radius: float = 0.08
    guidance_input: str = "measured"
    anchor_bandwidth: float = 0.0
    tracking_gain: float = 4.0
    barrier_linear_gain: float = 2.0
    lag_compensation: float = 0.08


@dataclass(frozen=True)
class Payload:
    """Total boom-ring mass [kg]; 0 means as light as MuJoCo allows."""

    mass: float = 1.0


@dataclass(frozen=True)
class Flight:
    """Cascaded PD flight controller (see controllers/flight.py).

    Attributes:
        compensation: "none" or "feedforward" (static payload weight share).
        velocity_gain: xy velocity loop gain [1/s].
        altitude_kp: [1/s^2]; altitude_kd: [1/s].
        attitude_kp: [1/s^2]; attitude_kd: [1/s] (scaled by the inertia).
        yaw_kp: [1/s^2]; yaw_kd: [1/s].
        max_tilt: Largest commanded tilt [rad].
        velocity_integral_gain: k_I of the integral action on u - v at the
            control rate [1/s]; 0 disables (controllers/velocity_integral.py).
        velocity_integral_limit: Clamp of that integral, per component [m/s].
    """

    compensation: str = "feedforward"
    velocity_gain: float = 12.0
    altitude_kp: float = 25.0
    altitude_kd: float = 10.0
    attitude_kp: float = 900.0
    attitude_kd: float = 60.0
    yaw_kp: float = 25.0
    yaw_kd: float = 10.0
    max_tilt: float = 0.6
    velocity_integral_gain: float = 2.0
    velocity_integral_limit: float = 0.5


@dataclass(frozen=True)
class Sim:
    """Run settings.

    Attributes:
        duration: Simulated time [s].
        timestep: Physics step [s]; the control period must be a whole
            multiple of it.
        deadlock_time: A formation at rest short of the standoff circle for
            longer than this is reported as deadlocked [s].
        deadlock_speed: "At rest" means every UAV's net displacement over
            ``deadlock_time`` is below ``deadlock_speed * deadlock_time`` [m/s].
    """

    duration: float = 100.0
    timestep: float = 0.001
    deadlock_time: float = 10.0
    deadlock_speed: float = 0.01


@dataclass(frozen=True)
class Disturbance:
    """What a real flight meets and Assumption 1 leaves out (physics runs only;
    :mod:`mjsim.disturbance`). Every key is off by default, and a run with all
    of them off is bit for bit a run without the table.

    Attributes:
        drag_coefficient: c, linear aerodynamic drag of each vehicle body,
            F = -c (v - w) with v its velocity and w the air's [kg/s] (N per
            m/s); 0 (default): no aerodynamics, as the plant always had.
            models/quadrotor/README.md gives the value for the shipped
            vehicle, 0.25 kg/s (Luukkonen 2011). Wind and gusts act through
            it, so they need it > 0.
        wind_velocity: Steady horizontal wind w0 = [vx, vy] [m/s].
        gust_intensity: sigma, rms of each horizontal gust component [m/s];
            a spatially uniform Ornstein-Uhlenbeck process added to the wind.
        gust_timescale: T, the gusts' correlation time [s] (autocorrelation
            exp(-|tau| / T)).
        position_noise: std of white noise on each vehicle position
            component the controllers see, per physics step [m].
        velocity_noise: std of white noise on each vehicle velocity
            component the controllers see, per physics step [m/s].
        sensing_delay: the controllers see the state this long after it
            happened [s]; a whole number of physics steps.
        motor_time_constant: first-order lag of every rotor's thrust behind
            its command, MuJoCo actuator dynamics ``filterexact`` [s].
        seed: one seed for the gusts and both noises (independent streams).
    """

    drag_coefficient: float = 0.0
    wind_velocity: tuple[float, float] = (0.0, 0.0)
    gust_intensity: float = 0.0
    gust_timescale: float = 2.0
    position_noise: float = 0.0
    velocity_noise: float = 0.0
    sensing_delay: float = 0.0
    motor_time_constant: float = 0.0
    seed: float = 0.0

    @property
    def air(self) -> bool:
        """Drag on the vehicles (with still, steady or gusty air)."""
        return self.drag_coefficient > 0

    @property
    def sensing(self) -> bool:
        """The controllers see something other than the true state."""
        return self.position_noise > 0 or self.velocity_noise > 0 or self.sensing_delay > 0

    @property
    def active(self) -> bool:
        return self.air or self.sensing or self.motor_time_constant > 0


ESCAPE_MODES = ("route", "off")


@dataclass(frozen=True)
class Escape:
    """The escape layer above the QP (:mod:`controllers.escape`, Section V).

    Attributes:
        mode: "route": detect the QP's equilibria from its KKT conditions and
            follow a global centroid route out of them; "off": the plain QP
            (the equilibria are still detected and reported). ``mjsim ...
            --paper-exact`` runs without it either way.
        stall_window: W [s] over which progress toward the target is measured.
        stall_speed: progress below this over W, with the CLF row held and a
            barrier row active, is an equilibrium [m/s].
        lookahead: how far ahead along the route the CLF target is put [m].
        resolution: cell side of the route grid [m].
        detour_weight: how much longer a wide detour may be than a squeeze
            through a gap narrower than the square (factor 1 + w).
        max_replans: detections after which the layer gives up (a whole number).
        max_backout: longest stretch of the flown path a route may retrace
            to get off the wall of a gap the formation is held in; 0 never
            backs out [m].
    """

    mode: str = "route"
    stall_window: float = EscapeParams.stall_window
    stall_speed: float = EscapeParams.stall_speed
    lookahead: float = EscapeParams.lookahead
    resolution: float = EscapeParams.resolution
    detour_weight: float = EscapeParams.detour_weight
    max_replans: float = EscapeParams.max_replans
    max_backout: float = EscapeParams.max_backout


@dataclass(frozen=True)
class Scenario:
    """One validated scenario; see the README's schema table."""

    name: str
    formation: Formation
    target: Target
    obstacles: tuple[Obstacle, ...]
    guidance: Guidance = field(default_factory=Guidance)
    safety: Safety = field(default_factory=Safety)
    payload: Payload = field(default_factory=Payload)
    flight: Flight = field(default_factory=Flight)
    sim: Sim = field(default_factory=Sim)
    escape: Escape = field(default_factory=Escape)
    disturbance: Disturbance = field(default_factory=Disturbance)
    source: str = "<memory>"
    polygon_obstacles: tuple[PolygonObstacle, ...] = ()
    """Box and polygon obstacles (``type = "box"`` or ``"polygon"``); discs
    stay in ``obstacles``."""
    notes: tuple[str, ...] = field(default=(), compare=False)
    """One-line notes of corrections made while loading (e.g. typed positions
    moved onto the exact ring), for the CLI to print; not part of equality."""

    @property
    def edge_length(self) -> float:
        """d [m]."""
        return self.formation.edge_length

    @property
    def control_substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(1.0 / (self.guidance.control_rate * self.sim.timestep)))

    @property
    def obstacle_centers(self) -> np.ndarray:
        """(M, 2) [m]."""
        return np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 2)

    @property
    def obstacle_radii(self) -> np.ndarray:
        """(M,) [m]."""
        return np.array([o.radius for o in self.obstacles], dtype=float)

    def with_overrides(self, **changes: Any) -> Scenario:
        """A re-validated copy with ``section.key`` overrides, e.g.
        ``{"payload.mass": 2.0}``.

        The copy goes through the same parser as a file (via its TOML form),
        so an override is checked exactly like the key it replaces.
        """
        raw = tomllib.loads(scenario_to_toml(self))
        for dotted, value in changes.items():
            section, _, key = dotted.partition(".")
            table = raw.setdefault(section, {}) if key else raw
            if not isinstance(table, dict):
                raise ScenarioError(f"{dotted}: cannot override inside {section!r}")
            table[key or section] = _as_toml_value(value)
        parsed = parse_scenario(raw, source=self.source)
        # Notes on the formation as loaded go stale once it is overridden.
        kept = () if any(k.partition(".")[0] == "formation" for k in changes) else self.notes
        return replace(parsed, notes=kept + parsed.notes)


def _as_toml_value(value: Any) -> Any:
    """Tuples (as the dataclasses hold them) become lists, as TOML gives them."""
    if isinstance(value, (tuple, list)):
        return [_as_toml_value(v) for v in value]
    return value


# ---------------------------------------------------------------- writing


def scenario_to_toml(s: Scenario) -> str:
    """The fully resolved scenario as TOML; :func:`parse_scenario` reads it back
    to an equal object (run directories keep one, so a run can be re-rendered)."""

    def value(v: Any) -> str:
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v))

    lines = [f"name = {value(s.name)}", "", "[formation]",
             f"positions = {value(s.formation.positions)}",
             f"altitude = {value(s.formation.altitude)}", "", "[target]",
             f"position = {value(s.target.position)}",
             f"standoff_radius = {value(s.target.standoff_radius)}"]
    for obstacle in s.obstacles:
        lines += ["", "[[obstacles]]", f"center = {value(obstacle.center)}",
                  f"radius = {value(obstacle.radius)}", f"height = {value(obstacle.height)}"]
    for polygon in s.polygon_obstacles:  # after the discs, boxes as their corners
        lines += ["", "[[obstacles]]", 'type = "polygon"', f"vertices = {value(polygon.vertices)}",
                  f"height = {value(polygon.height)}"]
    for section in ("guidance", "safety", "payload", "flight", "sim", "escape", "disturbance"):
        table = getattr(s, section)
        lines += ["", f"[{section}]"]
        lines += [f"{f} = {value(getattr(table, f))}" for f in table.__dataclass_fields__]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- parsing


def default_scenario_path() -> Path:
    """The shipped paper scenario (Section IV)."""
    return Path(str(resources.files("mjsim.scenarios").joinpath("paper.toml")))


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read and validate a scenario file (the paper's when ``path`` is None)."""
    path = Path(path) if path is not None else default_scenario_path()
    if not path.is_file():
        raise ScenarioError(f"scenario: file not found: '{path}'")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario: '{path}' is not valid TOML ({err})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"scenario: '{path}' is not a UTF-8 text file") from None
    return parse_scenario(raw, source=str(path))


def parse_scenario(raw: dict[str, Any], source: str = "<memory>") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML mapping."""
    top = _Table(raw, "")
    name = top.string("name", default=Path(source).stem if source != "<memory>" else "scenario")

    formation = top.table("formation", required=True)
    positions, notes = _formation_positions(formation)
    form = Formation(positions=positions, altitude=formation.number("altitude", Formation.altitude))
    formation.finish()

    target = top.table("target", required=True)
    tgt = Target(
        position=target.point("position"),
        standoff_radius=target.number("standoff_radius"),
    )
    target.finish()

    obstacles, polygons, disc_keys, polygon_keys = [], [], [], []
    for index, entry in enumerate(top.array_of_tables("obstacles")):
        obstacle = _obstacle(entry)
        entry.finish()
        if isinstance(obstacle, Obstacle):
            obstacles.append(obstacle)
            disc_keys.append(entry.prefix)
        else:
            polygons.append(obstacle)
            polygon_keys.append(entry.prefix)

    sections = {}
    for key, cls in (("guidance", Guidance), ("safety", Safety), ("payload", Payload),
                     ("flight", Flight), ("sim", Sim), ("escape", Escape),
                     ("disturbance", Disturbance)):
        table = top.table(key)
        sections[key] = table.dataclass(cls)
        table.finish()
    top.finish()

    scenario = Scenario(name=name, formation=form, target=tgt, obstacles=tuple(obstacles),
                        polygon_obstacles=tuple(polygons), source=source, notes=notes,
                        **sections)
    validate(scenario, obstacle_keys=tuple(disc_keys + polygon_keys))
    return scenario


def _obstacle(entry: _Table) -> Obstacle | PolygonObstacle:
    """One ``[[obstacles]]`` table: a disc (default), a box or a polygon."""
    kind = entry.string("type", "disc")
    _check(kind in OBSTACLE_TYPES, entry.key("type"),
           f"must be one of {', '.join(OBSTACLE_TYPES)}", kind)
    if kind in ("disc", "circle"):
        return Obstacle(center=entry.point("center"), radius=entry.number("radius"),
                        height=entry.number("height", Obstacle.height))
    if kind == "box":
        center = entry.point("center")
        size = entry.point("size")
        for axis, length in zip("xy", size):
            _check(length > 0, entry.key("size"), f"l_{axis} must be positive", list(size))
        vertices = box_vertices(center, size, entry.number("yaw", 0.0))
    else:
        vertices = entry.vertices("vertices")
        try:
            vertices = convex_polygon(vertices).vertices
        except PolygonError as err:
            raise ScenarioError(f"{entry.key('vertices')}: {err} (got "
                                f"{[list(v) for v in vertices]})") from None
    return PolygonObstacle(vertices=vertices, height=entry.number("height", PolygonObstacle.height))


def _check_obstacle(key: str, obstacle: Obstacle | PolygonObstacle, ring: np.ndarray,
                    target: tuple[float, float]) -> None:
    """Size, height, start clear of it, target outside it."""
    _check(obstacle.height > 0, f"{key}.height", "must be positive", obstacle.height)
    if isinstance(obstacle, Obstacle):
        _check(obstacle.radius > 0, f"{key}.radius", "must be positive", obstacle.radius)
        clearance = signed_distance_to_polygon(ring, np.array(obstacle.center)) - obstacle.radius
        where, value = f"center {list(obstacle.center)}, radius {obstacle.radius}", obstacle.center
        gap = math.dist(obstacle.center, target) - obstacle.radius
    else:
        convex = obstacle.convex
        clearance = float(ring_distances(ring[None], convex)[0])
        where = f"vertices {[list(v) for v in obstacle.vertices]}"
        value = obstacle.vertices
        gap = float(point_distances(np.array(target), convex))
    _check(clearance > 0, key, f"start not in the safe set: the payload polygon is "
           f"{clearance:.6g} m from the obstacle ({where})", value)
    _check(gap > 0, key, f"target.position {list(target)} lies inside this obstacle", value)


SQUARE_KEYS = ("center", "heading", "edge_length")
"""The square form of ``[formation]``, the alternative to ``positions``."""


def square_positions(center: tuple[float, float], heading: float,
                     edge_length: float) -> tuple[tuple[float, float], ...]:
    """UAVs 1..4 on a square of side ``edge_length`` [m] about ``center`` [m].

    With forward f = (cos heading, sin heading) and left l = f turned by
    +90 deg, UAV 1 is rear-left, 2 rear-right, 3 front-right, 4 front-left:
    p = center + d/2 (-f + l, -f - l, f - l, f + l), counter-clockwise, the
    1-3 diagonal from rear-left to front-right. Heading 0 [rad] faces +x and
    gives the paper's order: center (2, 4) and d = 2 are Section IV's
    (1, 5), (1, 3), (3, 3), (3, 5).
    """
    half = edge_length / 2
    fx, fy = math.cos(heading) * half, math.sin(heading) * half
    lx, ly = -fy, fx
    cx, cy = center
    return ((cx - fx + lx, cy - fy + ly), (cx - fx - lx, cy - fy - ly),
            (cx + fx - lx, cy + fy - ly), (cx + fx + lx, cy + fy + ly))


def _formation_positions(table: _Table) -> tuple[tuple[tuple[float, float], ...], tuple[str, ...]]:
    """Positions from ``[formation]`` (either form), moved onto the exact ring,
    and the notes of any correction."""
    square = [k for k in SQUARE_KEYS if k in table.raw]
    if "positions" in table.raw and square:
        raise ScenarioError(f"formation: give either positions or the square "
                            f"({', '.join(SQUARE_KEYS)}), not both "
                            f"(got positions and {', '.join(square)})")
    if not square:
        if "positions" not in table.raw:
            raise ScenarioError("formation.positions: missing required key (or give the "
                                "square: formation.center, formation.edge_length, "
                                "formation.heading)")
        typed = table.points("positions", count=4)
        return _exact_ring(typed, "formation.positions")
    center = table.point("center")
    edge_length = table.number("edge_length")
    heading = table.number("heading", 0.0)
    _check(edge_length > 0, "formation.edge_length", "must be positive", edge_length)
    return square_positions(center, heading, edge_length), ()


def project_to_ring(p: np.ndarray, iterations: int = 20) -> tuple[np.ndarray, float]:
    """The ring with four equal edges nearest to p (4, 2) in least squares [m].

    Minimises sum_k |q_k - p_k|^2 over q and d subject to |q_i - q_j| = d
    on the ring edges: each step solves that problem with the constraints
    linearised at the current q (a 5 x 5 KKT system in the multipliers,
    whose sum is 0 because d is free); at its fixed point q - p lies in the
    span of the constraint gradients, the first-order condition of the
    nearest ring. Converges in 2-3 steps for spreads up to EDGE_TOLERANCE_M.

    Returns:
        (q, d): q (4, 2) [m] and the common edge length [m].
    """
    p = np.asarray(p, dtype=float)
    q = p.copy()
    d = float(np.mean(np.linalg.norm(p[EDGES[:, 0]] - p[EDGES[:, 1]], axis=1)))
    for _ in range(iterations):
        diff = q[EDGES[:, 0]] - q[EDGES[:, 1]]
        lengths = np.linalg.norm(diff, axis=1)
        unit = diff / lengths[:, None]
        jac = np.zeros((4, 8))  # d|q_i - q_j| / dq
        for row, (i, j) in enumerate(EDGES):
            jac[row, 2 * i:2 * i + 2] = unit[row]
            jac[row, 2 * j:2 * j + 2] = -unit[row]
        # q_new = p + J^T lam, d_new = d + delta with
        # J (q_new - q) - delta = -(lengths - d) and sum(lam) = 0.
        rhs = jac @ (q - p).ravel() - (lengths - d)
        kkt = np.zeros((5, 5))
        kkt[:4, :4] = jac @ jac.T
        kkt[:4, 4] = -1.0
        kkt[4, :4] = 1.0
        sol = np.linalg.solve(kkt, np.append(rhs, 0.0))
        q_new = p + (jac.T @ sol[:4]).reshape(4, 2)
        d += float(sol[4])
        step = float(np.abs(q_new - q).max())
        q = q_new
        if step <= 1e-15 * max(1.0, float(np.abs(p).max())):
            break
    return q, d


def _exact_ring(typed: tuple[tuple[float, float], ...], key: str
                ) -> tuple[tuple[tuple[float, float], ...], tuple[str, ...]]:
    """Typed positions, checked, and moved onto the exact ring when their edges
    differ by more than EDGE_EXACT_M (up to EDGE_TOLERANCE_M)."""
    p = np.array(typed, dtype=float)
    edges = np.linalg.norm(p[EDGES[:, 0]] - p[EDGES[:, 1]], axis=1)
    _check(float(edges.min()) > 0, key, "UAV positions must be distinct", typed)
    _check(is_convex_ring(p), key,
           "must be a convex ring in ring order (edges 1-2, 2-3, 3-4, 4-1 without crossing)",
           typed)
    spread = float(edges.max() - edges.min())
    _check(spread <= EDGE_TOLERANCE_M, key,
           f"edge lengths must agree within {EDGE_TOLERANCE_M:g} m, "
           f"they are {np.round(edges, 9).tolist()}", typed)
    if spread <= EDGE_EXACT_M:
        return typed, ()
    q, d = project_to_ring(p)
    moved = float(np.linalg.norm(q - p, axis=1).max())
    note = (f"{key}: edge lengths differed by {spread:.3g} m; moved onto the nearest ring "
            f"with equal edges d = {d:.9g} m (largest correction {moved:.3g} m)")
    return tuple((float(x), float(y)) for x, y in q), (note,)


class _Table:
    """Strict reader for one TOML table: typed getters, unknown keys rejected."""

    def __init__(self, raw: Any, prefix: str) -> None:
        if not isinstance(raw, dict):
            raise ScenarioError(f"{prefix or 'scenario'}: expected a table, got {raw!r}")
        self.raw = raw
        self.prefix = prefix
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def _get(self, name: str, default: Any, required: bool) -> Any:
        self.used.add(name)
        if name not in self.raw:
            if required or default is _REQUIRED:
                raise ScenarioError(f"{self.key(name)}: missing required key")
            return default
        return self.raw[name]

    def number(self, name: str, default: Any = None) -> float:
        value = self._get(name, default, required=default is None)
        return _as_number(value, self.key(name))

    def string(self, name: str, default: str | None = None) -> str:
        value = self._get(name, default, required=default is None)
        if not isinstance(value, str):
            raise ScenarioError(f"{self.key(name)}: expected a string, got {value!r}")
        return value

    def point(self, name: str) -> tuple[float, float]:
        value = self._get(name, None, required=True)
        return _as_point(value, self.key(name))

    def points(self, name: str, count: int) -> tuple[tuple[float, float], ...]:
        value = self._get(name, None, required=True)
        if not isinstance(value, list) or len(value) != count:
            raise ScenarioError(f"{self.key(name)}: expected {count} [x, y] points, got {value!r}")
        return tuple(_as_point(p, f"{self.key(name)}[{i}]") for i, p in enumerate(value))

    def vertices(self, name: str) -> list[tuple[float, float]]:
        """A list of at least 3 [x, y] points (convexity is checked by the caller)."""
        value = self._get(name, None, required=True)
        if not isinstance(value, list) or len(value) < 3:
            raise ScenarioError(f"{self.key(name)}: expected a list of >= 3 [x, y] vertices, "
                                f"got {value!r}")
        return [_as_point(p, f"{self.key(name)}[{i}]") for i, p in enumerate(value)]

    def table(self, name: str, required: bool = False) -> _Table:
        value = self._get(name, {}, required=required)
        return _Table(value, self.key(name))

    def array_of_tables(self, name: str) -> list[_Table]:
        value = self._get(name, [], required=False)
        if not isinstance(value, list):
            raise ScenarioError(f"{self.key(name)}: expected an array of tables, got {value!r}")
        return [_Table(v, f"{self.key(name)}[{i}]") for i, v in enumerate(value)]

    def dataclass(self, cls: type) -> Any:
        kwargs = {}
        for f in cls.__dataclass_fields__.values():
            if f.name not in self.raw:
                continue
            if f.type in ("str", str):
                kwargs[f.name] = self.string(f.name, getattr(cls, f.name))
            elif f.type == "tuple[float, float]":
                kwargs[f.name] = self.point(f.name)
            else:
                kwargs[f.name] = self.number(f.name, getattr(cls, f.name))
        return cls(**kwargs)

    def finish(self) -> None:
        unknown = sorted(set(self.raw) - self.used)
        if unknown:
            raise ScenarioError(f"{self.key(unknown[0])}: unknown key (got {self.raw[unknown[0]]!r})")


_REQUIRED = object()


def _as_number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{key}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(f"{key}: must be finite, got {value!r}")
    return value


def _as_point(value: Any, key: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise ScenarioError(f"{key}: expected an [x, y] pair, got {value!r}")
    return (_as_number(value[0], f"{key}[0]"), _as_number(value[1], f"{key}[1]"))


# ---------------------------------------------------------------- validation


def _check(condition: bool, key: str, message: str, value: Any) -> None:
    if not condition:
        raise ScenarioError(f"{key}: {message} (got {value!r})")


def validate(s: Scenario, obstacle_keys: tuple[str, ...] | None = None) -> None:
    """Raise :class:`ScenarioError` for the first inconsistency found.

    Args:
        obstacle_keys: The key of each of ``s.obstacles + s.polygon_obstacles``
            in the file (a file may mix the types); default: that order,
            as :func:`scenario_to_toml` writes them.
    """
    _check(bool(s.name.strip()), "name", "must not be empty", s.name)
    for index, point in enumerate(s.formation.positions + (s.target.position,)):
        for value in point:
            _check(math.isfinite(value), "formation.positions" if index < 4 else "target.position",
                   "must be finite", point)
    p = s.formation.array
    _check(s.formation.altitude > 0, "formation.altitude", "must be positive", s.formation.altitude)
    edges = np.linalg.norm(p[EDGES[:, 0]] - p[EDGES[:, 1]], axis=1)
    _check(float(edges.min()) > 0, "formation.positions", "UAV positions must be distinct",
           s.formation.positions)
    _check(is_convex_ring(p), "formation.positions",
           "must be a convex ring in ring order (edges 1-2, 2-3, 3-4, 4-1 without crossing)",
           s.formation.positions)
    _check(float(edges.max() - edges.min()) <= EDGE_EXACT_M, "formation.positions",
           f"edge lengths must agree within {EDGE_EXACT_M:g} m, "
           f"they are {np.round(edges, 15).tolist()}", s.formation.positions)
    d = s.edge_length

    g = s.guidance
    for name in ("eta", "beta_T", "beta_c", "w1", "w2", "gamma", "u_max", "control_rate"):
        _check(getattr(g, name) > 0, f"guidance.{name}", "must be positive", getattr(g, name))
    _check(g.edge_stabilization >= 0, "guidance.edge_stabilization", "must be >= 0",
           g.edge_stabilization)
    _check(g.delta_min > 0, "guidance.delta_min", "must be positive", g.delta_min)
    _check(g.delta_min < g.delta_max, "guidance.delta_min",
           f"must be < guidance.delta_max = {g.delta_max!r}", g.delta_min)
    _check(g.delta_max < 2 * d, "guidance.delta_max", f"must be < 2 d = {2 * d!r} m", g.delta_max)
    diag13 = float(np.linalg.norm(p[0] - p[2]))
    _check(g.delta_min < diag13 < g.delta_max, "formation.positions",
           f"start not in the safe set: |p_13| = {diag13:.6g} m is outside "
           f"(guidance.delta_min, guidance.delta_max) = ({g.delta_min!r}, {g.delta_max!r})",
           s.formation.positions)

    _check(s.target.standoff_radius > 0, "target.standoff_radius", "must be positive",
           s.target.standoff_radius)
    every = s.obstacles + s.polygon_obstacles
    keys = obstacle_keys or tuple(f"obstacles[{i}]" for i in range(len(every)))
    for key, obstacle in zip(keys, every):
        if isinstance(obstacle, PolygonObstacle):
            try:
                ConvexObstacle(obstacle.vertices)
            except PolygonError as err:
                raise ScenarioError(f"{key}.vertices: {err}") from None
        _check_obstacle(key, obstacle, p, s.target.position)

    sf = s.safety
    _check(sf.obstacle_margin >= 0, "safety.obstacle_margin", "must be >= 0", sf.obstacle_margin)
    _check(sf.vehicle_radius >= 0, "safety.vehicle_radius", "must be >= 0", sf.vehicle_radius)
    _check(sf.guidance_input in GUIDANCE_INPUTS, "safety.guidance_input",
           f"must be one of {', '.join(GUIDANCE_INPUTS)}", sf.guidance_input)
    _check(sf.anchor_bandwidth >= 0, "safety.anchor_bandwidth", "must be >= 0",
           sf.anchor_bandwidth)
    _check(sf.tracking_gain >= 0, "safety.tracking_gain", "must be >= 0", sf.tracking_gain)
    _check(sf.barrier_linear_gain >= 0, "safety.barrier_linear_gain", "must be >= 0",
           sf.barrier_linear_gain)
    _check(sf.lag_compensation >= 0, "safety.lag_compensation", "must be >= 0",
           sf.lag_compensation)
    _check(s.payload.mass >= 0, "payload.mass", "must be >= 0", s.payload.mass)

    f = s.flight
    _check(f.compensation in COMPENSATION_MODES, "flight.compensation",
           f"must be one of {', '.join(COMPENSATION_MODES)}", f.compensation)
    for name in ("velocity_gain", "altitude_kp", "altitude_kd", "attitude_kp", "attitude_kd",
                 "yaw_kp", "yaw_kd", "max_tilt"):
        _check(getattr(f, name) > 0, f"flight.{name}", "must be positive", getattr(f, name))
    _check(f.max_tilt < math.pi / 2, "flight.max_tilt", "must be < pi/2 rad", f.max_tilt)
    for name in ("velocity_integral_gain", "velocity_integral_limit"):
        _check(getattr(f, name) >= 0, f"flight.{name}", "must be >= 0", getattr(f, name))

    e = s.escape
    _check(e.mode in ESCAPE_MODES, "escape.mode", f"must be one of {', '.join(ESCAPE_MODES)}",
           e.mode)
    for name in ("stall_window", "stall_speed", "lookahead", "resolution"):
        _check(getattr(e, name) > 0, f"escape.{name}", "must be positive", getattr(e, name))
    _check(e.detour_weight >= 0, "escape.detour_weight", "must be >= 0", e.detour_weight)
    _check(e.max_backout >= 0, "escape.max_backout", "must be >= 0", e.max_backout)
    _check(e.max_replans >= 0 and float(e.max_replans).is_integer(), "escape.max_replans",
           "must be a whole number >= 0", e.max_replans)

    sim = s.sim
    for name in ("duration", "timestep", "deadlock_time", "deadlock_speed"):
        _check(getattr(sim, name) > 0, f"sim.{name}", "must be positive", getattr(sim, name))
    _check(sim.timestep <= 0.002, "sim.timestep", "must be <= 0.002 s", sim.timestep)
    ratio = 1.0 / (g.control_rate * sim.timestep)
    _check(abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1, "guidance.control_rate",
           f"control period 1/{g.control_rate!r} s must be a whole multiple of "
           f"sim.timestep = {sim.timestep!r} s", g.control_rate)
    _validate_disturbance(s)



def _validate_disturbance(s: Scenario) -> None:
    dist = s.disturbance
    for name in ("drag_coefficient", "gust_intensity", "position_noise", "velocity_noise",
                 "sensing_delay", "motor_time_constant"):
        _check(getattr(dist, name) >= 0, f"disturbance.{name}", "must be >= 0",
               getattr(dist, name))
    _check(dist.gust_timescale > 0, "disturbance.gust_timescale", "must be positive",
           dist.gust_timescale)
    _check(dist.seed >= 0 and float(dist.seed).is_integer() and dist.seed < 2 ** 63,
           "disturbance.seed", "must be a whole number >= 0", dist.seed)
    moving_air = any(w != 0 for w in dist.wind_velocity) or dist.gust_intensity > 0
    _check(dist.air or not moving_air,
           "disturbance.wind_velocity" if any(dist.wind_velocity) else "disturbance.gust_intensity",
           "the air acts on the vehicles through drag: set disturbance.drag_coefficient > 0 "
           "(0.25 kg/s for the shipped vehicle, models/quadrotor/README.md)",
           dist.wind_velocity if any(dist.wind_velocity) else dist.gust_intensity)
    steps = dist.sensing_delay / s.sim.timestep
    _check(abs(steps - round(steps)) < 1e-6, "disturbance.sensing_delay",
           f"must be a whole number of physics steps of sim.timestep = {s.sim.timestep!r} s",
           dist.sensing_delay)
