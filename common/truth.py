"""The truth: the arm the simulator renders and the metrics measure against. Nothing that plans or
estimates imports this module (a test holds ``components/planner``, ``components/estimator`` and
``components/vision`` to it).

In the geometric setting the truth is the published table (the thesis's protocol; the robot starts from
an estimate 46 mm / 54 deg off it). In the graphical setting it is the URDF's arm, worn by a seeded
:class:`~components.simulator.scene.Wear` unless the run says ``--no-wear`` (then nominal = truth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common import robots
from common.run_start import start_stream

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RunTruth:
    """The true arm of a run (before any change) and the test configurations the metrics average over."""

    arm: robots.RobotModel
    q_test: Array
    label: str  # how the truth relates to the robot's nominal model, for every table that reports it


def draw_truth(
    robot: str, seed: int, rep: int, n_test: int = 300, arm: robots.RobotModel | None = None, label: str = ""
) -> RunTruth:
    """The run's truth: ``arm`` (a worn arm the simulator built) or the published table, and the test poses."""
    table, _, _, rng = start_stream(robot, seed, rep)
    q_test = table.random_joints(rng, n_test)
    if arm is None:
        arm = table
        label = label or "nominal = truth (the published table)"
    return RunTruth(arm, q_test, label)
