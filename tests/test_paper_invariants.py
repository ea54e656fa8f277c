"""CI twin of the 100 s paper invariants (tests/test_physics.py, ``-m slow``).

The default physics run of the paper scenario, first 25 s: through the
squeeze between O1 and O2/O3 (t ~ 3-12 s), the dwell at the saddle and the
closest pass of O3 (t = 23.0 s). Every extreme of the README's 100 s
"default" column is reached within these 25 s (measured: the same numbers
to every printed digit), so the README's headline physics results are
checked in CI, not only under ``-m slow``.

A minimum over the first 25 s can only be >= the 100 s minimum and a
maximum only <=, so each threshold below is the README's printed value
moved by half a unit of its last printed digit (the rounding it was printed
with). Measured 2026-12-17 with the lag compensation (safety.lag_compensation
= 0.08 s) and without the escape layer; a guidance change re-baselines these
constants together with the README's table.
"""

from __future__ import annotations

import numpy as np
import pytest

from mjsim.metrics import compute_metrics
from mjsim.physics import PhysicsOptions, run_physics
from mjsim.scenario import load_scenario

PREFIX_S = 25.0
"""Simulated time: the squeeze, the dwell and O3's closest pass [s]."""

# README, "Physics plant: what Assumption 1 costs", column "default" (100 s):
PAYLOAD_CLEARANCE_MIN_M = (0.129 - 0.0005, 0.086 - 0.0005, 0.096 - 0.0005)
"""'payload clearance min (O1, O2, O3) | 0.129, 0.086, 0.096 m'."""

HARDPOINT_CLEARANCE_MIN_M = (0.190 - 0.0005, 0.153 - 0.0005, 0.177 - 0.0005)
"""'hardpoint clearance min | 0.190, 0.153, 0.177 m'."""

EDGE_DRIFT_3D_MAX_M = 7.2e-6 + 0.05e-6
"""'3-D edge drift max (ball-joint anchors) | 7.2e-6 m'."""

EDGE_DRIFT_XY_MAX_M = 4.1e-4 + 0.05e-4
"""'xy edge drift max (what the QP sees) | 4.1e-4 m'."""

DIAG13_RANGE_M = (2.828 - 0.0005, 3.840 + 0.0005)
"""'|p_13| range | 2.828 .. 3.840 m'; within the paper's [delta_min, delta_max]."""

ALTITUDE_ERROR_MAX_M = 0.032 + 0.0005
"""'rotor saturation / altitude error max | 0.18 % / 0.032 m'."""

CENTROID_ERROR_AT_PREFIX_END_M = 1.5
"""Progress: past the squeeze and the dwell, the centroid is 1.20 m from the
target at 25 s (measured; 3.4 m at 10 s) and converges by 100 s (README:
0.030 m)."""


@pytest.fixture(scope="module")
def prefix():
    # The README's column is the paper's route, flown without the escape layer
    # (which leaves the O2-O3 saddle at 8.3 s for a route round O2; README,
    # "Escaping the QP's equilibria").
    scenario = load_scenario().with_overrides(**{"escape.mode": "off"})
    log = run_physics(scenario, PhysicsOptions(duration=PREFIX_S, record_state=False))
    return scenario, log, compute_metrics(log, scenario)


def test_no_contact_and_no_qp_failure(prefix) -> None:
    _, log, metrics = prefix
    assert metrics["unstable"] is False, log.events
    assert metrics["collisions"] == 0
    assert metrics["qp_failures"] == 0
    assert metrics["duration_s"] == pytest.approx(PREFIX_S)


def test_clearances_at_least_the_readmes(prefix) -> None:
    _, log, metrics = prefix
    np.testing.assert_array_less(PAYLOAD_CLEARANCE_MIN_M, metrics["obstacle_clearance_min_m"])
    np.testing.assert_array_less(HARDPOINT_CLEARANCE_MIN_M, metrics["hardpoint_clearance_min_m"])
    # The paper's own barrier, on the MuJoCo state at every sample.
    assert log.h_obstacle.min() > 0


def test_edge_drift_shape_and_altitude_within_the_readmes(prefix) -> None:
    scenario, _, metrics = prefix
    assert metrics["edge_length_drift_max_m"] <= EDGE_DRIFT_3D_MAX_M
    assert metrics["edge_length_drift_xy_max_m"] <= EDGE_DRIFT_XY_MAX_M
    assert DIAG13_RANGE_M[0] <= metrics["diag13_min_m"]
    assert metrics["diag13_max_m"] <= DIAG13_RANGE_M[1]
    g = scenario.guidance
    assert g.delta_min <= metrics["diag13_min_m"] and metrics["diag13_max_m"] <= g.delta_max
    assert metrics["altitude_error_max_m"] <= ALTITUDE_ERROR_MAX_M


def test_the_formation_is_through_the_squeeze(prefix) -> None:
    _, _, metrics = prefix
    assert metrics["deadlock"] is False
    assert metrics["final_centroid_error_m"] <= CENTROID_ERROR_AT_PREFIX_END_M
