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

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import block_diag

from common import dh, robots
from common.priors import PriorKind, camera_prior, initial_covariance

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RunStart:
    """The robot's description, its initial estimate, the per-parameter error widths, its initial pose."""

    robot: robots.RobotDescription
    x0: Array
    widths: Array  # the links' (Table 5.2)
    q0: Array
    camera_prior: Array | None = None  # 6x6: where the robot estimates its fixed camera's pose

    def covariance(self, kind: PriorKind = "diagonal") -> Array:
        """P0: the links' prior of their widths (:func:`common.priors.initial_covariance`), and the camera's."""
        p = initial_covariance(self.widths, kind)
        return p if self.camera_prior is None else np.asarray(block_diag(p, self.camera_prior), dtype=float)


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
    camera: bool = False,
) -> RunStart:
    """Initial DH parameters uniform around the published table (widths 46 mm / 54 deg), a random pose;
    ``camera``: the state ends in the fixed camera's error, starting at none (the camera where described)."""
    table, u, q0, _ = start_stream(robot, seed, rep)
    widths = robots.initial_error_widths(table.n_joints, linear_width_m, np.radians(angular_width_deg), table.kinds)
    x0 = table.x + u * widths
    nominal = table.x if setting == "graphical" else x0
    prior = None
    if camera:
        from common.description import described_camera

        prior = camera_prior(described_camera(robot).t_base_cam)
        no_error = np.zeros(dh.CAMERA_PARAMS)  # the camera where described
        x0, nominal = np.concatenate([x0, no_error]), np.concatenate([nominal, no_error])
    return RunStart(table.describe(nominal), x0, np.where(widths > 0, widths, 1e-6), q0, prior)


def start_from_settings(settings: Mapping[str, Any]) -> RunStart:
    """What a component's settings say the robot knows (robot, seed, setting, and whether its state holds a
    fixed camera's pose: ``camera_estimate``, on by default, where a graphical arm has a camera beside it);
    a bad flag raises ValueError."""
    from common.description import has_fixed_camera
    from common.runtime import parse_flag

    robot, setting = str(settings["robot"]), str(settings.get("setting", "geometric"))
    try:
        flag = parse_flag(settings.get("camera_estimate", True))
    except ValueError as exc:
        raise ValueError(f"camera_estimate must be true or false: {exc}") from None
    camera = flag and setting == "graphical" and robot != "urdf" and has_fixed_camera(robot)
    return draw_start(robot, int(settings["seed"]), 0, setting=setting, camera=camera)


def noise_rng(seed: int, rep: int, seq: int) -> np.random.Generator:
    """The measurement-noise stream of sample ``seq``: the same draw however often it is retried."""
    return np.random.default_rng([seed, rep, 1, seq])


def planner_rng(seed: int, rep: int, seq: int) -> np.random.Generator:
    """The planner's random stream for the decision of sample ``seq`` (Random method)."""
    return np.random.default_rng([seed, rep, 2, seq])
