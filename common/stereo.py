"""Both eyes: the hand pose from the markers' corners in every view at once (a joint PnP), its covariance,
and that covariance predicted for hand poses not seen yet (the planner's).

A single small marker's IPPE pose is poor along the line of sight (its depth comes from the marker's
size in pixels, a few pixels for 3 cm at 0.3 m). A second eye 68 mm away sees the marker from a
direction about 13 deg apart, so its lateral precision constrains the first eye's depth. The joint PnP
finds the one hand pose whose markers' corners project onto the detected corners in every view (Gauss-
Newton on the reprojection error, the hand perturbed as ``p + dp``, ``exp(dtheta) R``: the estimator's
position + root-frame rotation vector), and its covariance is ``s^2 (J^T J)^-1`` with ``s`` the corner
noise in pixels (fitted on rendered frames by ``bodyschema vision-accuracy --eyes both``), raised to the
solution's own residual scale when that is larger (a poorly fitting solution admits it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.rotations import so3_exp

Array = NDArray[np.float64]


def marker_corners(length: float) -> Array:
    """The corners ``(4, 3)`` of a square marker in its frame, in OpenCV's ArUco order (TL, TR, BR, BL)."""
    h = length / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def corner_jacobians(
    t_root_hand: Array, t_hand_marker: Array, length: float, t_root_cam: Array, intrinsics: Array
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Projected corners ``(N, 4, 2)``, their Jacobians ``(N, 8, 6)`` w.r.t. the hand's ``(dp, dtheta)``,
    and whether all four lie in front of the camera ``(N,)``, for hand poses ``(N, 4, 4)`` and camera poses
    ``(N, 4, 4)`` or ``(4, 4)`` (camera -> root, OpenCV axes)."""
    t_root_hand = np.asarray(t_root_hand, dtype=float).reshape(-1, 4, 4)
    n = len(t_root_hand)
    cams = np.broadcast_to(np.asarray(t_root_cam, dtype=float), (n, 4, 4))
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    local = t_hand_marker[:3, :3] @ marker_corners(length).T + t_hand_marker[:3, 3:4]  # (3, 4) in the hand
    arm = np.einsum("nij,jk->nik", t_root_hand[:, :3, :3], local)  # R c: hand origin -> corner, root frame
    world = arm + t_root_hand[:, :3, 3:4]
    r_cam = np.swapaxes(cams[:, :3, :3], 1, 2)  # root -> camera
    xc = np.einsum("nij,njk->nik", r_cam, world - cams[:, :3, 3:4])  # (N, 3, 4)
    z = xc[:, 2]
    front = np.all(z > 1e-3, axis=1)
    zs = np.where(z > 1e-3, z, 1e-3)
    uv = np.stack([fx * xc[:, 0] / zs + cx, fy * xc[:, 1] / zs + cy], axis=-1)  # (N, 4, 2)
    # d(uv)/d(xc): [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]
    d_proj = np.zeros((n, 4, 2, 3))
    d_proj[..., 0, 0] = fx / zs
    d_proj[..., 0, 2] = -fx * xc[:, 0] / zs**2
    d_proj[..., 1, 1] = fy / zs
    d_proj[..., 1, 2] = -fy * xc[:, 1] / zs**2
    # d(world)/d(dp) = I; d(world)/d(dtheta) = -[R c]x (exp(dtheta) R c = R c + dtheta x R c)
    d_world = np.zeros((n, 4, 3, 6))
    d_world[..., :, :3] = np.eye(3)
    a = np.swapaxes(arm, 1, 2)  # (N, 4, 3)
    d_world[..., 0, 4], d_world[..., 0, 5] = a[..., 2], -a[..., 1]
    d_world[..., 1, 3], d_world[..., 1, 5] = -a[..., 2], a[..., 0]
    d_world[..., 2, 3], d_world[..., 2, 4] = a[..., 1], -a[..., 0]
    jac = np.einsum("nkab,nbc,nkcd->nkad", d_proj, r_cam, d_world).reshape(n, 8, 6)
    return uv, jac, front


def corner_information(
    t_root_hand: Array, t_hand_marker: Array, length: float, t_root_cam: Array, intrinsics: Array
) -> Array:
    """``J^T J`` ``(N, 6, 6)`` of one marker's four corners in one view, per unit pixel variance (zero
    where a corner lies behind the camera): :func:`corner_jacobians`' ``J`` (the reference), computed by the
    compiled loop of :mod:`common.view_kernels` (the planner's hot path; a test holds the two equal)."""
    from common.view_kernels import corner_information_batch

    # C-contiguous and writeable, as the one compiled signature (a broadcast camera is read-only).
    poses = np.require(np.asarray(t_root_hand, dtype=float).reshape(-1, 4, 4), np.float64, ["C", "W"])
    cams = np.require(np.broadcast_to(np.asarray(t_root_cam, dtype=float), poses.shape), np.float64, ["C", "W"])
    local = t_hand_marker[:3, :3] @ marker_corners(length).T + t_hand_marker[:3, 3:4]  # (3, 4) in the hand
    k = np.asarray([float(v) for v in intrinsics])
    return np.asarray(corner_information_batch(poses, np.require(local, np.float64, ["C", "W"]), cams, k))


def look_at(eye: Array, targets: Array) -> Array:
    """Camera poses ``(N, 4, 4)`` at ``eye`` (3,) looking at ``targets`` ``(N, 3)``, image-up near root +z
    (the eyes' roll stays level): where the planner expects an eye to be when it fixates the hand."""
    targets = np.asarray(targets, dtype=float).reshape(-1, 3)
    z = targets - eye
    z /= np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    out = np.tile(np.eye(4), (len(targets), 1, 1))
    out[:, :3, 0], out[:, :3, 1], out[:, :3, 2] = x, np.cross(z, x), z
    out[:, :3, 3] = eye
    return out


@dataclass(frozen=True)
class StereoNoise:
    """The corner noise of the joint PnP: ``sigma_px`` per image coordinate.

    The default is the fit to 600 rendered stereo frames of the graphical setting (``bodyschema
    vision-accuracy --eyes both``): the value that makes the joint PnP's median NIS over the frames that of
    chi-square(6) (the median: a frame with a misplaced corner has a heavy tail).
    """

    sigma_px: float = 0.35

    def __post_init__(self) -> None:
        if not 0.0 < self.sigma_px <= 100.0:
            raise ValueError(f"sigma_px must be in (0, 100], not {self.sigma_px}")

    def covariance(self, information: Array, residual_var: float = 0.0) -> Array:
        """``s^2 (J^T J)^-1`` with ``s^2`` the larger of ``sigma_px^2`` and the solution's residual variance."""
        cov = max(self.sigma_px**2, residual_var) * np.linalg.inv(information)
        return np.asarray(0.5 * (cov + cov.T), dtype=float)


@dataclass(frozen=True)
class JointPnP:
    """The joint PnP's solution: the hand pose, ``J^T J`` at it, the residual variance, the RMS in pixels."""

    t_root_hand: Array
    information: Array
    residual_var: float
    rms_px: float


def joint_pnp(
    detections: Sequence[tuple[Array, Array, Array]],
    intrinsics: Array,
    length: float,
    start: Array,
    iterations: int = 20,
) -> JointPnP | None:
    """The hand pose whose markers project onto the detected corners in every view, from ``start``.

    ``detections``: ``(corners (4, 2), t_root_cam, t_hand_marker)`` per marker found in a view. None when
    the problem is degenerate (fewer than 6 residuals, or a singular ``J^T J``) or a corner falls behind a
    camera at the solution.
    """
    m = len(detections)
    if 8 * m < 6:
        return None
    observed = np.concatenate([np.asarray(c, dtype=float).reshape(8) for c, _, _ in detections])
    t = np.array(start, dtype=float)

    def linearise(pose: Array) -> tuple[Array, Array, bool]:
        res, jacs, ok = [], [], True
        for _, cam, t_hm in detections:
            uv, jac, front = corner_jacobians(pose[None], t_hm, length, cam, intrinsics)
            res.append(uv[0].reshape(8))
            jacs.append(jac[0])
            ok = ok and bool(front[0])
        return np.concatenate(res) - observed, np.vstack(jacs), ok

    r, jac, ok = linearise(t)
    cost = float(r @ r)
    for _ in range(iterations):
        info = jac.T @ jac
        try:
            step = -np.linalg.solve(info + 1e-9 * np.trace(info) * np.eye(6), jac.T @ r)
        except np.linalg.LinAlgError:
            return None
        for _ in range(8):  # halve the step while the reprojection error does not drop
            trial = t.copy()
            trial[:3, 3] += step[:3]
            trial[:3, :3] = so3_exp(step[3:]) @ t[:3, :3]
            r_try, jac_try, ok_try = linearise(trial)
            if float(r_try @ r_try) <= cost:
                break
            step = 0.5 * step
        else:
            break
        t, r, jac, ok, cost = trial, r_try, jac_try, ok_try, float(r_try @ r_try)
        if np.abs(step).max() < 1e-10:
            break
    info = jac.T @ jac
    if not ok or np.linalg.cond(info) > 1e14:
        return None
    dof = max(1, len(r) - 6)
    return JointPnP(t, info, cost / dof, float(np.sqrt(cost / len(r) * 2.0)))
