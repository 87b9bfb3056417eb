"""Geometric simulator core (thesis 4.5.1): the true arm's exact pose plus Table 4.3 noise.

With a change (:mod:`common.changes`) the true arm is the one of the sample being taken: the caller
says which (``seq``, 1-based, as on the wire); without ``seq`` it is the arm as it was before any change.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.changes import Change, changed_model
from common.noise import GeometricNoise
from common.observation import Observation
from common.robots import RobotModel

Array = NDArray[np.float64]


class GeometricSimulator:
    """Moves the true arm within its joint limits and reports the noisy hand pose."""

    def __init__(
        self,
        truth: RobotModel,
        noise: GeometricNoise,
        rng: np.random.Generator | None = None,
        change: Change | None = None,
    ) -> None:
        self.truth = truth
        self.noise = noise
        self.rng = rng if rng is not None else np.random.default_rng()
        self.change = change

    def arm(self, seq: int | None = None) -> RobotModel:
        """The true arm when sample ``seq`` is taken (None or 0: before any sample)."""
        return changed_model(self.truth, self.change, 0 if seq is None else seq)

    def true_pose(self, q: Array, seq: int | None = None) -> Array:
        """Exact hand pose ``(4, 4)`` at joints ``q`` (clipped into the limits, as the arm is) at sample ``seq``."""
        from common import kernels  # the compiled chain: a tenth of numpy's per-call cost for one pose

        arm = self.arm(seq)
        q = arm.clip(np.asarray(q, dtype=float))[None]
        poses, _ = kernels.pose_jacobian_batch(q, arm.x, arm.kinds, arm.base, arm.tool)
        return poses[0]

    def observe(self, q: Array, rng: np.random.Generator | None = None, seq: int | None = None) -> Observation:
        """One noisy observation of the hand at joints ``q`` at sample ``seq``; the noise comes from ``rng``."""
        position, rotation = self.noise.sample(self.true_pose(q, seq), self.rng if rng is None else rng)
        pose = np.eye(4)
        pose[:3, :3] = rotation
        return Observation(
            position, rotation, self.noise.pose_covariance(pose[None])[0], noise_sigmas=self.noise.sigmas
        )
