"""Vision core (thesis 4.2): hand pose from ArUco markers in one camera image.

Markers of the 4x4 dictionary are detected with sub-pixel corner refinement, each marker's pose in the
camera comes from ``solvePnP`` with the square-marker IPPE solver, and is carried into the root frame with
the camera pose published with the image and the known marker-to-hand transform. When both markers of the
hand are seen, their hand poses are fused by inverse-variance weighting (with both eyes, markers seen in
two views go through one joint PnP instead: :func:`estimate_hand_views`). The covariance sent with a mono
observation is, by default, the same joint PnP's in the one view (the corner noise through ``(J^T J)^-1``,
which follows each view's geometry); the thesis's pose-dependent model (4.4), ``sigma^2 = a r^2 + b (phi -
45)^2`` with ``r`` the camera-marker distance and ``phi`` the view angle (Fig. 4.4a), stays selectable
(``MarkerNoise(corners=False)``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from common.markers import DICTIONARY, MarkerLayout
from common.noise import MarkerNoise, pose_covariance_diagonal, view_geometry
from common.observation import Observation
from common.rotations import rotation_angle, so3_exp, so3_log
from common.stereo import StereoNoise, joint_pnp

Array = NDArray[np.float64]
if cv2.aruco.DICT_4X4_50 != DICTIONARY:  # common names the dictionary without importing OpenCV
    raise ImportError("common.markers.DICTIONARY is not OpenCV's DICT_4X4_50")


@dataclass(frozen=True)
class MarkerPose:
    """One detected marker: id, image corners, pose in the camera, view geometry."""

    marker_id: int
    corners: Array  # (4, 2) pixels
    t_cam_marker: Array
    r: float
    phi_deg: float
    reprojection_px: float
    # IPPE's second solution for the square (its normal mirrored about the line of sight), kept when it
    # reprojects nearly as well: a single small marker cannot tell the two apart.
    t_cam_marker_alt: Array | None = None


@dataclass(frozen=True)
class HandEstimate:
    """The fused hand pose in the root frame, its covariance, and the markers it came from."""

    t_root_hand: Array
    covariance: Array
    markers: list[MarkerPose]
    alternatives: list[Array] = field(default_factory=list)  # other hand poses the image allows
    information: Array | None = None  # the joint PnP's J^T J (per unit pixel variance) when it made the estimate

    def observation(self, covariance: Array | None = None) -> Observation:
        """The estimator's observation of this estimate (with ``covariance`` in place of its own if given)."""
        t = self.t_root_hand
        alternatives = tuple((a[:3, 3].copy(), a[:3, :3].copy()) for a in self.alternatives)
        cov = self.covariance if covariance is None else covariance
        return Observation(t[:3, 3].copy(), t[:3, :3].copy(), cov, alternatives)


# OpenCV's sub-pixel corners of a marker lie inside the true ones: on rendered frames by a median 0.23-0.29 px
# (two sets of 90 markers, 40-110 px across, constant in size; ``bodyschema vision-accuracy`` measures it
# against the projected true corners). Shrunk corners make a marker look farther: +0.6 % in depth, a bias
# of 1.5-2 mm at the hand that no noise model averages out. The detector moves each corner back out, along
# the line from the marker's centre, by this much (a sensor calibration, measured once like the noise).
CORNER_BIAS_PX = 0.25


def outward(corners: Array, distance_px: float) -> Array:
    """``corners`` ``(4, 2)`` moved ``distance_px`` away from their centre, each along its own direction."""
    if distance_px == 0.0:
        return corners
    d = corners - corners.mean(axis=0)
    return corners + distance_px * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


class MarkerDetector:
    """ArUco detection + IPPE pose for one marker dictionary and size."""

    def __init__(self, length: float, ambiguity_px: float = 1.0, corner_bias_px: float = CORNER_BIAS_PX) -> None:
        self.ambiguity_px = ambiguity_px
        self.corner_bias_px = corner_bias_px
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARY), params)
        h = length / 2.0
        # Corner order of detectMarkers: top-left, top-right, bottom-right, bottom-left (marker x right, y up).
        self.object_points = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def detect(self, image: NDArray[np.uint8], intrinsics: Array) -> list[MarkerPose]:
        """Every marker found in ``image`` (RGB or grey) with its pose in the camera frame."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self.detector.detectMarkers(grey)
        if ids is None or len(ids) == 0:  # OpenCV 5 returns an empty array rather than None
            return []
        fx, fy, cx, cy = intrinsics
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        out = []
        for marker_id, c in zip(ids.ravel(), corners, strict=True):
            img_pts = outward(c.reshape(4, 2).astype(np.float64), self.corner_bias_px)
            n_sol, rvecs, tvecs, errors = cv2.solvePnPGeneric(
                self.object_points, img_pts, k, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
            )
            if not n_sol:
                continue
            errs = np.asarray(errors, dtype=float).ravel()
            order = np.argsort(errs)
            poses = []
            for j in order:
                t = np.eye(4)
                t[:3, :3] = cv2.Rodrigues(rvecs[j])[0]
                t[:3, 3] = np.asarray(tvecs[j]).ravel()
                poses.append(t)
            # solvePnPGeneric reports the RMS error; the mean corner distance is what max_reproj_px bounds.
            proj, _ = cv2.projectPoints(self.object_points, rvecs[order[0]], tvecs[order[0]], k, None)
            err = float(np.linalg.norm(proj.reshape(4, 2) - img_pts, axis=1).mean())
            alt = None
            if len(poses) > 1 and errs[order[1]] <= max(2.0 * errs[order[0]], errs[order[0]] + self.ambiguity_px):
                alt = poses[1]
            r, phi = view_geometry(np.eye(4), poses[0])
            out.append(MarkerPose(int(marker_id), img_pts, poses[0], float(r), float(phi), err, alt))
        return out


def estimate_hand(
    markers: list[MarkerPose], t_root_cam: Array, layout: MarkerLayout, noise: MarkerNoise, max_reproj_px: float = 2.0
) -> HandEstimate | str:
    """Fuse the markers of the layout into a hand pose in the root frame, or return why not (a miss)."""
    usable = [m for m in markers if m.marker_id in layout.markers and m.reprojection_px <= max_reproj_px]
    if not usable:
        return "no hand marker visible" if not markers else "no usable hand marker"

    def hand_pose(m: MarkerPose, t_cam_marker: Array) -> Array:
        return t_root_cam @ t_cam_marker @ np.linalg.inv(layout.markers[m.marker_id])

    if not noise.isotropic:
        return _fuse_full(usable, t_root_cam, layout, noise, hand_pose)
    poses, var_p, var_r = [], [], []
    for m in usable:
        t_root_hand = hand_pose(m, m.t_cam_marker)
        vp, vr = noise.variances(np.array(m.r), np.array(m.phi_deg))
        poses.append(t_root_hand)
        var_p.append(float(vp))
        var_r.append(float(vr))
    wp, wr = 1.0 / np.array(var_p), 1.0 / np.array(var_r)
    position = sum(w * t[:3, 3] for w, t in zip(wp, poses, strict=True)) / wp.sum()
    # Rotations: weighted mean in the tangent space of the first (the markers agree to a few degrees).
    ref = poses[0][:3, :3]
    delta = sum(w * so3_log(t[:3, :3] @ ref.T) for w, t in zip(wr, poses, strict=True)) / wr.sum()
    fused = np.eye(4)
    fused[:3, :3] = so3_exp(delta) @ ref
    fused[:3, 3] = position
    cov = pose_covariance_diagonal(1.0 / wp.sum(), 1.0 / wr.sum())
    alt = usable[0].t_cam_marker_alt
    alternatives = [hand_pose(usable[0], alt)] if len(usable) == 1 and alt is not None else []
    return HandEstimate(fused, cov, usable, alternatives)


def _fuse_full(
    usable: list[MarkerPose],
    t_root_cam: Array,
    layout: MarkerLayout,
    noise: MarkerNoise,
    hand_pose: Callable[[MarkerPose, Array], Array],
) -> HandEstimate:
    """Information-weighted fusion with each marker's full hand covariance (its depth error along the line
    of sight, its turn about in-plane axes, the lever arm to the hand): in the tangent space of the first."""
    poses = [hand_pose(m, m.t_cam_marker) for m in usable]
    t_markers = np.array([t_root_cam @ m.t_cam_marker for m in usable])
    eye = t_root_cam[:3, 3]
    covs = np.array(
        [
            noise.hand_covariance(eye, t[None], layout.markers[m.marker_id])[0]
            for m, t in zip(usable, t_markers, strict=True)
        ]
    )
    infos = np.linalg.inv(covs)
    ref = poses[0]
    info = infos.sum(axis=0)
    rhs = np.zeros(6)
    for w, t in zip(infos, poses, strict=True):
        rhs += w @ np.concatenate([t[:3, 3] - ref[:3, 3], so3_log(t[:3, :3] @ ref[:3, :3].T)])
    cov = np.linalg.inv(info)
    delta = cov @ rhs
    fused = np.eye(4)
    fused[:3, :3] = so3_exp(delta[3:]) @ ref[:3, :3]
    fused[:3, 3] = ref[:3, 3] + delta[:3]
    alt = usable[0].t_cam_marker_alt
    alternatives = [hand_pose(usable[0], alt)] if len(usable) == 1 and alt is not None else []
    return HandEstimate(fused, 0.5 * (cov + cov.T), usable, alternatives)


def fit_noise(r: Array, phi_deg: Array, sq_err: Array) -> tuple[float, float]:
    """Least-squares fit of (4.4): ``sq_err ~= a r^2 + b (phi - 45)^2`` with a, b >= 0."""
    from scipy.optimize import nnls

    design = np.column_stack([np.asarray(r) ** 2, (np.asarray(phi_deg) - 45.0) ** 2])
    coef, _ = nnls(design, np.asarray(sq_err, dtype=float))
    return float(coef[0]), float(coef[1])


def estimate_hand_views(
    views: list[tuple[list[MarkerPose], Array]],
    intrinsics: Array,
    layout: MarkerLayout,
    noise: MarkerNoise,
    stereo: StereoNoise,
    max_reproj_px: float = 2.0,
) -> HandEstimate | str:
    """The hand from the markers found in one or more views ``(markers, t_root_cam)`` (the right eye first).

    Markers in two views, or in one with the ``corners`` noise form (the default): the joint PnP over every
    corner seen (common.stereo), started from up to four of the markers' IPPE poses (the right eye's first)
    and kept where the reprojection error is least; its covariance is the corner noise carried through
    ``(J^T J)^-1``. Two views tell IPPE's mirrored pose from the true one, so no alternative is sent; a
    single marker in a single view keeps its mirrored pose, refined the same way, as the alternative.
    Otherwise (or where the joint PnP is degenerate): that view's (4.4) estimate.
    """
    usable = [
        [m for m in ms if m.marker_id in layout.markers and m.reprojection_px <= max_reproj_px] for ms, _ in views
    ]
    seen = [i for i, u in enumerate(usable) if u]
    if not seen or (len(seen) < 2 and not noise.corners):
        i = seen[0] if seen else 0
        return estimate_hand(views[i][0], views[i][1], layout, noise, max_reproj_px)
    detections = [(m.corners, views[i][1], layout.markers[m.marker_id]) for i in seen for m in usable[i]]

    def hand(i: int, m: MarkerPose, t_cam_marker: Array) -> Array:
        return views[i][1] @ t_cam_marker @ np.linalg.inv(layout.markers[m.marker_id])

    starts = [
        hand(i, m, t_cam_marker)
        for i in seen
        for m in usable[i]
        for t_cam_marker in (m.t_cam_marker, m.t_cam_marker_alt)
        if t_cam_marker is not None
    ]
    solved = (joint_pnp(detections, intrinsics, layout.length, x) for x in starts[:4])
    solutions = [s for s in solved if s is not None]
    if not solutions:
        i = seen[0]
        return estimate_hand(views[i][0], views[i][1], layout, noise, max_reproj_px)
    best = min(solutions, key=lambda s: s.rms_px)
    alternatives = []
    if len(detections) == 1:  # IPPE's mirrored pose, refined the same way, unless it converged onto the best
        far = [s for s in solutions if rotation_angle(s.t_root_hand[:3, :3], best.t_root_hand[:3, :3]) > 1e-3]
        if far:
            alternatives = [far[0].t_root_hand]
    cov = stereo.covariance(best.information, best.residual_var)
    return HandEstimate(
        best.t_root_hand, cov, [m for i in seen for m in usable[i]], alternatives, information=best.information
    )
