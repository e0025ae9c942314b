"""Shared test set-up: DDS stays on this host, on a domain of our own (docs/ARCHITECTURE.md, test environment).

The environment variables are set at import time, before any test module imports rclpy.
"""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "73")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO / "config" / "scenarios"
SCENARIO_NAMES = ("crossroad", "testroad")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def scenarios():
    """Both shipped scenarios, loaded once: name -> Scenario."""
    from idc_planning.scenario import load_scenario

    return {name: load_scenario(SCENARIO_DIR / f"{name}.yaml") for name in SCENARIO_NAMES}


@pytest.fixture(scope="session")
def crossroad(scenarios):
    return scenarios["crossroad"]
