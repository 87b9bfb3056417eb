"""Measurement noise models: the geometric setting's (Table 4.3) and the markers' (4.4, graphical setting).

Geometric: a sample is the true hand pose with Gaussian noise added to the position (2 mm), to each component of the
unit rotation axis (8 %, then re-normalised) and to the rotation angle (5 deg). The covariance the sensor
sends is that noise mapped to the pose residual the estimator uses (position + rotation vector in the root
frame) at the measured rotation: the axis noise moves the rotation perpendicular to the axis by
``(beta + e) * sigma_axis``. The sensor declares the model too, and the smoother re-evaluates it at the
angle it predicts (:meth:`GeometricNoise.covariance_at`, ``components.estimator.core.at_predicted_angle``).

Graphical: the hand pose measured from a marker is the more uncertain the farther the marker and the
further its view angle from 45 deg (:class:`MarkerNoise`, thesis 4.4 and Fig. 4.4a).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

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
        from common import kernels

        position = pose[:3, 3] + rng.normal(0.0, self.sigma_pos, 3)
        # angle and axis of the true rotation (the compiled log: this runs once per simulated sample)
        phi = kernels.rotation_vector(np.ascontiguousarray(pose[:3, :3], dtype=float))
        beta = float(np.sqrt(phi @ phi))
        rho = phi / beta if beta > 1e-12 else np.array([1.0, 0.0, 0.0])
        rho = rho + rng.normal(0.0, self.sigma_axis, 3)
        rho = rho / np.linalg.norm(rho)
        beta = beta + rng.normal(0.0, self.sigma_angle)
        return position, matrix_from_angle_axis(beta, rho)

    def covariance(self, rotation: Array) -> Array:
        """Covariance ``(..., 6, 6)`` of the position + root-frame rotation-vector error at ``rotation``."""
        beta, rho = angle_axis_from_matrix(rotation)
        outer = rho[..., :, None] * rho[..., None, :]
        perp = np.eye(3) - outer
        # The axis noise turns the measured rotation by the measured angle beta + e, not by beta: its
        # variance is E[(beta + e)^2] sigma_axis^2, which stays sigma_angle^2 sigma_axis^2 at beta = 0 (a
        # hand near the identity orientation; (beta sigma_axis)^2 alone gave a rotation NIS of 6 for 3 dof).
        perp_var = (beta[..., None, None] ** 2 + self.sigma_angle**2) * self.sigma_axis**2
        cov_phi = self.sigma_angle**2 * outer + perp_var * perp
        jl = left_jacobian(beta[..., None] * rho)
        cov_rot = jl @ cov_phi @ np.swapaxes(jl, -1, -2) + _ROT_VARIANCE_FLOOR * np.eye(3)
        out = np.zeros((*rotation.shape[:-2], 6, 6))
        out[..., :3, :3] = self.sigma_pos**2 * np.eye(3)
        out[..., 3:, 3:] = cov_rot
        return out

    @property
    def sigmas(self) -> tuple[float, float, float]:
        """``(sigma_pos, sigma_axis, sigma_angle)``: what an observation declares of its noise model."""
        return (self.sigma_pos, self.sigma_axis, self.sigma_angle)

    def covariance_at(self, angle: float, axis: Array, angle_var: float = 0.0) -> Array:
        """Covariance ``(6, 6)`` of a sample whose true rotation angle is ``angle`` (rad; a filter's prediction
        of it, with variance ``angle_var``), about the measured ``axis`` (3,).

        The axis noise turns the rotation by the *true* angle (the error is ``e rho_hat + beta (rho_hat - rho)``),
        so its share is ``(beta sigma_axis)^2``. :meth:`covariance` has only the measured angle ``beta + e``,
        which is correlated with the error: near the identity orientation (beta < 30 deg) its rotation NIS was
        1.3-1.8 of 3 for Table 4.3's samples; at the true angle 2.9-3.2 (``tests/test_noise_and_metrics.py``).
        """
        axis = np.asarray(axis, dtype=float)
        axis = axis / max(float(np.linalg.norm(axis)), 1e-12)
        outer = np.outer(axis, axis)
        cov_phi = self.sigma_angle**2 * outer + (angle**2 + angle_var) * self.sigma_axis**2 * (np.eye(3) - outer)
        jl = left_jacobian(angle * axis)
        out = np.zeros((6, 6))
        out[:3, :3] = self.sigma_pos**2 * np.eye(3)
        out[3:, 3:] = jl @ cov_phi @ jl.T + _ROT_VARIANCE_FLOOR * np.eye(3)
        return out

    def pose_covariance(self, poses: Array) -> Array:
        """:meth:`covariance` for a batch of hand poses ``(N, 4, 4)`` (compiled): the planner's prediction."""
        from common import kernels

        poses = np.ascontiguousarray(poses, dtype=float).reshape(-1, 4, 4)
        return kernels.geometric_covariance_batch(
            poses, self.sigma_pos, self.sigma_axis, self.sigma_angle, _ROT_VARIANCE_FLOOR
        )


@dataclass(frozen=True)
class MarkerNoise:
    """(4.4) for position (m^2) and rotation (rad^2): ``sigma^2 = a r^2 + b (phi - 45 deg)^2 + floor``.

    ``r`` in metres, ``phi`` in degrees; variances per axis. The defaults are the least-squares fit to 600
    rendered frames of the graphical setting with the detector's corner correction (``bodyschema
    vision-accuracy --frames 600 --seed 9300``: 373 markers, IPPE flips excluded): per axis 2.0 mm and
    0.73 deg at 0.3 m and 45 deg, 3.8 mm and 1.2 deg at 80 deg.
    """

    a_pos: float = 4.6e-5  # (m^2 / m^2)
    b_pos: float = 8.7e-9  # (m^2 / deg^2)
    a_rot: float = 1.8e-3  # (rad^2 / m^2)
    b_rot: float = 2.0e-7  # (rad^2 / deg^2)
    floor_pos: float = 1e-8
    floor_rot: float = 1e-6
    # The shape of a single marker's error (``bodyschema vision-accuracy`` fits it): the share of the
    # position variance along the line of sight (IPPE's depth; the rest is lateral, split between the two
    # other axes) and the share of the rotation variance about the marker's normal (the rest about its
    # in-plane axes). 1/3 and 1/3 are the thesis's isotropic (4.4), without the marker-to-hand lever arm.
    los_share: float = 0.997
    normal_share: float = 0.23
    # The mono covariance the vision sends and the planner predicts: ``corners`` (the default) is the PnP's
    # own ``s^2 (J^T J)^-1`` at the detected corners (common.stereo, in one view: the stereo estimate's
    # form), which follows each view's geometry; False keeps (4.4) above with its fitted shape. (4.4) was
    # fitted by least squares on squared errors over random frames, so its heavy tail sets its size: on the
    # poses the planners choose it was 2-11x too large in variance (median NIS against the true hand pose
    # 0.5-1.8 instead of chi-square(6)'s 5.35), by a factor that depends on the method, which is what an
    # active learner must not be given.
    corners: bool = True

    def __post_init__(self) -> None:
        if not (0.0 < self.los_share < 1.0 and 0.0 < self.normal_share < 1.0):
            raise ValueError("los_share and normal_share must lie in (0, 1)")

    @property
    def isotropic(self) -> bool:
        return abs(self.los_share - 1 / 3) < 1e-12 and abs(self.normal_share - 1 / 3) < 1e-12

    @classmethod
    def named(cls, form: str) -> MarkerNoise:
        """The noise model a command line names: ``corners``, ``shaped`` or ``isotropic`` (the thesis's (4.4))."""
        if form == "corners":
            return cls()
        if form == "shaped":
            return cls(corners=False)
        if form == "isotropic":
            return cls(los_share=1 / 3, normal_share=1 / 3, corners=False)
        raise ValueError(f"vision noise must be corners, shaped or isotropic, not {form!r}")

    def hand_covariance(self, eye: Array, t_root_marker: Array, t_hand_marker: Array) -> Array:
        """``(N, 6, 6)`` covariance of the hand pose (position, root-frame rotation vector) measured from
        markers at ``t_root_marker`` ``(N, 4, 4)`` seen from ``eye`` (3,): (4.4)'s size, the fitted shape in
        the line of sight and the marker's frame, carried to the hand through the marker-to-hand lever arm
        (``p_hand = p_marker + R_marker t``, so a turn of the marker moves the hand by ``-[R t]x dtheta``)."""
        t_root_marker = np.asarray(t_root_marker, dtype=float).reshape(-1, 4, 4)
        d = t_root_marker[:, :3, 3] - eye
        r = np.linalg.norm(d, axis=1)
        u = d / np.maximum(r, 1e-12)[:, None]
        normal = t_root_marker[:, :3, 2]
        phi = np.degrees(np.arccos(np.clip(-np.sum(normal * u, axis=1), -1.0, 1.0)))
        vp, vr = self.variances(r, phi)
        if self.isotropic:
            return pose_covariance_diagonal(vp, vr)
        eye3 = np.eye(3)
        uu = u[:, :, None] * u[:, None, :]
        nn = normal[:, :, None] * normal[:, None, :]
        lat, inplane = (1.0 - self.los_share) / 2.0, (1.0 - self.normal_share) / 2.0
        p_pos = 3.0 * vp[:, None, None] * (self.los_share * uu + lat * (eye3 - uu))
        p_rot = 3.0 * vr[:, None, None] * (self.normal_share * nn + inplane * (eye3 - nn))
        lever = t_root_marker[:, :3, :3] @ np.linalg.inv(t_hand_marker)[:3, 3]
        skew = np.zeros((len(r), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -lever[:, 2], lever[:, 1], -lever[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = lever[:, 2], -lever[:, 1], lever[:, 0]
        cross = -skew @ p_rot  # cov(position, rotation) = -[l]x P_rot
        out = np.zeros((len(r), 6, 6))
        out[:, :3, :3] = p_pos + skew @ p_rot @ np.swapaxes(skew, 1, 2)
        out[:, :3, 3:] = cross
        out[:, 3:, :3] = np.swapaxes(cross, 1, 2)
        out[:, 3:, 3:] = p_rot
        return out

    def variances(self, r: ArrayLike, phi_deg: ArrayLike) -> tuple[Array, Array]:
        """Position and rotation variances at distance ``r`` and view angle ``phi``."""
        r, phi = np.asarray(r, dtype=float), np.asarray(phi_deg, dtype=float)
        var_pos = self.a_pos * r**2 + self.b_pos * (phi - 45.0) ** 2 + self.floor_pos
        var_rot = self.a_rot * r**2 + self.b_rot * (phi - 45.0) ** 2 + self.floor_rot
        return var_pos, var_rot

    def covariance(self, r: ArrayLike, phi_deg: ArrayLike) -> Array:
        """The 6x6 residual covariance (position, rotation vector) per (r, phi)."""
        return pose_covariance_diagonal(*self.variances(r, phi_deg))


ISOTROPIC_MARKER_NOISE = MarkerNoise.named("isotropic")  # the thesis's (4.4) as it is

# Where the constant R of Table 5.3's naive variants is taken: a marker at 0.3 m seen at 45 deg.
NAIVE_REFERENCE = (0.3, 45.0)


def pose_covariance_diagonal(var_pos: Array, var_rot: Array) -> Array:
    """``(..., 6, 6)`` covariances with ``var_pos`` on the position and ``var_rot`` on the rotation axes."""
    var_pos, var_rot = np.asarray(var_pos, dtype=float), np.asarray(var_rot, dtype=float)
    out = np.zeros((*var_pos.shape, 6, 6))
    idx = np.arange(3)
    out[..., idx, idx] = var_pos[..., None]
    out[..., idx + 3, idx + 3] = var_rot[..., None]
    return out


def view_geometry(t_root_cam: Array, t_root_marker: Array) -> tuple[Array, Array]:
    """Distance ``r`` (m) and view angle ``phi`` (deg) between a marker's normal and the camera (Fig. 4.4a)."""
    to_cam = t_root_cam[..., :3, 3] - t_root_marker[..., :3, 3]
    r = np.linalg.norm(to_cam, axis=-1)
    normal = t_root_marker[..., :3, 2]
    cos_phi = np.sum(normal * to_cam, axis=-1) / np.maximum(r, 1e-12)
    return r, np.degrees(np.arccos(np.clip(cos_phi, -1.0, 1.0)))
