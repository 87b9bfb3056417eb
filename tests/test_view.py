"""The Rerun view: a live run and a camera frame become the entities a person watches, read back from the
saved .rrd with Rerun's own reader; garbage on the wire is ignored; bad sinks are one line and exit 2."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from bodyschema import view
from bodyschema.cli import main
from common import metrics, run_start
from common.keys import Keys
from common.messages import CameraFrame, Estimate, MessageError
from common.runtime import zenoh_config
from common.truth import draw_truth
from components.estimator import node as estimator
from components.planner import node as planner
from components.simulator import node as simulator
from tests.zenoh_util import Running, free_port, open_router, settings_for, wait_alive


def _batches(path: Path, entity: str) -> list:
    from rerun.chunk import RrdReader

    out = []
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if str(chunk.entity_path).lstrip("/") == entity:
            out.append(chunk.to_record_batch())
    return out


def _column(path: Path, entity: str, name: str) -> list:
    values: list = []
    for rb in _batches(path, entity):
        if name in rb.schema.names:
            values += rb.column(name).to_pylist()
    return values


def test_a_live_run_is_saved_with_every_entity(tmp_path: Path) -> None:
    port = free_port()
    router = open_router(port)
    common = {"run_id": "view", "samples": 5, "seed": 2}
    session = zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], []))
    truth = draw_truth("thesis", 2, 0)
    chain = run_start.draw_start("thesis", 2, 0).robot

    def truth_error(est: Estimate) -> tuple[float, float]:
        return metrics.pose_errors(truth.arm, truth.arm.x, est.x, truth.q_test)

    rrd = tmp_path / "run.rrd"
    run_view = view.RunView(view.open_stream(save=rrd), chain, truth_error, view.viewer_urdf(tmp_path))
    live = view.LiveView(session, "bodyschema/icub", run_view)
    seen: list[int] = []  # every valid estimate this session got (what reached the view's subscriber too)

    def on_estimate(sample: zenoh.Sample) -> None:
        with contextlib.suppress(MessageError):
            seen.append(Estimate.decode(sample.payload.to_bytes()).seq)

    session.declare_subscriber(Keys().estimate, on_estimate)
    est = Running(estimator.serve, settings_for(estimator.DEFAULTS, port, state_dir=str(tmp_path), **common))
    sim = Running(simulator.serve, settings_for(simulator.DEFAULTS, port, **common))
    wait_alive(port, ("estimator", "simulator"))
    session.put(Keys().estimate, b"not a message")  # garbage on the wire: ignored, counted
    plan = Running(planner.serve, settings_for(planner.DEFAULTS, port, method="al", evals=300, **common))
    plan.thread.join(120)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not (5 in seen and live.counts[Keys().estimate] >= len(seen) + 1):
        time.sleep(0.02)
    live.close()
    view.finish(run_view.rec)
    sim.stop()
    est.stop()
    session.close()
    router.close()
    assert run_view.garbage == 1
    entities = view.saved_entities(rrd)
    missing = set(view.ENTITIES + view.TRUTH_ENTITIES) - entities - {"events/misses"}  # a run may miss nothing
    assert not missing, missing
    assert any(e.startswith("world/arm/iCub/visual_geometries/r_hand") for e in entities)  # the URDF's meshes
    # The truth error curve ends where the run ended: the last value is the final estimate's error.
    errors = [v for v in _column(rrd, "curves/error/position_mm", "Scalars:scalars") if v]
    assert len(errors) >= 5 and errors[-1][0] < errors[0][0]


def test_a_camera_frame_shows_its_image_and_the_markers_found(tmp_path: Path) -> None:
    image = np.full((240, 320, 3), 255, dtype=np.uint8)
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), 0, 80)
    image[80:160, 120:200] = marker[..., None]
    frame = CameraFrame("r1", 3, np.zeros(7), np.eye(4), np.array([300.0, 300.0, 160.0, 120.0]), image, 1.0)
    rrd = tmp_path / "frame.rrd"
    run_view = view.RunView(view.open_stream(save=rrd), run_start.draw_start("urdf", 0, 0).robot)
    run_view.feed("bodyschema/icub/simulator/frame", frame.encode())
    run_view.feed("bodyschema/icub/simulator/frame", b"BSFR\x00\x00")  # a truncated frame: ignored
    view.finish(run_view.rec)
    assert run_view.garbage == 1
    entities = view.saved_entities(rrd)
    assert {e.format(eye="right") for e in view.CAMERA_ENTITIES} <= entities
    labels = _column(rrd, "world/camera/right/image/markers", "LineStrips2D:labels")
    assert labels == [["0"]]  # the marker, found by the vision's own detector


@pytest.mark.parametrize("robot", ["icub-left", "panda"])
def test_any_described_arm_is_drawn_at_its_own_joints(tmp_path: Path, robot: str) -> None:
    # Not only the iCub's right arm: the description's URDF, its chain's joints, rooted at its base link.
    from common.messages import JointTarget

    chain = run_start.draw_start(robot, 0, 0).robot
    rrd = tmp_path / "arm.rrd"
    urdf = view.viewer_urdf(tmp_path, robot)
    run_view = view.RunView(view.open_stream(save=rrd), chain, None, urdf, view.viewer_base_link(robot))
    assert sorted(j.name for j in run_view.joints) == sorted(chain.joint_names)
    q = (chain.lower + chain.upper) / 2
    run_view.feed("bodyschema/icub/planner/target", JointTarget("r1", 1, q, np.zeros(3), 1.0).encode())
    view.finish(run_view.rec)
    assert run_view.garbage == 0
    entities = view.saved_entities(rrd)
    assert "world/arm/transforms" in entities
    hand = "l_hand" if robot == "icub-left" else "panda_hand"
    assert any(hand in e and "visual_geometries" in e for e in entities)  # its own meshes


def test_bad_sinks_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["view"]) == 2
    assert "nothing to show" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["view", "--save", str(tmp_path / "out.txt")]) == 2
    assert ".rrd" in capsys.readouterr().err
