"""Geometric simulator core (thesis 4.5.1): the true arm's exact pose plus Table 4.3 noise."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.noise import GeometricNoise
from common.observation import Observation
from common.robots import RobotModel

Array = NDArray[np.float64]


class GeometricSimulator:
    """Moves the true arm within its joint limits and reports the noisy hand pose."""

    def __init__(self, truth: RobotModel, noise: GeometricNoise, rng: np.random.Generator | None = None) -> None:
        self.truth = truth
        self.noise = noise
        self.rng = rng if rng is not None else np.random.default_rng()

    def true_pose(self, q: Array) -> Array:
        """Exact hand pose ``(4, 4)`` at joints ``q`` (clipped into the limits, as the arm is)."""
        from common import kernels  # the compiled chain: a tenth of numpy's per-call cost for one pose

        q = self.truth.clip(np.asarray(q, dtype=float))[None]
        poses, _ = kernels.pose_jacobian_batch(q, self.truth.x, self.truth.base, self.truth.tool)
        return poses[0]

    def observe(self, q: Array, rng: np.random.Generator | None = None) -> Observation:
        """One noisy observation of the hand at joints ``q``; the noise comes from ``rng`` (or the own stream)."""
        position, rotation = self.noise.sample(self.true_pose(q), self.rng if rng is None else rng)
        pose = np.eye(4)
        pose[:3, :3] = rotation
        return Observation(position, rotation, self.noise.pose_covariance(pose[None])[0])
