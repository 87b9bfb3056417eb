"""How well the vision measures the hand in rendered frames, and the fit of the noise model (4.4).

Random arm configurations (seeded); the eye fixates the true hand (the best case for the gaze); each
frame is rendered, its markers detected, and every marker's hand estimate compared with the renderer's
own hand pose. Reported: median and 95th-percentile position and orientation error, the detection rate
by distance and view angle, the rate of gross IPPE flips, the render and detect times, and the least-
squares fit of ``sigma^2 = a r^2 + b (phi - 45)^2`` per axis for position and rotation (gross flips
excluded: they are outliers for the estimator's gate, not noise).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import robots
from common.camera import DEFAULT_RENDERER
from common.noise import MarkerNoise, view_geometry
from common.rotations import rotation_angle, so3_log
from common.runtime import write_text_atomic
from common.stereo import StereoNoise, corner_jacobians
from components.vision.core import CORNER_BIAS_PX

CHI2_6_MEDIAN = 5.3481  # the median of chi-square(6)

GROSS_DEG = 20.0  # a marker whose orientation is off by more than this is an IPPE flip or a bad corner


def _nis(t: Any, hand: Any, cov: Any) -> float:
    """The NIS of pose ``t`` against the true ``hand`` under covariance ``cov``."""
    err = np.concatenate([t[:3, 3] - hand[:3, 3], so3_log(t[:3, :3] @ hand[:3, :3].T)])
    return float(err @ np.linalg.solve(cov, err))


def measure(frames: int, seed: int = 0, renderer: str = DEFAULT_RENDERER) -> dict[str, Any]:
    """Render ``frames`` random configurations and collect per-frame and per-marker records."""
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator
    from components.vision.core import MarkerDetector, estimate_hand, estimate_hand_views

    t0 = time.perf_counter()
    sim = GraphicalSimulator(GraphicalConfig(shader=renderer))
    truth = robots.get_model("urdf")
    detector = MarkerDetector(sim.layout.length)
    rng = np.random.default_rng([seed, 91])
    warm = time.perf_counter()
    first = sim.capture(truth.random_joints(rng), np.array([-0.2, 0.1, 0.1]))
    warm_up_s = time.perf_counter() - t0
    del first, warm
    per_frame: list[dict[str, Any]] = []
    per_marker: list[dict[str, Any]] = []
    example = None
    for i in range(frames):
        q = truth.random_joints(rng)
        t1 = time.perf_counter()
        frame = sim.capture(q, truth.fk(q[None], truth.x)[0, :3, 3])
        t2 = time.perf_counter()
        found = detector.detect(frame.pixels, frame.intrinsics)
        t3 = time.perf_counter()
        hand = frame.t_root_hand_true
        geo = {mid: view_geometry(frame.t_root_cam, hand @ t) for mid, t in sim.layout.markers.items()}
        best = min(geo, key=lambda m: float(geo[m][1]))
        rec: dict[str, Any] = {
            "render_ms": (t2 - t1) * 1e3,
            "detect_ms": (t3 - t2) * 1e3,
            "r": float(geo[best][0]),
            "phi": float(geo[best][1]),
            "on_target": frame.gaze is None or bool(frame.gaze.on_target),  # a fixed camera has no gaze
            "detected": any(m.marker_id in sim.layout.markers for m in found),
        }
        for m in found:
            if m.marker_id not in sim.layout.markers:
                continue
            est = frame.t_root_cam @ m.t_cam_marker @ np.linalg.inv(sim.layout.markers[m.marker_id])
            dp = est[:3, 3] - hand[:3, 3]
            dr = so3_log(est[:3, :3] @ hand[:3, :3].T)
            # The marker's own error in its shape: along the line of sight / lateral, about the normal / in-plane.
            true_marker = hand @ sim.layout.markers[m.marker_id]
            seen_marker = frame.t_root_cam @ m.t_cam_marker
            dpm = seen_marker[:3, 3] - true_marker[:3, 3]
            los = true_marker[:3, 3] - frame.t_root_cam[:3, 3]
            los /= np.linalg.norm(los)
            drm = true_marker[:3, :3].T @ so3_log(seen_marker[:3, :3] @ true_marker[:3, :3].T)
            # How far the detector's (corrected) corners lie outside the true marker's projected ones.
            uv = corner_jacobians(
                hand[None], sim.layout.markers[m.marker_id], sim.layout.length, frame.t_root_cam, frame.intrinsics
            )[0][0]
            out_dir = uv - uv.mean(axis=0)
            out_dir /= np.linalg.norm(out_dir, axis=1, keepdims=True)
            radial_px = float(np.mean(np.sum((m.corners - uv) * out_dir, axis=1)))
            per_marker.append(
                {
                    "id": m.marker_id,
                    "r": m.r,
                    "phi": m.phi_deg,
                    "pos_err_mm": float(np.linalg.norm(dp) * 1e3),
                    "rot_err_deg": float(np.degrees(np.linalg.norm(dr))),
                    "sq_pos": float(dp @ dp / 3.0),
                    "sq_rot": float(dr @ dr / 3.0),
                    "sq_los": float((dpm @ los) ** 2),
                    "sq_lateral": float((dpm @ dpm - (dpm @ los) ** 2) / 2.0),
                    "sq_normal": float(drm[2] ** 2),
                    "sq_inplane": float((drm[0] ** 2 + drm[1] ** 2) / 2.0),
                    "radial_px": radial_px,
                }
            )
        # What the vision sends (the corners form), and (4.4) with its fitted shape at its own fused pose.
        views = [(found, frame.t_root_cam)]
        fused = estimate_hand_views(views, frame.intrinsics, sim.layout, MarkerNoise(), StereoNoise())
        modelled = estimate_hand(found, frame.t_root_cam, sim.layout, MarkerNoise(corners=False))
        if not isinstance(modelled, str):
            rec["nis_model"] = _nis(modelled.t_root_hand, hand, modelled.covariance)
        if not isinstance(fused, str):
            err = np.concatenate(
                [fused.t_root_hand[:3, 3] - hand[:3, 3], so3_log(fused.t_root_hand[:3, :3] @ hand[:3, :3].T)]
            )
            rec["nis"] = float(err @ np.linalg.solve(fused.covariance, err))  # the declared covariance's own test
            if fused.information is not None:  # at unit corner noise: the fit of sigma_px
                rec["nis_unit"] = float(err @ fused.information @ err)
            rec["pos_err_mm"] = float(np.linalg.norm(fused.t_root_hand[:3, 3] - hand[:3, 3]) * 1e3)
            rec["rot_err_deg"] = float(np.degrees(rotation_angle(fused.t_root_hand[:3, :3], hand[:3, :3])))
            # The better of the pose and its IPPE alternative: what the estimator can recover by choosing.
            rec["best_rot_err_deg"] = min(
                float(np.degrees(rotation_angle(c[:3, :3], hand[:3, :3])))
                for c in [fused.t_root_hand, *fused.alternatives]
            )
            rec["ambiguous"] = bool(fused.alternatives)
            if example is None and 25 < rec["phi"] < 55 and rec["rot_err_deg"] < 5:
                example = (frame, found)
        per_frame.append(rec)
        if (i + 1) % 100 == 0:
            print(f"  {i + 1}/{frames} frames", flush=True)
    return {
        "frames": per_frame,
        "markers": per_marker,
        "warm_up_s": warm_up_s,
        "example": example,
        "sim": sim,
        "renderer": renderer,
    }


def fit(markers: list[dict[str, Any]]) -> dict[str, Any]:
    """Fit (4.4) to the per-marker squared errors (per axis), gross flips excluded."""
    from components.vision.core import fit_noise

    good = [m for m in markers if m["rot_err_deg"] <= GROSS_DEG]
    if len(good) < 3:  # too few detections to fit two coefficients
        nan = float("nan")
        return {
            "a_pos": nan,
            "b_pos": nan,
            "a_rot": nan,
            "b_rot": nan,
            "los_share": nan,
            "normal_share": nan,
            "markers_used": len(good),
        }
    r = np.array([m["r"] for m in good])
    phi = np.array([m["phi"] for m in good])
    a_pos, b_pos = fit_noise(r, phi, np.array([m["sq_pos"] for m in good]))
    a_rot, b_rot = fit_noise(r, phi, np.array([m["sq_rot"] for m in good]))
    los, lat = (float(np.mean([m[k] for m in good])) for k in ("sq_los", "sq_lateral"))
    nrm, inp = (float(np.mean([m[k] for m in good])) for k in ("sq_normal", "sq_inplane"))
    return {
        "a_pos": a_pos,
        "b_pos": b_pos,
        "a_rot": a_rot,
        "b_rot": b_rot,
        "los_share": los / (los + 2 * lat),
        "normal_share": nrm / (nrm + 2 * inp),
        "markers_used": len(good),
    }


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _spread(records: list[dict[str, Any]], key: str) -> dict[str, float]:
    """Median and 95th percentile of ``key`` over ``records``."""
    values = [r[key] for r in records]
    return {"median": _pct(values, 50), "p95": _pct(values, 95)}


def summarise(data: dict[str, Any]) -> dict[str, Any]:
    frames, markers = data["frames"], data["markers"]
    fused = [f for f in frames if "pos_err_mm" in f]
    good = [f for f in fused if f["rot_err_deg"] <= GROSS_DEG]
    out: dict[str, Any] = {
        "frames": len(frames),
        "renderer": data.get("renderer", "sapien"),  # files written before the lit default
        "warm_up_s": data["warm_up_s"],
        "render_ms_median": _pct([f["render_ms"] for f in frames], 50),
        "detect_ms_median": _pct([f["detect_ms"] for f in frames], 50),
        "render_detect_ms_median": _pct([f["render_ms"] + f["detect_ms"] for f in frames], 50),
        "detection_rate": len(fused) / max(1, len(frames)),
        "gross_rate": 1.0 - len(good) / max(1, len(fused)),
        "gross_rate_best_of_alternatives": sum(f["best_rot_err_deg"] > GROSS_DEG for f in fused) / max(1, len(fused)),
        "ambiguous_rate": sum(f["ambiguous"] for f in fused) / max(1, len(fused)),
        "pos_err_mm": _spread(fused, "pos_err_mm"),
        "rot_err_deg": _spread(fused, "rot_err_deg"),
        "pos_err_mm_without_gross": _spread(good, "pos_err_mm"),
        "rot_err_deg_without_gross": _spread(good, "rot_err_deg"),
        "fit": fit(markers),
        "nis_mean": float(np.mean([f["nis"] for f in good])) if good else float("nan"),
        "nis_median": _pct([f["nis"] for f in good], 50),
        "nis_model_median": _pct([f["nis_model"] for f in good if "nis_model" in f], 50),
        "nis_model_mean": float(np.mean([f["nis_model"] for f in good if "nis_model" in f] or [np.nan])),
    }
    unit = [f["nis_unit"] for f in good if "nis_unit" in f]
    out["sigma_px_fit"] = float(np.sqrt(np.median(unit) / CHI2_6_MEDIAN)) if unit else float("nan")
    out["sigma_px_used"] = StereoNoise().sigma_px
    # The corner bias left after the detector's correction, and the correction that would leave none.
    radial = [m["radial_px"] for m in markers if m["rot_err_deg"] <= GROSS_DEG]
    out["corner_bias_residual_px"] = _pct(radial, 50)
    out["corner_bias_fit_px"] = CORNER_BIAS_PX - out["corner_bias_residual_px"]
    by_r, by_phi = [], []
    for lo, hi in ((0.0, 0.2), (0.2, 0.25), (0.25, 0.3), (0.3, 0.35), (0.35, 0.45), (0.45, 1.0)):
        sel = [f for f in frames if lo <= f["r"] < hi]
        det = [f for f in sel if "pos_err_mm" in f]
        by_r.append(_bin(f"{lo:.2f}-{hi:.2f} m", sel, det))
    for lo, hi in ((0, 15), (15, 30), (30, 45), (45, 60), (60, 75), (75, 90), (90, 180)):
        sel = [f for f in frames if lo <= f["phi"] < hi]
        det = [f for f in sel if "pos_err_mm" in f]
        by_phi.append(_bin(f"{lo}-{hi} deg", sel, det))
    out["by_distance"], out["by_view_angle"] = by_r, by_phi
    return out


def _bin(label: str, sel: list[dict[str, Any]], det: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "bin": label,
        "frames": len(sel),
        "detection_rate": len(det) / len(sel) if sel else float("nan"),
        "pos_median_mm": _pct([f["pos_err_mm"] for f in det], 50),
        "pos_p95_mm": _pct([f["pos_err_mm"] for f in det], 95),
        "rot_median_deg": _pct([f["rot_err_deg"] for f in det], 50),
        "rot_p95_deg": _pct([f["rot_err_deg"] for f in det], 95),
    }


def format_summary(s: dict[str, Any]) -> str:
    f = s["fit"]
    lines = [
        f"frames {s['frames']} (renderer {s.get('renderer', 'sapien')}), detection rate {s['detection_rate']:.1%}, "
        f"gross flips {s['gross_rate']:.1%} of detections ({s['gross_rate_best_of_alternatives']:.1%} when the "
        f"better of a pose and its IPPE alternative is kept; {s['ambiguous_rate']:.0%} of detections carry one)",
        f"position error median {s['pos_err_mm']['median']:.2f} mm, p95 {s['pos_err_mm']['p95']:.2f} mm "
        f"(without flips {s['pos_err_mm_without_gross']['median']:.2f} / {s['pos_err_mm_without_gross']['p95']:.2f})",
        f"orientation error median {s['rot_err_deg']['median']:.2f} deg, p95 {s['rot_err_deg']['p95']:.2f} deg "
        f"(without flips {s['rot_err_deg_without_gross']['median']:.2f} / {s['rot_err_deg_without_gross']['p95']:.2f})",
        f"render {s['render_ms_median']:.1f} ms + detect {s['detect_ms_median']:.1f} ms per frame (median), "
        f"render+detect {s['render_detect_ms_median']:.1f} ms; warm-up {s['warm_up_s']:.1f} s",
        f"noise fit (4.4, per axis): position a = {f['a_pos']:.3g} m^2/m^2, b = {f['b_pos']:.3g} m^2/deg^2; "
        f"rotation a = {f['a_rot']:.3g} rad^2/m^2, b = {f['b_rot']:.3g} rad^2/deg^2 ({f['markers_used']} markers)",
        f"shape: {f.get('los_share', float('nan')):.3f} of the position variance along the line of sight, "
        f"{f.get('normal_share', float('nan')):.3f} of the rotation variance about the normal",
        f"the hand's NIS against the truth (without flips; chi-square(6): mean 6, median 5.35): under the "
        f"covariance the vision sends (corners) mean {s['nis_mean']:.2f}, median {s['nis_median']:.2f}; under "
        f"(4.4) with the fitted shape mean {s['nis_model_mean']:.2f}, median {s['nis_model_median']:.2f}",
        f"corner noise: fitted sigma_px {s['sigma_px_fit']:.3f} (median NIS = chi-square(6)'s), used "
        f"{s['sigma_px_used']:.3f}; corners outside the true ones by a median {s['corner_bias_residual_px']:+.3f} px "
        f"after the detector's correction of {CORNER_BIAS_PX:.3f} px (the fit: {s['corner_bias_fit_px']:.3f} px)",
        "",
        "| bin | frames | detected | pos median / p95 mm | ori median / p95 deg |",
        "|---|---|---|---|---|",
    ]
    for b in s["by_distance"] + s["by_view_angle"]:
        lines.append(
            f"| {b['bin']} | {b['frames']} | {b['detection_rate']:.0%} | "
            f"{b['pos_median_mm']:.2f} / {b['pos_p95_mm']:.2f} | {b['rot_median_deg']:.2f} / {b['rot_p95_deg']:.2f} |"
        )
    return "\n".join(lines)


def draw_example(frame: Any, found: list[Any], path: Path) -> None:
    """The frame with the detected markers outlined and their axes drawn."""
    import cv2

    img = np.ascontiguousarray(frame.pixels[..., ::-1])
    fx, fy, cx, cy = frame.intrinsics
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    for m in found:
        cv2.aruco.drawDetectedMarkers(img, [m.corners.reshape(1, 4, 2).astype(np.float32)], np.array([[m.marker_id]]))
        rvec = cv2.Rodrigues(m.t_cam_marker[:3, :3])[0]
        cv2.drawFrameAxes(img, k, None, rvec, m.t_cam_marker[:3, 3], 0.02, 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def plot(data: dict[str, Any], fitted: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = [m for m in data["markers"] if m["rot_err_deg"] <= GROSS_DEG]
    if len(markers) < 3:
        return  # nothing to plot
    r = np.array([m["r"] for m in markers])
    phi = np.array([m["phi"] for m in markers])
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    model = MarkerNoise(fitted["a_pos"], fitted["b_pos"], fitted["a_rot"], fitted["b_rot"], 0.0, 0.0)
    for col, (key, scale, unit) in enumerate((("pos_err_mm", 1.0, "mm"), ("rot_err_deg", 1.0, "deg"))):
        err = np.array([m[key] for m in markers]) * scale
        ax[0, col].scatter(r, err, s=4, alpha=0.5)
        ax[0, col].set_xlabel("distance r (m)")
        ax[0, col].set_ylabel(f"error ({unit})")
        ax[1, col].scatter(phi, err, s=4, alpha=0.5)
        ax[1, col].set_xlabel("view angle phi (deg)")
        ax[1, col].set_ylabel(f"error ({unit})")
        rr = np.linspace(max(0.05, r.min()), r.max(), 50)
        vp, vr = model.variances(rr, np.full_like(rr, 45.0))
        sigma = np.sqrt(3 * (vp if col == 0 else vr)) * (1e3 if col == 0 else np.degrees(1.0))
        ax[0, col].plot(rr, sigma, "r-", label="fit (4.4), phi = 45: sqrt(3) sigma")
        ax[0, col].legend()
    fig.suptitle(f"vision error per marker vs distance and view angle ({len(markers)} markers)")
    fig.tight_layout()
    fig.savefig(out / "vision_errors.png", dpi=100)
    plt.close(fig)


def run(
    frames: int, out: Path, seed: int = 0, picture: Path | None = None, renderer: str = DEFAULT_RENDERER
) -> dict[str, Any]:
    data = measure(frames, seed, renderer)
    summary = summarise(data)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "vision_accuracy.json", json.dumps(summary, indent=2) + "\n")
    write_text_atomic(out / "vision_accuracy.md", format_summary(summary) + "\n")
    plot(data, summary["fit"], out)
    if data["example"] is not None:
        frame, found = data["example"]
        draw_example(frame, found, picture or out / "frame.png")
    return summary
