"""Both eyes' detection tables, fitted to the views of calibration runs (``visibility-fit --eyes both``).

The mono table (:func:`bodyschema.visibility.fit_detection`) sees each marker from the resting eye in
frames that fixate the true hand. With both eyes that under-predicted the outcomes of calibration runs in
its middle by 0.1-0.2 (Random, 25 worn arms, seed 6000): the head turns to the hand and brings each eye
centimetres nearer, and a run's eyes fixate where the *estimate* puts the hand, not where it is. So the
stereo tables are fitted to what the planner will have in a run: Random calibration runs of worn arms
(Random's poses do not depend on any visibility prediction), each attempt's markers seen from where
:class:`common.gaze.FixatedEyes` puts each eye for the hand pose the planner predicted, and whether that
eye's detector found each marker in the rendered frame. Only views the planner's gates leave whole (at most
``beyond_range_deg[0]`` past the gaze range, the marker at least ``fixated_near[1]`` from the fixated eye) are
fitted; the gates' tapers
were measured on their own (common.noise.PredictedMarkerNoise).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.detection import EYE_TABLES, DetectionModel, view_direction

Array = NDArray[np.float64]
COLUMNS = ("attempt", "eye", "marker", "r", "phi", "psi", "whole", "found")


def record_run_views(runs: int, seed: int, samples: int = 50, renderer: str = "default") -> Array:
    """``(M, 8)`` rows of :data:`COLUMNS`, one per eye and marker of every attempt of ``runs`` Random stereo
    calibrations (graphical, worn arms, seed ``seed``, repetitions 0..runs-1)."""
    from bodyschema.calibration import RunConfig, calibrate
    from common.detection import stored_detection
    from common.gaze import FixatedEyes, HeadKinematics, rest_eyes
    from common.markers import icub_hand_layout
    from common.noise import MarkerNoise, PredictedMarkerNoise
    from components.planner.core import PlannerConfig
    from components.vision.core import MarkerDetector

    # Random chooses its poses without any visibility prediction, and the estimate does not depend on one:
    # with the planner's geometry gates the runs are those it would make with the tables being fitted.
    config = RunConfig(
        robot="urdf",
        setting="graphical",
        samples=samples,
        seed=seed,
        eyes="both",
        renderer=renderer,
        visibility="geometry",
    )
    head = HeadKinematics()
    layout = icub_hand_layout()
    markers = list(layout.markers.items())
    # The planner's gaze range and near gate (the eye at rest for the range, as the planner has them).
    gates = PredictedMarkerNoise(
        MarkerNoise(), rest_eyes("both", head)[0], tuple(layout.markers.values()), detection=stored_detection()
    )
    fixated = FixatedEyes("both", head)
    detector = MarkerDetector(layout.length)
    rows: list[tuple[float, ...]] = []

    def sink(k: int, q: Array, frame: Any, predicted: Array | None) -> None:
        if predicted is None:
            return
        attempt = len(rows) // (len(frame.views) * len(markers))
        moved = fixated(predicted[None, :3, 3])[0]
        reach = float(gates.in_gaze_range(predicted[None])[0])
        for e, view in enumerate(frame.views):
            found = {m.marker_id for m in detector.detect(view.pixels, view.intrinsics) if m.reprojection_px <= 2.0}
            for index, (mid, t_hand_marker) in enumerate(markers):
                t_root_marker = predicted @ t_hand_marker
                r, phi, psi = (float(v) for v in view_direction(moved[e], t_root_marker))
                whole = reach >= 1.0 and r >= gates.fixated_near[1]
                rows.append((attempt, e, index, r, phi, psi, float(whole), float(mid in found)))

    for rep in range(runs):
        calibrate(config, PlannerConfig("random"), rep, frame_sink=sink)
        print(f"  {rep + 1}/{runs} runs, {len(rows)} eye-marker views", flush=True)
    return np.array(rows, dtype=float).reshape(-1, len(COLUMNS))


def fit_eye_tables(views: Array) -> tuple[tuple[DetectionModel, ...], dict[str, Any]]:
    """One table per eye from :func:`record_run_views`' rows, and how well they are calibrated.

    Each eye's logistic is first fitted to its own whole views, then the two are refined together on what
    the planner predicts from them: that the hand is seen (some marker found by some eye) in the attempts
    whose views are all whole, the eyes fully dependent (a marker's chance the likelier eye's) and the
    markers independent, as ``PredictedMarkerNoise`` combines them. Fitted per eye alone, the tables
    over-promised the hand in the middle of the range (predicted 0.4-0.5 seen 0.33 of 46 held-out attempts,
    seed 6000): the likelier eye of two is the more optimistic one. Refined jointly, the held-out
    log-likelihood rose on both development seeds tried (6000: -497.5 to -465.0, 7700: -197.3 to -189.9).
    The refinement fits the hand, not each eye: the tables are then what the combination needs (kept with
    each eye's own views in the cost as well, the hand's calibration fell back to the per-eye fit's).
    """
    from scipy.optimize import minimize

    from bodyschema.visibility import calibration
    from common.detection import N_FEATURES, features

    n_eyes = len(EYE_TABLES)
    tables: list[DetectionModel] = []
    info: dict[str, Any] = {}
    for e, name in enumerate(EYE_TABLES):
        v = views[(views[:, 1] == e) & (views[:, 6] > 0.5)]
        tables.append(DetectionModel.fit(v[:, 3], v[:, 4], v[:, 5], v[:, 2], v[:, 7]))
        info[name] = {"whole views": len(v)}
    attempts = _attempts(views, n_eyes)
    if len(attempts):
        a = attempts  # (A, eyes, markers, columns)
        feats = features(a[..., 3], a[..., 4], a[..., 5], a[..., 2])  # (A, eyes, markers, N_FEATURES)
        facing, seen = a[..., 4] < 90.0, a[..., 7].max(axis=(1, 2)) > 0.5

        def hand(w: Array) -> Array:
            z = np.einsum("aemf,ef->aem", feats, w.reshape(n_eyes, N_FEATURES))
            p = np.where(facing, 1.0 / (1.0 + np.exp(-np.clip(z, -30.0, 30.0))), 0.0)
            return np.asarray(1.0 - np.prod(1.0 - p.max(axis=1), axis=1))

        def cost(w: Array) -> float:
            h = np.clip(hand(w), 1e-9, 1.0 - 1e-9)
            return float(-np.sum(np.where(seen, np.log(h), np.log(1.0 - h))) + 0.5 * 1e-2 * w @ w)

        w0 = np.concatenate([t.weights for t in tables])
        result = minimize(cost, w0, method="L-BFGS-B")
        if np.all(np.isfinite(result.x)) and result.fun <= cost(w0):
            w = result.x.reshape(n_eyes, N_FEATURES)
            tables = [DetectionModel(w[e], t.views) for e, t in enumerate(tables)]
        info["attempts"] = len(a)
        info["log-likelihood per eye / joint"] = [-cost(w0), -float(min(result.fun, cost(w0)))]
        info["calibration"] = calibration(hand(np.concatenate([t.weights for t in tables])).tolist(), seen.tolist())
    return tuple(tables), info


def _attempts(views: Array, n_eyes: int) -> Array:
    """``(A, eyes, markers, columns)``: the attempts whose every eye-marker view is whole and present."""
    n_markers = int(views[:, 2].max()) + 1 if len(views) else 0
    out = []
    for attempt in np.unique(views[:, 0]):
        rows = views[views[:, 0] == attempt]
        if len(rows) != n_eyes * n_markers or not np.all(rows[:, 6] > 0.5):
            continue
        grid = np.full((n_eyes, n_markers, views.shape[1]), np.nan)
        grid[rows[:, 1].astype(int), rows[:, 2].astype(int)] = rows
        if np.all(np.isfinite(grid)):
            out.append(grid)
    return np.array(out).reshape(-1, n_eyes, n_markers, views.shape[1])
