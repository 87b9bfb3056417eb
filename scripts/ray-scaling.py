#!/usr/bin/env python3
# Usage: .venv/bin/python scripts/ray-scaling.py [--reps 4] [--samples 15] [--methods random,al] [--renderer lit]
"""Wall time of one experiment on a local Ray cluster with 1 and with 2 workers, and a cluster projection.

Starts a private Ray cluster on this machine (loopback, as many CPUs as it has), runs the same experiment
(``--methods``, default Random and AL, ``--reps`` repetitions of ``--samples`` samples) with one actor and
then with two, checks that the two gave the same rows (timings aside), and prints the wall times, their
ratio and each task's time. The
projection for a cluster of ``W`` workers is ``ceil(300 / W)`` tasks of 50 samples each (the thesis's graphical
protocol is 300 such tasks), from the mean per-sample time measured here, plus the overhead one worker had.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

import numpy as np

from common.camera import DEFAULT_RENDERER, RENDERERS


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=4)
    parser.add_argument("--samples", type=int, default=15)
    parser.add_argument("--setting", choices=("geometric", "graphical"), default="graphical")
    parser.add_argument("--renderer", choices=RENDERERS, default=DEFAULT_RENDERER)
    parser.add_argument("--seed", type=int, default=9700)
    parser.add_argument("--methods", default="random,al", help="comma-separated, as experiment's")
    args = parser.parse_args()

    import ray

    from bodyschema import executors
    from bodyschema.calibration import RunConfig
    from bodyschema.experiment import TIMING_COLUMNS, make_variants
    from components.planner.core import PlannerConfig

    robot = "urdf" if args.setting == "graphical" else "thesis"
    renderer = args.renderer if args.setting == "graphical" else DEFAULT_RENDERER
    config = RunConfig(robot=robot, setting=args.setting, samples=args.samples, seed=args.seed, renderer=renderer)
    variants = make_variants(args.methods.split(","), PlannerConfig("al"))
    tasks = executors.longest_first([(config, v, rep, False) for rep in range(args.reps) for v in variants])
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False, configure_logging=False)
    walls: dict[int, float] = {}
    rows: dict[int, Any] = {}
    task_s: list[float] = []
    try:
        for workers in (1, 2):
            t0 = time.perf_counter()
            got = list(executors.ray_results(tasks, workers))
            walls[workers] = time.perf_counter() - t0
            rows[workers] = sorted(
                (
                    (v.label, rep, [{k: x for k, x in r.items() if k not in TIMING_COLUMNS} for r in rr])
                    for v, rep, rr in got
                ),
                key=lambda t: (t[0], t[1]),
            )
            if workers == 1:
                task_s = [sum(r.get("iteration_ms", 0.0) for r in rr) / 1e3 for _, _, rr in got]
    finally:
        ray.shutdown()
    same = repr(rows[1]) == repr(rows[2])
    print(
        f"{len(tasks)} tasks ({args.setting}, renderer {renderer}, {args.samples} samples each), {os.cpu_count()} CPUs"
    )
    print(f"| workers | wall s |\n|---|---|\n| 1 | {walls[1]:.1f} |\n| 2 | {walls[2]:.1f} |")
    print(f"2 workers / 1 worker: {walls[2] / walls[1]:.2f}; the same rows (timings aside): {same}")
    per = np.array(task_s)
    warm = max(0.0, walls[1] - per.sum())  # what one worker spent beyond its tasks' own loops
    print(f"per task (its samples' loop): median {np.median(per):.1f} s, max {per.max():.1f} s; overhead {warm:.1f} s")
    t50 = float(np.mean(per)) * 50 / args.samples  # one 50-sample task, from the mean of these
    print(f"projection for the thesis's graphical protocol (300 tasks of 50 samples, {t50:.0f} s each):")
    for w in (1, 2, 8, 32, 64):
        print(f"  {w:3d} workers: {(math.ceil(300 / w) * t50 + warm) / 60:.1f} min")
    return 0 if same and math.isfinite(walls[2]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
