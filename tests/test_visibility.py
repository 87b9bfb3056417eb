"""Miss causes judged from the truth, and the visibility calibration table."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from bodyschema import visibility
from common.markers import MarkerLayout
from common.rotations import so3_exp

FACING = np.diag([1.0, -1.0, -1.0])  # marker z (its normal) towards a camera at the origin looking along +z


def _frame(position: list[float], turn_deg: float = 0.0, shown: tuple[int, int] | None = None) -> SimpleNamespace:
    hand = np.eye(4)
    hand[:3, :3] = so3_exp(np.radians(turn_deg) * np.array([0.0, 1.0, 0.0])) @ FACING
    hand[:3, 3] = position
    return SimpleNamespace(
        t_root_cam=np.eye(4),
        t_root_hand_true=hand,
        intrinsics=np.array([500.0, 500.0, 320.0, 240.0]),
        pixels=np.zeros((480, 640, 3), np.uint8),
        marker_pixels={} if shown is None else {0: shown},
    )


@pytest.mark.parametrize(
    ("frame", "cause"),
    [
        (_frame([0.0, 0.0, 0.4]), "not detected"),
        (_frame([0.0, 0.0, 0.4], shown=(300, 1000)), "hidden by the body"),
        (_frame([0.0, 0.0, 0.4], shown=(950, 1000)), "not detected"),
        (_frame([0.0, 0.0, 3.0]), "too small"),
        (_frame([0.0, 0.0, 0.15]), "too close"),
        (_frame([0.0, 0.0, 0.4], turn_deg=80.0), "too oblique"),
        (_frame([0.0, 0.0, 0.4], turn_deg=120.0), "facing away"),
        (_frame([0.5, 0.0, 0.4]), "outside the image"),
        (_frame([0.0, 0.0, -0.4]), "outside the image"),
    ],
)
def test_each_miss_gets_the_first_test_its_marker_fails(frame: SimpleNamespace, cause: str) -> None:
    assert visibility.marker_cause(frame, np.eye(4), 0.03, frame.marker_pixels.get(0)) == cause


def test_a_frame_takes_the_cause_of_the_marker_nearest_to_being_seen() -> None:
    away = np.eye(4)
    away[:3, :3] = so3_exp(np.radians(150.0) * np.array([0.0, 1.0, 0.0]))
    layout = MarkerLayout(0.03, {0: np.eye(4), 1: away})
    frame = _frame([0.0, 0.0, 0.4], shown=(10, 1000))
    assert visibility.miss_cause(frame, layout) == "hidden by the body"
    assert visibility.cause_of("no hand marker visible (truth: hidden by the body)") == "hidden by the body"


def test_the_calibration_bins_predictions_against_outcomes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p = [0.05] * 10 + [0.95] * 20 + [float("nan")]
    seen = [False] * 9 + [True] + [True] * 15 + [False] * 5 + [True]
    bins = visibility.calibration(p, seen)
    assert [(b["n"], round(b["observed"], 2)) for b in bins] == [(10, 0.1), (20, 0.75)]
    from bodyschema.plots import plot_visibility

    path = tmp_path / "visibility.png"
    plot_visibility({"al": bins, "random": visibility.calibration([0.5] * 40, [True] * 25 + [False] * 15)}, path)
    assert path.stat().st_size > 10_000  # a figure, not an empty file


def test_the_calibration_check_tells_a_biased_predictor_from_small_bins_noise() -> None:
    rng = np.random.default_rng(11)
    p = rng.uniform(0.0, 1.0, 1200)
    calibrated = visibility.calibration_check(p, rng.random(1200) < p, seed=1)
    biased = visibility.calibration_check(p, rng.random(1200) < 0.7 * p, seed=1)
    assert calibrated["p_value"] is not None and biased["p_value"] is not None
    assert calibrated["p_value"] > 0.01 and biased["p_value"] < 0.001
    assert biased["worst_gap"] is not None and biased["worst_gap"] > 0.2
    # ~120 attempts a bin: a calibrated predictor rarely strays beyond 0.1; with ~40 a bin it often does.
    assert calibrated["p_beyond"] is not None and calibrated["p_beyond"] < 0.2
    small = visibility.calibration_check(p[:400], rng.random(400) < p[:400], seed=1)
    assert small["p_beyond"] is not None and small["p_beyond"] > calibrated["p_beyond"]
    # No bin with 30 attempts: nothing to check.
    assert visibility.calibration_check(p[:20], p[:20] > 0.5)["worst_gap"] is None
