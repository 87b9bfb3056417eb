"""A power loss at any write: the estimator's files, as a disk would hold them, resume to the same end."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.messages import HandObservation
from components.estimator.durable import DiskModel
from components.estimator.node import DEFAULTS, EstimatorService
from tests.test_checkpoint import _observations as _checkpoint_observations

N = 12


def _observations() -> list[HandObservation]:
    return _checkpoint_observations(N, run_id="pl", seed=5, miss_at=5)


def test_every_crash_point_resumes_to_the_uninterrupted_end(tmp_path: Path) -> None:
    settings = {**DEFAULTS, "run_id": "pl", "samples": N, "state_every": 4}
    observations = _observations()
    run_dir = tmp_path / "run"
    disk = DiskModel()
    service = EstimatorService(settings, run_dir / "estimator-pl.json", disk)
    service.defer_persist, service.background_fsync = True, False  # as the shell, with the fsyncs in order
    for obs in observations:
        service.handle(obs)
        service.persist()
    x_end, p_end = service.ekf.x.copy(), service.ekf.P.copy()
    points = disk.crash_points
    assert len(points) > 2 * N  # an append, its fsync, and the state writes
    resumed_at = []
    for i, files in enumerate(points):
        where = tmp_path / f"crash-{i}"
        for path, data in files.items():
            target = where / path.relative_to(run_dir)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        again = EstimatorService(settings, where / "estimator-pl.json")  # resumes, or starts afresh
        resumed_at.append(again.last_seq)
        for obs in observations[again.last_seq :]:  # what the planner asks for again: the samples after it
            again.handle(obs)
        assert np.array_equal(again.ekf.x, x_end) and np.array_equal(again.ekf.P, p_end), f"crash point {i}"
    assert max(resumed_at) == N and min(resumed_at) == 0
    print(
        f"\n{len(points)} simulated power losses, each resumed to the same end (from samples {sorted(set(resumed_at))})"
    )
