"""Comparison metrics of thesis 4.4: mean position error (4.5), mean orientation error (4.6-4.7) and
accumulated L1 joint movement (4.8)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common import dh
from common.robots import Chain
from common.rotations import rotation_angle

Array = NDArray[np.float64]


def pose_errors(model: Chain, x_true: Array, x_est: Array, q_test: Array) -> tuple[float, float]:
    """Mean position error (mm, 4.5) and mean orientation error (deg, 4.6-4.7) over ``q_test`` (N, n)."""
    t_true = dh.forward_kinematics(q_test, x_true, model.base, model.tool, model.kinds)
    t_est = dh.forward_kinematics(q_test, x_est, model.base, model.tool, model.kinds)
    pos = np.linalg.norm(t_true[:, :3, 3] - t_est[:, :3, 3], axis=-1)
    ori = rotation_angle(t_true[:, :3, :3], t_est[:, :3, :3])
    return float(pos.mean() * 1000.0), float(np.degrees(ori).mean())


def joint_movement_deg(q_from: Array, q_to: Array) -> float:
    """The L1 joint movement of one step of (4.8), in degrees."""
    return float(np.degrees(np.abs(np.asarray(q_to) - np.asarray(q_from)).sum()))


def accumulated_movement_deg(trajectory: Array) -> Array:
    """(4.8) at every iteration of a trajectory ``(K+1, n)`` whose first row is the initial pose."""
    steps = np.degrees(np.abs(np.diff(np.asarray(trajectory), axis=0)).sum(axis=1))
    return np.concatenate([[0.0], np.cumsum(steps)])
