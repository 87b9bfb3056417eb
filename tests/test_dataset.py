"""Recorded datasets: a rendered run written as one and solved offline, and every malformed file refused."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from bodyschema import cli
from bodyschema.dataset import Camera, DatasetError, DatasetWriter, read_dataset
from common import runfile
from common.markers import icub_hand_layout
from tests.graphical import require_sapien


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset of a 10-sample Random run of the rendered worn arm, and that run's own file."""
    require_sapien()
    out = tmp_path_factory.mktemp("data") / "ds"
    argv = ["dataset-from-run", "--setting", "graphical", "--samples", "10", "--seed", "8200", "--out", str(out)]
    assert cli.main(argv) == 0
    return out


def test_a_rendered_run_solved_from_its_dataset_sees_what_the_run_saw(
    rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = read_dataset(rendered, 7)
    assert len(ds.samples()) == 10 and ds.robot == "urdf" and ds.camera.width == 640
    out = tmp_path / "cal"
    assert cli.main(["calibrate", "--dataset", str(rendered), "--out", str(out)]) == 0
    mine = runfile.load(out / "run.json")
    run = runfile.load(rendered / "run" / "run.json")
    # The same frames through the same vision (the PNGs are lossless): the same observations and misses.
    assert [r.startswith("miss") for r in mine.reasons] == [r.startswith("miss") for r in run.reasons]
    for a, b in zip(mine.samples, run.samples, strict=True):
        assert np.array_equal(a.q, b.q)
        if a.obs.covariance[0, 0] != 1.0:  # not a miss
            np.testing.assert_allclose(a.obs.position, b.obs.position, atol=1e-12)
            np.testing.assert_allclose(a.obs.covariance, b.obs.covariance, rtol=1e-6, atol=1e-14)
    capsys.readouterr()
    # The report knows no truth, unless the simulated dataset's truth file is given to the metrics.
    assert cli.main(["report", str(out)]) == 0
    assert "Truth: not known (recorded data" in capsys.readouterr().out
    assert cli.main(["report", str(out), "--truth", str(rendered / "truth.json")]) == 0
    text = capsys.readouterr().out
    assert "worn `urdf` arm (wear seed 8200" in text and "| refined |" in text
    assert cli.main(["export", str(out)]) == 0  # the calibrated URDF of a recorded run, checked


def _blank_dataset(root: Path, n: int = 3) -> Path:
    """A dataset whose images show nothing (every sample a miss): the files' checks need no renderer."""
    k = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    w = DatasetWriter(root, "urdf", Camera(640, 480, k, np.zeros(5)), icub_hand_layout(), 7)
    for s in range(1, n + 1):
        w.add(s, 0.1 * s, np.zeros(7), "right", np.zeros((480, 640, 3), np.uint8), np.eye(4))
    w.close()
    return root


def test_a_dataset_without_markers_is_all_misses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = _blank_dataset(tmp_path / "blank")
    assert cli.main(["calibrate", "--dataset", str(root)]) == 0
    assert "0 accepted, 3 without a usable marker" in capsys.readouterr().out


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda r: (r / "camera.yaml").unlink(), "camera.yaml: missing"),
        (lambda r: (r / "camera.yaml").write_text("%YAML 1.2\n---\nimage_width: 640\n"), "camera_matrix"),
        (
            lambda r: (r / "markers.yaml").write_text(
                "length: 2\nmarkers: {1: {position: [0,0,0], rotation: [0,0,0]}}\n"
            ),
            "a length in (0, 1) m",
        ),
        (lambda r: (r / "robot.txt").unlink(), "robot.txt: missing"),
        (
            lambda r: _edit_views(r, lambda t: t.replace("images/00002-right.png", "../../etc/passwd")),
            "is not a file inside",
        ),
        (
            lambda r: _edit_views(r, lambda t: t.replace(",0.100000,", ",fast,", 1)),
            "views.csv:2: a number is malformed",
        ),
        (lambda r: _edit_views(r, _drop_q7), "6 joints per row, urdf has 7"),
        (lambda r: _edit_views(r, lambda t: t.split("\n")[0] + "\n"), "views.csv: no views"),
    ],
)
def test_a_malformed_dataset_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], damage, message
) -> None:  # type: ignore[no-untyped-def]
    root = _blank_dataset(tmp_path / "bad")
    damage(root)
    assert cli.main(["calibrate", "--dataset", str(root)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (root / "calibration").exists()  # nothing written


def _drop_q7(text: str) -> str:
    return "\n".join(",".join(f for i, f in enumerate(line.split(",")) if i != 8) for line in text.split("\n"))


def _edit_views(root: Path, edit) -> None:  # type: ignore[no-untyped-def]
    path = root / "views.csv"
    path.write_text(edit(path.read_text()))


def test_an_unreadable_image_and_a_wrong_size_are_named(tmp_path: Path) -> None:
    root = _blank_dataset(tmp_path / "img")
    ds = read_dataset(root, 7)
    (root / ds.views[0].image).write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="not an image OpenCV can read"):
        ds.image(ds.views[0])
    cv2.imwrite(str(root / ds.views[1].image), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(DatasetError, match="10x10, the camera's images are 640x480"):
        ds.image(ds.views[1])
    shutil.rmtree(root / "images")
    with pytest.raises(DatasetError, match="is not a file inside"):
        read_dataset(root)
    assert not (root / "truth.json").exists()  # the writer leaves no truth file without one given


def test_an_unknown_robot_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = _blank_dataset(tmp_path / "robot")
    (root / "robot.txt").write_text("no-such-arm\n")
    assert cli.main(["calibrate", "--dataset", str(root)]) == 2
    assert "no-such-arm" in capsys.readouterr().err


def test_the_panda_with_its_fixed_camera_round_trips_through_a_dataset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    require_sapien()
    out = tmp_path / "ds"
    argv = ["dataset-from-run", "--setting", "graphical", "--robot", "panda", "--visibility", "geometry"]
    assert cli.main([*argv, "--samples", "6", "--method", "al", "--seed", "8201", "--out", str(out)]) == 0
    ds = read_dataset(out, 7)
    assert ds.robot == "panda" and ds.camera.width == 1280 and set(ds.layout.markers) == {0, 1}
    cal = tmp_path / "cal"
    assert cli.main(["calibrate", "--dataset", str(out), "--out", str(cal)]) == 0
    mine, run = runfile.load(cal / "run.json"), runfile.load(out / "run" / "run.json")
    assert [r.startswith("miss") for r in mine.reasons] == [r.startswith("miss") for r in run.reasons]
    capsys.readouterr()
    assert cli.main(["report", str(cal), "--truth", str(out / "truth.json")]) == 0
    assert "worn `panda` arm (wear seed 8201" in capsys.readouterr().out
    assert cli.main(["export", str(cal)]) == 0
    assert "panda_calibrated.urdf" in capsys.readouterr().out
