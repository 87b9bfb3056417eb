"""The occlusion model on a 1-D case like Fig. 3.7 (square-wave visibility)."""

from __future__ import annotations

import numpy as np
import pytest

from components.planner.occlusion import OcclusionModel


def test_prior_expects_the_hand_to_be_seen() -> None:
    assert OcclusionModel().success_probability(np.array([[0.3]]))[0] == 1.0
    assert OcclusionModel(a0=1, b0=1).success_probability(np.array([[0.3]]))[0] == 0.5


def test_square_wave_1d_like_fig_3_7() -> None:
    model = OcclusionModel(length_scale=0.05, sigma=1.0, a0=1.0, b0=1.0)
    xs = np.linspace(0.05, 0.95, 10)
    visible = (xs % 0.5) < 0.25  # square wave: seen on [0, .25) and [.5, .75)
    for x, v in zip(xs, visible, strict=True):
        model.add(np.array([x]), bool(v))
    eta = model.success_probability(xs[:, None], fast=False)  # the exact float64 formula
    # At a training point the kernel is sigma = 1: eta = (S + 1) / (S + U + 2) plus the neighbours' pull.
    assert np.all(eta[visible] > 0.6) and np.all(eta[~visible] < 0.4)
    # Exactly at the first point, with the neighbours' weights by hand:
    k = np.exp(-0.5 * ((xs - xs[0]) / 0.05) ** 2)
    expected = (k @ visible + 1) / (k @ visible + 1 + k @ ~visible + 1)
    assert eta[0] == pytest.approx(expected, rel=1e-12)
    # Far from all data the prior returns (0.5 for a0 = b0 = 1).
    assert model.success_probability(np.array([[5.0]]))[0] == pytest.approx(0.5)


def test_prior_a0_1_b0_0_is_one_until_a_miss_nearby() -> None:
    model = OcclusionModel(length_scale=0.1)
    model.add(np.array([0.2, 0.2]), True)
    assert model.success_probability(np.array([[0.8, 0.8]]))[0] == pytest.approx(1.0)
    model.add(np.array([0.8, 0.8]), False)
    eta = model.success_probability(np.array([[0.8, 0.8], [0.2, 0.2]]))
    assert eta[0] == pytest.approx(1.0 / 2.0, rel=1e-6)  # (0 + 1) / (0 + 1 + 1 + 0)
    assert eta[1] > 0.99


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError):
        OcclusionModel(length_scale=0.0)
    with pytest.raises(ValueError):
        OcclusionModel(a0=0.0, b0=0.0)


def test_fast_probability_matches_the_reference() -> None:
    rng = np.random.default_rng(1)
    model = OcclusionModel(length_scale=np.full(7, 0.2))
    for _ in range(300):
        u = rng.random(7)
        model.add(u, bool(u[0] > 0.4))
    cand = rng.random((50, 7))
    np.testing.assert_allclose(model.success_probability(cand), model.success_probability(cand, fast=False), atol=1e-5)


def test_with_predictions_it_learns_what_the_prediction_gets_wrong() -> None:
    from components.planner.occlusion import OcclusionModel

    thesis, same = OcclusionModel(length_scale=0.2), OcclusionModel(length_scale=0.2)
    rng = np.random.default_rng(4)
    for _ in range(30):
        u, ok = rng.random(7), bool(rng.random() < 0.6)
        thesis.add(u, ok)
        same.add(u, ok, expected=1.0)
    probe = rng.random((50, 7))
    assert np.allclose(thesis.success_probability(probe), same.success_probability(probe))  # E = 1: (3.46)
    # A detection model that predicted 0.5 where every attempt succeeded, and 0.9 where every one missed.
    m = OcclusionModel(length_scale=0.05)
    for _ in range(10):
        m.add(np.full(7, 0.2), True, expected=0.5)
        m.add(np.full(7, 0.8), False, expected=0.9)
    low, high, far = m.success_probability(np.array([np.full(7, 0.2), np.full(7, 0.8), np.full(7, 0.5)]))
    assert low > 1.5 and high < 0.15 and abs(far - 1.0) < 1e-6  # far from both: no evidence, no correction
    with pytest.raises(ValueError, match="probability"):
        m.add(np.zeros(7), True, expected=1.5)


def test_the_runs_recalibration_learns_an_optimistic_model_and_starts_at_the_identity() -> None:
    from common.detection import recalibrate
    from components.planner.recalibration import VisibilityCalibration

    cal = VisibilityCalibration()
    assert cal.params == (0.0, 1.0)
    p = np.array([0.0, 0.3, 0.85])
    assert np.array_equal(recalibrate(p, cal.params), p)
    rng = np.random.default_rng(5)
    for _ in range(300):  # the model says 0.85 where 0.6 is found
        cal.add(0.85, bool(rng.random() < 0.6))
    after = recalibrate(np.array([0.85, 0.0]), cal.params)
    assert abs(after[0] - 0.6) < 0.08 and after[1] == 0.0
    few = VisibilityCalibration()
    few.add(0.85, False)  # one miss moves the map a little, not all the way
    assert 0.5 < recalibrate(np.array([0.85]), few.params)[0] < 0.85
    with pytest.raises(ValueError, match="probability"):
        few.add(1.5, True)


def test_the_recalibration_is_the_map_fit_and_ignores_the_models_certainties() -> None:
    from scipy.optimize import minimize

    from common.detection import LOGIT_EPS, logit
    from components.planner.recalibration import VisibilityCalibration

    rng = np.random.default_rng(8)
    # Outcomes almost separated by the model (where a full Newton step overshot to beta ~ 50), and hard
    # gates' zeros that are found half the time (which the map cannot move and must not learn from).
    p = np.concatenate([rng.uniform(0.6, 0.99, 25), rng.uniform(0.05, 0.3, 10), np.zeros(15)])
    found = np.concatenate([rng.random(25) < 0.95, rng.random(10) < 0.05, rng.random(15) < 0.5])
    cal = VisibilityCalibration()
    for pi, fi in zip(p, found, strict=True):
        cal.add(float(pi), bool(fi))
    keep = (p > LOGIT_EPS) & (p < 1 - LOGIT_EPS)
    x, y = logit(p[keep]), found[keep].astype(float)
    lam = cal.prior_weight * 0.25

    def objective(w: np.ndarray) -> float:
        z = w[0] + w[1] * x
        return float(np.sum(np.logaddexp(0, z) - y * z) + 0.5 * lam * (w[0] ** 2 + (w[1] - 1) ** 2))

    best = minimize(objective, [0.0, 1.0]).x
    np.testing.assert_allclose(cal.params, best, atol=1e-4)
    assert 0.3 < cal.params[1] < 5.0
