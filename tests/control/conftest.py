"""Shared fixtures: the SITL profile, its design, and controllers built once per session."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from companion.control import design as design_mod
from companion.control.config import ControlConfig, load_control_profile
from companion.control.nmpc import RobustNMPC, with_solver

ROOT = Path(__file__).resolve().parents[2]
PROFILE = ROOT / "config" / "sitl.yaml"


@pytest.fixture(scope="session")
def profile() -> tuple[ControlConfig, float]:
    """The SITL profile's control section, with a time limit no solve meets: these tests are
    about what the solver finds, on a host that may be busy (test_solve_budget tests the
    limit)."""
    control, desired = load_control_profile(PROFILE)
    return with_solver(control, time_limit_s=10.0), desired.height_m


@pytest.fixture(scope="session")
def paper_config(profile: tuple[ControlConfig, float]) -> ControlConfig:
    """The paper's problem: the SITL profile without the real-image constraint, qrqp."""
    control, _ = profile
    control = dataclasses.replace(
        control, visibility=dataclasses.replace(control.visibility, enabled=False)
    )
    return with_solver(control, qpsol="qrqp")


@pytest.fixture(scope="session")
def design(profile: tuple[ControlConfig, float]) -> design_mod.Design:
    control, z_star = profile
    # Computed afresh (not read from config/design): the tests check the design, not a file.
    return design_mod.design(control, z_star)


@pytest.fixture(scope="session")
def paper_nmpc(paper_config: ControlConfig, design: design_mod.Design) -> RobustNMPC:
    return RobustNMPC(paper_config, design)
