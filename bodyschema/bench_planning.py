"""The graphical planner's decision time (``bodyschema bench``): the cost is mostly the visibility and noise
prediction for each batch of candidates, the detection table over the hand pose's sigma points (mono) or
each eye's table from where the fixating head puts it (both eyes). No rendering: SAPIEN is not needed."""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def graphical_decision_figures(decisions: int) -> list[Any]:
    """Median AL decision time with the graphical setting's noise model, mono and stereo, from the prior
    shrinking by halves (the early decisions predict from the factory model, the later from the estimate)."""
    from bodyschema.bench import Figure
    from bodyschema.calibration import RunConfig, draw_start
    from common.gaze import HeadKinematics
    from common.markers import icub_hand_layout
    from common.planner_noise import planner_marker_noise
    from common.priors import initial_covariance, nominal_covariance
    from components.planner.core import ACost, PlannerConfig, criterion_weights, plan, prediction_state
    from components.planner.outcomes import Outcomes
    from components.planner.recalibration import VisibilityCalibration

    config = RunConfig(robot="urdf", setting="graphical", seed=7740)
    start = draw_start(config, 0)
    robot, head, layout = start.robot, HeadKinematics(), icub_hand_layout()
    p0 = initial_covariance(start.widths, config.prior)
    weights = criterion_weights(robot, p0, "scaled")
    outcomes = Outcomes(robot, None, VisibilityCalibration())
    figures = []
    for eyes in ("right", "both"):
        noise = planner_marker_noise(eyes, "detection", marker_noise=config.marker_noise, head=head, layout=layout)
        rng = np.random.default_rng(1)
        times = []
        for i in range(decisions + 1):  # the first one warms the compiled code up
            q = robot.random_joints(rng)
            x, p = start.x0 + rng.normal(size=start.x0.size) * 1e-3, p0 * 0.5 ** (i % 6)
            cost = ACost(
                robot,
                x,
                p,
                weights,
                outcomes.planning_noise(noise),
                x_noise=prediction_state(robot, x, p, q),
                p_noise=nominal_covariance(robot.n_joints, kinds=robot.kinds),
            )
            t0 = time.perf_counter()
            plan(robot, cost, q, PlannerConfig("al"), np.random.default_rng(i))
            times.append(time.perf_counter() - t0)
        ms = float(np.median(times[1:]) * 1e3)
        note = "sigma points of the hand pose" if noise.left_eye is None else "each eye's table from the fixated eyes"
        figures.append(Figure(f"graphical planner decision, AL, eyes {eyes} (median)", ms, "ms", "printed", None, note))
    return figures
