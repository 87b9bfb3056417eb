"""Both eyes' detection tables: each eye seen from where it will be, fitted to runs' views (issue 12)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bodyschema.cli import main
from bodyschema.visibility_runs import COLUMNS, fit_eye_tables
from common.detection import (
    EYE_BODY_DETECTION_FILE,
    EYE_TABLES,
    DetectionModel,
    stored_detection,
    stored_eye_detection,
    stored_eye_gaze_taper,
    view_direction,
)
from common.marker_prediction import PredictedMarkerNoise
from common.noise import MarkerNoise
from tests.graphical import require_sapien


def _facing_poses() -> np.ndarray:
    """Three hand poses 0.3 m in front of an eye at the origin, the marker's normal towards it."""
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = [[-0.3, 0.0, 0.0], [-0.3, 0.03, 0.0], [-0.3, 0.0, 0.03]]
    poses[:, :3, :3] = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T
    return poses


def _moved(points: np.ndarray) -> np.ndarray:
    """Two eyes that will be 8 cm nearer the hands than at rest, 6 cm apart: ``(N, 2, 3)``."""
    eyes = np.array([[-0.08, -0.03, 0.0], [-0.08, 0.03, 0.0]])
    return np.broadcast_to(eyes, (len(points), 2, 3)).copy()


def test_each_eye_sees_with_its_own_table_from_where_it_will_be() -> None:
    poses, markers = _facing_poses(), (np.eye(4),)
    det = stored_detection()
    right, left = stored_eye_detection()
    noise = PredictedMarkerNoise(
        MarkerNoise(), np.zeros(3), markers, detection=det, left_eye=np.array([0.0, 0.06, 0.0]), fixated=_moved,
        eye_detection=(right, left),
    )  # fmt: skip
    moved = _moved(poses[:, :3, 3])
    expected = [table.probability(*view_direction(moved[:, e], poses), 0) for e, table in enumerate((right, left))]
    assert np.all(np.linalg.norm(moved - poses[:, None, :3, 3], axis=2) > noise.fixated_near[1])  # no near taper
    np.testing.assert_allclose(noise.seen_probability(poses), np.max(expected, axis=0), rtol=1e-12)
    # Fitted on the runs' own predictions, the tables take no sigma points: a pose covariance changes nothing.
    assert not noise.wants_pose_covariance
    cov = np.tile(np.diag([1e-4] * 3 + [1e-2] * 3), (3, 1, 1))
    np.testing.assert_allclose(noise.seen_probability(poses, cov), noise.seen_probability(poses), rtol=1e-12)
    # The resting eyes' table predicts something else for the same poses (so the tables are in use).
    rest = PredictedMarkerNoise(MarkerNoise(), np.zeros(3), markers, detection=det, left_eye=np.array([0.0, 0.06, 0.0]))
    assert np.abs(rest.seen_probability(poses) - noise.seen_probability(poses)).max() > 0.01


def test_eye_tables_need_the_fixated_eyes_and_one_table_per_eye() -> None:
    tables = stored_eye_detection()
    with pytest.raises(ValueError, match="per-eye"):
        det = stored_detection()
        PredictedMarkerNoise(MarkerNoise(), np.zeros(3), (np.eye(4),), detection=det, eye_detection=tables)
    with pytest.raises(ValueError, match="per-eye"):  # one eye, two tables
        PredictedMarkerNoise(
            MarkerNoise(), np.zeros(3), (np.eye(4),), detection=stored_detection(), fixated=_moved, eye_detection=tables
        )


def test_the_committed_tables_load_and_a_broken_file_is_one_line(tmp_path: Path) -> None:
    tables = stored_eye_detection()
    assert len(tables) == len(EYE_TABLES) and all(t.views > 1000 for t in tables)
    bad = tmp_path / "eyes.json"
    bad.write_text(json.dumps({"right": tables[0].to_json()}))
    with pytest.raises(ValueError, match="per-eye marker detection tables") as err:
        stored_eye_detection(bad)
    assert "\n" not in str(err.value)
    full, none = stored_eye_gaze_taper()
    assert 0.0 <= full < none
    for taper, says in (("missing", "cannot read"), ([50.0, 40.0], "full < none"), ("ab", "cannot read")):
        doc = {"right": tables[0].to_json(), "left": tables[1].to_json()}
        bad.write_text(json.dumps(doc if taper == "missing" else {**doc, "beyond_range_deg": taper}))
        with pytest.raises(ValueError, match=says) as err:
            stored_eye_gaze_taper.__wrapped__(bad)
        assert "\n" not in str(err.value)


TAPER = (25.0, 45.0)  # the gaze range's taper the synthetic outcomes are drawn with (deg past the range)


def _views(tables: tuple[DetectionModel, ...], n: int, seed: int) -> np.ndarray:
    """``n`` attempts of two eyes and two markers with outcomes drawn from ``tables``, the eyes fully
    dependent (one uniform per marker decides both eyes: what one eye's chance misses the likelier one may
    still see); a fifth of the attempts past the gaze range, found as :data:`TAPER` tapers the chance."""
    rng = np.random.default_rng(seed)
    rows = []
    for attempt in range(n):
        beyond = 0.0 if rng.random() < 0.8 else rng.uniform(0.0, 80.0)
        reach = np.clip((TAPER[1] - beyond) / (TAPER[1] - TAPER[0]), 0.0, 1.0)
        u = rng.random(2)
        for e, table in enumerate(tables):
            r, phi, psi = rng.uniform(0.16, 0.45, 2), rng.uniform(0.0, 85.0, 2), rng.uniform(-180.0, 180.0, 2)
            # a third of the markers partly behind the body
            hidden = np.where(rng.random(2) < 1 / 3, rng.integers(1, 10, 2) / 9.0, 0.0)
            p = reach * table.probability(r, phi, psi, np.arange(2), hidden)
            for m in range(2):
                rows.append((attempt, e, m, r[m], phi[m], psi[m], beyond <= 40.0, u[m] < p[m], beyond, hidden[m]))
    return np.array(rows, dtype=float)


def test_the_fit_recovers_each_eyes_table_and_the_gaze_taper() -> None:
    truth = stored_eye_detection(EYE_BODY_DETECTION_FILE)  # the tables that weigh what the forearm hides
    views = _views(truth, 3000, 3)
    assert fit_eye_tables(views)[1] == PredictedMarkerNoise.beyond_range_deg  # kept unless asked to fit
    assert all(t.hidden is None for t in fit_eye_tables(views)[0])  # without --body, none of it
    fitted, taper, info = fit_eye_tables(views, fit_taper=True, body=True)
    assert abs(taper[0] - TAPER[0]) <= 6.0 and abs(taper[1] - TAPER[1]) <= 6.0, taper
    rng = np.random.default_rng(4)
    r, phi, psi = rng.uniform(0.18, 0.4, 500), rng.uniform(0.0, 70.0, 500), rng.uniform(-180.0, 180.0, 500)
    for e, name in enumerate(EYE_TABLES):
        gap = np.abs(fitted[e].probability(r, phi, psi, 1) - truth[e].probability(r, phi, psi, 1))
        assert gap.mean() < 0.03, name  # the views past the taper's start (rarely found) did not drag it down
        # and the body's occlusion: a marker partly hidden is found as seldom as the truth says
        assert truth[e].hidden is not None and fitted[e].hidden is not None
        for share in (1 / 9, 4 / 9):
            h = np.full(500, share)
            gap = np.abs(fitted[e].probability(r, phi, psi, 0, h) - truth[e].probability(r, phi, psi, 0, h))
            assert gap.mean() < 0.05, (name, share)  # (blind to it: 0.3-0.8 off)
        assert info[name]["whole views"] == pytest.approx((0.8 + 0.2 * taper[0] / 80.0) * 3000 * 2, rel=0.05)
    # The hand seen, over every attempt: the eyes here are fully dependent, as the prediction takes them.
    assert info["attempts"] == 3000
    for b in info["calibration"]:
        if b["n"] >= 200:
            assert abs(b["observed"] - b["predicted"]) < 0.1, b
    past = info["past the gaze range"]
    assert past["attempts"] == pytest.approx(0.2 * 3000, rel=0.15)
    assert abs(past["predicted"] - past["seen"]) < 0.05


def test_too_few_attempts_past_the_range_keep_the_start_taper() -> None:
    views = _views(stored_eye_detection(), 400, 6)
    attempts = views.reshape(-1, 4, len(COLUMNS))
    inside = attempts[attempts[:, 0, 8] == 0.0]
    few = np.concatenate([inside, attempts[attempts[:, 0, 8] > 0.0][:5]]).reshape(-1, len(COLUMNS))
    assert fit_eye_tables(few, fit_taper=True)[1] == PredictedMarkerNoise.beyond_range_deg


def test_visibility_fit_both_eyes_from_a_views_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    views = tmp_path / "views.csv"
    np.savetxt(views, _views(stored_eye_detection(), 400, 5), delimiter=",", header=",".join(COLUMNS), comments="")
    out = tmp_path / "eyes.json"
    assert main(["visibility-fit", "--eyes", "both", "--views", str(views), "--out", str(out), "--fit-taper"]) == 0
    assert len(stored_eye_detection(out)) == 2
    assert stored_eye_gaze_taper(out)[0] < stored_eye_gaze_taper(out)[1]
    assert "right eye" in capsys.readouterr().out
    header = ",".join(COLUMNS)
    for text, says in (
        ("r,phi,psi\n0.2,10,0\n", "columns"),
        (header + "\n", "no views"),
        (header + "\n0,0,0,0.2,10,0,1,1,0,0\n0,2,0,0.2,10,0,1,1,0,0\n", "row 3: bad eye"),
        (header + "\n0,0,0,0.2,10,0,1,0.5,0,0\n", "bad found"),
        (header + "\n0.5,0,0,0.2,10,0,1,1,0,0\n", "bad attempt"),
        (header + "\n0,0,0,0.2,10,0,1,1,-3,0\n", "bad beyond"),
        (header + "\n0,0,0,0.2,10,0,1,1,0,1.5\n", "bad hidden"),
        (header + "\n0,0,0,0.2,10,0,1,1\n", "columns"),  # a views file of session 10 (no beyond)
        (header + "\n0,0,x,0.2,10,0,1,1,0,0\n", "cannot read"),
    ):
        views.write_text(text)
        assert main(["visibility-fit", "--eyes", "both", "--views", str(views), "--out", str(out)]) == 2, text
        err = capsys.readouterr().err.strip()
        assert says in err and "\n" not in err, err
    # A views file of session 13 (no forearm share) fits the default tables, not the body ones.
    old = _views(stored_eye_detection(), 400, 5)[:, :-1]
    np.savetxt(views, old, delimiter=",", header=",".join(COLUMNS[:-1]), comments="")
    assert main(["visibility-fit", "--eyes", "both", "--views", str(views), "--out", str(out)]) == 0
    assert main(["visibility-fit", "--eyes", "both", "--body", "--views", str(views), "--out", str(out)]) == 2
    assert "columns" in capsys.readouterr().err
    assert main(["visibility-fit", "--fit-taper", "--out", str(out)]) == 2  # the mono table has no taper to fit
    assert "need --eyes both" in capsys.readouterr().err
    # Nothing is rendered when the result could not be written.
    nowhere = tmp_path / "missing" / "eyes.json"
    assert main(["visibility-fit", "--eyes", "both", "--runs", "1", "--out", str(nowhere)]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_runs_views_are_seen_from_where_the_simulators_gaze_puts_each_eye(monkeypatch: pytest.MonkeyPatch) -> None:
    require_sapien()
    from bodyschema import calibration
    from bodyschema.visibility_runs import record_run_views
    from common.gaze import GazeController
    from common.markers import icub_hand_layout

    predicted_poses: list[np.ndarray] = []
    real = calibration.calibrate

    def keeping(*args: Any, frame_sink: Any = None, **kw: Any) -> Any:
        def sink(k: int, q: np.ndarray, frame: Any, predicted: np.ndarray | None) -> None:
            assert predicted is not None
            predicted_poses.append(predicted)
            frame_sink(k, q, frame, predicted)

        return real(*args, frame_sink=sink, **kw)

    monkeypatch.setattr(calibration, "calibrate", keeping)
    views = record_run_views(1, seed=7720, samples=4)
    assert views.shape == (4 * 4, len(COLUMNS)) and len(predicted_poses) == 4
    gaze, markers = GazeController(), list(icub_hand_layout().markers.values())
    checked = 0
    for a, predicted in enumerate(predicted_poses):
        # Each eye's distance to each marker, from the simulator's own gaze at the predicted hand.
        right, left = gaze.fixate_both(predicted[:3, 3])
        for e, eye in enumerate((right, left)):
            for m, t_hand_marker in enumerate(markers):
                row = views[4 * a + 2 * e + m]
                assert (row[0], row[1], row[2]) == (a, e, m)
                if right.on_target and left.on_target:  # with the neck at a limit the two solvers may differ
                    r = np.linalg.norm((predicted @ t_hand_marker)[:3, 3] - eye.t_root_cam[:3, 3])
                    assert row[3] == pytest.approx(r, abs=1e-3)
                    checked += 1
    assert checked > 0
    assert set(np.unique(views[:, 6:8])) <= {0.0, 1.0} and np.all(views[:, 8] >= 0.0)
    assert np.all((views[:, 9] >= 0.0) & (views[:, 9] <= 1.0))
