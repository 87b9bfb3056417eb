"""`experiment --executor ray`: the same results as the local executor, also when a worker dies mid-run."""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Iterator
from typing import Any

import pytest

from bodyschema import executors
from bodyschema.calibration import RunConfig
from bodyschema.experiment import TIMING_COLUMNS, make_variants, run_experiment
from components.planner.core import PlannerConfig

ray = pytest.importorskip("ray")  # part of the dev extra: CI has it


@pytest.fixture(scope="module")
def cluster() -> Iterator[None]:
    """A private two-CPU Ray cluster on loopback, for this module's tests (its start is the slow part)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield
    finally:
        ray.shutdown()


def _untimed(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without their timings, NaN written out (NaN != NaN, and a pickled NaN is another object)."""

    def value(v: Any) -> Any:
        return "nan" if isinstance(v, float) and math.isnan(v) else v

    return [{k: value(v) for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _experiment(samples: int) -> tuple[RunConfig, list[Any]]:
    config = RunConfig(setting="geometric", samples=samples, seed=4242)
    return config, make_variants(["random", "al"], PlannerConfig("al"))


def test_ray_runs_give_the_local_results(cluster: None) -> None:
    config, variants = _experiment(8)
    local = run_experiment(config, variants, 3, workers=1, progress=False)
    on_ray = run_experiment(config, variants, 3, workers=2, progress=False, executor="ray")
    assert len(on_ray) == len(local) == 2 * 3 * 9
    assert _untimed(on_ray) == _untimed(local)


def test_a_killed_worker_costs_its_task_a_retry_and_the_results_stay_the_same(cluster: None) -> None:
    config, variants = _experiment(40)
    tasks = [(config, v, rep, False) for rep in range(4) for v in variants]
    actors: list[Any] = []
    pids: list[int] = []

    def started(handles: list[Any]) -> None:  # before any task: the actors answer at once
        actors.extend(handles)
        pids.extend(ray.get([a.pid.remote() for a in handles], timeout=120))

    stream = executors.ray_results(tasks, 2, on_workers=started)
    got = [next(stream)]  # both actors are busy now: the pool handed the freed one the next task
    victim, pid = actors[0], pids[0]
    os.kill(pid, signal.SIGKILL)
    got += list(stream)
    assert sorted((v.label, rep) for v, rep, _ in got) == sorted((v.label, rep) for _, v, rep, _ in tasks)
    # The actor came back in a new process, and every run is the local executor's.
    assert ray.get(victim.pid.remote(), timeout=120) != pid
    local = {(v.label, rep): rows for v, rep, rows in executors.local_results(tasks, 1)}
    for v, rep, rows in got:
        assert _untimed(rows) == _untimed(local[(v.label, rep)])


def test_the_executor_names_what_it_lacks() -> None:
    config, variants = _experiment(2)
    with pytest.raises(executors.ExecutorError, match="executor must be one of"):
        run_experiment(config, variants, 1, progress=False, executor="slurm")
    with pytest.raises(executors.ExecutorError, match="--address is for --executor ray"):
        run_experiment(config, variants, 1, progress=False, address="10.0.0.1:6379")
    # An address nothing answers at, or not an address: one line at once (Ray's client would retry for minutes).
    with pytest.raises(executors.ExecutorError, match=r"no Ray cluster at '127\.0\.0\.1:1'"):
        run_experiment(config, variants, 1, progress=False, executor="ray", address="127.0.0.1:1")
    with pytest.raises(executors.ExecutorError, match="must be auto or HOST:PORT"):
        run_experiment(config, variants, 1, progress=False, executor="ray", address="cluster")


def test_more_workers_than_the_cluster_has_cpus_is_refused_not_a_hang(cluster: None) -> None:
    config, variants = _experiment(2)
    with pytest.raises(executors.ExecutorError, match="more than the Ray cluster's 2 CPUs"):
        run_experiment(config, variants, 2, workers=3, progress=False, executor="ray")
