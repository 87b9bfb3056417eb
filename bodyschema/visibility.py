"""Why a sample showed no marker, and how well the planner predicted that it would (issue 12).

Every miss of the graphical setting gets one cause, judged from the truth (the rendered arm, the marker
pixels the renderer's segmentation shows): the evaluation's business only, never the filter's or the
planner's. Per marker the first test it fails, in this order; the frame's cause is that of the marker that
came nearest to being seen:

``outside the image`` (a corner outside the picture or behind the eye), ``facing away`` (view angle
>= 90 deg), ``too oblique`` (75-90 deg, where ArUco stops finding the 4x4 markers), ``too close``
(< 0.2 m, it overflows what the eye fixates), ``too small`` (< 12 px a side), ``hidden by the body`` (the
segmentation shows < 90 % of its quad), else ``not detected`` (in plain view, yet the detector missed it).

The calibration of the planner's visibility prediction bins the probability it gave each chosen pose
(``p_seen``: its geometric prediction times the occlusion model's success probability) against the rate
at which those poses showed a marker.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from common.camera import DEFAULT_RENDERER

CAUSES = (
    "not detected",
    "hidden by the body",
    "too small",
    "too close",
    "too oblique",
    "facing away",
    "outside the image",
)  # nearest to seen first
MIN_SIDE_PX = 12.0
MIN_SHOWN = 0.9
BINS = np.linspace(0.0, 1.0, 11)


def marker_cause(frame: Any, t_hand_marker: Any, length: float, shown: tuple[int, int] | None) -> str:
    """The first visibility test marker ``t_hand_marker`` fails in ``frame`` (see the module's docstring)."""
    from common.noise import view_geometry

    cam = frame.t_root_cam
    t_root_marker = frame.t_root_hand_true @ t_hand_marker
    a = length / 2
    square = np.array([[-a, a, 0, 1], [a, a, 0, 1], [a, -a, 0, 1], [-a, -a, 0, 1]], dtype=float).T
    corners = np.linalg.inv(cam) @ t_root_marker @ square
    h, w = frame.pixels.shape[:2]
    fx, fy, cx, cy = frame.intrinsics
    if np.any(corners[2] <= 1e-3):
        return "outside the image"
    u, v = fx * corners[0] / corners[2] + cx, fy * corners[1] / corners[2] + cy
    if np.any((u < 0) | (u >= w) | (v < 0) | (v >= h)):
        return "outside the image"
    r, phi = (float(z) for z in view_geometry(cam, t_root_marker))
    if phi >= 90.0:
        return "facing away"
    if phi >= 75.0:
        return "too oblique"
    if r < 0.2:
        return "too close"
    side = np.hypot(np.diff(np.append(u, u[0])), np.diff(np.append(v, v[0]))).mean()
    if side < MIN_SIDE_PX:
        return "too small"
    if shown is not None and shown[1] > 0 and shown[0] < MIN_SHOWN * shown[1]:
        return "hidden by the body"
    return "not detected"


def miss_cause(frame: Any, layout: Any) -> str:
    """The frame's cause: that of its marker nearest to being seen."""
    causes = [marker_cause(frame, t, layout.length, frame.marker_pixels.get(mid)) for mid, t in layout.markers.items()]
    return min(causes, key=CAUSES.index)


def cause_of(reason: str) -> str:
    """The cause named in a harness miss reason (``... (truth: CAUSE)``), or "" where it names none."""
    for cause in CAUSES:
        if f"truth: {cause}" in reason:
            return cause
    return ""


def cause_table(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per variant label, how many misses had each cause (rows with a ``miss_cause`` column)."""
    out: dict[str, Counter[str]] = {}
    for r in rows:
        cause = str(r.get("miss_cause", "") or "")
        if cause:
            out.setdefault(str(r["label"]), Counter())[cause] += 1
    return {k: {c: v[c] for c in CAUSES if v[c]} for k, v in out.items()}


def calibration(p_seen: Sequence[float], seen: Sequence[bool]) -> list[dict[str, float]]:
    """Predicted probability of a seen marker vs the observed rate, in ten bins of the prediction."""
    p = np.asarray(p_seen, dtype=float)
    s = np.asarray(seen, dtype=float)
    keep = np.isfinite(p)
    p, s = p[keep], s[keep]
    rows = []
    for lo, hi in itertools.pairwise(BINS):
        m = (p >= lo) & ((p < hi) if hi < 1.0 else (p <= hi))
        if m.any():
            rows.append(
                {"lo": float(lo), "hi": float(hi), "n": int(m.sum()), "predicted": float(p[m].mean()),
                 "observed": float(s[m].mean())}
            )  # fmt: skip
    return rows


def calibration_check(
    p_seen: Sequence[float],
    seen: Sequence[bool],
    min_attempts: int = 30,
    within: float = 0.1,
    draws: int = 2000,
    seed: int = 0,
) -> dict[str, float | None]:
    """How far the binned calibration's worst bin (>= ``min_attempts``) is from the diagonal, and what a
    perfectly calibrated predictor would show on the same predictions: outcomes drawn as Bernoulli(p) ``draws``
    times (a parametric bootstrap, seeded). ``p_value``: the share of draws whose worst gap is at least the
    observed one (small: a real miscalibration, not the bins' sampling noise); ``p_beyond``: the share whose
    worst gap exceeds ``within`` (how often a calibrated predictor would miss a "within 0.1" target with bins
    this size: 0.37 for 25 stereo Random runs' 1250 attempts, whose middle bins hold ~55 each)."""
    p = np.asarray(p_seen, dtype=float)
    s = np.asarray(seen, dtype=float)
    keep = np.isfinite(p)
    p, s = np.clip(p[keep], 0.0, 1.0), s[keep]
    index = np.clip(np.digitize(p, BINS) - 1, 0, len(BINS) - 2)
    counts = np.bincount(index, minlength=len(BINS) - 1)
    big = counts >= min_attempts
    if not big.any():
        return {"worst_gap": None, "p_value": None, "p_beyond": None}
    predicted = np.bincount(index, weights=p, minlength=len(BINS) - 1)

    def worst(outcomes: np.ndarray) -> np.ndarray:  # (D, n) -> (D,) the largest |gap| over the big bins
        observed = np.stack([np.bincount(index, weights=o, minlength=len(BINS) - 1) for o in outcomes])
        return np.asarray(np.abs((observed - predicted)[:, big] / counts[big]).max(axis=1))

    gap = float(worst(s[None])[0])
    rng = np.random.default_rng(seed)
    sims = worst(rng.random((draws, len(p))) < p)
    return {"worst_gap": gap, "p_value": float(np.mean(sims >= gap - 1e-12)), "p_beyond": float(np.mean(sims > within))}


def format_tables(
    causes: dict[str, dict[str, int]],
    cal: dict[str, list[dict[str, float]]],
    checks: dict[str, dict[str, float | None]] | None = None,
) -> str:
    """Markdown of the miss causes per variant, of the visibility calibration per variant, and (``checks``,
    :func:`calibration_check` per variant) of how its worst bin compares with a calibrated predictor's."""
    lines = ["### Misses by cause (judged from the truth)", "", "| variant | " + " | ".join(CAUSES) + " |"]
    lines.append("|---" * (len(CAUSES) + 1) + "|")
    for label, counts in sorted(causes.items()):
        lines.append(f"| {label} | " + " | ".join(str(counts.get(c, 0)) for c in CAUSES) + " |")
    lines += ["", "### Predicted vs observed visibility of the chosen poses", ""]
    lines += ["| variant | bin | attempts | predicted | observed | gap |", "|---|---|---|---|---|---|"]
    for label, rows in sorted(cal.items()):
        for b in rows:
            gap = b["observed"] - b["predicted"]
            lines.append(
                f"| {label} | {b['lo']:.1f}-{b['hi']:.1f} | {b['n']} | {b['predicted']:.2f} | {b['observed']:.2f} "
                f"| {gap:+.2f} |"
            )
    if checks:
        lines += ["", "Worst bin (>= 30 attempts) against a calibrated predictor on the same predictions (2000 draws):"]
        lines += ["", "| variant | worst gap | p (a calibrated one as far off) | p (a calibrated one beyond 0.1) |"]
        lines.append("|---|---|---|---|")
        for label, c in sorted(checks.items()):
            if c["worst_gap"] is not None:
                lines.append(f"| {label} | {c['worst_gap']:.3f} | {c['p_value']:.3f} | {c['p_beyond']:.3f} |")
    return "\n".join(lines) + "\n"


def fit_detection(
    frames: int, seed: int = 9100, views_file: Any = None, renderer: str = DEFAULT_RENDERER
) -> tuple[Any, dict[str, Any]]:
    """Render ``frames`` random configurations of the nominal arm (the eye fixating the hand), record per
    marker whether it was found against how the eye at rest sees it, and fit the detection model. With
    ``views_file`` the views are also written there (CSV), or read from it when it exists (no rendering)."""
    from pathlib import Path

    from common.detection import DetectionModel

    if views_file is not None and Path(views_file).exists():
        v = np.loadtxt(views_file, delimiter=",", skiprows=1, ndmin=2)
        model = DetectionModel.fit(v[:, 0], v[:, 1], v[:, 2], v[:, 3], v[:, 4])
        return model, _fit_info(model, v, {"views_file": str(views_file)})
    v, info = _render_views(frames, seed, renderer)
    if views_file is not None:
        np.savetxt(views_file, v, delimiter=",", header="r,phi,psi,marker,found", comments="", fmt="%.6g")
    model = DetectionModel.fit(v[:, 0], v[:, 1], v[:, 2], v[:, 3], v[:, 4])
    return model, _fit_info(model, v, info)


def _fit_info(model: Any, v: Any, info: dict[str, Any]) -> dict[str, Any]:
    # How well it is calibrated on its own views (facing the eye), per decile of the prediction.
    p = model.probability(v[:, 0], v[:, 1], v[:, 2], v[:, 3])
    facing = v[:, 1] < 90.0
    info = {**info, "markers": len(v)}
    info["calibration"] = calibration(p[facing].tolist(), (v[facing, 4] > 0.5).tolist())
    return info


def _render_views(frames: int, seed: int, renderer: str) -> tuple[Any, dict[str, Any]]:
    from common import robots
    from common.detection import view_direction
    from common.gaze import neutral_eye_position
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator
    from components.vision.core import MarkerDetector

    sim = GraphicalSimulator(GraphicalConfig(shader=renderer))
    arm = robots.get_model("urdf")
    detector = MarkerDetector(sim.layout.length)
    eye = neutral_eye_position(sim.config.eye, sim.gaze.head)
    rng = np.random.default_rng([seed, 92])
    views: list[tuple[float, float, float, int, bool]] = []
    causes: Counter[str] = Counter()
    for i in range(frames):
        q = arm.random_joints(rng)
        frame = sim.capture(q, arm.fk(q[None], arm.x)[0, :3, 3])
        seen = {m.marker_id for m in detector.detect(frame.pixels, frame.intrinsics) if m.reprojection_px <= 2.0}
        for index, (mid, t) in enumerate(sim.layout.markers.items()):
            r, phi, psi = view_direction(eye, frame.t_root_hand_true @ t)
            views.append((float(r), float(phi), float(psi), index, mid in seen))
            if mid not in seen and phi < 90.0:
                causes[marker_cause(frame, t, sim.layout.length, frame.marker_pixels.get(mid))] += 1
        if (i + 1) % 200 == 0:
            print(f"  {i + 1}/{frames} frames", flush=True)
    info = {"frames": frames, "seed": seed, "renderer": renderer, "unfound_facing": dict(causes)}
    return np.array(views, dtype=float), info
