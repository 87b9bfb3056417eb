"""The mono covariance from the corners (the default form): the PnP's own ``s^2 (J^T J)^-1`` in one view.

It must be what its name says on noisy corners (consistent against the truth), the planner must predict the
same covariance the vision sends, and an ambiguous single marker must still offer its mirrored pose.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.camera import CameraSpec
from common.marker_prediction import PredictedMarkerNoise
from common.markers import BACK_ID, icub_hand_layout
from common.noise import MarkerNoise
from common.rotations import rotation_angle, so3_exp, so3_log
from common.stereo import StereoNoise, corner_jacobians, look_at
from components.vision.core import MarkerDetector, MarkerPose, estimate_hand_views
from tests.test_vision import INTRINSICS, _back_marker_from_above

K = CameraSpec().intrinsics


def _hand_and_camera(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A hand 0.3 m from the eye, its palm marker turned 30-50 deg from the line of sight, and the camera
    fixating the hand."""
    layout = icub_hand_layout()
    t_hm = layout.markers[BACK_ID]
    eye = np.array([0.0, -0.034, 0.0])
    hand = np.eye(4)
    hand[:3, 3] = eye + np.array([-0.3, 0.0, -0.1]) + rng.normal(0.0, 0.01, 3)
    cam = look_at(eye, hand[None, :3, 3])[0]
    # turn the hand so that the marker's normal points at the camera, then tilt it away by 30..50 deg
    normal_hand = t_hm[:3, 2]
    to_cam = -cam[:3, 2]
    axis = np.cross(normal_hand, to_cam)
    angle = np.arccos(np.clip(normal_hand @ to_cam, -1.0, 1.0))
    facing = so3_exp(axis / np.linalg.norm(axis) * angle)
    tilt_axis = np.cross(to_cam, rng.normal(size=3))
    tilt = so3_exp(tilt_axis / np.linalg.norm(tilt_axis) * np.radians(rng.uniform(30.0, 50.0)))
    hand[:3, :3] = tilt @ facing
    return hand, cam, t_hm


def _observe(
    hand: np.ndarray, cam: np.ndarray, t_hm: np.ndarray, noise_px: float, rng: np.random.Generator, sigma_px: float
) -> Any:
    """The vision's estimate from the marker's corners with ``noise_px`` of noise, declared as ``sigma_px``."""
    layout = icub_hand_layout()
    uv, _, front = corner_jacobians(hand[None], t_hm, layout.length, cam, K)
    assert front[0]
    corners = uv[0] + (rng.normal(0.0, noise_px, (4, 2)) if noise_px > 0 else 0.0)
    t_cam_marker = np.linalg.inv(cam) @ hand @ t_hm  # the start; the joint PnP refines it from the corners
    marker = MarkerPose(BACK_ID, corners, t_cam_marker, 0.3, 40.0, 0.0)
    return estimate_hand_views([([marker], cam)], K, layout, MarkerNoise(), StereoNoise(sigma_px))


def test_the_mono_corner_covariance_is_consistent_against_the_truth() -> None:
    rng = np.random.default_rng(11)
    nis = []
    for _ in range(300):
        hand, cam, t_hm = _hand_and_camera(rng)
        est = _observe(hand, cam, t_hm, 0.35, rng, 0.35)
        assert not isinstance(est, str) and est.information is not None
        t = est.t_root_hand
        e = np.concatenate([t[:3, 3] - hand[:3, 3], so3_log(t[:3, :3] @ hand[:3, :3].T)])
        nis.append(float(e @ np.linalg.solve(est.covariance, e)))
    # chi-square(6) scaled by 1 / max(1, residual variance / s^2): the residual of 8 corners fitted by 6
    # numbers has 2 degrees of freedom, so the expected NIS is 6 x 0.85 = 5.1 (the (4.4) form gives ~1 here).
    assert 4.3 < float(np.mean(nis)) < 6.0


def test_the_planner_predicts_the_covariance_the_vision_sends() -> None:
    rng = np.random.default_rng(12)
    hand, cam, t_hm = _hand_and_camera(rng)
    # Exact corners: no residual, so the vision's covariance is s^2 (J^T J)^-1 at the truth, which is what the
    # planner predicts (the vision raises it where the corners fit worse than their noise; no prediction can).
    est = _observe(hand, cam, t_hm, 0.0, rng, 0.35)
    assert not isinstance(est, str)
    planner = PredictedMarkerNoise(MarkerNoise(), cam[:3, 3], (t_hm,), stereo=StereoNoise(0.35))
    np.testing.assert_allclose(planner(hand[None])[0], est.covariance, rtol=1e-5, atol=1e-18)
    shaped = PredictedMarkerNoise(MarkerNoise(corners=False), cam[:3, 3], (t_hm,))
    assert not np.allclose(shaped(hand[None])[0], planner(hand[None])[0])


def test_an_ambiguous_single_marker_still_offers_its_mirrored_pose() -> None:
    hand, cam, image = _back_marker_from_above(np.array([0.3, -0.2, 0.4]))
    layout = icub_hand_layout()
    found = MarkerDetector(layout.length).detect(image, INTRINSICS)
    est = estimate_hand_views([(found, cam)], INTRINSICS, layout, MarkerNoise(), StereoNoise())
    assert not isinstance(est, str) and est.information is not None  # the corners form made it
    candidates = [est.t_root_hand, *est.alternatives]
    errors = [float(np.degrees(rotation_angle(c[:3, :3], hand[:3, :3]))) for c in candidates]
    assert len(candidates) == 2 and min(errors) < 5.0 < max(errors)


def test_the_covariance_and_the_visibility_together_are_each_alone() -> None:
    from common.detection import stored_detection

    layout = icub_hand_layout()
    rng = np.random.default_rng(12)
    for eyes in ("right", "both"):
        eye = np.array([-0.05, -0.034, 0.35])
        left = np.array([-0.05, 0.034, 0.35]) if eyes == "both" else None
        for form in ("corners", "shaped"):
            noise = PredictedMarkerNoise(
                MarkerNoise.named(form),
                eye,
                tuple(layout.markers.values()),
                detection=stored_detection(),
                left_eye=left,
                stereo=StereoNoise() if left is not None else None,
            )
            poses = np.repeat(np.eye(4)[None], 30, axis=0)
            poses[:, :3, 3] = eye + np.array([-0.3, 0.0, -0.15]) + rng.normal(0.0, 0.05, (30, 3))
            poses[:, :3, :3] = so3_exp(rng.normal(0.0, 1.0, (30, 3)))
            cov = np.repeat((1e-6 * np.eye(6))[None], 30, axis=0)
            both = noise.covariance_and_seen(poses, cov)
            np.testing.assert_array_equal(both[0], noise(poses, cov))
            np.testing.assert_array_equal(both[1], noise.seen_probability(poses, cov))
            assert both[1].max() > 0.0 and both[1].min() < 1.0  # some poses likely, some not
