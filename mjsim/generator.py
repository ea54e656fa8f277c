"""Seeded random scenarios for ``mjsim campaign``: disc, box and polygon
obstacles between a rotated start square and a random target.

Scenario ``i`` of seed ``S`` draws from the ``i``-th child of
``numpy.random.SeedSequence(S)``, so it depends on ``S`` and ``i`` only: the
first 100 scenarios of ``--n 200`` are those of ``--n 100``. Each one keeps
every non-geometric setting of the base scenario (``guidance``, ``safety``,
``payload``, ``flight``, ``sim``; the paper's by default) and its edge length
d, and draws, in this order:

1. the obstacle count, uniform in ``obstacle_count`` (inclusive);
2. the start heading theta, uniform in [-max_heading, +max_heading] [rad]:
   the start is the base's square of edge d (UAVs 1..4 at (-d/2, +d/2),
   (-d/2, -d/2), (+d/2, -d/2), (+d/2, +d/2) in ring order) rotated by theta
   about ``start_center``;
3. the target, uniform in ``target_region``; the standoff radius is the base's;
4. the obstacles one at a time: its type, uniform over ``obstacle_types``
   (drawn only when there is more than one, so a single type spends no
   random numbers on it), its centre uniform in ``obstacle_region`` and its
   shape (below), redrawn (up to :data:`PLACEMENT_TRIES` times) until all
   of these hold:

   - start: the obstacle's surface is at least C from the start polygon
     (the signed distance between the filled square and the obstacle,
     :func:`controllers.convex.ring_distances`, >= C);
   - target: it is at least C outside the standoff circle (the target's
     signed distance to the obstacle >= R + C), so any formation on the
     standoff circle is clear of it by C: arrival is possible by
     construction;
   - overlap rule: obstacles do not overlap; the surfaces of any two are at
     least ``obstacle_gap`` apart (a gap may still be too narrow for the
     formation: it must then go around);

   where C = safety.obstacle_margin + safety.vehicle_radius of the base
   scenario + ``clearance_extra`` (0.10 + 0.08 + 0.10 = 0.28 m for the
   paper's), so even the physics run's inflated barriers hold at the start
   and on the standoff circle. If an obstacle cannot be placed, steps 2-4
   are redrawn with the same count (at most :data:`SCENARIO_TRIES` times;
   then the options are reported as infeasible).

The shapes, all sized by ``obstacle_radius`` = (r_min, r_max):

- ``circle``: a disc of radius r uniform in [r_min, r_max];
- ``box``: half side lengths each uniform in [r_min, r_max] (sides 0.6 to
  2.0 m by default, the discs' diameters) and yaw uniform in [-pi/2, pi/2);
- ``polygon``: K uniform in :data:`POLYGON_VERTICES` corners on a circle of
  radius r uniform in [r_min, r_max], at angles 2 pi k / K + phi plus a
  jitter uniform within +-:data:`POLYGON_JITTER` of the spacing (phi
  uniform), then squeezed along a random direction by a factor uniform in
  [:data:`POLYGON_MIN_ASPECT`, 1]. Points on a circle in angular order are
  in convex position and an affine squeeze keeps them so: the polygon is
  convex and fits in the disc of radius r (a disc's size range).

Every scenario then goes through the scenario parser
(:func:`mjsim.scenario.parse_scenario`) before it is used or written.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from controllers.convex import (
    ConvexObstacle,
    PolygonError,
    convex_polygon,
    disc,
    point_distances,
    ring_distances,
)
from controllers.geometry import signed_distance_to_polygon
from mjsim.runlog import atomic_write_bytes
from mjsim.scenario import Scenario, ScenarioError, parse_scenario, scenario_to_toml

CLEARANCE_EXTRA_M = 0.10
"""Default clearance on top of the base scenario's physics margins [m]."""
PLACEMENT_TRIES = 100
"""Draws per obstacle before its scenario is redrawn."""
SCENARIO_TRIES = 100
"""Redraws of one scenario before the options are reported as infeasible."""
MAX_SCENARIOS = 10_000
"""Largest --n (names carry four digits)."""
OBSTACLE_TYPES = ("circle", "box", "polygon")
"""Values of ``--obstacle-types`` (comma-separated, distinct)."""
POLYGON_VERTICES = (3, 7)
"""Corner count range of a random polygon, inclusive."""
POLYGON_JITTER = 0.3
"""Angular jitter of a polygon's corners, as a fraction of their spacing 2 pi / K."""
POLYGON_MIN_ASPECT = 0.6
"""Smallest squeeze factor of a random polygon [-]."""
SQUARE_CORNERS = np.array([[-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5], [0.5, 0.5]])
"""The start square in units of d, UAVs 1..4 in ring order (the paper's layout)."""


class GeneratorError(ScenarioError):
    """A bad generator option; ``str(err)`` is one line naming the option (exit status 2)."""


@dataclass(frozen=True)
class GeneratorOptions:
    """What :func:`generate_scenarios` draws from (see the module docstring).

    Attributes:
        obstacle_count: (min, max) obstacles per scenario, inclusive.
        obstacle_radius: (min, max) obstacle radius [m].
        obstacle_region: (x_min, x_max, y_min, y_max) box of obstacle centres
            [m]; the default surrounds the paper's obstacle field, between its
            start (x <= 3.4 m) and target (x = 10 m).
        start_center: Centre of the start square [m] (the paper's).
        max_heading: Largest rotation of the start square either way [rad].
        target_region: (x_min, x_max, y_min, y_max) box of targets [m].
        obstacle_gap: Smallest distance between two obstacle surfaces [m].
        clearance_extra: Added to the base's obstacle_margin + vehicle_radius
            to give the start and standoff clearance C [m].
        obstacle_types: Distinct entries of :data:`OBSTACLE_TYPES` that each
            obstacle's type is drawn from (uniformly).
    """

    obstacle_count: tuple[int, int] = (2, 5)
    obstacle_radius: tuple[float, float] = (0.3, 1.0)
    obstacle_region: tuple[float, float, float, float] = (4.5, 8.5, 0.5, 7.5)
    start_center: tuple[float, float] = (2.0, 4.0)
    max_heading: float = 0.4
    target_region: tuple[float, float, float, float] = (9.5, 11.0, 2.5, 5.5)
    obstacle_gap: float = 0.1
    clearance_extra: float = CLEARANCE_EXTRA_M
    obstacle_types: tuple[str, ...] = ("circle",)

    def __post_init__(self) -> None:
        types = self.obstacle_types
        _require(isinstance(types, tuple) and len(types) > 0
                 and all(t in OBSTACLE_TYPES for t in types) and len(set(types)) == len(types),
                 "--obstacle-types", f"must be distinct entries of {','.join(OBSTACLE_TYPES)}",
                 ",".join(map(str, types)) if isinstance(types, tuple) else types)
        low, high = self.obstacle_count
        _require(all(float(v).is_integer() and v >= 0 for v in (low, high)) and low <= high,
                 "--obstacles", "must be whole numbers 0 <= MIN <= MAX", self.obstacle_count)
        low_r, high_r = self.obstacle_radius
        _require(_finite(low_r, high_r) and 0 < low_r <= high_r, "--obstacle-radius",
                 "must be finite with 0 < MIN <= MAX [m]", self.obstacle_radius)
        for option, box in (("--obstacle-region", self.obstacle_region),
                            ("--target-region", self.target_region)):
            _require(len(box) == 4 and _finite(*box) and box[0] <= box[1] and box[2] <= box[3],
                     option, "must be finite XMIN,XMAX,YMIN,YMAX with XMIN <= XMAX and "
                     "YMIN <= YMAX [m]", box)
        _require(len(self.start_center) == 2 and _finite(*self.start_center), "--start-center",
                 "must be a finite X,Y [m]", self.start_center)
        _require(_finite(self.max_heading) and 0 <= self.max_heading <= math.pi,
                 "--max-heading", "must be in [0, pi] rad", self.max_heading)
        _require(_finite(self.obstacle_gap) and self.obstacle_gap >= 0, "--obstacle-gap",
                 "must be finite and >= 0 [m]", self.obstacle_gap)
        _require(_finite(self.clearance_extra) and self.clearance_extra >= 0,
                 "--clearance-extra", "must be finite and >= 0 [m]", self.clearance_extra)

    def to_toml(self) -> str:
        """The options as a ``[generator]`` TOML table (one line per option).

        ``obstacle_types`` is written only when it is not the default
        (circles), so a circle campaign's settings are those it had before
        the option existed and its folder is still accepted.
        """
        lines = ["[generator]"]
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "obstacle_types":
                if value != f.default:
                    lines.append(f"{f.name} = [{', '.join(chr(34) + v + chr(34) for v in value)}]")
                continue
            text = (f"[{', '.join(repr(v) for v in value)}]" if isinstance(value, tuple)
                    else repr(value))
            lines.append(f"{f.name} = {text}")
        return "\n".join(lines) + "\n"


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _require(condition: bool, option: str, rule: str, value: Any) -> None:
    if not condition:
        shown = ",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else value
        raise GeneratorError(f"{option}: {rule} (got {shown})")


def required_clearance(base: Scenario, options: GeneratorOptions) -> float:
    """C [m]: how far every obstacle surface stays from the start polygon and
    outside the standoff circle (see the module docstring)."""
    return (base.safety.obstacle_margin + base.safety.vehicle_radius
            + options.clearance_extra)


def start_square(center: tuple[float, float], edge: float, heading: float) -> np.ndarray:
    """The start ring, (4, 2) [m]: the base's square of edge ``edge`` rotated by
    ``heading`` [rad] about ``center``."""
    c, s = math.cos(heading), math.sin(heading)
    rotation = np.array([[c, -s], [s, c]])
    return np.asarray(center, dtype=float) + edge * SQUARE_CORNERS @ rotation.T


def scenario_name(seed: int, index: int) -> str:
    """Name (and file stem) of scenario ``index`` of ``seed``, e.g. ``seed1-0007``."""
    return f"seed{seed}-{index:04d}"


def _uniform_in(rng: np.random.Generator, box: tuple[float, float, float, float]) -> np.ndarray:
    return np.array([rng.uniform(box[0], box[1]), rng.uniform(box[2], box[3])])


Drawn = tuple[dict[str, Any], ConvexObstacle]
"""One placed obstacle: its ``[[obstacles]]`` entry (without height) and its shape."""


def _draw_shape(rng: np.random.Generator, kind: str, center: np.ndarray,
                options: GeneratorOptions) -> Drawn:
    """An obstacle of ``kind`` about ``center`` [m] (see the module docstring)."""
    low, high = options.obstacle_radius
    if kind == "circle":
        radius = rng.uniform(low, high)
        return {"center": center.tolist(), "radius": float(radius)}, disc(center, radius)
    if kind == "box":
        half = np.array([rng.uniform(low, high), rng.uniform(low, high)])
        yaw = rng.uniform(-math.pi / 2, math.pi / 2)
        c, s = math.cos(yaw), math.sin(yaw)
        corners = center + (SQUARE_CORNERS * 2 * half) @ np.array([[c, s], [-s, c]])
        entry = {"type": "box", "center": center.tolist(), "size": (2 * half).tolist(),
                 "yaw": float(yaw)}
        return entry, convex_polygon(corners)
    count = int(rng.integers(POLYGON_VERTICES[0], POLYGON_VERTICES[1] + 1))
    radius = rng.uniform(low, high)
    spacing = 2 * math.pi / count
    angles = (rng.uniform(0.0, 2 * math.pi) + spacing * np.arange(count)
              + rng.uniform(-POLYGON_JITTER, POLYGON_JITTER, count) * spacing)
    points = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    squeeze = rng.uniform(POLYGON_MIN_ASPECT, 1.0)
    axis = rng.uniform(0.0, math.pi)
    u = np.array([math.cos(axis), math.sin(axis)])
    points = points - (1.0 - squeeze) * np.outer(points @ u, u)
    vertices = center + points
    return {"type": "polygon", "vertices": vertices.tolist()}, convex_polygon(vertices)


def obstacle_gap(a: ConvexObstacle, b: ConvexObstacle) -> float:
    """Signed distance between two convex obstacles [m]: that of their cores
    (:func:`controllers.convex.ring_distances` takes any convex vertex list,
    or a point, as its first polygon) minus both radii; two discs directly."""
    if a.is_disc and b.is_disc:
        return math.dist(a.vertices[0], b.vertices[0]) - a.radius - b.radius
    return float(ring_distances(a.array[None], b)[0]) - a.radius


def _target_gap(target: np.ndarray, shape: ConvexObstacle) -> float:
    """Signed distance from the target to the obstacle [m]."""
    if shape.is_disc:
        return math.dist(shape.vertices[0], target) - shape.radius
    return float(point_distances(target, shape))


def _start_gap(start: np.ndarray, shape: ConvexObstacle) -> float:
    """Signed distance between the filled start square and the obstacle [m]."""
    if shape.is_disc:
        return signed_distance_to_polygon(start, np.array(shape.vertices[0])) - shape.radius
    return float(ring_distances(start[None], shape)[0])


def _place_obstacles(rng: np.random.Generator, count: int, start: np.ndarray,
                     target: np.ndarray, options: GeneratorOptions, clearance: float,
                     standoff: float) -> list[Drawn] | None:
    """Random sequential placement under the module's three rules; None if one fails."""
    placed: list[Drawn] = []
    types = options.obstacle_types
    for _ in range(count):
        for _ in range(PLACEMENT_TRIES):
            kind = types[int(rng.integers(len(types)))] if len(types) > 1 else types[0]
            center = _uniform_in(rng, options.obstacle_region)
            try:
                entry, shape = _draw_shape(rng, kind, center, options)
            except PolygonError:  # a degenerate draw (not seen in practice): redraw
                continue
            if (_target_gap(target, shape) >= standoff + clearance  # cheap tests first
                    and all(obstacle_gap(shape, other) >= options.obstacle_gap
                            for _, other in placed)
                    and _start_gap(start, shape) >= clearance):
                placed.append((entry, shape))
                break
        else:
            return None
    return placed


def generate_scenario(base: Scenario, options: GeneratorOptions, seed: int,
                      index: int) -> Scenario:
    """Scenario ``index`` of ``seed`` (see the module docstring), validated.

    Raises:
        GeneratorError: the options leave no room for the obstacles.
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(index + 1)[index])
    return _draw(base, options, seed, index, rng)


def _draw(base: Scenario, options: GeneratorOptions, seed: int, index: int,
          rng: np.random.Generator) -> Scenario:
    clearance = required_clearance(base, options)
    standoff = base.target.standoff_radius
    count = int(rng.integers(options.obstacle_count[0], options.obstacle_count[1] + 1))
    for _ in range(SCENARIO_TRIES):
        heading = rng.uniform(-options.max_heading, options.max_heading)
        start = start_square(options.start_center, base.edge_length, heading)
        target = _uniform_in(rng, options.target_region)
        obstacles = _place_obstacles(rng, count, start, target, options, clearance, standoff)
        if obstacles is not None:
            break
    else:
        kinds = ("" if options.obstacle_types == ("circle",)
                 else f"({','.join(options.obstacle_types)}) ")
        raise GeneratorError(
            f"--obstacle-region: no room for {count} obstacles {kinds}of radius "
            f"{options.obstacle_radius[0]:g}-{options.obstacle_radius[1]:g} m at least "
            f"{clearance:g} m from the start and the standoff circle and "
            f"{options.obstacle_gap:g} m apart (scenario {scenario_name(seed, index)}, "
            f"{SCENARIO_TRIES} draws; got {','.join(f'{v:g}' for v in options.obstacle_region)})")
    raw = tomllib.loads(scenario_to_toml(base))
    raw["name"] = scenario_name(seed, index)
    raw["formation"]["positions"] = start.tolist()
    raw["target"]["position"] = target.tolist()
    height = base.obstacles[0].height if base.obstacles else 4.0
    raw["obstacles"] = [{**entry, "height": height} for entry, _ in obstacles]
    return parse_scenario(raw, source=f"{scenario_name(seed, index)}.toml")


def generate_scenarios(base: Scenario, options: GeneratorOptions, n: int,
                       seed: int) -> list[Scenario]:
    """The first ``n`` scenarios of ``seed``: scenario i from child i of
    ``SeedSequence(seed).spawn(n)`` (a prefix of any larger ``n``).

    Raises:
        GeneratorError: ``n`` or ``seed`` out of range, or infeasible options.
    """
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_SCENARIOS:
        raise GeneratorError(f"--n: must be a whole number from 1 to {MAX_SCENARIOS} (got {n})")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise GeneratorError(f"--seed: must be a whole number >= 0 (got {seed})")
    children = np.random.SeedSequence(seed).spawn(n)
    return [_draw(base, options, seed, i, np.random.default_rng(child))
            for i, child in enumerate(children)]


def write_scenarios(scenarios: list[Scenario], folder: Path) -> list[Path]:
    """``folder/<name>.toml`` for each scenario (fully resolved, atomic); the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for scenario in scenarios:
        path = folder / f"{scenario.name}.toml"
        atomic_write_bytes(path, scenario_to_toml(scenario).encode())
        paths.append(path)
    return paths


# ---------------------------------------------------------------- command line


CLI_OPTIONS: tuple[tuple[str, str, int, str, str], ...] = (
    ("--obstacles", "obstacle_count", 2, "MIN,MAX", "obstacle count range, inclusive"),
    ("--obstacle-radius", "obstacle_radius", 2, "MIN,MAX", "obstacle radius range [m]"),
    ("--obstacle-region", "obstacle_region", 4, "XMIN,XMAX,YMIN,YMAX",
     "box of obstacle centres [m]"),
    ("--start-center", "start_center", 2, "X,Y", "centre of the start square [m]"),
    ("--max-heading", "max_heading", 1, "RAD", "start square rotated uniformly within +-RAD"),
    ("--target-region", "target_region", 4, "XMIN,XMAX,YMIN,YMAX", "box of targets [m]"),
    ("--obstacle-gap", "obstacle_gap", 1, "M", "smallest distance between obstacle surfaces [m]"),
    ("--clearance-extra", "clearance_extra", 1, "M",
     "start and standoff clearance on top of the base's obstacle_margin + vehicle_radius [m]"),
)
"""The generator's command-line options: flag, GeneratorOptions field, how many
comma-separated numbers, metavar, help."""


TYPES_FLAG = "--obstacle-types"
"""The one non-numeric generator option (GeneratorOptions.obstacle_types)."""


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """The generator's options (``mjsim campaign``), parsed by :func:`options_from_args`."""
    defaults = GeneratorOptions()
    group = parser.add_argument_group("scenario generator (without --scenarios)")
    for flag, name, _, metavar, text in CLI_OPTIONS:
        value = getattr(defaults, name)
        shown = ",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else f"{value:g}"
        group.add_argument(flag, metavar=metavar, help=f"{text} (default: {shown})")
    group.add_argument(TYPES_FLAG, metavar="TYPE,...",
                       help=f"obstacle types drawn from, any of {','.join(OBSTACLE_TYPES)} "
                            f"(default: {','.join(defaults.obstacle_types)})")


def _numbers(text: str, option: str, count: int) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != count or not _finite(*values):
        raise GeneratorError(f"{option}: expected {count} comma-separated finite numbers "
                             f"(got {text!r})")
    return values


def options_from_args(args: argparse.Namespace) -> GeneratorOptions:
    """The GeneratorOptions of the command line (defaults where not given).

    Raises:
        GeneratorError: malformed or out-of-range value, naming the option.
    """
    changes: dict[str, Any] = {}
    for flag, name, count, _, _ in CLI_OPTIONS:
        text = getattr(args, _dest(flag), None)
        if text is None:
            continue
        values = _numbers(text, flag, count)
        if name == "obstacle_count":
            _require(all(v.is_integer() for v in values), flag, "must be whole numbers",
                     values)
            values = tuple(int(v) for v in values)
        changes[name] = values[0] if count == 1 else values
    text = getattr(args, _dest(TYPES_FLAG), None)
    if text is not None:
        changes["obstacle_types"] = tuple(part.strip() for part in text.split(","))
    return GeneratorOptions(**changes)


def given_options(args: argparse.Namespace) -> list[str]:
    """The generator options given on the command line, as their flags."""
    flags = [flag for flag, *_ in CLI_OPTIONS] + [TYPES_FLAG]
    return [flag for flag in flags if getattr(args, _dest(flag), None) is not None]
