"""mjsim.generator: determinism, the prefix property, validity, the documented
clearances (checked with geometry written here), option errors (exit 2)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mjsim import cli
from mjsim.generator import (
    GeneratorError,
    GeneratorOptions,
    generate_scenario,
    generate_scenarios,
    write_scenarios,
)
from mjsim.scenario import Scenario, load_scenario, parse_scenario, scenario_to_toml

N = 40
SEED = 11


@pytest.fixture(scope="module")
def scenarios(paper: Scenario) -> list[Scenario]:
    return generate_scenarios(paper, GeneratorOptions(), N, SEED)


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point q to the segment ab."""
    ab = b - a
    s = min(1.0, max(0.0, float(np.dot(q - a, ab) / np.dot(ab, ab))))
    return float(np.hypot(*(a + s * ab - q)))


def _inside(q: np.ndarray, ring: np.ndarray) -> bool:
    """q strictly inside a convex ring (either orientation): all edge cross products agree."""
    signs = [np.sign((b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0]))
             for a, b in zip(ring, np.roll(ring, -1, axis=0))]
    return all(s > 0 for s in signs) or all(s < 0 for s in signs)


def _polygon_distance(q: np.ndarray, ring: np.ndarray) -> float:
    """Distance from q to the filled polygon (0 inside), by brute force over the edges."""
    if _inside(q, ring):
        return 0.0
    return min(_segment_distance(q, a, b) for a, b in zip(ring, np.roll(ring, -1, axis=0)))


def test_same_seed_same_scenarios_and_prefix(paper: Scenario,
                                             scenarios: list[Scenario]) -> None:
    again = generate_scenarios(paper, GeneratorOptions(), N, SEED)
    assert [scenario_to_toml(s) for s in again] == [scenario_to_toml(s) for s in scenarios]
    prefix = generate_scenarios(paper, GeneratorOptions(), 7, SEED)
    assert [scenario_to_toml(s) for s in prefix] == [scenario_to_toml(s) for s in scenarios[:7]]
    assert scenario_to_toml(generate_scenario(paper, GeneratorOptions(), SEED, 23)) \
        == scenario_to_toml(scenarios[23])
    other = generate_scenarios(paper, GeneratorOptions(), 7, SEED + 1)
    assert all(a.obstacles != b.obstacles for a, b in zip(other, scenarios))
    assert len({s.name for s in scenarios}) == N and scenarios[3].name == f"seed{SEED}-0003"


def test_every_scenario_is_valid_and_keeps_the_base_settings(
        paper: Scenario, scenarios: list[Scenario], tmp_path: Path) -> None:
    paths = write_scenarios(scenarios, tmp_path)
    for scenario, path in zip(scenarios, paths):
        assert path == tmp_path / f"{scenario.name}.toml"
        loaded = load_scenario(path)  # the parser validates it again from the file
        assert scenario_to_toml(loaded) == scenario_to_toml(scenario)
        for section in ("guidance", "safety", "payload", "flight", "sim"):
            assert getattr(scenario, section) == getattr(paper, section)
        assert scenario.target.standoff_radius == paper.target.standoff_radius
        raw = tomllib.loads(path.read_text())
        assert parse_scenario(raw).obstacles == scenario.obstacles


def test_draws_stay_in_their_ranges(scenarios: list[Scenario]) -> None:
    o = GeneratorOptions()
    counts = set()
    for s in scenarios:
        p = s.formation.array
        edges = np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1)
        np.testing.assert_allclose(edges, 2.0, atol=1e-12)  # the paper's d
        np.testing.assert_allclose(p.mean(axis=0), o.start_center, atol=1e-12)
        # UAV 2 -> 3 runs along +x in the paper's square; rotated by the heading.
        heading = math.atan2(p[2, 1] - p[1, 1], p[2, 0] - p[1, 0])
        assert abs(heading) <= o.max_heading
        x, y = s.target.position
        assert o.target_region[0] <= x <= o.target_region[1]
        assert o.target_region[2] <= y <= o.target_region[3]
        counts.add(len(s.obstacles))
        for ob in s.obstacles:
            assert o.obstacle_radius[0] <= ob.radius <= o.obstacle_radius[1]
            assert o.obstacle_region[0] <= ob.center[0] <= o.obstacle_region[1]
            assert o.obstacle_region[2] <= ob.center[1] <= o.obstacle_region[3]
    assert counts == {2, 3, 4, 5}
    headings = [math.atan2(*(s.formation.array[2] - s.formation.array[1])[::-1])
                for s in scenarios]
    assert max(headings) > 0.2 and min(headings) < -0.2  # the whole range is used


WHOLE_FIELD = GeneratorOptions(obstacle_region=(0.0, 12.0, 0.0, 8.0), obstacle_gap=0.05)
"""Obstacles anywhere, start square and standoff circle included: every rule must bind."""


@pytest.mark.parametrize("options", [GeneratorOptions(), WHOLE_FIELD], ids=["default", "field"])
def test_documented_clearances_hold(paper: Scenario, options: GeneratorOptions) -> None:
    """C = obstacle_margin + vehicle_radius + clearance_extra (0.28 m) from the start
    polygon and outside the standoff circle; obstacle surfaces obstacle_gap apart."""
    clearance = paper.safety.obstacle_margin + paper.safety.vehicle_radius + 0.1
    assert clearance == pytest.approx(0.28)
    closest = {"start": math.inf, "target": math.inf, "gap": math.inf}
    for s in generate_scenarios(paper, options, N, SEED):
        ring = s.formation.array
        target = np.array(s.target.position)
        for k, ob in enumerate(s.obstacles):
            c = np.array(ob.center)
            to_start = _polygon_distance(c, ring) - ob.radius
            assert to_start >= clearance - 1e-12, (s.name, k, to_start)
            for vertex in ring:  # the hardpoints, for the vehicle discs
                assert np.hypot(*(vertex - c)) - ob.radius >= clearance - 1e-12
            to_target = np.hypot(*(c - target)) - ob.radius - s.target.standoff_radius
            assert to_target >= clearance - 1e-12, (s.name, k, to_target)
            for other in s.obstacles[k + 1:]:
                gap = np.hypot(*(c - np.array(other.center))) - ob.radius - other.radius
                assert gap >= options.obstacle_gap - 1e-12, (s.name, k, gap)
                closest["gap"] = min(closest["gap"], gap)
            closest["start"] = min(closest["start"], to_start)
            closest["target"] = min(closest["target"], to_target)
    if options is WHOLE_FIELD:  # the rules bind: draws do come that close
        assert closest["start"] < clearance + 0.05 and closest["target"] < clearance + 0.05
        assert closest["gap"] < options.obstacle_gap + 0.05


def test_options_change_the_draws(paper: Scenario) -> None:
    options = GeneratorOptions(obstacle_count=(1, 1), obstacle_radius=(0.5, 0.5),
                               max_heading=0.0, target_region=(10, 10, 4, 4))
    for s in generate_scenarios(paper, options, 5, 0):
        assert len(s.obstacles) == 1 and s.obstacles[0].radius == 0.5
        assert s.target.position == (10.0, 4.0)
        np.testing.assert_allclose(s.formation.array, paper.formation.array, atol=1e-12)


@pytest.mark.parametrize("kwargs, option", [
    ({"obstacle_count": (5, 2)}, "--obstacles"),
    ({"obstacle_count": (-1, 2)}, "--obstacles"),
    ({"obstacle_radius": (0.0, 1.0)}, "--obstacle-radius"),
    ({"obstacle_radius": (1.0, 0.5)}, "--obstacle-radius"),
    ({"obstacle_region": (5.0, 4.0, 0.0, 1.0)}, "--obstacle-region"),
    ({"target_region": (0.0, 1.0, math.nan, 1.0)}, "--target-region"),
    ({"max_heading": -0.1}, "--max-heading"),
    ({"obstacle_gap": -0.1}, "--obstacle-gap"),
    ({"clearance_extra": math.inf}, "--clearance-extra"),
])
def test_bad_options_name_the_option(kwargs: dict, option: str) -> None:
    with pytest.raises(GeneratorError) as info:
        GeneratorOptions(**kwargs)
    assert str(info.value).startswith(f"{option}: ") and "\n" not in str(info.value)


def test_infeasible_options_are_reported(paper: Scenario) -> None:
    crowded = GeneratorOptions(obstacle_count=(3, 3), obstacle_region=(5.0, 5.1, 4.0, 4.1))
    with pytest.raises(GeneratorError, match=r"^--obstacle-region: no room for 3 obstacles"):
        generate_scenarios(paper, crowded, 1, 0)


@pytest.mark.parametrize("argv, option", [
    (["--n", "3", "--obstacles", "5,2"], "--obstacles"),
    (["--n", "3", "--obstacles", "2.5,3"], "--obstacles"),
    (["--n", "3", "--obstacle-radius", "0.3"], "--obstacle-radius"),
    (["--n", "3", "--obstacle-region", "a,b,c,d"], "--obstacle-region"),
    (["--n", "3", "--target-region", "9,8,1,2"], "--target-region"),
    (["--n", "3", "--max-heading=-1"], "--max-heading"),
    (["--n", "3", "--start-center", "1,2,3"], "--start-center"),
    (["--n", "3", "--obstacle-gap=-1"], "--obstacle-gap"),
    (["--n", "3", "--obstacles", "4,4", "--obstacle-region", "5,5.1,4,4.1"],
     "--obstacle-region"),
    (["--n", "0"], "--n"),
    (["--n", "two"], "--n"),
    (["--n", "3", "--seed=-2"], "--seed"),
    (["--seed", "1"], "--n"),
    (["--n", "2", "--base", "missing.toml"], "--base"),
    (["--n", "3", "--obstacle-types", "box,cube"], "--obstacle-types"),
    (["--n", "3", "--obstacle-types", "box,box"], "--obstacle-types"),
    (["--n", "3", "--obstacle-types", ""], "--obstacle-types"),
    (["--n", "3", "--obstacle-types", "circle,"], "--obstacle-types"),
])
def test_cli_option_errors_exit_2_before_any_work(
        argv: list[str], option: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert cli.main(["campaign", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {option}: ") and err.count("\n") == 1, err
    assert not out.exists()


# ---------------------------------------------------------------- obstacle types


CIRCLE_DIGESTS = {
    1: "71543e877162240fef6ff6dc42d383157f709b498779cdaf51cea7c6e896fb7a",
    2: "ef2206b59ce2739e36e27f64acb471e4a60f2742ed4e6629fed2ce82f821d93a",
    7: "61134bf6614dcf1c8c507a0a687f0c4a14783d52b1943f44f975f186e67c8579",
}
"""SHA-256 of what the generator draws in the TOMLs of scenarios 0..5 of each
seed (paper base, default options), concatenated: each file up to its
[guidance] table (name, formation, target, obstacles; the tables after it
are the base scenario's, and grow with the schema). Computed with the
generator of commit 2002c08, before --obstacle-types."""
OPTIONS_DIGEST = "07c649c2e5b3444917147d075b2639cd44e19448c667a0e9adfecf7dfb44bba8"
"""SHA-256 of GeneratorOptions().to_toml() before --obstacle-types (a campaign
folder's settings: an older circle campaign must still be accepted)."""

MIXED = GeneratorOptions(obstacle_types=("circle", "box", "polygon"))


@pytest.mark.parametrize("seed", sorted(CIRCLE_DIGESTS))
def test_default_circle_scenarios_are_byte_identical_to_before(paper: Scenario, seed: int,
                                                                tmp_path: Path) -> None:
    import hashlib

    paths = write_scenarios(generate_scenarios(paper, GeneratorOptions(), 6, seed), tmp_path)
    drawn = [p.read_bytes().split(b"\n[guidance]")[0] for p in paths]
    assert all(b"[[obstacles]]" in d and b"[safety]" not in d for d in drawn)
    digest = hashlib.sha256(b"".join(drawn)).hexdigest()
    assert digest == CIRCLE_DIGESTS[seed]
    explicit = GeneratorOptions(obstacle_types=("circle",))
    assert [scenario_to_toml(s) for s in generate_scenarios(paper, explicit, 6, seed)] \
        == [p.read_text() for p in paths]
    assert hashlib.sha256(GeneratorOptions().to_toml().encode()).hexdigest() == OPTIONS_DIGEST


def _boundary(vertices: np.ndarray, spacing: float = 1e-3) -> np.ndarray:
    """Points every <= ``spacing`` m along a closed polygon's boundary (N, 2)."""
    out = []
    for a, b in zip(vertices, np.roll(vertices, -1, axis=0)):
        n = max(1, int(math.ceil(np.hypot(*(b - a)) / spacing)))
        out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(out)


def _shape_distance(q: np.ndarray, shape: tuple) -> np.ndarray:
    """Signed distance from points q (..., 2) to a disc ("disc", centre, r) or a
    filled convex polygon ("poly", V): brute force, vectorized."""
    from test_polygon_runs import brute_point_sd

    if shape[0] == "disc":
        return np.hypot(*(q - shape[1]).T) - shape[2]
    return brute_point_sd(q, shape[1])


def _outline(shape: tuple, spacing: float = 1e-3) -> np.ndarray:
    if shape[0] == "poly":
        return _boundary(shape[1], spacing)
    t = np.linspace(0.0, 2 * np.pi, int(2 * np.pi * shape[2] / spacing) + 1)
    return shape[1] + shape[2] * np.stack([np.cos(t), np.sin(t)], axis=1)


def test_mixed_types_are_valid_convex_and_keep_the_clearances(paper: Scenario) -> None:
    """All three types occur; each scenario re-parses to itself; boxes and polygons
    are convex (every vertex on one side of every edge) with sizes in the
    documented ranges; start, standoff and gap rules by brute force on the
    boundaries (1 mm sampling, so 1 mm of tolerance)."""
    from test_polygon_runs import brute_point_sd

    clearance = paper.safety.obstacle_margin + paper.safety.vehicle_radius + 0.1
    low, high = MIXED.obstacle_radius
    seen = {"circle": 0, "box": 0, "polygon": 0}
    for s in generate_scenarios(paper, MIXED, 30, 2):
        assert parse_scenario(tomllib.loads(scenario_to_toml(s)), source=s.source) == s
        shapes = [("disc", np.array(o.center), o.radius) for o in s.obstacles]
        seen["circle"] += len(s.obstacles)
        for polygon in s.polygon_obstacles:
            v = np.array(polygon.vertices)
            for a, b in zip(v, np.roll(v, -1, axis=0)):
                cross = (b[0] - a[0]) * (v[:, 1] - a[1]) - (b[1] - a[1]) * (v[:, 0] - a[0])
                assert np.all(cross >= -1e-12)  # counter-clockwise and convex
            sides = np.hypot(*(np.roll(v, -1, axis=0) - v).T)
            diameter = max(np.hypot(*(p - q)) for p in v for q in v)
            if len(v) == 4 and abs((v[1] - v[0]) @ (v[2] - v[1])) < 1e-9:
                seen["box"] += 1
                assert np.all(sides >= 2 * low - 1e-9) and np.all(sides <= 2 * high + 1e-9)
            else:
                seen["polygon"] += 1
                assert 3 <= len(v) <= 7 and diameter <= 2 * high + 1e-9
            shapes.append(("poly", v))
        ring, target = s.formation.array, np.array(s.target.position)
        for k, shape in enumerate(shapes):
            outline = _outline(shape)
            assert brute_point_sd(outline, ring).min() >= clearance - 1e-3, (s.name, k)
            assert _shape_distance(ring, shape).min() >= clearance - 1e-12
            assert float(_shape_distance(target[None], shape)[0]) \
                >= s.target.standoff_radius + clearance - 1e-12
            for other in shapes[k + 1:]:
                assert _shape_distance(outline, other).min() >= MIXED.obstacle_gap - 1e-3
    assert min(seen.values()) >= 5, seen


@pytest.mark.parametrize("kind", ["box", "polygon"])
def test_a_single_type_draws_only_that_type(paper: Scenario, kind: str) -> None:
    for s in generate_scenarios(paper, GeneratorOptions(obstacle_types=(kind,)), 8, 3):
        assert not s.obstacles and s.polygon_obstacles
        boxes = [len(o.vertices) == 4 and abs(np.subtract(o.vertices[1], o.vertices[0])
                                              @ np.subtract(o.vertices[2], o.vertices[1])) < 1e-9
                 for o in s.polygon_obstacles]
        assert all(boxes) if kind == "box" else not all(boxes)


def test_obstacle_types_reach_the_campaign_settings(paper: Scenario) -> None:
    assert 'obstacle_types = ["circle", "box", "polygon"]' in MIXED.to_toml()
    assert "obstacle_types" not in GeneratorOptions().to_toml()
    assert tomllib.loads(MIXED.to_toml())["generator"]["obstacle_types"] == list(
        MIXED.obstacle_types)


def test_obstacle_types_is_refused_with_a_scenario_folder(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "mine"
    folder.mkdir()
    out = tmp_path / "out"
    assert cli.main(["campaign", "--scenarios", str(folder), "--obstacle-types", "box",
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --obstacle-types: not used with --scenarios") \
        and err.count("\n") == 1, err
    assert not out.exists()
