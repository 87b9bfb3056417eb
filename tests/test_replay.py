"""Record a run over Zenoh to MCAP, then replay each component alone against it."""

from __future__ import annotations

import time
from pathlib import Path

import zenoh
from mcap.reader import make_reader

from bodyschema import recording
from common.keys import Keys
from common.messages import Estimate
from common.runtime import zenoh_config
from components.estimator import node as estimator
from components.planner import node as planner
from components.simulator import node as simulator
from tests.zenoh_util import Running, free_port, open_router, settings_for, wait_alive


def test_record_then_replay_each_component(tmp_path: Path) -> None:
    port = free_port()
    router = open_router(port)
    common = {"run_id": "rec", "samples": 6, "seed": 2}
    path = tmp_path / "run.mcap"
    session = zenoh.open(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], []))
    rec = recording.LiveRecorder(session, "bodyschema/icub", path, {**common, "method": "al", "evals": 300})
    estimates: list[int] = []  # the same session's other subscriber: what reached the recorder's too
    session.declare_subscriber(Keys().estimate, lambda s: estimates.append(Estimate.decode(s.payload.to_bytes()).seq))
    est = Running(estimator.serve, settings_for(estimator.DEFAULTS, port, state_dir=str(tmp_path), **common))
    sim = Running(simulator.serve, settings_for(simulator.DEFAULTS, port, **common))
    wait_alive(port, ("estimator", "simulator"))
    plan = Running(planner.serve, settings_for(planner.DEFAULTS, port, method="al", evals=300, **common))
    plan.thread.join(120)
    # The last estimate reached the session, and the recorder has taken in as many estimates as we saw.
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not (6 in estimates and rec.counts[Keys().estimate] >= len(estimates)):
        time.sleep(0.02)
    assert 6 in estimates and rec.counts[Keys().estimate] >= len(estimates)
    count = rec.close()  # drains what its subscriber queued
    sim.stop()
    est.stop()
    session.close()
    router.close()
    assert count >= 6 * 4  # target, state, observation, estimate per sample
    with path.open("rb") as fh:  # a standard MCAP file with JSON schemas
        summary = make_reader(fh).get_summary()
    assert summary is not None
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    loaded = recording.read_recording(path)
    assert loaded.settings["method"] == "al"
    for component, defaults in (
        ("estimator", estimator.DEFAULTS),
        ("planner", planner.DEFAULTS),
        ("simulator", simulator.DEFAULTS),
    ):
        settings = {**defaults, **{k: v for k, v in loaded.settings.items() if k in defaults}}
        report = recording.replay(loaded, component, settings)
        assert report.ok(1e-9), report
        assert report.compared >= 6
    published: list[str] = []
    settings = {**estimator.DEFAULTS, **{k: v for k, v in loaded.settings.items() if k in estimator.DEFAULTS}}
    recording.replay(loaded, "estimator", settings, publish=lambda key, payload: published.append(key))
    assert published == ["bodyschema/icub/estimator/estimate"] * 6


def test_frames_are_also_recorded_as_images_foxglove_displays(tmp_path: Path) -> None:
    import base64
    import json

    import cv2
    import numpy as np

    from common.messages import CameraFrame

    rng = np.random.default_rng(0)
    right, left = (rng.integers(0, 255, (24, 32, 3), dtype=np.uint8) for _ in range(2))
    k = np.array([30.0, 30.0, 16.0, 12.0])
    frame = CameraFrame("r1", 1, np.zeros(7), np.eye(4), k, right, 12.5, "both", np.eye(4), left)
    path = tmp_path / "frames.mcap"
    rec = recording.McapRecorder(path)
    key = Keys().frame
    rec.write(key, frame.encode())
    rec.write(key, b"BSFR garbage")  # recorded as it came, no image made of it
    rec.close()
    assert (rec.count, rec.images) == (2, 2)
    with path.open("rb") as fh:
        reader = make_reader(fh)
        images = {
            ch.topic: json.loads(msg.data) for s, ch, msg in reader.iter_messages() if s and s.name.startswith("fox")
        }
    assert set(images) == {f"{key}/right", f"{key}/left"}
    for eye, pixels in (("right", right), ("left", left)):
        body = images[f"{key}/{eye}"]
        assert body["format"] == "png" and body["timestamp"] == {"sec": 12, "nsec": 500_000_000}
        png = np.frombuffer(base64.b64decode(body["data"]), dtype=np.uint8)
        assert np.array_equal(cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB), pixels)
    with path.open("rb") as fh:
        schemas = {s.name: s.encoding for s in make_reader(fh).get_summary().schemas.values()}
    assert schemas["foxglove.CompressedImage"] == "jsonschema"
    assert [k for k, _ in recording.read_recording(path).messages] == [key, key]  # the derived images left out
