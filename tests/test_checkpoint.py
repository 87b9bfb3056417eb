"""The estimator's checkpoint: the estimate goes out before the state is persisted, and nothing is lost."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common import run_start
from common.messages import Estimate, HandObservation
from common.noise import GeometricNoise
from common.truth import draw_truth
from components.estimator.node import DEFAULTS, EstimatorService
from components.simulator.core import GeometricSimulator


def _observations(n: int, run_id: str = "ck", seed: int = 4, miss_at: int = 3) -> list[HandObservation]:
    """``n`` geometric observations at random joints of run ``run_id``, sample ``miss_at`` a miss."""
    start = run_start.draw_start("thesis", 0, 0)
    sim = GeometricSimulator(draw_truth("thesis", 0, 0).arm, GeometricNoise())
    rng = np.random.default_rng(seed)
    out = []
    for seq in range(1, n + 1):
        q = start.robot.random_joints(rng)
        if seq == miss_at:
            out.append(HandObservation(run_id, seq, q, False, np.zeros(3), np.eye(3), np.eye(6), "vision", "none", 0.0))
            continue
        out.append(HandObservation.of(run_id, seq, q, sim.observe(q, run_start.noise_rng(0, 0, seq)), "geometric", 0.0))
    return out


def test_a_kill_after_publishing_before_persisting_resumes_at_the_published_estimate(tmp_path: Path) -> None:
    settings = {**DEFAULTS, "run_id": "ck", "samples": 10}
    path = tmp_path / "estimator-ck.json"
    observations = _observations(6)
    service = EstimatorService({**settings, "state_every": 4}, path)
    service.defer_persist = True  # as in the shell: the state file at samples 4, 8, ...; fsync in a thread
    for obs in observations[:5]:
        service.handle(obs)
        service.persist()
    published, _ = service.handle(observations[5])  # published; then "killed" before persist()
    # The state file is at sample 4; the journal holds 6 samples: 5 and 6 are applied again on load.
    assert published is not None
    resumed = EstimatorService(settings, path)
    assert resumed.last_seq == 6
    sent = Estimate.decode(published)
    for est in (Estimate.decode(resumed.latest), Estimate.decode(EstimatorService(settings, path).latest)):
        # The same estimate, bit for bit (only the time stamp differs); the second load reads the repair.
        assert est.seq == sent.seq and np.array_equal(est.x, sent.x) and np.array_equal(est.P, sent.P)
        assert (est.n_updates, est.n_rejected, est.last_reason) == (sent.n_updates, sent.n_rejected, sent.last_reason)
    assert resumed.reasons == service.reasons and resumed.accepted == service.accepted


def test_a_fresh_run_writes_its_state_at_once_and_drops_a_stale_journal(tmp_path: Path) -> None:
    settings = {**DEFAULTS, "run_id": "ck", "samples": 10}
    path = tmp_path / "estimator-ck.json"
    journal = path.with_suffix(".samples.jsonl")
    journal.write_text('{"stale": true}\n')
    service = EstimatorService(settings, path)
    assert path.exists() and not journal.exists()
    assert EstimatorService(settings, path).last_seq == 0 == service.last_seq


def test_every_state_write_follows_an_fsync_of_the_journal(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # After a power loss the state must not claim journal lines the disk never got: each state write is
    # preceded by a synchronous fsync of the journal, whatever the background thread has done.
    from components.estimator import node
    from components.estimator.durable import DiskModel

    class Idle:  # the background fsync thread never gets to run: only the synchronous fsyncs count
        def __init__(self, *args: object, **kwargs: object) -> None:
            pass

        def start(self) -> None:
            pass

    monkeypatch.setattr(node.threading, "Thread", Idle)
    settings = {**DEFAULTS, "run_id": "ck", "samples": 10, "state_every": 4}
    disk = DiskModel()
    path = tmp_path / "estimator-ck.json"
    service = EstimatorService(settings, path, disk)
    service.defer_persist = True
    journal = path.with_suffix(".samples.jsonl")
    for obs in _observations(9):
        service.handle(obs)
        service.persist()
        if obs.seq % 4 == 0:  # the state of this sample was written: durable, and so are the lines it covers
            assert disk.durable[path] == path.read_bytes()
            assert disk.durable.get(journal, b"").count(b"\n") == obs.seq
        else:  # between state writes the background fsync (idle here) is all the journal gets
            assert disk.durable.get(journal, b"").count(b"\n") == obs.seq - obs.seq % 4


def test_a_resume_reapplies_the_journal_with_the_observations_as_they_came(tmp_path: Path) -> None:
    # Observations with an IPPE alternative: the journal keeps the one the filter chose and the one that
    # came, so re-applying its tail after the last state write gives the same state as the run that went on.
    from common.rotations import so3_exp

    settings = {**DEFAULTS, "run_id": "ck", "samples": 12, "state_every": 4}
    path = tmp_path / "estimator-ck.json"
    observations = []
    for obs in _observations(10):
        if obs.ok and obs.seq % 2 == 0:
            flipped = so3_exp(np.array([0.0, 2.5, 0.0])) @ obs.rotation
            obs = HandObservation(  # the mirrored pose first: the filter has to choose
                "ck",
                obs.seq,
                obs.q,
                True,
                obs.position + 0.01,
                flipped,
                obs.covariance,
                "vision",
                "",
                0.0,
                True,
                obs.position,
                obs.rotation,
            )
        observations.append(obs)
    service = EstimatorService(settings, path)
    service.defer_persist = True  # the state at samples 4 and 8; 9 and 10 only in the journal
    for obs in observations:
        service.handle(obs)
        service.persist()
    resumed = EstimatorService(settings, path)
    assert resumed.last_seq == 10
    a, b = service.online, resumed.online
    assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
    assert a.ambiguous == b.ambiguous and any(a.ambiguous[8:])
    assert a.statuses == b.statuses and np.array_equal(a.nis, b.nis, equal_nan=True)
