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
from bodyschema.compose import GEOMETRIC, load_compose, services_from_compose
from bodyschema.up import Stack
from bodyschema.watcher import RunWatcher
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


Schedule = list[tuple[int, tuple[str, ...]]]  # (the estimate's seq that triggers it, what to kill at once)


def run_with_faults(target: str, samples: int, kills: list[int], seed: int, port: int, work: Path) -> FaultRun:
    """One authenticated run of the compose services; ``target`` is killed when the estimate reaches each seq."""
    return run_schedule([(k, (target,)) for k in kills], samples, seed, port, work, label=target)


def run_schedule(schedule: Schedule, samples: int, seed: int, port: int, work: Path, label: str = "") -> FaultRun:
    """One authenticated run of the compose services with the kills of ``schedule`` (the router crashes and
    comes back; a component gets SIGKILL and compose's restart policy brings it back)."""
    kills = [k for k, _ in schedule]
    target = label or "+".join(sorted({t for _, ts in schedule for t in ts}))
    creds = work / "secrets"
    access.make_credentials(creds)
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {
        "BODYSCHEMA_RUN_ID": f"faults-{target.replace('+', '-')}-{seed}",
        "BODYSCHEMA_SAMPLES": str(samples),
        "BODYSCHEMA_SEED": str(seed),
        "BODYSCHEMA_LOG_LEVEL": "WARNING",
        **GEOMETRIC,
    }
    services = services_from_compose(load_compose(COMPOSE), endpoint, work, env, credentials=creds)
    stack = Stack(services, work / "logs", max_restarts=2 * len(kills) + 3)
    stack.start_router(endpoint, creds)
    watcher = RunWatcher(endpoint, "bodyschema/icub", creds)
    t0 = time.perf_counter()
    completed = False
    try:
        stack.start_all()
        pending = sorted(schedule)
        deadline = time.monotonic() + 120 + 15 * len(kills)
        while time.monotonic() < deadline:
            while pending and watcher.latest_seq >= pending[0][0]:
                _, at_once = pending.pop(0)
                for name in at_once:  # components first, then the router: all down together
                    if name != "router":
                        stack.kill(name)
                if "router" in at_once:
                    stack.restart_router()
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


def random_schedules(n: int, samples: int, seed: int) -> list[Schedule]:
    """``n`` seeded schedules: 1-5 kills each at random samples, each of one target or two at once (any
    component or the router)."""
    rng = np.random.default_rng([seed, 77])
    out = []
    for _ in range(n):
        k = int(rng.integers(1, 6))
        at = sorted(rng.choice(np.arange(2, samples - 1), size=k, replace=False).tolist())
        kills = []
        for seq in at:
            width = int(rng.integers(1, 3))
            kills.append((int(seq), tuple(sorted(rng.choice(TARGETS, size=width, replace=False).tolist()))))
        out.append(kills)
    return out


def stress_table(n: int, samples: int = 30, seed: int = 0, port: int = 18900) -> str:
    """Markdown: ``n`` random schedules, each run to completion or its deadline, against the clean run."""
    ref = run_calibration(RunConfig(samples=samples, seed=seed), PlannerConfig(method="ucsal"), 0)[-1]
    rows, totals = [], {"kills": 0, "hangs": 0, "duplicates": 0, "lost": 0, "differ": 0}
    for i, schedule in enumerate(random_schedules(n, samples, seed)):
        with tempfile.TemporaryDirectory() as tmp:
            run = run_schedule(schedule, samples, seed, port + i, Path(tmp))
        same = bool(np.isclose(run.pos_mm, ref["pos_err_mm"], rtol=1e-9, atol=0.0))
        same = same and bool(np.isclose(run.ori_deg, ref["ori_err_deg"], rtol=1e-9, atol=0.0))
        totals["kills"] += sum(len(ts) for _, ts in schedule)
        totals["hangs"] += not run.completed
        totals["duplicates"] += run.duplicates
        totals["lost"] += run.lost
        totals["differ"] += not same
        what = ", ".join(f"{k}: {'+'.join(ts)}" for k, ts in schedule)
        rows.append(
            f"| {i} | {what} | {'yes' if run.completed else 'HANG'} | {run.duplicates} | {run.lost} | "
            f"{'equal' if same else f'{run.pos_mm:.4f} mm'} | {run.wall_s:.0f} |"
        )
        print(rows[-1], flush=True)
    head = [
        f"{n} random schedules of {samples} samples (seed {seed}): {totals['kills']} kills, {totals['hangs']} hangs, "
        f"{totals['duplicates']} duplicates, {totals['lost']} losses, {totals['differ']} final estimates differing "
        f"from the clean run's ({ref['pos_err_mm']:.4f} mm)",
        "",
        "| run | kills (at sample: what) | completed | duplicates | lost | final vs clean | wall s |",
        "|---|---|---|---|---|---|---|",
    ]
    return "\n".join(head + rows)
