"""The draws that start a run (Table 5.2), shared by the in-process harness and the Zenoh components.

Every component of a run computes the same start from ``(robot, seed, rep)``: the true model, the
nominal (wrong) initial DH estimate, the initial arm pose and the test configurations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common import robots

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RunStart:
    """True model, initial estimate, per-parameter error widths, initial pose, test configurations."""

    truth: robots.RobotModel
    x0: Array
    widths: Array
    q0: Array
    q_test: Array


def draw_start(
    robot: str, seed: int, rep: int, linear_width_m: float = 0.046, angular_width_deg: float = 54.0, n_test: int = 300
) -> RunStart:
    """Initial DH parameters uniform around the truth (widths 46 mm / 54 deg) and a random initial pose."""
    truth = robots.get_model(robot)
    rng = np.random.default_rng([seed, rep, 0])
    widths = robots.initial_error_widths(truth.n_joints, linear_width_m, np.radians(angular_width_deg))
    x0 = truth.x + (rng.random(truth.n_params) - 0.5) * widths
    q0 = truth.random_joints(rng)
    q_test = truth.random_joints(rng, n_test)
    return RunStart(truth, x0, np.where(widths > 0, widths, 1e-6), q0, q_test)


def noise_rng(seed: int, rep: int, seq: int) -> np.random.Generator:
    """The measurement-noise stream of sample ``seq``: the same draw however often it is retried."""
    return np.random.default_rng([seed, rep, 1, seq])


def planner_rng(seed: int, rep: int, seq: int) -> np.random.Generator:
    """The planner's random stream for the decision of sample ``seq`` (Random method)."""
    return np.random.default_rng([seed, rep, 2, seq])
