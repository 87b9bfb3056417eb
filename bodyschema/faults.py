"""Fault injection: SIGKILL a component (or crash the router) at seeded random moments of a run.

Each run goes to completion under the compose restart policies; the estimator's history then shows
whether any sample was applied twice or lost, and the final error is compared with the uninterrupted
run of the same seed (the whole loop is deterministic, so it should be equal).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bodyschema.calibration import RunConfig, run_calibration
from bodyschema.up import GEOMETRIC, RunWatcher, Stack, load_compose, services_from_compose
from common import access, metrics
from common.truth import draw_truth
from components.planner.core import PlannerConfig

COMPOSE = Path(__file__).resolve().parent.parent / "compose.yaml"
TARGETS = ("estimator", "simulator", "vision", "planner", "router")


@dataclass
class FaultRun:
    target: str
    kills: list[int]
    applied: int
    duplicates: int
    lost: int
    completed: bool
    pos_mm: float
    ori_deg: float
    restarts: int
    wall_s: float


def run_with_faults(target: str, samples: int, kills: list[int], seed: int, port: int, work: Path) -> FaultRun:
    """One authenticated run of the compose services; ``target`` is killed when the estimate reaches each seq."""
    creds = work / "secrets"
    access.make_credentials(creds)
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {
        "BODYSCHEMA_RUN_ID": f"faults-{target}-{seed}",
        "BODYSCHEMA_SAMPLES": str(samples),
        "BODYSCHEMA_SEED": str(seed),
        "BODYSCHEMA_LOG_LEVEL": "WARNING",
        **GEOMETRIC,
    }
    services = services_from_compose(load_compose(COMPOSE), endpoint, work, env, credentials=creds)
    stack = Stack(services, work / "logs", max_restarts=len(kills) + 3)
    stack.start_router(endpoint, creds)
    watcher = RunWatcher(endpoint, "bodyschema/icub", creds)
    t0 = time.perf_counter()
    completed = False
    try:
        stack.start_all()
        pending = sorted(kills)
        deadline = time.monotonic() + 120 + 15 * len(kills)
        while time.monotonic() < deadline:
            while pending and watcher.latest_seq >= pending[0]:
                pending.pop(0)
                if target == "router":
                    stack.restart_router()
                else:
                    stack.kill(target)
            exited = stack.supervise()
            if exited.get("planner") == 0:
                completed = True
                break
            if exited:
                break
            time.sleep(0.02)
        final = watcher.final_estimate(timeout=10.0)
        history = watcher.history(timeout=10.0)
    finally:
        watcher.close()
        stack.stop_all()
    truth = draw_truth("thesis", seed, 0)
    seqs = [] if history is None else history.seqs
    pos, ori = (float("nan"), float("nan"))
    if final is not None:
        pos, ori = metrics.pose_errors(truth.arm, truth.arm.x, final.x, truth.q_test)
    restarts = sum(s.restarts for s in services)
    return FaultRun(
        target,
        kills,
        len(seqs),
        len(seqs) - len(set(seqs)),
        len(set(range(1, samples + 1)) - set(seqs)),
        completed and final is not None and final.seq == samples,
        pos,
        ori,
        restarts,
        time.perf_counter() - t0,
    )


def fault_table(samples: int = 50, kills_per_run: int = 5, seeds: tuple[int, ...] = (0,), port: int = 17900) -> str:
    """Markdown: fault target x runs -> completed, duplicates, losses, final error against the clean run."""
    lines = [
        "| target | runs | completed | applied | duplicates | lost | final pos mm (clean) | final ori deg (clean) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for target in TARGETS:
        runs = []
        clean = []
        for seed in seeds:
            rng = np.random.default_rng([seed, TARGETS.index(target)])
            kills = sorted(rng.choice(np.arange(2, samples - 1), size=kills_per_run, replace=False).tolist())
            with tempfile.TemporaryDirectory() as tmp:
                runs.append(run_with_faults(target, samples, kills, seed, port, Path(tmp)))
            port += 1
            ref = run_calibration(RunConfig(samples=samples, seed=seed), PlannerConfig(method="ucsal"), 0)[-1]
            clean.append((ref["pos_err_mm"], ref["ori_err_deg"]))
        lines.append(
            f"| {target} | {len(runs)} | {sum(r.completed for r in runs)} | "
            f"{'/'.join(str(r.applied) for r in runs)} | {sum(r.duplicates for r in runs)} | "
            f"{sum(r.lost for r in runs)} | "
            + " ".join(f"{r.pos_mm:.3f} ({c[0]:.3f})" for r, c in zip(runs, clean, strict=True))
            + " | "
            + " ".join(f"{r.ori_deg:.3f} ({c[1]:.3f})" for r, c in zip(runs, clean, strict=True))
            + " |"
        )
    return "\n".join(lines)
