"""The geometric setting's measurement noise (Table 4.3) and its first-order covariance.

A sample is the true hand pose with Gaussian noise added to the position (2 mm), to each component of the
unit rotation axis (8 %, then re-normalised) and to the rotation angle (5 deg). The covariance handed to
the estimator is that noise mapped to the pose residual the estimator uses (position + rotation vector in
the root frame): the axis noise moves the rotation perpendicular to the axis by ``beta * sigma_axis``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.rotations import angle_axis_from_matrix, left_jacobian, matrix_from_angle_axis

Array = NDArray[np.float64]

# Keeps the rotation block positive definite at beta = 0, where the axis noise has no effect at all.
_ROT_VARIANCE_FLOOR = 1e-10


@dataclass(frozen=True)
class GeometricNoise:
    """Standard deviations of Table 4.3 (metres, fraction of the unit axis, radians)."""

    sigma_pos: float = 0.002
    sigma_axis: float = 0.08
    sigma_angle: float = float(np.radians(5.0))

    def sample(self, pose: Array, rng: np.random.Generator) -> tuple[Array, Array]:
        """Noisy ``(position (3,), rotation (3, 3))`` of one true pose ``(4, 4)``."""
        position = pose[:3, 3] + rng.normal(0.0, self.sigma_pos, 3)
        beta, rho = angle_axis_from_matrix(pose[:3, :3])
        rho = rho + rng.normal(0.0, self.sigma_axis, 3)
        rho = rho / np.linalg.norm(rho)
        beta = beta + rng.normal(0.0, self.sigma_angle)
        return position, matrix_from_angle_axis(beta, rho)

    def covariance(self, rotation: Array) -> Array:
        """Covariance ``(..., 6, 6)`` of the position + root-frame rotation-vector error at ``rotation``."""
        beta, rho = angle_axis_from_matrix(rotation)
        outer = rho[..., :, None] * rho[..., None, :]
        perp = np.eye(3) - outer
        cov_phi = self.sigma_angle**2 * outer + (beta[..., None, None] * self.sigma_axis) ** 2 * perp
        jl = left_jacobian(beta[..., None] * rho)
        cov_rot = jl @ cov_phi @ np.swapaxes(jl, -1, -2) + _ROT_VARIANCE_FLOOR * np.eye(3)
        out = np.zeros((*rotation.shape[:-2], 6, 6))
        out[..., :3, :3] = self.sigma_pos**2 * np.eye(3)
        out[..., 3:, 3:] = cov_rot
        return out

    def pose_covariance(self, poses: Array) -> Array:
        """:meth:`covariance` for a batch of hand poses ``(N, 4, 4)`` (compiled): the planner's prediction."""
        from common import kernels

        poses = np.ascontiguousarray(poses, dtype=float).reshape(-1, 4, 4)
        return kernels.geometric_covariance_batch(
            poses, self.sigma_pos, self.sigma_axis, self.sigma_angle, _ROT_VARIANCE_FLOOR
        )
