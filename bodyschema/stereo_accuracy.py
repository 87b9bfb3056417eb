"""Both eyes against one on the same rendered frames: the hand's error, its consistency, the corner noise.

Random arm configurations (seeded; not the tests' seeds); both eyes fixate the true hand; each stereo
frame is measured twice: mono, the right eye's image alone (IPPE per marker, (4.4), the thesis's), and
stereo, both images (the joint PnP of common.stereo where both eyes find a marker, else the one eye's
mono estimate). Reported per mode: the rate of frames with a hand, the median and 95th percentile of the
position and orientation errors over the frames both modes measured, and the NIS under the declared
covariance. The corner noise ``sigma_px`` is fitted as the value that makes the joint PnP's median NIS
that of chi-square(6) (5.35): the median, because IPPE-free as it is, a frame with a badly found corner
still has a heavy tail.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import robots
from common.camera import DEFAULT_RENDERER
from common.noise import MarkerNoise
from common.rotations import rotation_angle, so3_log
from common.runtime import write_text_atomic
from common.stereo import StereoNoise

CHI2_6_MEDIAN = 5.348


def _errors(t: Any, hand: Any, cov: Any) -> dict[str, float]:
    err = np.concatenate([t[:3, 3] - hand[:3, 3], so3_log(t[:3, :3] @ hand[:3, :3].T)])
    return {
        "pos_err_mm": float(np.linalg.norm(err[:3]) * 1e3),
        "rot_err_deg": float(np.degrees(rotation_angle(t[:3, :3], hand[:3, :3]))),
        "nis": float(err @ np.linalg.solve(cov, err)),
    }


def measure(frames: int, seed: int, stereo: StereoNoise, renderer: str = DEFAULT_RENDERER) -> list[dict[str, Any]]:
    """One record per stereo frame: the mono and the stereo measurement (absent where none was made)."""
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator
    from components.vision.core import MarkerDetector, estimate_hand_views

    sim = GraphicalSimulator(GraphicalConfig(eye="both", shader=renderer))
    truth = robots.get_model("urdf")
    detector = MarkerDetector(sim.layout.length)
    rng = np.random.default_rng([seed, 93])
    noise = MarkerNoise()
    out = []
    for i in range(frames):
        q = truth.random_joints(rng)
        frame = sim.capture(q, truth.fk(q[None], truth.x)[0, :3, 3])
        hand = frame.t_root_hand_true
        views = [(detector.detect(v.pixels, v.intrinsics), v.t_root_cam) for v in frame.views]
        rec: dict[str, Any] = {"eyes_with_marker": sum(1 for ms, _ in views if ms)}
        mono = estimate_hand_views(views[:1], frame.intrinsics, sim.layout, noise, stereo)  # the right eye's
        if not isinstance(mono, str):
            rec["mono"] = _errors(mono.t_root_hand, hand, mono.covariance)
        both = estimate_hand_views(views, frame.intrinsics, sim.layout, noise, stereo)
        if not isinstance(both, str):
            rec["stereo"] = _errors(both.t_root_hand, hand, both.covariance)
            rec["stereo"]["joint"] = both.information is not None  # the joint PnP made it (not a mono fallback)
            if both.information is not None:  # its NIS at unit corner noise, for the fit of sigma_px
                t = both.t_root_hand
                err = np.concatenate([t[:3, 3] - hand[:3, 3], so3_log(t[:3, :3] @ hand[:3, :3].T)])
                rec["stereo"]["nis_unit"] = float(err @ both.information @ err)
        out.append(rec)
        if (i + 1) % 100 == 0:
            print(f"  {i + 1}/{frames} stereo frames", flush=True)
    return out


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def summarise(records: list[dict[str, Any]], stereo: StereoNoise) -> dict[str, Any]:
    both = [r for r in records if "mono" in r and "stereo" in r]
    summary: dict[str, Any] = {"frames": len(records), "frames_measured_by_both": len(both)}
    for mode in ("mono", "stereo"):
        got = [r[mode] for r in records if mode in r]
        same = [r[mode] for r in both]
        summary[mode] = {
            "hand_rate": len(got) / max(1, len(records)),
            "pos_median_mm": _pct([g["pos_err_mm"] for g in same], 50),
            "pos_p95_mm": _pct([g["pos_err_mm"] for g in same], 95),
            "rot_median_deg": _pct([g["rot_err_deg"] for g in same], 50),
            "rot_p95_deg": _pct([g["rot_err_deg"] for g in same], 95),
            "nis_mean": float(np.mean([g["nis"] for g in got])) if got else float("nan"),
            "nis_median": _pct([g["nis"] for g in got], 50),
        }
    joint = [r["stereo"] for r in records if "stereo" in r and r["stereo"].get("joint")]
    unit = [j["nis_unit"] for j in joint]
    summary["joint_pnp_frames"] = len(joint)
    summary["sigma_px_fit"] = float(np.sqrt(np.median(unit) / CHI2_6_MEDIAN)) if unit else float("nan")
    summary["sigma_px_used"] = stereo.sigma_px
    summary["p95_position_ratio"] = summary["stereo"]["pos_p95_mm"] / summary["mono"]["pos_p95_mm"]
    return summary


def format_summary(s: dict[str, Any]) -> str:
    lines = [
        f"{s['frames']} stereo frames, {s['frames_measured_by_both']} with a hand in both modes; "
        f"the joint PnP on {s['joint_pnp_frames']} (markers in both eyes)",
        "",
        "| mode | frames with a hand | pos median / p95 mm | ori median / p95 deg | NIS mean / median |",
        "|---|---|---|---|---|",
    ]
    for mode in ("mono", "stereo"):
        m = s[mode]
        lines.append(
            f"| {mode} | {m['hand_rate']:.0%} | {m['pos_median_mm']:.2f} / {m['pos_p95_mm']:.2f} | "
            f"{m['rot_median_deg']:.2f} / {m['rot_p95_deg']:.2f} | {m['nis_mean']:.2f} / {m['nis_median']:.2f} |"
        )
    lines += [
        "",
        f"stereo / mono p95 position error: {s['p95_position_ratio']:.2f} (target <= 0.5)",
        f"corner noise: fitted sigma_px {s['sigma_px_fit']:.3f} (median NIS = chi-square(6)'s), "
        f"used {s['sigma_px_used']:.3f}",
    ]
    return "\n".join(lines)


def run(frames: int, out: Path, seed: int = 0, renderer: str = DEFAULT_RENDERER) -> dict[str, Any]:
    t0 = time.perf_counter()
    stereo = StereoNoise()
    records = measure(frames, seed, stereo, renderer)
    summary = summarise(records, stereo)
    summary["wall_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "stereo_accuracy.json", json.dumps(summary, indent=2) + "\n")
    write_text_atomic(out / "stereo_accuracy.md", format_summary(summary) + "\n")
    return summary
