"""The draws that start a run (Table 5.2): what the robot knows when it starts, and nothing more.

Every component of a run computes the same start from ``(robot, seed, rep, setting)``: the robot's
description (structure, limits, nominal model), the initial DH estimate (uniform around the published
table, widths 46 mm / 54 deg), the initial arm pose. The arm the simulator renders is not here: it is
:mod:`common.truth`'s, which only the simulator and the metrics import.

The nominal model in the description is the robot's factory kinematics where it has one that is not its
truth: in the graphical setting the unworn URDF (the rendered arm is worn unless ``--no-wear``, which is
the thesis's case of nominal = truth, labelled so). In the geometric setting of the thesis the published
table is the truth itself, so the robot's only belief is its initial estimate, and that is its nominal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common import robots

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RunStart:
    """The robot's description, its initial estimate, the per-parameter error widths, its initial pose."""

    robot: robots.RobotDescription
    x0: Array
    widths: Array
    q0: Array


def start_stream(robot: str, seed: int, rep: int) -> tuple[robots.RobotModel, Array, Array, np.random.Generator]:
    """The published model, the initial error's uniform draw, the initial pose and the stream they came from.

    One stream, so that :mod:`common.truth` draws its test configurations after these, as it always has.
    """
    table = robots.get_model(robot)
    rng = np.random.default_rng([seed, rep, 0])
    u = rng.random(table.n_params) - 0.5
    q0 = table.random_joints(rng)
    return table, u, q0, rng


def draw_start(
    robot: str,
    seed: int,
    rep: int,
    linear_width_m: float = 0.046,
    angular_width_deg: float = 54.0,
    setting: str = "geometric",
) -> RunStart:
    """Initial DH parameters uniform around the published table (widths 46 mm / 54 deg), a random pose."""
    table, u, q0, _ = start_stream(robot, seed, rep)
    widths = robots.initial_error_widths(table.n_joints, linear_width_m, np.radians(angular_width_deg), table.kinds)
    x0 = table.x + u * widths
    nominal = table.x if setting == "graphical" else x0
    return RunStart(table.describe(nominal), x0, np.where(widths > 0, widths, 1e-6), q0)


def noise_rng(seed: int, rep: int, seq: int) -> np.random.Generator:
    """The measurement-noise stream of sample ``seq``: the same draw however often it is retried."""
    return np.random.default_rng([seed, rep, 1, seq])


def planner_rng(seed: int, rep: int, seq: int) -> np.random.Generator:
    """The planner's random stream for the decision of sample ``seq`` (Random method)."""
    return np.random.default_rng([seed, rep, 2, seq])
