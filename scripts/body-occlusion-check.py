#!/usr/bin/env python3
# Usage: .venv/bin/python scripts/body-occlusion-check.py [--reps 15] [--seeds 14000,14100]
"""The per-eye tables with and without the forearm's occlusion, on the same Random stereo attempts.

Random stereo calibrations of rendered worn arms (Random's poses do not depend on any prediction); for every
attempt the hand pose and the joints the planner predicted with, and whether some marker was found. Both
tables (``common/data/marker_detection_eyes.json``, ``..._body.json``) then predict the hand seen at those
poses, as the planner does before its run's recalibration and occlusion model: printed are the mean
log-likelihood per attempt and the calibration in ten bins; and, per eye, what hid the palm's marker in
the rendered segmentation where the default table put it in its middle range (0.2-0.6).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import Counter
from typing import Any

import cv2
import numpy as np

from bodyschema import calibration as cal
from common.body_occlusion import icub_forearm
from common.detection import EYE_BODY_DETECTION_FILE, stored_eye_detection
from common.planner_noise import planner_marker_noise
from components.planner.core import PlannerConfig


def attempts(reps: int, seed: int) -> list[dict[str, Any]]:
    log: list[dict[str, Any]] = []
    seen_fn, measure_fn = cal.GraphicalSensor.seen_probability, cal.GraphicalSensor.measure

    def seen(self: Any, q: np.ndarray, cost: Any, outcomes: Any) -> tuple[float, float, float]:
        x = cost.x if cost.x_noise is None else cost.x_noise
        self.probe = {"q": q.copy(), "pose": self.robot.fk(q[None], x)[0]}
        return seen_fn(self, q, cost, outcomes)

    def measure(self: Any, q: np.ndarray, ekf: Any, k: int) -> Any:
        obs, reason, timing = measure_fn(self, q, ekf, k)
        scene = self.sim.scene
        names = {link.entity.per_scene_id: link.name for link in scene.robot.get_links()}
        palm = scene.markers[min(scene.markers)].per_scene_id
        hiders = []
        a = scene.quad_half
        square = np.array([[-a, a, 0, 1], [a, a, 0, 1], [a, -a, 0, 1], [-a, -a, 0, 1]], dtype=float).T
        for view in self.sim.last_views:
            seg = scene.cameras[view.eye].get_picture("Segmentation")[..., 1]
            shown, quad = view.marker_pixels.get(min(scene.markers), (0, 0))
            c = (
                np.linalg.inv(view.t_root_cam)
                @ view.t_root_hand_true
                @ scene.layout.markers[min(scene.markers)]
                @ square
            )
            if quad == 0 or shown >= 0.9 * quad or np.any(c[2] <= 1e-3):
                hiders.append("")
                continue
            # what covers the palm's quad where it is less than 90 % shown: the commonest link inside it
            fx, fy, cx, cy = view.intrinsics
            uv = np.stack([fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy], axis=1)
            mask = np.zeros(seg.shape, np.uint8)
            cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1)
            inside = seg[(mask > 0) & (seg != palm)]
            ids, counts = np.unique(inside, return_counts=True)
            hiders.append(names.get(int(ids[np.argmax(counts)]), "?") if len(ids) else "")
        log.append({**self.probe, "seen": obs is not None, "hiders": hiders})
        return obs, reason, timing

    capture = cal.GraphicalSensor._simulator

    def simulator(self: Any) -> Any:
        sim = capture(self)
        if not getattr(sim, "_keeps_views", False):
            real = sim.capture

            def keeping(*args: Any, **kw: Any) -> Any:
                frame = real(*args, **kw)
                sim.last_views = frame.views
                return frame

            sim.capture, sim._keeps_views = keeping, True
        return sim

    cal.GraphicalSensor._simulator = simulator  # type: ignore[method-assign]
    cal.GraphicalSensor.seen_probability = seen  # type: ignore[method-assign]
    cal.GraphicalSensor.measure = measure  # type: ignore[method-assign]
    config = cal.RunConfig(robot="urdf", setting="graphical", samples=50, seed=seed, eyes="both")
    for rep in range(reps):
        cal.calibrate(config, PlannerConfig("random"), rep)
        print(f"  seed {seed}: {rep + 1}/{reps} runs, {len(log)} attempts", flush=True)
    return log


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=15)
    parser.add_argument("--seeds", default="14000,14100")
    args = parser.parse_args()
    log = [a for s in args.seeds.split(",") for a in attempts(args.reps, int(s))]
    poses, q = np.array([a["pose"] for a in log]), np.array([a["q"] for a in log])
    seen = np.array([a["seen"] for a in log], dtype=float)
    base = planner_marker_noise("both", "detection")
    body = dataclasses.replace(
        base, eye_detection=stored_eye_detection(EYE_BODY_DETECTION_FILE), occluder=icub_forearm(), hand_map=None
    )  # the default tables' hand map is fitted to them, not to these
    for name, p in (
        ("default tables", base.seen_probability(poses)),
        ("body tables", body.seen_probability(poses, joints=q)),
    ):
        pc = np.clip(p, 1e-6, 1 - 1e-6)
        ll = float(np.mean(np.where(seen > 0, np.log(pc), np.log1p(-pc))))
        print(f"{name}: {len(p)} attempts, log-likelihood of the hand seen per attempt {ll:.3f}")
        for lo in np.arange(0.0, 1.0, 0.1):
            m = (p >= lo) & ((p < lo + 0.1) if lo < 0.85 else (p <= 1.0))
            if m.any():
                gap = seen[m].mean() - p[m].mean()
                span, n, pred, obs = f"{lo:.1f}-{lo + 0.1:.1f}", m.sum(), p[m].mean(), seen[m].mean()
                print(f"  {span}: {n:4d} attempts, predicted {pred:.2f}, seen {obs:.2f} ({gap:+.2f})")
    hiders = Counter(h for a in log for h in a["hiders"] if h)
    print("what hid the palm's marker (< 90 % shown), per eye view:", dict(hiders.most_common(6)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
