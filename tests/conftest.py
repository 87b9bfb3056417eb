"""Shared fixtures: the robot model and seeded generators."""

from __future__ import annotations

import numpy as np
import pytest

from common import robots


@pytest.fixture
def model() -> robots.RobotModel:
    return robots.get_model("thesis")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
