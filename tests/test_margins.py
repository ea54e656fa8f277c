"""The margin budget (controllers/margins.py) against the compiled vehicle."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from controllers.margins import footprint_bound, margin_budget
from controllers.vehicle import QuadrotorParams
from mjsim.assembly import BOOM_RADIUS
from mjsim.scenario import load_scenario


@pytest.fixture(scope="module")
def vehicle_model():
    from importlib.resources import as_file

    from mjsim.models import QUADROTOR, model_file

    with as_file(model_file(QUADROTOR)) as path:
        return mujoco.MjModel.from_xml_path(str(path))


def _rim_points(model) -> np.ndarray:
    """Points on the top and bottom rims of every rotor collision cylinder,
    relative to the hardpoint site, in the body frame, (K, 3) [m]."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    hardpoint = data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "hardpoint")]
    angles = np.linspace(0.0, 2 * math.pi, 361)
    points = []
    for k in range(4):
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"prop{k}")
        radius, half = model.geom_size[g, 0], model.geom_size[g, 1]
        center = data.geom_xpos[g]
        for z in (-half, half):
            ring = np.stack([radius * np.cos(angles), radius * np.sin(angles),
                             np.full_like(angles, z)], axis=1)
            points.append(center + ring - hardpoint)
    return np.concatenate(points)


def test_footprint_bound_is_the_largest_reach_over_every_tilt(vehicle_model) -> None:
    """Tilt the compiled vehicle's rotor rims about the hardpoint by every
    angle and axis: their horizontal reach never exceeds the bound, and
    comes within 0.5 mm of it."""
    params = QuadrotorParams()
    bound = footprint_bound(params.footprint_radius, params.rotor_top_height)
    rims = _rim_points(vehicle_model)
    reach = 0.0
    for axis_angle in np.linspace(0.0, 2 * math.pi, 24, endpoint=False):
        axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
        for tilt in np.linspace(0.0, math.pi / 2, 91):
            rot = np.zeros(9)
            mujoco.mju_axisAngle2Quat(quat := np.zeros(4), axis, tilt)
            mujoco.mju_quat2Mat(rot, quat)
            moved = rims @ rot.reshape(3, 3).T
            reach = max(reach, float(np.linalg.norm(moved[:, :2], axis=1).max()))
    assert reach <= bound + 1e-12
    assert reach >= bound - 5e-4


def test_default_margins_leave_a_tracking_allowance_on_both_rows() -> None:
    safety = load_scenario().safety
    params = QuadrotorParams()
    budget = margin_budget(safety.obstacle_margin, safety.vehicle_radius, BOOM_RADIUS,
                           params.footprint_radius, params.rotor_top_height)
    assert budget.polygon_tracking == pytest.approx(0.10 - 0.015)
    assert budget.vehicle_tracking == pytest.approx(0.18 - math.hypot(0.12, 0.075))
    assert budget.polygon_tracking > 0 and budget.vehicle_tracking > 0
    assert budget.kept(0.015, budget.footprint) and not budget.kept(0.0149, budget.footprint)
    assert not budget.kept(0.1, budget.footprint - 1e-4)
