"""The planner's marker detection table and its visibility prediction over the hand pose's uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from common.detection import DetectionModel, stored_detection
from common.marker_prediction import PredictedMarkerNoise
from common.noise import MarkerNoise


def test_the_fit_recovers_how_often_markers_are_found() -> None:
    # Found less the more oblique, and never from one side (psi around 180 deg: the fingers' side).
    rng = np.random.default_rng(0)
    n = 6000
    phi, psi, r = rng.uniform(0, 180, n), rng.uniform(-180, 180, n), rng.uniform(0.2, 0.45, n)
    truth = np.clip(1.0 - phi / 90.0, 0.0, 1.0) * np.where(np.abs(psi) > 135.0, 0.1, 0.9)
    found = rng.random(n) < truth
    model = DetectionModel.fit(r, phi, psi, np.zeros(n), found)
    p = model.probability(np.full(4, 0.3), np.array([10.0, 10.0, 70.0, 120.0]), np.array([0.0, 180.0, 0.0, 0.0]))
    assert p[0] > 0.7 and p[1] < 0.3 and p[2] < p[0] and p[3] == 0.0
    facing = phi < 90.0
    pred = model.probability(r, phi, psi, 0)[facing]
    assert abs(pred.mean() - found[facing].mean()) < 0.01  # calibrated on average (a logistic fit's property)
    again = DetectionModel.from_json(model.to_json())
    assert np.array_equal(again.weights, model.weights)
    with pytest.raises(ValueError, match="finite"):
        DetectionModel(np.full(13, np.nan))


def test_the_committed_model_loads_and_says_an_oblique_marker_is_seldom_found() -> None:
    model = stored_detection()
    p = model.probability(np.full(3, 0.3), np.array([30.0, 85.0, 120.0]), np.zeros(3), 0)
    assert p[0] > 0.6 and p[1] < 0.3 and p[2] == 0.0


def test_uncertainty_about_the_hand_pose_softens_the_prediction() -> None:
    # A marker facing the eye 0.3 m away is found most of the time; if the hand may be turned by tens of
    # degrees (an uncertain estimate), the sigma points see it obliquely too, and the prediction drops.
    noise = PredictedMarkerNoise(MarkerNoise(), np.zeros(3), (np.eye(4),), detection=stored_detection())
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # normal along +x: the eye
    pose[:3, 3] = [-0.3, 0.0, 0.0]
    certain = noise.seen_probability(pose[None])[0]
    cov = np.diag([0.05**2] * 3 + [np.radians(40.0) ** 2] * 3)[None]
    uncertain = noise.seen_probability(pose[None], cov)[0]
    assert certain > 0.7 and uncertain < certain - 0.1
    assert noise(pose[None], cov).shape == (1, 6, 6)


def test_the_naive_constant_noise_predicts_nothing_about_visibility() -> None:
    # Table 5.3's Naive AL plans with a constant R: its occlusion model must learn every miss as a miss,
    # which it does only if its prediction of a seen marker is 1 (not the detection model's).
    noise = PredictedMarkerNoise(MarkerNoise(), np.zeros(3), (np.eye(4),), constant=True, detection=stored_detection())
    away = np.eye(4)
    away[:3, 3] = [0.3, 0.0, 0.0]  # the marker's normal points away from the eye
    assert noise.seen_probability(away[None])[0] == 1.0


def test_a_table_of_four_markers_tells_each_apart_and_two_marker_tables_keep_their_columns() -> None:
    from common.detection import features, n_features

    rng = np.random.default_rng(31)
    n = 6000
    r, phi, psi, marker = (
        rng.uniform(0.8, 1.6, n),
        rng.uniform(0, 85, n),
        rng.uniform(-180, 180, n),
        rng.integers(0, 4, n),
    )
    hidden = np.array([0.0, -2.5, 1.0, -0.5])  # marker 1 is mostly hidden, marker 2 seldom
    z = 2.0 - 3.0 * (phi / 90.0) ** 2 + hidden[marker]
    found = rng.random(n) < 1.0 / (1.0 + np.exp(-z))
    model = DetectionModel.fit(r, phi, psi, marker, found)
    assert model.n_markers == 4 and model.weights.shape == (n_features(4),)
    for m in range(4):
        truth = 1.0 / (1.0 + np.exp(-(2.0 - 3.0 * (30.0 / 90.0) ** 2 + hidden[m])))
        assert model.probability(1.2, 30.0, 0.0, m) == pytest.approx(truth, abs=0.05), m
    # Two markers: the indicator of marker 1 and its slope are the index and the index times the view angle.
    cols = features(np.array([1.0, 1.0]), np.array([45.0, 45.0]), np.zeros(2), np.array([0, 1]))
    assert cols.shape == (2, 11) and list(cols[:, -2]) == [0.0, 1.0] and list(cols[:, -1]) == [0.0, 0.5]
    with pytest.raises(ValueError, match="finite numbers"):
        DetectionModel(np.zeros(12))
