"""Any described arm in the graphical setting: its markers and a camera fixed beside it (issue 15)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from common.camera import CameraSpec, FixedCamera, look_at
from common.description import load_description
from tests.graphical import require_sapien


def test_look_at_points_the_optical_axis_and_keeps_the_picture_upright() -> None:
    t = look_at(np.array([2.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(t[:3, 2], [-1.0, 0.0, 0.0], atol=1e-12)  # z forward, towards the target
    np.testing.assert_allclose(t[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)  # y down: the world's up is image-up
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
    for target, up, says in (([2.0, 0.0, 1.0], [0, 0, 1], "own position"), ([2.0, 0.0, 0.0], [0, 0, 1], "along")):
        with pytest.raises(ValueError, match=says):
            look_at(np.array([2.0, 0.0, 1.0]), np.array(target), np.array(up, dtype=float))


def test_a_fixed_camera_sees_what_projects_into_its_picture() -> None:
    camera = FixedCamera(look_at(np.array([2.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 1.0])), CameraSpec())
    centre, behind = np.zeros(3), np.array([4.0, 0.0, 2.0])
    aside = np.array([0.0, 5.0, 0.0])  # 68 deg off the axis: outside the 32 deg half field of view
    assert list(camera.sees(np.stack([centre, behind, aside]))) == [True, False, False]
    # At the picture's edge: inside with no margin, outside with one.
    spec = camera.spec
    ray = np.array([(spec.width - 1 - 1.0 - spec.cx) / spec.fx, 0.0, 1.0])
    edge = camera.position + camera.t_base_cam[:3, :3] @ (ray * 2.0)
    assert camera.sees(edge[None])[0] and not camera.sees(edge[None], margin_px=5.0)[0]


def test_the_panda_preset_has_markers_and_a_camera_and_bad_sections_are_one_line(tmp_path: Path) -> None:
    d = load_description("panda")
    layout, camera = d["markers"], d["camera"]
    assert layout.length == pytest.approx(0.08) and set(layout.markers) == {0, 1}
    for t in layout.markers.values():
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(layout.markers[0][:3, 2], [1.0, 0.0, 0.0])  # marker 0 faces the hand's +x
    assert camera.sees(np.array([[0.0, 0.0, 0.4]]))[0]  # the middle of its reach is in the picture
    base = f"urdf: {d['urdf']}\nbase_link: panda_link0\ntip_link: panda_hand_tcp\n"
    good_marker = "{position: [0.04, 0, -0.08], normal: [1, 0, 0], up: [0, 0, 1]}"
    for extra, says in (
        ("markers: {length: 0.05}\n", "length and poses"),
        (f"markers: {{length: 2.0, poses: {{0: {good_marker}}}}}\n", "0.005..0.5"),
        (f"markers: {{length: 0.05, poses: {{60: {good_marker}}}}}\n", "0..49"),
        ("markers: {length: 0.05, poses: {0: {position: [0, 0], normal: [1, 0, 0], up: [0, 0, 1]}}}\n", "3 finite"),
        ("markers: {length: 0.05, poses: {0: {position: [0, 0, 0], normal: [1, 0, 0], up: [2, 0, 0]}}}\n", "along"),
        ("markers: {length: 0.05, poses: {0: {position: [0, 0, 0], normal: [0, 0, 0], up: [0, 0, 1]}}}\n", "zero"),
        ("camera: {position: [1, 0, 0]}\n", "position and look_at"),
        ("camera: {position: [1, 0, 0], look_at: [1, 0, 0]}\n", "own position"),
        ("camera: {position: [1, 0, 0], look_at: [0, 0, 0], fx: -3}\n", "positive"),
        ("camera: {position: [1, 0, 0], look_at: [0, 0, 0], lens: 3}\n", "position and look_at"),
        ("camera: {position: [1, 0, 0], look_at: [0, 0, 0], width: 640.5}\n", "whole number"),
        ("camera: {position: [1, 0, 0], look_at: [0, 0, 0], cx: 900}\n", "inside the"),
        (f"markers: {{length: 0.05, poses: {{true: {good_marker}}}}}\n", "0..49"),
    ):
        bad = tmp_path / "bad.yaml"
        bad.write_text(base + extra)
        with pytest.raises(ValueError, match=says) as err:
            load_description(str(bad))
        assert "\n" not in str(err.value)


def test_the_vision_needs_a_descriptions_markers_only_in_the_graphical_setting(tmp_path: Path) -> None:
    from common.runtime import ConfigError
    from components.vision.node import VisionService

    bare = _cameraless(tmp_path)
    VisionService({"run_id": "r", "robot": bare, "setting": "geometric"})  # no frames to look at
    assert set(VisionService({"run_id": "r", "robot": "panda", "setting": "graphical"}).layout.markers) == {0, 1}
    with pytest.raises(ConfigError, match="no markers"):
        VisionService({"run_id": "r", "robot": bare, "setting": "graphical"})


def test_a_description_whose_mesh_is_missing_is_one_line(tmp_path: Path) -> None:
    from common.description import described_model
    from components.simulator.arm_scene import clean_urdf

    urdf = load_description("panda")["urdf"]
    broken = tmp_path / "panda.urdf"
    broken.write_text(urdf.read_text().replace("visual/link3.dae", "visual/no-such-link.dae"))
    with pytest.raises(ValueError, match="no-such-link") as err:
        clean_urdf(broken, None, described_model("panda").joint_names[1:])
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("robot", ["panda", "icub-left"])
def test_the_rendered_worn_arm_is_its_dh_truth_and_its_markers_are_found(robot: str) -> None:
    require_sapien()
    from common.description import described_model
    from common.truth import Wear
    from components.simulator.arm_scene import described_truth
    from components.simulator.fixed_camera import FixedCameraSimulator
    from components.vision.core import MarkerDetector

    wear = Wear(4)
    truth, nominal = described_truth(robot, wear), described_model(robot)
    assert np.abs(truth.x[: nominal.n_params] - nominal.x).max() > 1e-3  # the wear moved the table
    np.testing.assert_array_equal(truth.base, nominal.base)  # on the nominal base and tool
    np.testing.assert_array_equal(truth.tool, nominal.tool)
    sim = FixedCameraSimulator(robot, wear)
    detector = MarkerDetector(sim.layout.length)
    rng = np.random.default_rng(5)
    found, errors = 0, []
    for _ in range(12):
        q = nominal.random_joints(rng)
        frame = sim.capture(q)
        fk = truth.fk(q[None], truth.x)[0]
        np.testing.assert_allclose(frame.t_root_hand_true, fk, atol=5e-6)  # SAPIEN poses are float32
        assert frame.pixels.shape == (960, 1280, 3) and frame.gaze is None
        seen = [m for m in detector.detect(frame.pixels, frame.intrinsics) if m.marker_id in sim.layout.markers]
        found += bool(seen)
        for m in seen:  # the camera pose is the description's: the marker is where the truth puts it
            marker = frame.t_root_cam @ m.t_cam_marker
            errors.append(np.linalg.norm(marker[:3, 3] - (fk @ sim.layout.markers[m.marker_id])[:3, 3]))
    # 1.2-2 m away, a 40-50 px marker's distance is known to a centimetre or two (along the line of sight).
    assert found >= 3 and np.median(errors) < 0.04
    sim.close()


def _cameraless(tmp_path: Path) -> str:
    """A description with no markers and no camera (the iCub's left arm's chain alone)."""
    copy = tmp_path / "bare.yaml"
    copy.write_text("name: bare\nurdf: example-robot-data:icub_description/robots/icub.urdf\nbase_link: root_link\n"
                    "tip_link: l_hand_dh_frame\nhold: [torso_pitch, torso_roll, torso_yaw]\n")  # fmt: skip
    return str(copy)


def _untabled(tmp_path: Path) -> str:
    """A copy of the panda's description under another name: a fixed camera with no fitted table."""
    text = (Path(__file__).resolve().parent.parent / "common" / "data" / "robots" / "panda.yaml").read_text()
    urdf = load_description("panda")["urdf"]
    copy = tmp_path / "untabled.yaml"
    copy.write_text(text.replace("name: panda", "name: untabled").replace(
        "urdf: example-robot-data:panda_description/urdf/panda.urdf", f"urdf: {urdf}"))  # fmt: skip
    assert load_description(str(copy))["name"] == "untabled"
    return str(copy)


def test_the_panda_calibrates_in_the_graphical_setting(tmp_path: Path) -> None:
    require_sapien()
    from bodyschema.calibration import RunConfig, calibrate
    from components.planner.core import PlannerConfig

    with pytest.raises(ValueError, match="no fitted detection table"):
        RunConfig(robot=_untabled(tmp_path), setting="graphical")  # its camera's table is not fitted
    with pytest.raises(ValueError, match="markers and a camera"):
        RunConfig(robot=_cameraless(tmp_path), setting="graphical", visibility="geometry")
    run = calibrate(RunConfig(robot="panda", setting="graphical", samples=12, seed=9301, visibility="geometry"),
                    PlannerConfig("al"), 0)  # fmt: skip
    first, last = run.rows[0], run.rows[-1]
    assert "worn arm" in run.truth.label
    assert last["pos_err_mm"] < 0.1 * first["pos_err_mm"] and sum(run.accepted) >= 6


def test_a_camera_off_its_description_is_estimated_or_it_biases_the_arm(tmp_path: Path) -> None:
    """The rendered camera is off where the description puts it (the wear's camera error): with the camera's
    error in the state the run reaches what the images allow; trusting the description it cannot."""
    require_sapien()
    from bodyschema.calibration import RunConfig, calibrate, repetition_wear
    from bodyschema.export import export_all
    from common import dh
    from common.description import described_camera
    from components.planner.core import PlannerConfig
    from components.simulator.arm_scene import camera_truth

    ends = {}
    for estimate in (True, False):
        config = RunConfig(robot="panda", setting="graphical", samples=15, seed=9302, camera_estimate=estimate)
        run = calibrate(config, PlannerConfig("al"), 0)
        assert ("(estimated)" if estimate else "(not estimated)") in run.truth.label
        assert run.ekf.x.size == run.start.robot.n_params == 28 + (6 if estimate else 0)
        ends[estimate] = run.rows[-1]["pos_err_mm"]
        if estimate:
            true_camera = run.truth.arm.x[28:]
            estimated = run.ekf.x[28:]
            assert np.linalg.norm(true_camera[:3]) > 0.005  # the camera really is off
            files = export_all(run.start.robot.chain(), run.ekf.x, run.ekf.P, tmp_path, "panda")
            assert str(tmp_path / "camera.yaml") in files["files"] and files["urdf_check"]["max_pos_m"] < 1e-9
            written = np.array(yaml.safe_load((tmp_path / "camera.yaml").read_text())["calibrated"]["matrix"])
            described = described_camera("panda").t_base_cam
            np.testing.assert_allclose(written, np.linalg.inv(dh.camera_transform(estimated)) @ described, atol=1e-9)
            true_pose = camera_truth("panda", repetition_wear(config, 0))[0]
            assert np.abs(written - true_pose).max() < np.abs(described - true_pose).max()  # nearer than believed
            seen = dh.camera_transform(estimated) @ np.linalg.inv(dh.camera_transform(true_camera))
            assert np.degrees(np.linalg.norm(dh.camera_error(seen)[3:])) < 1.0  # turned within a degree
    assert ends[False] > 5.0 and ends[True] < 0.3 * ends[False], ends  # 15 samples: 2.5 mm against 13.7


def test_up_runs_the_panda_over_zenoh_like_the_harness(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Four processes with the fixed camera: the simulator renders the worn panda, the vision finds the
    description's markers, the planner predicts from the camera; the result is the harness's."""
    require_sapien()
    from bodyschema import cli
    from bodyschema.calibration import RunConfig, calibrate
    from components.planner.core import PlannerConfig
    from tests.zenoh_util import free_port

    compose = Path(__file__).resolve().parent.parent / "compose.yaml"
    args = ["up", "--compose", str(compose), "--data-dir", str(tmp_path), "--port", str(free_port())]
    args += ["--setting", "graphical", "--robot", "panda", "--samples", "5", "--method", "al", "--timeout", "300"]
    args += ["--record", str(tmp_path / "run.mcap")]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    after = float(out.split("after:  position error ")[1].split()[0])
    config = RunConfig(robot="panda", setting="graphical", samples=5)  # its camera's detection table
    run = calibrate(config, PlannerConfig(method="al"), 0)
    assert int(out.split("samples 5, updates ")[1].replace(",", " ").split()[0]) == sum(run.accepted)
    assert after == pytest.approx(run.rows[-1]["pos_err_mm"], abs=0.006)  # printed with 2 decimals
    for component in ("vision", "planner", "estimator", "simulator"):
        assert cli.main(["replay", str(tmp_path / "run.mcap"), "--component", component]) == 0
        text = capsys.readouterr().out
        assert "equal to the recording" in text and "missing none" in text, (component, text)
    # Replayed with another camera_estimate than the run's, the estimator says why in one line.
    for component in ("estimator", "planner"):
        argv = ["replay", str(tmp_path / "run.mcap"), "--component", component, "--set", "camera_estimate=false"]
        assert cli.main(argv) == 2 and "camera_estimate" in capsys.readouterr().err
    # A robot with no camera is refused in one line before anything starts.
    argv = ["up", "--setting", "graphical", "--robot", _cameraless(tmp_path), "--data-dir", str(tmp_path / "x")]
    assert cli.main(argv) == 2
    assert "with markers and a camera" in capsys.readouterr().err
    argv = ["up", "--setting", "graphical", "--robot", "panda", "--change", "offset", "--data-dir", str(tmp_path / "y")]
    assert cli.main(argv) == 2 and "iCub only" in capsys.readouterr().err


def test_a_fixed_camera_plans_with_its_table_or_else_the_geometry_gates(tmp_path: Path) -> None:
    from bodyschema.cli import build_parser
    from bodyschema.commands.calibrate import _configs
    from bodyschema.commands.common import CliError

    parser = build_parser()
    untabled = _untabled(tmp_path)
    run, _ = _configs(parser.parse_args(["calibrate", "--setting", "graphical", "--robot", untabled]), "al")
    assert run.visibility == "geometry"  # no table fitted for that camera
    run, _ = _configs(parser.parse_args(["calibrate", "--setting", "graphical", "--robot", "panda"]), "al")
    assert run.visibility == "detection"  # the panda's camera has its table (common/data)
    run, _ = _configs(parser.parse_args(["calibrate", "--setting", "graphical"]), "al")
    assert run.robot == "urdf" and run.visibility == "detection"
    args = parser.parse_args(["calibrate", "--setting", "graphical", "--robot", untabled, "--visibility", "detection"])
    with pytest.raises(CliError, match="no fitted detection table"):
        _configs(args, "al")
    args = parser.parse_args(["calibrate", "--setting", "graphical", "--robot", "panda", "--camera-error-mm", "100"])
    with pytest.raises(CliError, match="camera error must be within"):
        _configs(args, "al")  # one line before anything renders


def test_the_planners_prediction_for_each_setting_is_built_from_the_stored_tables() -> None:
    from common.detection import EYE_BODY_DETECTION_FILE, stored_detection, stored_eye_detection, stored_eye_gaze_taper
    from common.planner_noise import fixed_camera_noise, planner_marker_noise

    both = planner_marker_noise("both", "detection")
    assert both.eye_detection == stored_eye_detection() and both.beyond_range_deg == stored_eye_gaze_taper()
    assert both.detection is stored_detection() and both.fixated is not None and both.left_eye is not None
    assert both.occluder is None and not both.wants_joints  # the default tables do not weigh the forearm
    body = planner_marker_noise("both", "body")
    assert body.eye_detection == stored_eye_detection(EYE_BODY_DETECTION_FILE) and body.wants_joints
    with pytest.raises(ValueError, match="both eyes"):
        planner_marker_noise("right", "body")
    from bodyschema.calibration import RunConfig

    for setting, eyes in (("graphical", "right"), ("geometric", "right")):  # refused before anything renders
        with pytest.raises(ValueError, match="both eyes"):
            RunConfig(robot="urdf", setting=setting, eyes=eyes, visibility="body")
    assert RunConfig(robot="urdf", setting="graphical", eyes="both", visibility="body").visibility == "body"
    mono = planner_marker_noise("right", "detection", naive=True)
    assert mono.eye_detection is None and mono.fixated is None and mono.left_eye is None and mono.constant
    assert planner_marker_noise("left", "geometry").detection is None
    with pytest.raises(ValueError, match="visibility"):
        planner_marker_noise("right", "tables")
    d = load_description("panda")
    fixed = fixed_camera_noise(d["camera"], d["markers"])
    assert fixed.camera is d["camera"] and np.array_equal(fixed.eye, d["camera"].position)
    assert fixed.intrinsics == tuple(d["camera"].spec.intrinsics) and fixed.marker_length == pytest.approx(0.08)


def test_up_ends_at_a_components_configuration_error_with_its_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A component that exits 2 (a ConfigError) fails the same way every time: up is not restarting it five
    times, it stops at once with that component's one line."""
    from bodyschema import cli
    from tests.zenoh_util import free_port

    compose = (Path(__file__).resolve().parent.parent / "compose.yaml").read_text()
    bad = tmp_path / "compose.yaml"
    vision = 'command: ["python", "-m", "components.vision"'
    bad.write_text(compose.replace(vision, vision + ', "--log-level", "LOUD"'))
    assert bad.read_text() != compose
    args = ["up", "--compose", str(bad), "--data-dir", str(tmp_path / "d"), "--port", str(free_port())]
    assert cli.main([*args, "--setting", "geometric", "--samples", "3", "--timeout", "120"]) == 2
    err = capsys.readouterr().err
    assert "vision:" in err and "LOUD" in err and "restarting" not in err, err


def test_a_fixed_cameras_table_is_fitted_from_a_views_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bodyschema.cli import main
    from common.detection import DetectionModel, stored_camera_detection

    truth = stored_camera_detection("panda")
    assert truth is not None and truth.views > 500
    rng = np.random.default_rng(8)
    r, phi, psi, m = (
        rng.uniform(1.2, 2.8, 3000),
        rng.uniform(0, 89, 3000),
        rng.uniform(-180, 180, 3000),
        rng.integers(0, 2, 3000),
    )
    found = rng.random(3000) < truth.probability(r, phi, psi, m)
    views = tmp_path / "views.csv"
    np.savetxt(
        views, np.column_stack([r, phi, psi, m, found]), delimiter=",", header="r,phi,psi,marker,found", comments=""
    )
    out = tmp_path / "panda.json"
    assert main(["visibility-fit", "--robot", "panda", "--views", str(views), "--out", str(out)]) == 0
    fitted = DetectionModel.from_json(json.loads(out.read_text()))
    grid = rng.uniform(1.3, 2.6, 400), rng.uniform(0, 80, 400), rng.uniform(-180, 180, 400)
    assert np.abs(fitted.probability(*grid, 1) - truth.probability(*grid, 1)).mean() < 0.05
    capsys.readouterr()
    for argv, says in (
        (["--robot", _cameraless(tmp_path)], "no markers and camera"),
        (["--robot", "panda", "--eyes", "both"], "the iCub's"),
        (["--robot", "no-such-arm"], "unknown robot"),
    ):
        assert main(["visibility-fit", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1, err
    views.write_text("r,phi,psi,marker,found\n1.5,10,0,0,0.5\n")
    assert main(["visibility-fit", "--robot", "panda", "--views", str(views), "--out", str(out)]) == 2
    assert "bad value" in capsys.readouterr().err


def test_camera_yaml_of_the_true_error_is_the_true_camera_pose(tmp_path: Path) -> None:
    from bodyschema.export import write_camera
    from common import dh
    from common.description import described_camera
    from common.truth import Wear
    from components.simulator.arm_scene import camera_truth

    true_pose, seen = camera_truth("so-arm", Wear(12))
    write_camera(dh.camera_error(seen), described_camera("so-arm").t_base_cam, tmp_path)
    written = yaml.safe_load((tmp_path / "camera.yaml").read_text())
    np.testing.assert_allclose(np.array(written["calibrated"]["matrix"]), true_pose, atol=1e-9)
    write_camera(dh.camera_error(seen), None, tmp_path)  # no pose to be relative to: the error alone
    assert "calibrated" not in yaml.safe_load((tmp_path / "camera.yaml").read_text())
