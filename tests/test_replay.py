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
