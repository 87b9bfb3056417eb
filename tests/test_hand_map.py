"""The map of the hand's combined chance (common.hand_map): fitted, stored, and applied where it belongs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bodyschema.cli import main
from common.detection import EYE_DETECTION_FILE, stored_detection, stored_eye_detection, stored_eye_hand_map
from common.hand_map import HandMap
from common.marker_prediction import PredictedMarkerNoise
from common.noise import MarkerNoise
from common.planner_noise import robot_marker_noise


def _outcomes(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, HandMap]:
    """Predictions uniform in [0, 1] and outcomes drawn from a known monotone map of them."""
    truth = HandMap((0.0, 0.2, 0.4, 0.6, 0.8, 1.0), (0.02, 0.12, 0.30, 0.70, 0.85, 0.90))
    rng = np.random.default_rng(seed)
    p = rng.random(n)
    return p, rng.random(n) < truth(p), truth


def test_the_fit_recovers_a_known_map_and_is_nondecreasing() -> None:
    p, seen, truth = _outcomes(20_000, 1)
    fitted = HandMap.fit(p, seen, 6)
    assert np.all(np.diff(fitted.values) >= 0)
    grid = np.linspace(0.0, 1.0, 101)
    assert np.abs(fitted(grid) - truth(grid)).max() < 0.03
    # Outcomes that follow the prediction give (nearly) the identity.
    ident = HandMap.fit(p, np.random.default_rng(2).random(len(p)) < p, 6)
    assert np.abs(ident(grid) - grid).max() < 0.03


def test_bad_maps_and_too_few_attempts_are_one_line_errors() -> None:
    for knots, values in (
        ((0.0, 0.5), (0.0, 1.0)),  # does not reach 1
        ((0.0, 0.5, 1.0), (0.0, 0.6, 0.5)),  # decreasing
        ((0.0, 1.0), (0.0, 1.2)),  # not a probability
        ((0.0, 1.0), (0.0,)),  # one value short
    ):
        with pytest.raises(ValueError, match="hand map") as err:
            HandMap(knots, values)
        assert "\n" not in str(err.value)
    for bad in ([1, 2], {"knots": [0, 1]}, {"knots": "ab", "values": [0, 1]}, {"knots": [0, 1], "values": [0, None]}):
        with pytest.raises(ValueError, match="hand map"):
            HandMap.from_json(bad)
    with pytest.raises(ValueError, match="needs >= 60 attempts"):
        HandMap.fit(np.full(20, 0.5), np.ones(20, dtype=bool))


def _stereo_noise(hand_map: HandMap | None) -> PredictedMarkerNoise:
    """Two resting eyes before three hand poses (the fixated eyes 8 cm nearer), the stored per-eye tables."""

    def moved(points: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.array([[-0.08, -0.03, 0.0], [-0.08, 0.03, 0.0]]), (len(points), 2, 3)).copy()

    return PredictedMarkerNoise(
        MarkerNoise(), np.zeros(3), (np.eye(4),), detection=stored_detection(), left_eye=np.array([0.0, 0.06, 0.0]),
        fixated=moved, eye_detection=stored_eye_detection(), hand_map=hand_map,
    )  # fmt: skip


def test_the_map_changes_the_hands_chance_and_not_the_information() -> None:
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = [[-0.3, 0.0, 0.0], [-0.3, 0.03, 0.0], [-0.3, 0.0, 0.03]]
    poses[:, :3, :3] = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T
    squash = HandMap((0.0, 1.0), (0.1, 0.6))
    plain, mapped = _stereo_noise(None), _stereo_noise(squash)
    raw = plain.seen_probability(poses)
    assert np.ptp(raw) > 0.0 and np.all(raw > 0.2)
    np.testing.assert_allclose(mapped.seen_probability(poses), squash(raw), rtol=1e-12)
    np.testing.assert_allclose(mapped(poses), plain(poses), rtol=1e-12)  # each marker's weight is the tables'
    cov, seen = mapped.covariance_and_seen(poses)
    np.testing.assert_allclose(seen, squash(raw), rtol=1e-12)
    np.testing.assert_allclose(cov, plain(poses), rtol=1e-12)


def test_the_committed_map_is_the_stereo_default_only() -> None:
    stored = stored_eye_hand_map()
    assert stored is not None and np.all(np.diff(stored.values) >= 0)
    assert robot_marker_noise("urdf", "both", "detection").hand_map == stored
    assert robot_marker_noise("urdf", "both", "body").hand_map is None  # fitted for the default tables
    assert robot_marker_noise("urdf", "right", "detection").hand_map is None
    assert replace(robot_marker_noise("urdf", "both", "detection"), hand_map=None).hand_map is None


def test_visibility_map_from_an_attempts_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p, seen, truth = _outcomes(3000, 3)
    attempts = tmp_path / "attempts.csv"
    rows = np.column_stack([np.full(len(p), 7.0), np.arange(len(p)) // 50, np.arange(len(p)) % 50 + 1, p, seen])
    np.savetxt(attempts, rows, delimiter=",", header="seed,run,sample,predicted,seen", comments="")
    out = tmp_path / "tables.json"
    out.write_text(EYE_DETECTION_FILE.read_text())
    assert main(["visibility-map", "--attempts", str(attempts), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    committed = json.loads(EYE_DETECTION_FILE.read_text())
    assert doc["right"] == committed["right"] and doc["left"] == committed["left"]  # the tables are kept
    fitted = stored_eye_hand_map.__wrapped__(out)
    grid = np.linspace(0.0, 1.0, 51)
    assert np.abs(fitted(grid) - truth(grid)).max() < 0.08
    assert doc["hand_map"]["fit"]["attempts"] == 3000
    assert "3000 attempts" in capsys.readouterr().out
    # Bad input: one line each, and the tables file is left as it was.
    before = out.read_text()
    broken = tmp_path / "broken.csv"
    broken.write_text("seed,run,sample,predicted,seen\n1,0,1,1.5,1\n")
    for argv, message in (
        (["--attempts", str(broken)], "bad value"),
        (["--attempts", str(attempts), "--knots", "1"], "--knots"),
        (["--attempts", str(attempts), "--out", str(tmp_path / "none.json")], "cannot read"),
    ):
        assert main(["visibility-map", *argv, *([] if "--out" in argv else ["--out", str(out)])]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    assert out.read_text() == before
    with pytest.raises(SystemExit):
        main(["visibility-map", "--seeds", "1,1"])


class _Graded:
    """A noise model whose chance of the hand seen grows with the hand's x (0 to 1 over -0.5..0.5 m), mapped
    by ``hand_map`` where given (as PredictedMarkerNoise maps its combined chance)."""

    def __init__(self, hand_map: HandMap | None) -> None:
        self.hand_map = hand_map

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        return np.broadcast_to(1e-8 * np.eye(6), (len(poses), 6, 6)).copy()

    def seen_probability(self, poses: np.ndarray) -> np.ndarray:
        p = np.clip(0.5 + poses[:, 0, 3], 0.0, 1.0)
        return p if self.hand_map is None else self.hand_map(p)


def test_the_visibility_floor_is_mapped_with_the_chance_so_the_same_candidates_pass() -> None:
    from common import robots
    from common.priors import initial_covariance
    from components.planner.core import ACost, criterion_weights

    model = robots.thesis_model()
    p0 = initial_covariance(robots.initial_error_widths(7))
    weights = criterion_weights(model, p0, "scaled")
    qs = model.random_joints(np.random.default_rng(8), 400)
    squeeze = HandMap((0.0, 0.6, 1.0), (0.0, 0.85, 0.9))
    plain = ACost(model, model.x, p0, weights, _Graded(None), min_seen=0.7)
    mapped = ACost(model, model.x, p0, weights, _Graded(squeeze), min_seen=0.7)
    assert mapped.min_seen == pytest.approx(float(squeeze(0.7)))
    short_plain, short_mapped = plain.shortfall(qs), mapped.shortfall(qs)
    assert 0 < (short_plain > 0).sum() < len(qs)
    np.testing.assert_array_equal(short_plain > 0, short_mapped > 0)
    # The ranking is the map's: the same candidate is the cheapest either way.
    assert int(np.argmin(plain(qs))) == int(np.argmin(mapped(qs)))


def test_the_runs_platt_correction_learns_from_the_tables_own_chance() -> None:
    from common.marker_prediction import without_hand_map

    noise = robot_marker_noise("urdf", "both", "detection")
    assert noise.hand_map is not None and without_hand_map(noise).hand_map is None
    plain = robot_marker_noise("urdf", "right", "detection")
    assert without_hand_map(plain) is plain


def test_the_inverse_undoes_the_map_where_it_rises() -> None:
    m = HandMap((0.0, 0.2, 0.4, 0.6, 0.8, 1.0), (0.005, 0.157, 0.344, 0.665, 0.847, 0.908))
    p = np.linspace(0.0, 1.0, 201)
    np.testing.assert_allclose(m.inverse(m(p)), p, atol=1e-12)
    flat = HandMap((0.0, 0.5, 1.0), (0.2, 0.2, 0.9))
    assert flat.inverse(np.array([0.2]))[0] == 0.0  # the least chance that maps there


def test_naive_al_predicts_no_chance_so_nothing_is_mapped() -> None:
    assert robot_marker_noise("urdf", "both", "detection", naive=True).hand_map is None
    assert robot_marker_noise("urdf", "both", "detection", hand_map=False).hand_map is None


def test_visibility_map_refuses_an_unwritable_attempts_file_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "tables.json"
    out.write_text(EYE_DETECTION_FILE.read_text())
    missing = tmp_path / "no" / "attempts.csv"
    assert main(["visibility-map", "--attempts", str(missing), "--out", str(out), "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot write" in err and len(err.splitlines()) == 1
    header = tmp_path / "header.csv"
    header.write_text("seed,run,sample,predicted,seen\n")
    assert main(["visibility-map", "--attempts", str(header), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
