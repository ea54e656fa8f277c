"""Scenario loading: the shipped paper file, and one row per kind of bad input.

Each bad file is written to tmp_path from a mapping (a small TOML writer is
below), so that every row states exactly the change it makes and the one-line
message it expects.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mjsim.scenario import ScenarioError, load_scenario, parse_scenario, scenario_to_toml

PAPER_POSITIONS = [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0]]
BASE: dict[str, Any] = {
    "name": "base",
    "formation": {"positions": PAPER_POSITIONS, "altitude": 1.5},
    "target": {"position": [10.0, 4.0], "standoff_radius": math.sqrt(2.0)},
    "obstacles": [{"center": [6.0, 5.6], "radius": 0.5}, {"center": [7.5, 4.0], "radius": 0.5},
                  {"center": [6.0, 1.5], "radius": 1.0}],
    "guidance": {"eta": 5.0, "delta_min": 1.0, "delta_max": 3.87, "control_rate": 100.0},
    "sim": {"duration": 100.0, "timestep": 0.001},
}


# ---------------------------------------------------------------- a minimal TOML writer


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else
                                                 "-inf" if value == -math.inf else repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(value)


def to_toml(data: dict[str, Any]) -> str:
    lines = [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, (dict, list))
             or (isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for key, value in data.items():
        if isinstance(value, dict):
            lines.append(f"\n[{key}]")
            lines += [f"{k} = {toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for entry in value:
                lines.append(f"\n[[{key}]]")
                lines += [f"{k} = {toml_value(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"


def write(tmp_path: Path, data: dict[str, Any], name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(to_toml(data), encoding="utf-8")
    return path


def changed(path: str, value: Any) -> dict[str, Any]:
    """BASE with one dotted key set (``obstacles.0.radius``); value DELETE removes it."""
    data = copy.deepcopy(BASE)
    *parents, leaf = path.split(".")
    node: Any = data
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
    if value is DELETE:
        del node[leaf]
    else:
        node[leaf] = value
    return data


DELETE = object()


# ---------------------------------------------------------------- the paper file


def test_paper_scenario_has_section_iv_values() -> None:
    s = load_scenario()
    np.testing.assert_array_equal(s.formation.array, PAPER_POSITIONS)
    assert s.edge_length == pytest.approx(2.0, abs=1e-15)  # exact inputs; 1e-15 covers sqrt
    assert s.target.position == (10.0, 4.0)
    assert s.target.standoff_radius == pytest.approx(math.sqrt(2.0), rel=1e-15)
    assert [(o.center, o.radius) for o in s.obstacles] == [
        ((6.0, 5.6), 0.5), ((7.5, 4.0), 0.5), ((6.0, 1.5), 1.0)]
    g = s.guidance
    assert (g.eta, g.delta_min, g.delta_max, g.beta_T, g.beta_c, g.w1, g.w2, g.gamma, g.u_max) == (
        5.0, 1.0, 3.87, 2.0, 2.0, 2.0, 4.0, 10.0, 1.0)
    assert s.sim.duration == 100.0
    assert s.control_substeps == round(1.0 / (g.control_rate * s.sim.timestep))
    # delta_max = 3.87 ~ sqrt(15): the rhombus of side 2 with |p_24| = delta_min = 1.
    assert g.delta_max == pytest.approx(math.sqrt(4 * 2.0**2 - g.delta_min**2), abs=0.003)


def test_base_mapping_is_valid(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, BASE))
    assert s.name == "base" and len(s.obstacles) == 3
    assert s.source == str(tmp_path / "case.toml")


# ---------------------------------------------------------------- bad inputs

BOWTIE = [PAPER_POSITIONS[i] for i in (0, 2, 1, 3)]
DART = [[0.0, 0.0], [2.0, 1.0], [4.0, 0.0], [2.0, 3.0]]
RECT_1E5 = [[1.0, 5.00001], [1.0, 3.0], [3.0, 3.0], [3.0, 5.00001]]  # spread 1e-5 m
RECT_2E3 = [[1.0, 5.002], [1.0, 3.0], [3.0, 3.0], [3.0, 5.002]]  # spread 2e-3 m
SQUARE = {"center": [2.0, 4.0], "heading": 0.3, "edge_length": 2.0, "altitude": 1.5}
BOX = {"type": "box", "center": [6.0, 4.0], "size": [1.0, 0.6], "yaw": 0.3}
TRIANGLE = {"type": "polygon", "vertices": [[5.0, 6.0], [6.0, 6.5], [5.2, 7.0]]}
PENTAGRAM = [[6.0 + math.cos(a), 4.0 + math.sin(a)] for a in
             (math.pi / 2 + 4 * math.pi / 5 * k for k in range(5))]


def with_obstacle(entry: dict[str, Any], index: int = 1) -> dict[str, Any]:
    """BASE with ``entry`` inserted into [[obstacles]] at ``index``."""
    data = copy.deepcopy(BASE)
    data["obstacles"].insert(index, entry)
    return data


BAD_CASES = [
    # (id, mapping, expected key prefix, exact message fragment)
    ("unknown-top", changed("colour", "red"), "colour", "colour: unknown key (got 'red')"),
    ("unknown-table", changed("guidance.etta", 5.0), "guidance.etta",
     "guidance.etta: unknown key (got 5.0)"),
    ("unknown-obstacle-key", changed("obstacles.1.radious", 0.5), "obstacles[1].radious",
     "obstacles[1].radious: unknown key (got 0.5)"),
    ("unknown-section", changed("physics", {"g": 9.81}), "physics",
     "physics: unknown key (got {'g': 9.81})"),
    ("missing-target", changed("target", DELETE), "target", "target: missing required key"),
    ("missing-radius", changed("obstacles.0.radius", DELETE), "obstacles[0].radius",
     "obstacles[0].radius: missing required key"),
    ("type-string", changed("guidance.eta", "five"), "guidance.eta",
     "guidance.eta: expected a number, got 'five'"),
    ("type-bool", changed("guidance.gamma", True), "guidance.gamma",
     "guidance.gamma: expected a number, got True"),
    ("type-table", changed("target", 3.0), "target", "target: expected a table, got 3.0"),
    ("type-point", changed("target.position", 10.0), "target.position",
     "target.position: expected an [x, y] pair, got 10.0"),
    ("nan", changed("guidance.eta", math.nan), "guidance.eta",
     "guidance.eta: must be finite, got nan"),
    ("inf", changed("target.position", [math.inf, 4.0]), "target.position[0]",
     "target.position[0]: must be finite, got inf"),
    ("three-points", changed("formation.positions", PAPER_POSITIONS[:3]), "formation.positions",
     "formation.positions: expected 4 [x, y] points, got [[1.0, 5.0], [1.0, 3.0], [3.0, 3.0]]"),
    ("five-points", changed("formation.positions", PAPER_POSITIONS + [[2.0, 6.0]]),
     "formation.positions", "formation.positions: expected 4 [x, y] points"),
    ("3d-point", changed("formation.positions", [[1.0, 5.0, 0.0]] + PAPER_POSITIONS[1:]),
     "formation.positions[0]",
     "formation.positions[0]: expected an [x, y] pair, got [1.0, 5.0, 0.0]"),
    ("non-convex", changed("formation.positions", DART), "formation.positions",
     "formation.positions: must be a convex ring in ring order"),
    ("bow-tie", changed("formation.positions", BOWTIE), "formation.positions",
     ("formation.positions: must be a convex ring in ring order (edges 1-2, 2-3, 3-4, 4-1 "
     "without crossing) (got ((1.0, 5.0), (3.0, 3.0), (1.0, 3.0), (3.0, 5.0)))")),
    ("coincident", changed("formation.positions", [[1.0, 5.0], [1.0, 5.0], [3.0, 3.0], [3.0, 5.0]]),
     "formation.positions", "formation.positions: UAV positions must be distinct"),
    ("unequal-edges", changed("formation.positions", RECT_2E3), "formation.positions",
     ("formation.positions: edge lengths must agree within 0.001 m, they are "
     "[2.002, 2.0, 2.002, 2.0]")),
    ("both-forms", changed("formation.center", [2.0, 4.0]), "formation",
     ("formation: give either positions or the square (center, heading, edge_length), "
      "not both (got positions and center)")),
    ("no-positions", changed("formation.positions", DELETE), "formation.positions",
     "formation.positions: missing required key (or give the square"),
    ("square-without-center", changed("formation", {"heading": 0.3, "edge_length": 2.0}),
     "formation.center", "formation.center: missing required key"),
    ("square-without-edge", changed("formation", {"center": [2.0, 4.0]}),
     "formation.edge_length", "formation.edge_length: missing required key"),
    ("square-edge-zero", changed("formation", {**SQUARE, "edge_length": 0.0}),
     "formation.edge_length", "formation.edge_length: must be positive (got 0.0)"),
    ("square-heading-string", changed("formation", {**SQUARE, "heading": "north"}),
     "formation.heading", "formation.heading: expected a number, got 'north'"),
    ("square-heading-nan", changed("formation", {**SQUARE, "heading": math.nan}),
     "formation.heading", "formation.heading: must be finite, got nan"),
    ("square-unknown-key", changed("formation", {**SQUARE, "yaw": 0.3}),
     "formation.yaw", "formation.yaw: unknown key (got 0.3)"),
    ("square-too-long", changed("formation", {**SQUARE, "edge_length": 1.9}),
     "guidance.delta_max", "guidance.delta_max: must be < 2 d = 3.7999"),
    ("overlap-obstacle", changed("obstacles.0.center", [3.2, 4.0]), "obstacles[0]",
     "obstacles[0]: start not in the safe set: the payload polygon is -0.3 m from the obstacle"),
    ("obstacle-inside-polygon", changed("obstacles", [{"center": [2.0, 4.0], "radius": 0.1}]),
     "obstacles[0]", "obstacles[0]: start not in the safe set: the payload polygon is -1.1 m"),
    ("diag13-above", changed("guidance.delta_max", 2.5), "formation.positions",
     ("formation.positions: start not in the safe set: |p_13| = 2.82843 m is outside "
     "(guidance.delta_min, guidance.delta_max) = (1.0, 2.5)")),
    ("diag13-below", changed("guidance.delta_min", 3.0), "formation.positions",
     "|p_13| = 2.82843 m is outside (guidance.delta_min, guidance.delta_max) = (3.0, 3.87)"),
    ("delta-min-ge-max", changed("guidance.delta_min", 3.87), "guidance.delta_min",
     "guidance.delta_min: must be < guidance.delta_max = 3.87 (got 3.87)"),
    ("delta-max-ge-2d", changed("guidance.delta_max", 4.0), "guidance.delta_max",
     "guidance.delta_max: must be < 2 d = 4.0 m (got 4.0)"),
    ("delta-min-zero", changed("guidance.delta_min", 0.0), "guidance.delta_min",
     "guidance.delta_min: must be positive (got 0.0)"),
    ("delta-min-negative", changed("guidance.delta_min", -1.0), "guidance.delta_min",
     "guidance.delta_min: must be positive (got -1.0)"),
    ("eta-zero", changed("guidance.eta", 0.0), "guidance.eta",
     "guidance.eta: must be positive (got 0.0)"),
    ("gamma-negative", changed("guidance.gamma", -10.0), "guidance.gamma",
     "guidance.gamma: must be positive (got -10.0)"),
    ("beta-zero", changed("guidance.beta_T", 0), "guidance.beta_T",
     "guidance.beta_T: must be positive (got 0.0)"),
    ("w2-negative", changed("guidance.w2", -4.0), "guidance.w2",
     "guidance.w2: must be positive (got -4.0)"),
    ("u-max-zero", changed("guidance.u_max", 0.0), "guidance.u_max",
     "guidance.u_max: must be positive (got 0.0)"),
    ("edge-k-negative", changed("guidance.edge_stabilization", -1.0),
     "guidance.edge_stabilization", "guidance.edge_stabilization: must be >= 0 (got -1.0)"),
    ("obstacle-radius-zero", changed("obstacles.2.radius", 0.0), "obstacles[2].radius",
     "obstacles[2].radius: must be positive (got 0.0)"),
    ("standoff-negative", changed("target.standoff_radius", -1.0), "target.standoff_radius",
     "target.standoff_radius: must be positive (got -1.0)"),
    ("duration-zero", changed("sim.duration", 0.0), "sim.duration",
     "sim.duration: must be positive (got 0.0)"),
    ("timestep-zero", changed("sim.timestep", 0.0), "sim.timestep",
     "sim.timestep: must be positive (got 0.0)"),
    ("timestep-negative", changed("sim.timestep", -0.001), "sim.timestep",
     "sim.timestep: must be positive (got -0.001)"),
    ("control-period-not-multiple", changed("guidance.control_rate", 300.0),
     "guidance.control_rate", ("guidance.control_rate: control period 1/300.0 s must be a whole "
     "multiple of sim.timestep = 0.001 s (got 300.0)")),
    ("control-faster-than-physics", changed("guidance.control_rate", 2000.0),
     "guidance.control_rate", "control period 1/2000.0 s must be a whole multiple"),
    ("target-in-obstacle", changed("target.position", [7.5, 4.2]), "obstacles[1]",
     "obstacles[1]: target.position [7.5, 4.2] lies inside this obstacle (got (7.5, 4.0))"),
    ("negative-payload", changed("payload.mass", -1.0), "payload.mass",
     "payload.mass: must be >= 0 (got -1.0)"),
    ("bad-compensation", changed("flight.compensation", "full"), "flight.compensation",
     "flight.compensation: must be one of none, feedforward (got 'full')"),
    ("empty-name", changed("name", " "), "name", "name: must not be empty (got ' ')"),
    # Box and polygon obstacles: the key is the entry's index in the file.
    ("obstacle-unknown-type", with_obstacle({**BOX, "type": "wall"}), "obstacles[1].type",
     "obstacles[1].type: must be one of disc, circle, box, polygon (got 'wall')"),
    ("box-size-zero", with_obstacle({**BOX, "size": [1.0, 0.0]}), "obstacles[1].size",
     "obstacles[1].size: l_y must be positive (got [1.0, 0.0])"),
    ("box-size-negative", with_obstacle({**BOX, "size": [-1.0, 1.0]}), "obstacles[1].size",
     "obstacles[1].size: l_x must be positive (got [-1.0, 1.0])"),
    ("box-size-missing", with_obstacle({k: v for k, v in BOX.items() if k != "size"}),
     "obstacles[1].size", "obstacles[1].size: missing required key"),
    ("box-size-nan", with_obstacle({**BOX, "size": [math.nan, 1.0]}), "obstacles[1].size[0]",
     "obstacles[1].size[0]: must be finite, got nan"),
    ("box-yaw-string", with_obstacle({**BOX, "yaw": "0.3"}), "obstacles[1].yaw",
     "obstacles[1].yaw: expected a number, got '0.3'"),
    ("box-with-radius", with_obstacle({**BOX, "radius": 0.5}), "obstacles[1].radius",
     "obstacles[1].radius: unknown key (got 0.5)"),
    ("polygon-with-center", with_obstacle({**TRIANGLE, "center": [5.0, 6.0]}),
     "obstacles[1].center", "obstacles[1].center: unknown key"),
    ("box-height-zero", with_obstacle({**BOX, "height": 0.0}), "obstacles[1].height",
     "obstacles[1].height: must be positive (got 0.0)"),
    ("polygon-non-convex", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0], [7.0, 6.0], [6.0, 6.5], [7.0, 7.0], [5.0, 7.0]]}), "obstacles[1].vertices",
     "obstacles[1].vertices: not convex: the boundary turns the other way at vertex 2"),
    ("polygon-self-intersecting", with_obstacle({"type": "polygon", "vertices": PENTAGRAM}),
     "obstacles[1].vertices", "obstacles[1].vertices: self-intersecting: the boundary winds 2"),
    ("polygon-bow-tie", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0], [6.0, 7.0], [6.0, 6.0], [5.0, 7.0]]}), "obstacles[1].vertices",
     "obstacles[1].vertices: not convex"),
    ("polygon-collinear", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0], [6.0, 6.5], [7.0, 7.0]]}), "obstacles[1].vertices",
     "obstacles[1].vertices: vertices are collinear (zero area) (got [[5.0, 6.0]"),
    ("polygon-two-vertices", with_obstacle({"type": "polygon", "vertices": [[5.0, 6.0],
                                                                           [6.0, 6.5]]}),
     "obstacles[1].vertices",
     "obstacles[1].vertices: expected a list of >= 3 [x, y] vertices, got [[5.0, 6.0], [6.0, 6.5]]"),
    ("polygon-duplicate-vertex", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0], [6.0, 6.0], [6.0, 6.0], [5.0, 7.0]]}), "obstacles[1].vertices",
     "obstacles[1].vertices: vertices 1 and 2 coincide at [6.0, 6.0]"),
    ("polygon-nan", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0], [6.0, math.nan], [5.2, 7.0]]}), "obstacles[1].vertices[1][1]",
     "obstacles[1].vertices[1][1]: must be finite, got nan"),
    ("polygon-string", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0], ["6", 6.5], [5.2, 7.0]]}), "obstacles[1].vertices[1][0]",
     "obstacles[1].vertices[1][0]: expected a number, got '6'"),
    ("polygon-3d-vertex", with_obstacle({"type": "polygon", "vertices": [
        [5.0, 6.0, 1.0], [6.0, 6.5], [5.2, 7.0]]}), "obstacles[1].vertices[0]",
     "obstacles[1].vertices[0]: expected an [x, y] pair"),
    ("polygon-missing-vertices", with_obstacle({"type": "polygon"}), "obstacles[1].vertices",
     "obstacles[1].vertices: missing required key"),
    ("box-overlaps-start", with_obstacle({"type": "box", "center": [3.2, 4.0],
                                          "size": [1.0, 1.0]}), "obstacles[1]",
     "obstacles[1]: start not in the safe set: the payload polygon is -0.3 m from the obstacle"),
    ("polygon-around-start", with_obstacle({"type": "polygon", "vertices": [
        [0.0, 2.0], [4.0, 2.0], [4.0, 6.0], [0.0, 6.0]]}, index=0), "obstacles[0]",
     "obstacles[0]: start not in the safe set: the payload polygon is -3 m"),
    ("target-in-box", with_obstacle({"type": "box", "center": [10.2, 4.1], "size": [1.0, 1.0]}),
     "obstacles[1]", "obstacles[1]: target.position [10.0, 4.0] lies inside this obstacle"),
    # A disc after a box: its key is its index in the file, not among the discs.
    ("disc-after-box", with_obstacle(BOX, index=0) | {"obstacles": [
        BOX, BASE["obstacles"][0], {"center": [3.2, 4.0], "radius": 0.5}]}, "obstacles[2]",
     "obstacles[2]: start not in the safe set: the payload polygon is -0.3 m"),
]


@pytest.mark.parametrize("data, key, fragment", [c[1:] for c in BAD_CASES],
                         ids=[c[0] for c in BAD_CASES])
def test_bad_scenario_is_rejected_with_one_line_naming_the_key(
        tmp_path: Path, data: dict[str, Any], key: str, fragment: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, data))
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{key}:"), message
    assert fragment in message, message


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError, match=r"^scenario: file not found: '.*nope\.toml'$"):
        load_scenario(path)


def test_not_toml(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[formation\npositions = 1\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"scenario: '{path}' is not valid TOML (")
    assert "\n" not in str(info.value)


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"name = \"\xff\xfe\"\n")
    with pytest.raises(ScenarioError, match="is not a UTF-8 text file"):
        load_scenario(path)


H24 = math.sqrt(2.0**2 - 1.9**2)  # [m] half of |p_24| for side 2 and |p_13| = 3.8
THIN_RHOMBUS = [[0.1, 4.0], [2.0, 4.0 - H24], [3.9, 4.0], [2.0, 4.0 + H24]]


@pytest.mark.parametrize("positions", [
    [[1.0, 5.0000005], [1.0, 3.0], [3.0, 3.0], [3.0, 5.0000005]],  # spread 5e-7 <= 1e-6
    [PAPER_POSITIONS[i] for i in (3, 2, 1, 0)],  # counter-clockwise ring
    THIN_RHOMBUS,  # |p_13| = 3.8 < delta_max = 3.87
])
def test_accepted_formations(tmp_path: Path, positions: list[list[float]]) -> None:
    s = load_scenario(write(tmp_path, changed("formation.positions", positions)))
    ring = s.formation.positions
    edges = [math.dist(a, b) for a, b in zip(ring, ring[1:] + ring[:1])]
    assert s.edge_length == pytest.approx(np.mean(edges), rel=1e-15)  # the mean, a few ulps


# ---------------------------------------------------------------- the square form and typed rings


def test_square_heading_zero_is_the_paper_square(tmp_path: Path) -> None:
    data = changed("formation", {"center": [2.0, 4.0], "heading": 0.0, "edge_length": 2.0})
    s = load_scenario(write(tmp_path, data))
    np.testing.assert_array_equal(s.formation.array, PAPER_POSITIONS)  # exact: cos 0, sin 0
    assert s.notes == ()
    # heading defaults to 0
    del data["formation"]["heading"]
    assert load_scenario(write(tmp_path, data)).formation == s.formation


@pytest.mark.parametrize("heading", [0.3, -2.0, math.pi / 2, 3.0])
def test_square_vertices_follow_the_heading(tmp_path: Path, heading: float) -> None:
    """UAV 1 rear-left, 2 rear-right, 3 front-right, 4 front-left of the heading,
    at d/2 along and across it: a counter-clockwise square of side d."""
    d, center = 2.0, np.array([2.0, 4.0])
    s = load_scenario(write(tmp_path, changed("formation", {
        "center": center.tolist(), "heading": heading, "edge_length": d})))
    forward = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    local = [((q - center) @ forward, (q - center) @ left) for q in s.formation.array]
    np.testing.assert_allclose(local, [(-1, 1), (-1, -1), (1, -1), (1, 1)], atol=1e-15)
    ring = s.formation.positions
    edges = [math.dist(a, b) for a, b in zip(ring, ring[1:] + ring[:1])]
    np.testing.assert_allclose(edges, d, rtol=1e-15)
    x, y = np.array(ring).T
    assert 0.5 * float(x @ np.roll(y, -1) - y @ np.roll(x, -1)) == pytest.approx(d * d)  # CCW


def nearest_ring_residual(typed: np.ndarray, q: np.ndarray) -> float:
    """First-order optimality of q as the nearest equal-edge ring to ``typed``:
    q - typed must be J^T lam with sum(lam) = 0 (J: gradients of the four edge
    lengths at q; the common length is free). Returns the least-squares
    residual of that system [m]."""
    jac = np.zeros((4, 8))
    for row, (i, j) in enumerate([(0, 1), (1, 2), (2, 3), (3, 0)]):
        e = (q[i] - q[j]) / np.linalg.norm(q[i] - q[j])
        jac[row, 2 * i:2 * i + 2] = e
        jac[row, 2 * j:2 * j + 2] = -e
    # lam = N c with N spanning {sum(lam) = 0}.
    basis = np.array([[1, -1, 0, 0], [0, 1, -1, 0], [0, 0, 1, -1]], dtype=float).T
    a = jac.T @ basis
    coef, *_ = np.linalg.lstsq(a, (q - typed).ravel(), rcond=None)
    return float(np.linalg.norm(a @ coef - (q - typed).ravel()))


def test_rotated_square_typed_to_six_decimals_loads_with_a_note(tmp_path: Path) -> None:
    # A square of side 2 turned by 0.7 rad about a centre that is not itself
    # a 6-decimal number (about a 6-decimal centre the rounding is symmetric
    # and the edges stay equal).
    heading, half = 0.7, 1.0
    f = np.array([math.cos(heading), math.sin(heading)])
    lft = np.array([-f[1], f[0]])
    exact = np.array([2.31415926, 4.27182818]) + half * np.array(
        [-f + lft, -f - lft, f - lft, f + lft])
    typed = np.round(exact, 6)
    typed_edges = np.linalg.norm(typed - np.roll(typed, -1, axis=0), axis=1)
    assert 1e-6 < typed_edges.max() - typed_edges.min() < 1e-5  # refused before (> 1e-6 m)
    s = load_scenario(write(tmp_path, changed("formation.positions", typed.tolist())))
    q = s.formation.array
    edges = np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1)
    assert edges.max() - edges.min() <= 1e-14
    moved = float(np.linalg.norm(q - typed, axis=1).max())
    assert 0 < moved <= 1e-6  # the rounding was at most 5e-7 per coordinate
    assert nearest_ring_residual(typed, q) <= 1e-6 * moved
    (note,) = s.notes
    assert "\n" not in note and note.startswith("formation.positions: edge lengths differed by")
    assert f"largest correction {moved:.3g} m" in note
    assert f"d = {edges.mean():.9g} m" in note


def test_rectangle_within_tolerance_moves_onto_the_nearest_ring(tmp_path: Path) -> None:
    """2 x 2.00001 m: the nearest ring with equal edges, checked by its
    first-order conditions and against SLSQP on the same problem."""
    from scipy.optimize import minimize

    typed = np.array(RECT_1E5)
    s = load_scenario(write(tmp_path, changed("formation.positions", RECT_1E5)))
    q = s.formation.array
    edges = np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1)
    assert edges.max() - edges.min() <= 1e-14
    assert nearest_ring_residual(typed, q) <= 1e-12

    def edge_gaps(x: np.ndarray) -> np.ndarray:
        r = x.reshape(4, 2)
        e = np.linalg.norm(r - np.roll(r, -1, axis=0), axis=1)
        return e[1:] - e[0]

    ref = minimize(lambda x: ((x - typed.ravel()) ** 2).sum(), typed.ravel(),
                   constraints={"type": "eq", "fun": edge_gaps}, method="SLSQP",
                   options={"ftol": 1e-20, "maxiter": 200})
    np.testing.assert_allclose(q.ravel(), ref.x, atol=1e-9)
    assert len(s.notes) == 1


def test_exact_positions_carry_no_note_and_notes_survive_overrides(tmp_path: Path) -> None:
    assert load_scenario().notes == ()
    s = load_scenario(write(tmp_path, changed("formation.positions", RECT_1E5)))
    heavier = s.with_overrides(**{"payload.mass": 2.0})
    assert heavier.notes == s.notes
    # A new formation replaces the note on the old one.
    assert s.with_overrides(**{"formation.positions": PAPER_POSITIONS}).notes == ()
    # Notes are not part of equality; the projected ring round-trips exactly.
    again = parse_scenario(tomllib.loads(scenario_to_toml(s)), source=s.source)
    assert again == s and again.notes == ()
    np.testing.assert_array_equal(again.formation.array, s.formation.array)


def test_square_form_round_trips_as_positions(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, changed("formation", dict(SQUARE))))
    text = scenario_to_toml(s)
    assert "positions = " in text and "heading" not in text
    again = parse_scenario(tomllib.loads(text), source=s.source)
    assert again == s
    np.testing.assert_array_equal(again.formation.array, s.formation.array)


# ---------------------------------------------------------------- box and polygon obstacles


def test_box_and_polygon_obstacles_are_parsed_apart_from_discs(tmp_path: Path) -> None:
    data = with_obstacle(BOX, index=1)
    data["obstacles"].append({**TRIANGLE, "vertices": TRIANGLE["vertices"][::-1]})  # clockwise
    data["obstacles"].append({"type": "circle", "center": [9.0, 7.0], "radius": 0.3})
    s = load_scenario(write(tmp_path, data))
    # Discs (default type, and "circle") stay in `obstacles`, in file order.
    assert [(o.center, o.radius) for o in s.obstacles] == [
        ((6.0, 5.6), 0.5), ((7.5, 4.0), 0.5), ((6.0, 1.5), 1.0), ((9.0, 7.0), 0.3)]
    box, triangle = s.polygon_obstacles
    # The box's corners: centre + R(yaw) (+-l_x/2, +-l_y/2), counter-clockwise.
    c, sn = math.cos(0.3), math.sin(0.3)
    rot = np.array([[c, -sn], [sn, c]])
    expected = [np.array([6.0, 4.0]) + rot @ np.array([sx * 0.5, sy * 0.3])
                for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    np.testing.assert_allclose(box.vertices, expected, atol=1e-15)
    assert box.height == 4.0
    # The clockwise triangle is stored counter-clockwise, first vertex kept.
    cw = TRIANGLE["vertices"][::-1]
    assert triangle.vertices == tuple(map(tuple, [cw[0], cw[2], cw[1]]))
    x, y = np.array(triangle.vertices).T
    assert float(x @ np.roll(y, -1) - y @ np.roll(x, -1)) > 0
    # Round trip (written as polygons after the discs).
    text = scenario_to_toml(s)
    assert text.count('type = "polygon"') == 2
    again = parse_scenario(tomllib.loads(text), source=s.source)
    assert again == s


def test_disc_scenarios_are_written_as_before() -> None:
    """Explicit type = "disc" is the default; the writer's disc blocks keep
    their three keys (a sweep folder's fingerprint is this text)."""
    paper = load_scenario()
    text = scenario_to_toml(paper)
    assert "type" not in text and paper.polygon_obstacles == ()
    blocks = text.split("[[obstacles]]")[1:]
    assert len(blocks) == 3
    for block in blocks:
        keys = [line.split(" = ")[0] for line in block.strip().splitlines()[:3]]
        assert keys == ["center", "radius", "height"]
    data = copy.deepcopy(BASE)
    for entry in data["obstacles"]:
        entry["type"] = "disc"
    assert parse_scenario(data).obstacles == parse_scenario(BASE).obstacles


def test_physics_flies_polygon_obstacles(tmp_path: Path) -> None:
    """``mjsim fly`` takes box and polygon obstacles (the MJCF models them,
    tests/test_model.py): a short run exits 0 and measures one clearance per
    obstacle, discs then boxes and polygons, the box's from its corners."""
    import json

    import numpy as np

    from controllers.convex import convex_polygon, ring_distances
    from mjsim.cli import main

    path = write(tmp_path, with_obstacle(BOX))
    s = load_scenario(path)
    out = tmp_path / "out"
    assert main(["fly", str(path), "--out", str(out), "--duration", "0.1"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    clearances = metrics["obstacle_clearance_min_m"]
    assert len(clearances) == len(s.obstacles) + 1
    c, si = math.cos(0.3), math.sin(0.3)
    corners = [(6.0 + c * x - si * y, 4.0 + si * x + c * y)
               for x, y in ((-0.5, -0.3), (0.5, -0.3), (0.5, 0.3), (-0.5, 0.3))]
    start = ring_distances(s.formation.array[None], convex_polygon(corners))[0]
    # 0.1 s at <= 1 m/s per UAV: within 0.1 m of the start's clearance.
    assert abs(clearances[-1] - float(start)) <= 0.1 and clearances[-1] <= float(start) + 1e-9
    assert np.isfinite(clearances).all()


def test_integers_are_numbers(tmp_path: Path) -> None:
    s = load_scenario(write(tmp_path, changed("guidance.eta", 5)))
    assert s.guidance.eta == 5.0 and isinstance(s.guidance.eta, float)


def test_no_obstacles_is_valid() -> None:
    data = copy.deepcopy(BASE)
    del data["obstacles"]
    assert parse_scenario(data).obstacles == ()


# ---------------------------------------------------------------- with_overrides


def test_with_overrides_applies_and_keeps_the_original() -> None:
    paper = load_scenario()
    heavier = paper.with_overrides(**{"payload.mass": 2.0, "guidance.gamma": 20.0})
    assert heavier.payload.mass == 2.0 and heavier.guidance.gamma == 20.0
    assert paper.payload.mass == 1.0 and paper.guidance.gamma == 10.0
    assert heavier.obstacles == paper.obstacles


@pytest.mark.parametrize("changes, fragment", [
    ({"guidance.delta_max": 4.5}, "guidance.delta_max: must be < 2 d = 4.0 m (got 4.5)"),
    ({"payload.mass": -0.5}, "payload.mass: must be >= 0 (got -0.5)"),
    ({"sim.duration": 0.0}, "sim.duration: must be positive (got 0.0)"),
    ({"guidance.control_rate": 300.0}, "guidance.control_rate: control period 1/300.0 s"),
    ({"guidance.delta_min": 3.0}, "formation.positions: start not in the safe set: |p_13|"),
    ({"formation.positions": tuple(tuple(q) for q in BOWTIE)},
     "formation.positions: must be a convex ring in ring order"),
    ({"escape.mode": "maybe"}, "escape.mode: must be one of route, off (got 'maybe')"),
    ({"escape.max_replans": 2.5}, "escape.max_replans: must be a whole number >= 0 (got 2.5)"),
    ({"escape.stall_window": 0.0}, "escape.stall_window: must be positive (got 0.0)"),
    ({"escape.detour_weight": -1.0}, "escape.detour_weight: must be >= 0 (got -1.0)"),
    ({"escape.max_backout": -0.5}, "escape.max_backout: must be >= 0 (got -0.5)"),
])
def test_with_overrides_revalidates(changes: dict[str, Any], fragment: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario().with_overrides(**changes)
    assert fragment in str(info.value)


@pytest.mark.parametrize("changes, fragment", [
    ({"guidance.gamma": math.inf}, "guidance.gamma: must be finite"),
    ({"sim.duration": math.nan}, "sim.duration: must be "),
    ({"guidance.eta": "five"}, "guidance.eta: expected a number"),
    ({"guidance.etta": 5.0}, "guidance.etta: unknown key"),
    ({"physics.g": 9.81}, "physics: unknown key"),
])
def test_with_overrides_checks_like_the_file_parser(changes: dict[str, Any],
                                                    fragment: str) -> None:
    """An override must pass the same checks as the same key in a TOML file."""
    with pytest.raises(ScenarioError) as info:
        load_scenario().with_overrides(**changes)
    assert fragment in str(info.value)
