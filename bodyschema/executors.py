"""Where an experiment's runs execute: ``local`` (this machine's cores) or ``ray`` (a Ray cluster).

A run is one task, ``(config, variant, repetition, refine)``; its seeds derive from the config's seed and the
repetition alone, so where and in which order tasks run changes nothing in their results (tests hold a Ray
run's results to the local one's, also with a worker killed mid-run). Both executors yield results as
tasks complete, which is what feeds the progress bar; the caller sorts the rows.

``ray``: Ray (the well-kept engine for this) runs one actor per worker; an actor is one long-lived process,
so the renderer it warms (SAPIEN's 5-10 s start, cached per process by ``bodyschema.calibration``) is paid
once per worker, not per task. An actor that dies is restarted and the task it held is retried by Ray
(``max_restarts``, ``max_task_retries``), so a lost worker costs time, not results. Without ``address`` a
private cluster is started on this machine (loopback) and shut down at the end; with one (``auto``, or
``HOST:PORT``) the run joins that cluster.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bodyschema.calibration import RunConfig
    from bodyschema.experiment import Variant

EXECUTORS = ("local", "ray")
Task = tuple["RunConfig", "Variant", int, bool]
Result = tuple["Variant", int, list[dict[str, Any]]]
RETRIES = 3  # a task is tried this many more times when its worker dies


class ExecutorError(RuntimeError):
    """An executor that cannot run (Ray missing, no cluster at the address): one line for the user."""


def run_task(task: Task) -> Result:
    """One (variant, repetition): the calibration run's CSV rows."""
    from dataclasses import replace

    from bodyschema.calibration import run_calibration

    config, variant, rep, refine = task
    if variant.noise_use != config.noise_use:
        config = replace(config, noise_use=variant.noise_use)  # type: ignore[arg-type]
    return variant, rep, run_calibration(config, variant.planner, rep, refine_at_end=refine)


def longest_first(tasks: Sequence[Task]) -> list[Task]:
    """The tasks whose planner searches with the full prediction first (AL, UCSAL, CCSAL: 3-6x a Random or
    a naive variant's run in the graphical setting, where the visibility and noise prediction is most of a
    decision), then the rest, each group in its given order. Longest-processing-time-first: the last tasks
    to finish are short ones, so no worker idles long at the end while another finishes a long run."""

    def short(task: Task) -> bool:
        return task[1].planner.method == "random" or task[1].noise_use != "full"

    return sorted(tasks, key=short)  # stable: each group keeps its order


def local_results(tasks: Sequence[Task], workers: int | None) -> Iterator[Result]:
    """The tasks on this machine: in this process (one worker) or a pool of ``workers`` processes."""
    n = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    if n == 1:
        yield from map(run_task, tasks)
        return
    # fork keeps start-up cheap; the cores hold no threads or open sessions at this point.
    with mp.get_context("fork").Pool(n) as pool:
        yield from pool.imap_unordered(run_task, tasks, chunksize=1)


class RunWorker:
    """What one Ray actor does: run tasks in its own long-lived process (its renderer stays warm)."""

    def run(self, task: Task) -> Result:
        return run_task(task)

    def pid(self) -> int:
        """The actor's process (the fault test kills it)."""
        return os.getpid()


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ExecutorError("--executor ray needs Ray: pip install 'bodyschema[ray]'") from None
    return ray


def ray_results(
    tasks: Sequence[Task],
    workers: int | None,
    address: str | None = None,
    on_workers: Any = None,
) -> Iterator[Result]:
    """The tasks on a Ray cluster, one actor per worker (``workers``, default: the cluster's CPUs).

    ``on_workers`` (tests, benchmarks) is called with the actor handles once they exist."""
    ray = _import_ray()
    _check_reachable(address)
    started = not ray.is_initialized()  # already connected (a caller's session): its cluster runs the tasks
    if started:
        try:
            ray.init(
                address=address,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
                runtime_env=_runtime_env(),
            )
        except (ConnectionError, RuntimeError, ValueError) as exc:
            why = (str(exc).splitlines() or [type(exc).__name__])[0][:160]
            where = f"no Ray cluster at {address!r}" if address else "Ray could not start a cluster here"
            raise ExecutorError(f"{where}: {why}") from None
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            raise ExecutorError("the Ray cluster has no CPUs for the workers (each takes one)")
        if workers is not None and workers > cpus:
            # Each actor holds its CPU for the whole run: one more than the cluster has would never start,
            # and the tasks queued on it would wait for ever.
            raise ExecutorError(f"--workers {workers} is more than the Ray cluster's {cpus} CPUs (one per worker)")
        n = max(1, min(workers or cpus, len(tasks)))
        actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=RETRIES)(RunWorker)
        actors = [actor.options(runtime_env=_actor_env(cpus, n)).remote() for _ in range(n)]
        if on_workers is not None:
            on_workers(actors)
        from ray.util import ActorPool

        # Ray's pool hands each idle actor the next task and yields results in completion order.
        yield from ActorPool(actors).map_unordered(lambda a, task: a.run.remote(task), list(tasks))
    finally:
        if started:
            ray.shutdown()


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """A ``HOST:PORT`` (or ``ray://HOST:PORT``) address must answer on its port: Ray's own client would
    retry an unreachable one for minutes, logging, before it gives up."""
    import socket

    if address is None or address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")  # [::1]:6379
    if not sep or not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536:
        raise ExecutorError(f"--address must be auto or HOST:PORT, not {address[:80]!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ExecutorError(f"no Ray cluster at {address[:80]!r}: {exc.strerror or exc}") from None


def _runtime_env() -> dict[str, Any]:
    """Workers import this project from the working tree the driver runs from (a cluster on other
    machines needs the project installed there, as the Dockerfile's image has it)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)}}


def _actor_env(cpus: int, actors: int) -> dict[str, Any]:
    """Each actor's CPU renderer (lavapipe) gets the cluster's CPUs per actor as rasterising threads, unless
    the user set ``LP_NUM_THREADS``: left alone it spawns one per core in every actor, and two actors on two
    cores then contend (measured here: 2 workers took 0.78x of 1 worker's wall time, 0.63x with one thread
    each, the same 2-worker time)."""
    threads = os.environ.get("LP_NUM_THREADS", str(max(1, cpus // max(1, actors))))
    return {"env_vars": {**_runtime_env()["env_vars"], "LP_NUM_THREADS": threads}}


def results(executor: str, tasks: Sequence[Task], workers: int | None, address: str | None = None) -> Iterator[Result]:
    """The tasks' results, as they complete, from the named executor."""
    if executor == "local":
        if address is not None:
            raise ExecutorError("--address is for --executor ray")
        return local_results(tasks, workers)
    if executor == "ray":
        return ray_results(tasks, workers, address)
    raise ExecutorError(f"executor must be one of {', '.join(EXECUTORS)}, not {executor[:40]!r}")
