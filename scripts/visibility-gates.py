#!/usr/bin/env python3
# Usage: .venv/bin/python scripts/visibility-gates.py [--reps 10] [--seed 7800]
"""How the planner's visibility prediction fares at the edges of its gates, on Random's poses.

Random calibrations on the rendered worn arm; for every attempt the planner's prediction (the detection
table, the run's recalibration, the occlusion model's correction), the predicted hand pose's excess past the
gaze range and its markers' distance from the eye, and whether the vision found a marker. Prints the found
rate against the table alone (no gates) by excess and by distance, and the calibration of the prediction the
planner used. Random does not plan, so its poses are the same whatever the prediction: before/after
comparisons of the model are on the same attempts.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from bodyschema import calibration as cal
from components.planner.core import PlannerConfig


def probe(reps: int, seed: int) -> list[dict[str, Any]]:
    log: list[dict[str, Any]] = []
    seen_fn, measure_fn = cal.GraphicalSensor.seen_probability, cal.GraphicalSensor.measure

    def seen(self: Any, q: np.ndarray, cost: Any, outcomes: Any) -> tuple[float, float, float]:
        out = seen_fn(self, q, cost, outcomes)
        noise = cost.noise
        pose = self.robot.fk(q[None], cost.x if cost.x_noise is None else cost.x_noise)[0]
        d = pose[:3, 3] - noise.eye
        az = np.degrees(np.arctan2(d[1], -d[0]))
        el = np.degrees(np.arctan2(d[2], np.hypot(d[0], d[1])))
        lo, hi = noise.elevation_deg
        excess = max(abs(az) - noise.max_azimuth_deg, lo - el, el - hi, 0.0)
        dist = min(float(np.linalg.norm((pose @ t)[:3, 3] - noise.eye)) for t in noise.markers)
        self.probe = {"p": out[2], "excess": excess, "dist": dist, "pose": pose, "noise": noise}
        return out

    def measure(self: Any, q: np.ndarray, ekf: Any, k: int) -> Any:
        obs, reason, timing = measure_fn(self, q, ekf, k)
        log.append({**self.probe, "seen": obs is not None})
        return obs, reason, timing

    cal.GraphicalSensor.seen_probability = seen  # type: ignore[method-assign]
    cal.GraphicalSensor.measure = measure  # type: ignore[method-assign]
    config = cal.RunConfig(robot="urdf", setting="graphical", samples=50, seed=seed)
    for rep in range(reps):
        cal.calibrate(config, PlannerConfig("random"), rep)
    return log


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=7800)
    args = parser.parse_args()
    log = probe(args.reps, args.seed)
    from dataclasses import replace

    seen = np.array([a["seen"] for a in log])
    noise = log[0]["noise"]
    # no gates (``closest`` exists from session 8 on: the script also runs on the code before it)
    wide = {"max_azimuth_deg": 180.0, "elevation_deg": (-90.0, 90.0), "min_distance": 0.0, "closest": 0.0}
    wide["recalibration"] = (0.0, 1.0)  # the table itself, not a run's correction of it
    open_noise = replace(noise, **{k: v for k, v in wide.items() if hasattr(noise, k)})
    table = np.array([float(open_noise.seen_probability(a["pose"][None])[0]) for a in log])
    excess, dist = np.array([a["excess"] for a in log]), np.array([a["dist"] for a in log])
    print(f"{len(log)} Random attempts (seed {args.seed}, {args.reps} runs x 50), found {seen.mean():.2f}\n")
    print("| past the gaze range, deg | attempts | found | the table alone |\n|---|---|---|---|")
    for lo, hi in ((0, 0), (0, 10), (10, 20), (20, 30), (30, 40), (40, 50), (50, 60), (60, 180)):
        m = excess == 0 if hi == 0 else (excess > lo) & (excess <= hi)
        if m.any():
            where = "inside" if hi == 0 else f"{lo}-{hi}"
            print(f"| {where} | {m.sum()} | {seen[m].mean():.2f} | {table[m].mean():.2f} |")
    print("\n| nearest marker from the eye, m | attempts | found | the table alone |\n|---|---|---|---|")
    for lo, hi in ((0.0, 0.1), (0.1, 0.15), (0.15, 0.2), (0.2, 0.25), (0.25, 0.3), (0.3, 1.0)):
        m = (dist >= lo) & (dist < hi)
        if m.any():
            print(f"| {lo:.2f}-{hi:.2f} | {m.sum()} | {seen[m].mean():.2f} | {table[m].mean():.2f} |")
    p = np.array([a["p"] for a in log])
    print("\n| the planner's prediction | attempts | predicted | found | gap |\n|---|---|---|---|---|")
    for lo in np.arange(0.0, 1.0, 0.1):
        m = (p >= lo) & ((p < lo + 0.1) if lo < 0.85 else (p <= 1.0))
        if m.any():
            gap = seen[m].mean() - p[m].mean()
            print(f"| {lo:.1f}-{lo + 0.1:.1f} | {m.sum()} | {p[m].mean():.2f} | {seen[m].mean():.2f} | {gap:+.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
