from __future__ import annotations

import numpy as np
import pytest

from common.markers import BACK_ID, PALM_ID, icub_hand_layout
from common.noise import MarkerNoise, view_geometry
from common.rotations import rotation_angle, so3_exp
from components.vision.core import MarkerDetector, MarkerPose, estimate_hand, fit_noise
from tests.synthetic_camera import look_at, paint_marker

INTRINSICS = np.array([514.681, 514.681, 319.5, 239.5])  # Table 4.2, principal point as SAPIEN renders


def _scene(t_root_hand: np.ndarray, t_root_cam: np.ndarray, ids: tuple[int, ...]) -> np.ndarray:
    layout = icub_hand_layout()
    image = np.full((480, 640, 3), 90, np.uint8)
    for i in ids:
        t_cam_marker = np.linalg.inv(t_root_cam) @ t_root_hand @ layout.markers[i]
        paint_marker(image, i, layout.length, t_cam_marker, INTRINSICS)
    return image


def _back_marker_from_above(turn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hand, camera and image of the back marker seen from above: the marker's normal is the hand's +y,
    turned up towards the camera, then by the rotation vector ``turn``."""
    hand = np.eye(4)
    hand[:3, :3] = so3_exp(turn) @ so3_exp(np.array([np.pi / 2, 0.0, 0.0]))
    hand[:3, 3] = [-0.25, 0.15, 0.05]
    cam = look_at(np.array([-0.05, 0.0, 0.45]), hand[:3, 3])
    return hand, cam, _scene(hand, cam, (BACK_ID,))


def test_view_geometry_of_a_marker_facing_the_camera() -> None:
    cam = np.eye(4)
    marker = np.eye(4)
    marker[:3, 3] = [0, 0, 0.5]
    marker[:3, :3] = np.diag([1.0, -1.0, -1.0])  # normal (z) pointing back at the camera
    r, phi = view_geometry(cam, marker)
    assert r == pytest.approx(0.5) and phi == pytest.approx(0.0, abs=1e-9)
    marker[:3, :3] = so3_exp(np.array([np.radians(45), 0, 0])) @ marker[:3, :3]
    assert view_geometry(cam, marker)[1] == pytest.approx(45.0)


def test_marker_pose_recovered_from_a_painted_image() -> None:
    # View angle 38 deg; some orientations fall into IPPE's two-fold ambiguity at this size (next test).
    hand, cam, image = _back_marker_from_above(np.array([0.6, -0.2, 0.4]))
    det = MarkerDetector(icub_hand_layout().length)
    markers = det.detect(image, INTRINSICS)
    assert [m.marker_id for m in markers] == [BACK_ID]
    est = estimate_hand(markers, cam, icub_hand_layout(), MarkerNoise())
    assert not isinstance(est, str)
    # A 3 cm marker at 0.4 m spans ~40 px: depth is good to about 1 % of the distance, the rest finer.
    err = est.t_root_hand[:3, 3] - hand[:3, 3]
    dist = np.linalg.norm(cam[:3, 3] - hand[:3, 3])
    assert np.linalg.norm(err) < 0.015 * dist
    view = (hand[:3, 3] - cam[:3, 3]) / dist
    assert np.linalg.norm(err - (err @ view) * view) < 0.002  # across the line of sight: within 2 mm
    assert np.degrees(rotation_angle(est.t_root_hand[:3, :3], hand[:3, :3])) < 5.0
    assert np.linalg.eigvalsh(est.covariance).min() > 0


def test_no_marker_is_a_miss() -> None:
    det = MarkerDetector(0.03)
    image = np.full((480, 640, 3), 90, np.uint8)
    markers = det.detect(image, INTRINSICS)
    assert markers == []
    assert estimate_hand(markers, np.eye(4), icub_hand_layout(), MarkerNoise()) == "no hand marker visible"


def test_two_markers_fuse_by_inverse_variance() -> None:
    # The two faces never face one camera together, so the fusion is checked on constructed detections:
    # the palm marker exact and near, the back marker 1 cm off and farther (larger variance).
    layout = icub_hand_layout()
    hand = np.eye(4)
    hand[:3, 3] = [-0.3, 0.0, 0.0]
    shifted = hand.copy()
    shifted[:3, 3] += [0.01, 0.0, 0.0]
    noise = MarkerNoise(los_share=1 / 3, normal_share=1 / 3)  # the thesis's isotropic (4.4)
    markers = [
        MarkerPose(PALM_ID, np.zeros((4, 2)), hand @ layout.markers[PALM_ID], 0.3, 45.0, 0.1),
        MarkerPose(BACK_ID, np.zeros((4, 2)), shifted @ layout.markers[BACK_ID], 0.6, 45.0, 0.1),
    ]
    est = estimate_hand(markers, np.eye(4), layout, noise)
    assert not isinstance(est, str)
    vp_near, _ = noise.variances(np.array(0.3), np.array(45.0))
    vp_far, _ = noise.variances(np.array(0.6), np.array(45.0))
    w_far = (1 / vp_far) / (1 / vp_near + 1 / vp_far)
    assert est.t_root_hand[0, 3] == pytest.approx(-0.3 + 0.01 * w_far, abs=1e-12)
    assert est.covariance[0, 0] == pytest.approx(1 / (1 / vp_near + 1 / vp_far))


def test_noise_model_values_and_fit() -> None:
    model = MarkerNoise(a_pos=2e-4, b_pos=3e-9, floor_pos=0.0)
    vp, _ = model.variances(np.array([0.5]), np.array([45.0]))
    assert vp[0] == pytest.approx(2e-4 * 0.25)
    rng = np.random.default_rng(0)
    r = rng.uniform(0.2, 0.8, 400)
    phi = rng.uniform(0, 90, 400)
    true_var = 2e-4 * r**2 + 3e-9 * (phi - 45) ** 2
    sq = true_var * rng.chisquare(3, 400) / 3
    a, b = fit_noise(r, phi, sq)
    assert a == pytest.approx(2e-4, rel=0.2) and b == pytest.approx(3e-9, rel=0.35)


def test_an_ambiguous_single_marker_offers_the_right_pose_as_its_alternative() -> None:
    # This orientation falls into IPPE's two-fold ambiguity: the best-reprojecting solution is the mirror
    # image (tens of degrees off), the second one is the truth; the estimate carries both.
    hand, cam, image = _back_marker_from_above(np.array([0.3, -0.2, 0.4]))
    layout = icub_hand_layout()
    est = estimate_hand(MarkerDetector(layout.length).detect(image, INTRINSICS), cam, layout, MarkerNoise())
    assert not isinstance(est, str)
    candidates = [est.t_root_hand, *est.alternatives]
    errors = [float(np.degrees(rotation_angle(c[:3, :3], hand[:3, :3]))) for c in candidates]
    assert len(candidates) == 2 and min(errors) < 5.0 < max(errors)


def test_a_markers_error_lies_along_the_line_of_sight_and_reaches_the_hand_through_the_lever() -> None:
    noise = MarkerNoise()
    layout = icub_hand_layout()
    t_hand_marker = layout.markers[PALM_ID]
    marker = np.eye(4)
    marker[:3, :3] = np.diag([1.0, -1.0, -1.0])  # facing an eye at the origin, 0.3 m along +z
    marker[:3, 3] = [0.0, 0.0, 0.3]
    cov = noise.hand_covariance(np.zeros(3), marker[None], t_hand_marker)[0]
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    w, v = np.linalg.eigh(cov[:3, :3])
    assert abs(v[2, -1]) > 0.99  # the largest position variance along the line of sight (z)
    assert w[-1] > 50 * w[0]
    assert np.abs(cov[:3, 3:]).max() > 0  # the marker's turn moves the hand: position and rotation couple
    iso = MarkerNoise(los_share=1 / 3, normal_share=1 / 3).hand_covariance(np.zeros(3), marker[None], t_hand_marker)
    vp, vr = noise.variances(np.array(0.3), np.array(0.0))
    assert np.allclose(iso[0], np.diag([vp] * 3 + [vr] * 3))


def test_full_covariances_fuse_by_information() -> None:
    # Two markers, each with its own line of sight, 1 mm off in different directions: the fused hand is
    # the information-weighted mean of the two hand poses (to first order), and its covariance the inverse
    # of the summed information.
    layout = icub_hand_layout()
    hand = np.eye(4)
    hand[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    hand[:3, 3] = [0.05, 0.02, 0.3]
    noise = MarkerNoise()
    eye = np.zeros(3)
    poses, infos, markers = [], [], []
    for mid, offset in ((PALM_ID, [0.001, 0.0, 0.0]), (BACK_ID, [0.0, 0.001, 0.001])):
        t_hand = hand.copy()
        t_hand[:3, 3] += offset
        t_marker = t_hand @ layout.markers[mid]
        to_eye = (eye - t_marker[:3, 3]) / np.linalg.norm(t_marker[:3, 3])
        phi = float(np.degrees(np.arccos(np.clip(t_marker[:3, 2] @ to_eye, -1, 1))))
        markers.append(MarkerPose(mid, np.zeros((4, 2)), t_marker, float(np.linalg.norm(t_marker[:3, 3])), phi, 0.1))
        poses.append(t_hand[:3, 3])
        infos.append(np.linalg.inv(noise.hand_covariance(eye, t_marker[None], layout.markers[mid])[0]))
    est = estimate_hand(markers, np.eye(4), layout, noise)
    assert not isinstance(est, str)
    info = infos[0] + infos[1]
    expected = np.linalg.solve(info, infos[0][:, :3] @ poses[0] + infos[1][:, :3] @ poses[1])
    assert np.allclose(est.t_root_hand[:3, 3], expected[:3], atol=1e-9)
    assert np.allclose(est.covariance, np.linalg.inv(info))
