"""Shared fixtures: the paper scenario and one kinematic run of it (~2 s, done once)."""

from __future__ import annotations

import pytest

from mjsim.kinematic import run_kinematic
from mjsim.runlog import RunLog
from mjsim.scenario import Scenario, load_scenario


@pytest.fixture(scope="session")
def paper() -> Scenario:
    """The shipped Section IV scenario."""
    return load_scenario()


@pytest.fixture(scope="session")
def paper_log(paper: Scenario) -> RunLog:
    """The full 100 s kinematic run of the paper scenario, eq. (19) as printed."""
    return run_kinematic(paper)
