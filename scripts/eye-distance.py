#!/usr/bin/env python3
# Usage: .venv/bin/python scripts/eye-distance.py [--method random] [--reps 10] [--seed 7700] [--eyes both]
"""How far the planner's predicted distance from each eye to the hand's marker is from the rendered one.

Calibrations on the rendered worn arm; at every attempt, the distance from each eye to the palm marker as
the planner predicts it (the hand where its prediction state puts it) from the eye at rest and from where
:class:`common.gaze.FixatedEyes` says the eye will be once the head fixates the hand frame (as the planner
and the simulator do), against the distance in the rendered frame (the real eye, the true hand). Prints the
error's median and 90th percentile per eye, and the misses' causes per eye (judged from the truth). The
near gate of the visibility prediction (``PredictedMarkerNoise.fixated_near`` with both eyes, ``closest``
to ``min_distance`` with one) is only as good as this distance.
"""

from __future__ import annotations

import argparse
from collections import Counter
from typing import Any

import numpy as np

from bodyschema import calibration as cal
from bodyschema.visibility import marker_cause
from common.gaze import FixatedEyes, rest_eyes
from components.planner.core import PlannerConfig


def probe(method: str, reps: int, seed: int, eyes: str) -> list[dict[str, Any]]:
    log: list[dict[str, Any]] = []
    seen_fn, measure_fn = cal.GraphicalSensor.seen_probability, cal.GraphicalSensor.measure
    state: dict[str, Any] = {}

    def seen(self: Any, q: np.ndarray, cost: Any, outcomes: Any) -> tuple[float, float, float]:
        state["pose"] = self.robot.fk(q[None], cost.x if cost.x_noise is None else cost.x_noise)[0]
        return seen_fn(self, q, cost, outcomes)

    def measure(self: Any, q: np.ndarray, ekf: Any, k: int) -> Any:
        capture = self.sim.capture
        frames: list[Any] = []

        def keep(*args: Any, **kwargs: Any) -> Any:
            frames.append(capture(*args, **kwargs))
            return frames[-1]

        self.sim.capture = keep
        try:
            obs, reason, timing = measure_fn(self, q, ekf, k)
        finally:
            self.sim.capture = capture
        mid, t_hm = next(iter(self.layout.markers.items()))
        predicted = (state["pose"] @ t_hm)[:3, 3]  # the marker; the gaze fixates the hand frame's origin
        views = frames[-1].views
        true = [(v.t_root_hand_true @ t_hm)[:3, 3] - v.t_root_cam[:3, 3] for v in views]
        log.append(
            {
                "predicted": predicted,
                "fixation": state["pose"][:3, 3].copy(),
                "true": [float(np.linalg.norm(d)) for d in true],
                "causes": [marker_cause(v, t_hm, self.layout.length, v.marker_pixels.get(mid)) for v in views],
                "seen": obs is not None,
            }
        )
        return obs, reason, timing

    cal.GraphicalSensor.seen_probability = seen  # type: ignore[method-assign]
    cal.GraphicalSensor.measure = measure  # type: ignore[method-assign]
    config = cal.RunConfig(robot="urdf", setting="graphical", samples=50, seed=seed, eyes=eyes)
    for rep in range(reps):
        cal.calibrate(config, PlannerConfig(method), rep)
    return log


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="random")
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=7700)
    parser.add_argument("--eyes", default="both", choices=("right", "left", "both"))
    args = parser.parse_args()
    log = probe(args.method, args.reps, args.seed, args.eyes)
    names = ("right", "left") if args.eyes == "both" else (args.eyes,)
    rest = [e for e in rest_eyes(args.eyes) if e is not None]
    predicted = np.array([a["predicted"] for a in log])
    fixated = FixatedEyes(args.eyes)(np.array([a["fixation"] for a in log]))
    true = np.array([a["true"] for a in log])
    print(f"{len(log)} attempts ({args.method}, seed {args.seed}, {args.reps} runs x 50, eyes {args.eyes})\n")
    print("| eye | predicted from | median error, m | 90th percentile, m | median bias, m |\n|---|---|---|---|---|")
    for e, name in enumerate(names):
        for label, eye in (("the eye at rest", rest[e][None]), ("the fixated eye", fixated[:, e])):
            err = np.linalg.norm(predicted - eye, axis=1) - true[:, e]
            print(
                f"| {name} | {label} | {np.median(np.abs(err)):.3f} | {np.percentile(np.abs(err), 90):.3f} "
                f"| {np.median(err):+.3f} |"
            )
    misses = Counter(" / ".join(a["causes"]) for a in log if not a["seen"])
    print(f"\n| misses' causes ({' / '.join(names)}) | count |\n|---|---|")
    for causes, n in misses.most_common():
        print(f"| {causes} | {n} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
