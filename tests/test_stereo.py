"""Both eyes: the corner Jacobians, the joint PnP, its predicted covariance, the two-eye camera frame."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import CameraSpec
from common.gaze import rest_eyes
from common.marker_prediction import PredictedMarkerNoise
from common.messages import CameraFrame, MessageError
from common.noise import MarkerNoise
from common.rotations import so3_exp
from common.stereo import StereoNoise, corner_information, corner_jacobians, joint_pnp, look_at

K = CameraSpec().intrinsics
LENGTH = 0.03
EYES = (np.array([0.0, -0.034, 0.0]), np.array([0.0, 0.034, 0.0]))


def _hand(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A hand 0.3 m in front of the eyes (root +x), and a marker on it facing them."""
    hand = np.eye(4)
    hand[:3, :3] = so3_exp(rng.normal(0.0, 0.3, 3))
    hand[:3, 3] = np.array([0.3, 0.0, 0.0]) + rng.normal(0.0, 0.02, 3)
    t_hm = np.eye(4)
    t_hm[:3, 3] = [0.01, 0.0, 0.02]
    # the marker's normal (its z) towards the eyes: z_root = -x
    want = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T
    t_hm[:3, :3] = hand[:3, :3].T @ want
    return hand, t_hm


def test_the_corner_jacobian_is_the_derivative_of_the_projection() -> None:
    rng = np.random.default_rng(1)
    hand, t_hm = _hand(rng)
    cam = look_at(EYES[0], hand[None, :3, 3])[0]
    uv, jac, front = corner_jacobians(hand[None], t_hm, LENGTH, cam, K)
    assert front[0]
    eps = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        moved = hand.copy()
        moved[:3, 3] += d[:3]
        moved[:3, :3] = so3_exp(d[3:]) @ hand[:3, :3]
        uv2, _, _ = corner_jacobians(moved[None], t_hm, LENGTH, cam, K)
        np.testing.assert_allclose((uv2 - uv).reshape(8) / eps, jac[0][:, k], rtol=1e-4, atol=1e-3)


def test_the_joint_pnp_finds_the_hand_and_two_eyes_fix_its_depth() -> None:
    rng = np.random.default_rng(2)
    hand, t_hm = _hand(rng)
    cams = [look_at(e, hand[None, :3, 3])[0] for e in EYES]
    detections = []
    for cam in cams:
        uv, _, _ = corner_jacobians(hand[None], t_hm, LENGTH, cam, K)
        detections.append((uv[0] + rng.normal(0.0, 0.3, (4, 2)), cam, t_hm))
    start = hand.copy()
    start[:3, 3] += [0.01, -0.005, 0.004]
    start[:3, :3] = so3_exp(np.array([0.05, -0.03, 0.02])) @ hand[:3, :3]
    sol = joint_pnp(detections, K, LENGTH, start)
    assert sol is not None and sol.rms_px < 1.0
    cov = StereoNoise(0.3).covariance(sol.information)
    err = np.linalg.norm(sol.t_root_hand[:3, 3] - hand[:3, 3])
    assert err < 4.0 * np.sqrt(np.trace(cov[:3, :3]))
    # Depth (root x, the line of sight): one eye's information on it is far less than two eyes'.
    mono = corner_information(hand[None], t_hm, LENGTH, cams[0], K)[0]
    depth_mono = np.linalg.inv(mono + 1e-12 * np.eye(6))[0, 0]
    depth_stereo = np.linalg.inv(sol.information)[0, 0]
    assert depth_stereo < 0.2 * depth_mono


def test_the_predicted_stereo_covariance_is_smaller_and_sees_more_than_one_eye() -> None:
    right, left = rest_eyes("both")
    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, 3] = right + np.array([-0.3, 0.0, -0.15]) + rng.normal(0.0, 0.02, (5, 3))
    facing = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T  # marker z = root +x: at the eyes
    poses[:, :3, :3] = facing
    markers = (np.eye(4),)
    mono = PredictedMarkerNoise(MarkerNoise(), right, markers)
    stereo = PredictedMarkerNoise(MarkerNoise(), right, markers, left_eye=left, stereo=StereoNoise())
    assert np.all(
        np.trace(stereo(poses)[:, :3, :3], axis1=1, axis2=2) < np.trace(mono(poses)[:, :3, :3], axis1=1, axis2=2)
    )
    assert np.all(stereo.seen_probability(poses) >= mono.seen_probability(poses))


def test_a_two_eye_frame_round_trips_and_a_missing_image_is_refused() -> None:
    right = np.zeros((4, 6, 3), np.uint8)
    left = np.full((4, 6, 3), 7, np.uint8)
    pose_l = np.eye(4)
    pose_l[1, 3] = 0.068
    f = CameraFrame("r1", 1, np.zeros(7), np.eye(4), K, right, 2.0, "both", pose_l, left)
    back = CameraFrame.decode(f.encode())
    assert [v[0] for v in back.views()] == ["right", "left"]
    assert np.array_equal(back.views()[1][2], left) and np.array_equal(back.left_pose, pose_l)
    assert (
        CameraFrame.decode(CameraFrame("r1", 1, np.zeros(7), np.eye(4), K, right, 2.0).encode()).views()[0][0]
        == "right"
    )
    with pytest.raises(MessageError, match="pixel bytes"):
        CameraFrame.decode(f.encode()[: -left.size])
    with pytest.raises(MessageError):
        CameraFrame("r1", 1, np.zeros(7), np.eye(4), K, right, 2.0, "both")


def test_both_eyes_see_a_marker_with_the_likelier_eyes_chance() -> None:
    # What hides a marker from one eye hides it from the other: fully dependent, not independent.
    right, left = rest_eyes("both")
    rng = np.random.default_rng(4)
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, :3, 3] = right + np.array([-0.3, 0.0, -0.15]) + rng.normal(0.0, 0.03, (6, 3))
    poses[:, :3, :3] = (
        so3_exp(np.array([0.0, 0.4, 0.0])) @ np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T
    )
    from common.detection import stored_detection

    markers = (np.eye(4),)
    det = stored_detection()
    both = PredictedMarkerNoise(MarkerNoise(), right, markers, detection=det, left_eye=left, stereo=StereoNoise())
    only = [PredictedMarkerNoise(MarkerNoise(), e, markers, detection=det) for e in (right, left)]
    expected = np.maximum(only[0].seen_probability(poses), only[1].seen_probability(poses))
    np.testing.assert_allclose(both.seen_probability(poses), expected, atol=1e-12)
