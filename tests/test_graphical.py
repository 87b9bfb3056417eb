"""The graphical setting: SAPIEN scene, gaze, predicted marker noise, and a short in-process calibration."""

from __future__ import annotations

import re

import numpy as np
import pytest

from common import robots
from common.gaze import GazeController, neutral_eye_position
from common.marker_prediction import PredictedMarkerNoise
from common.markers import PALM_ID, icub_hand_layout
from common.noise import MarkerNoise, view_geometry
from common.rotations import rotation_angle
from components.simulator.scene import _clean_urdf_text
from tests.graphical import require_sapien


@pytest.fixture(scope="module")
def simulator():  # type: ignore[no-untyped-def]
    require_sapien()
    from bodyschema.calibration import _graphical_simulator

    return _graphical_simulator(None)


def test_cleaned_urdf_has_no_textures_zero_inertias_or_package_paths() -> None:
    from common.urdf_dh import icub_urdf_path

    src = icub_urdf_path()
    text = _clean_urdf_text(src.read_text(), src.parent.parent)
    assert "<texture" not in text and "package://" not in text and "<collision>" not in text
    assert not re.search(r'<mass value="0"', text)
    assert not re.search(r'i(xx|yy|zz)="0"', text)
    assert 'rgba="0 0 0 1"' not in text  # the shipped colours are black


def test_gaze_fixates_a_reachable_point_and_clips_an_unreachable_one() -> None:
    gaze = GazeController()
    point = np.array([-0.25, 0.15, 0.1])  # in front, right, below the eyes
    g = gaze.fixate(point)
    assert g.on_target
    d = point - g.t_root_cam[:3, 3]
    assert np.degrees(np.arccos(g.t_root_cam[:3, 2] @ d / np.linalg.norm(d))) < 0.01
    assert np.all(g.neck >= gaze.head.lower - 1e-9) and np.all(g.neck <= gaze.head.upper + 1e-9)
    behind = gaze.fixate(np.array([0.5, 0.0, 0.3]))  # behind the head: out of every range
    assert not behind.on_target


def test_predicted_noise_is_unseen_away_close_and_out_of_range() -> None:
    layout = icub_hand_layout()
    eye = neutral_eye_position()
    iso = MarkerNoise.named("isotropic")  # the thesis's (4.4); the fitted shape below
    noise = PredictedMarkerNoise(iso, eye, tuple(layout.markers.values()))
    palm = layout.markers[PALM_ID]
    # A hand 30 cm in front of and below the eye, the palm marker turned to face it at 45 deg or so.
    hand = np.eye(4)
    hand[:3, 3] = eye + np.array([-0.25, 0.05, -0.15])
    to_eye = eye - hand[:3, 3]
    normal = to_eye / np.linalg.norm(to_eye)
    x = np.cross(normal, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    marker_rot = np.column_stack([x, np.cross(normal, x), normal])
    hand[:3, :3] = marker_rot @ palm[:3, :3].T
    seen = noise(hand[None])[0]
    r, phi = view_geometry(np.block([[np.eye(3), eye[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]), hand @ palm)
    vp, _ = MarkerNoise().variances(r, phi)
    assert seen[0, 0] == pytest.approx(float(vp), rel=1e-9)
    shaped = PredictedMarkerNoise(MarkerNoise.named("shaped"), eye, tuple(layout.markers.values()))
    assert np.allclose(shaped(hand[None])[0], MarkerNoise().hand_covariance(eye, (hand @ palm)[None], palm)[0])
    assert np.all(shaped(np.stack([hand.copy()]))[:, 0, 0] < noise.unseen)
    close = hand.copy()
    close[:3, 3] = eye + 0.05 * (hand[:3, 3] - eye) / np.linalg.norm(hand[:3, 3] - eye)
    behind = hand.copy()
    behind[:3, 3] = eye + np.array([0.3, 0.0, 0.0])
    out = noise(np.stack([close, behind]))
    assert np.all(out[:, 0, 0] == noise.unseen)
    const = PredictedMarkerNoise(MarkerNoise(), eye, tuple(layout.markers.values()), constant=True)
    c = const(np.stack([hand, close]))
    assert c[0, 0, 0] == c[1, 0, 0] == pytest.approx(float(MarkerNoise().variances(0.3, 45.0)[0]))


def test_rendered_hand_matches_the_urdf_dh_truth_and_markers_are_recovered(simulator) -> None:  # type: ignore[no-untyped-def]
    truth = robots.get_model("urdf")
    layout = simulator.layout
    from components.vision.core import MarkerDetector, estimate_hand

    detector = MarkerDetector(layout.length)
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(40):
        q = truth.random_joints(rng)
        frame = simulator.capture(q, truth.fk(q[None], truth.x)[0, :3, 3])
        # The renderer's own hand frame is the DH truth (float32 poses: well below a micrometre).
        assert np.abs(frame.t_root_hand_true - truth.fk(q[None], truth.x)[0]).max() < 1e-5
        phi = view_geometry(frame.t_root_cam, frame.t_root_hand_true @ layout.markers[PALM_ID])[1]
        if not (20.0 < phi < 60.0 and frame.gaze.on_target):
            continue
        est = estimate_hand(detector.detect(frame.pixels, frame.intrinsics), frame.t_root_cam, layout, MarkerNoise())
        assert not isinstance(est, str), est
        assert np.linalg.norm(est.t_root_hand[:3, 3] - frame.t_root_hand_true[:3, 3]) < 0.01
        assert np.degrees(rotation_angle(est.t_root_hand[:3, :3], frame.t_root_hand_true[:3, :3])) < 5.0
        found += 1
        if found == 3:
            break
    assert found == 3, "no well-placed palm among 40 random configurations"


def test_short_graphical_calibration_learns_and_counts_misses(simulator) -> None:  # type: ignore[no-untyped-def]
    from bodyschema.calibration import RunConfig, calibrate
    from components.planner.core import PlannerConfig

    run = calibrate(RunConfig(robot="urdf", setting="graphical", samples=12), PlannerConfig(method="al"), 0)
    first, last = run.rows[0], run.rows[-1]
    assert last["pos_err_mm"] < 0.5 * first["pos_err_mm"]
    assert last["misses"] == sum(1 for r in run.rows[1:] if r["miss"])
    assert last["discarded"] >= last["misses"]
    # Every sample is recorded, a miss with its status (as the estimator component records it)
    assert len(run.samples) == 12
    assert run.estimator is not None
    assert sum(s.value == "miss" for s in run.estimator.statuses) == last["misses"]
    assert all(r["render_ms"] > 0 for r in run.rows[1:])


@pytest.mark.parametrize("eyes", ["right", "both"])
def test_up_runs_a_short_graphical_calibration_over_zenoh_like_the_harness(
    tmp_path, capsys: pytest.CaptureFixture[str], eyes: str
) -> None:  # type: ignore[no-untyped-def]
    """Four processes, rendering and vision in the loop; the result equals the in-process harness's (mono
    and with both eyes)."""
    require_sapien()
    from pathlib import Path

    from bodyschema import cli
    from bodyschema.calibration import RunConfig, calibrate
    from components.planner.core import PlannerConfig
    from tests.zenoh_util import free_port

    compose = Path(__file__).resolve().parent.parent / "compose.yaml"
    args = ["up", "--compose", str(compose), "--data-dir", str(tmp_path), "--port", str(free_port())]
    args += ["--setting", "graphical", "--samples", "6", "--method", "al", "--timeout", "300", "--eyes", eyes]
    args += ["--record", str(tmp_path / "run.mcap")]
    if eyes == "both":  # shown live too: the view watches beside the run and changes none of it
        args += ["--view-save", str(tmp_path / "run.rrd")]
    rc = cli.main(args)
    out = capsys.readouterr().out
    assert rc == 0, out
    # The report of the estimator's checkpoint measures against the worn arm up rendered (from up's summary).
    (checkpoint,) = (tmp_path / "state").glob("estimator-*[0-9].json")
    assert cli.main(["report", str(checkpoint), "--out", str(tmp_path / "report")]) == 0
    text = capsys.readouterr().out
    assert "Truth: the arm at sample 6: worn `urdf` arm (wear seed 0" in text, text
    if eyes == "both":
        from bodyschema.view import saved_entities

        entities = saved_entities(tmp_path / "run.rrd")
        assert {"world/camera/left/image/markers", "world/camera/right/image", "curves/error/position_mm"} <= entities
    after = float(out.split("after:  position error ")[1].split()[0])
    run = calibrate(RunConfig(robot="urdf", setting="graphical", samples=6, eyes=eyes), PlannerConfig(method="al"), 0)
    counts = out.split("samples 6, updates ")[1].replace(",", " ").split()
    assert int(counts[0]) == len([a for a in run.accepted if a])
    # The same decisions, frames and updates, measured on the same test set.
    assert after == pytest.approx(run.rows[-1]["pos_err_mm"], abs=0.006)  # printed with 2 decimals
    # Each component alone against the recording reproduces what it published, frames included.
    for component in ("vision", "planner", "estimator", "simulator"):
        rc = cli.main(["replay", str(tmp_path / "run.mcap"), "--component", component])
        out = capsys.readouterr().out
        assert rc == 0 and "equal to the recording" in out and "missing none" in out, (component, out)


def test_wear_changes_the_true_arm_and_its_dh_table_stays_exact(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from common import metrics
    from common.truth import Wear
    from common.urdf_dh import PinocchioArm, pose_errors
    from components.simulator.graphical import truth_model
    from components.simulator.scene import render_urdf

    worn = truth_model(Wear(1))
    nominal = robots.get_model("urdf")
    rng = np.random.default_rng(0)
    q = nominal.random_joints(rng, 200)
    pos_mm, _ = metrics.pose_errors(nominal, nominal.x, worn.x, q)
    assert 1.0 < pos_mm < 30.0  # a few millimetres of wear, not a different robot
    arm = PinocchioArm(render_urdf(tmp_path, Wear(1)))
    pos, rot = pose_errors(worn.fk(q, worn.x), arm.fk(q))
    assert pos.max() < 1e-9 and rot.max() < 1e-9


def test_vision_accuracy_writes_its_report(tmp_path, simulator) -> None:  # type: ignore[no-untyped-def]
    import json

    from bodyschema.vision_accuracy import format_summary, run

    summary = run(8, tmp_path, seed=3, picture=tmp_path / "frame.png")
    assert summary["frames"] == 8 and 0.0 <= summary["detection_rate"] <= 1.0
    assert json.loads((tmp_path / "vision_accuracy.json").read_text())["frames"] == 8
    assert (tmp_path / "vision_errors.png").is_file() and "noise fit" in format_summary(summary)
