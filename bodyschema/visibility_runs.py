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
fitted; the gates' tapers were measured on their own (common.noise.PredictedMarkerNoise).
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
    """One table per eye, fitted to its own whole views of :func:`record_run_views`' rows, and how well they
    predict the hand seen (some marker found by some eye) in the attempts whose views are all whole, combined
    as ``PredictedMarkerNoise`` combines them (a marker's chance the likelier eye's, markers independent).

    Tried and not kept (session 10): refining the two tables jointly on that hand-level outcome. It raised
    the held-out log-likelihood of the hand seen on the tables alone (seed 6000: -497.5 to -465.0; 7700:
    -197.3 to -189.9), but in the stereo protocol (25 worn arms, seed 6000) AL ended worse (0.08 against 0.06
    mm at 50 samples) with a visibility bin off by +0.17: the refined tables are what the max over the eyes
    needs, no longer each eye's chance, which the predicted stereo information also weighs.
    """
    from bodyschema.visibility import calibration

    n_eyes = len(EYE_TABLES)
    tables: list[DetectionModel] = []
    info: dict[str, Any] = {}
    for e, name in enumerate(EYE_TABLES):
        v = views[(views[:, 1] == e) & (views[:, 6] > 0.5)]
        model = DetectionModel.fit(v[:, 3], v[:, 4], v[:, 5], v[:, 2], v[:, 7])
        facing = v[:, 4] < 90.0
        p = model.probability(v[facing, 3], v[facing, 4], v[facing, 5], v[facing, 2])
        info[name] = {"whole views": len(v), "calibration": calibration(p.tolist(), (v[facing, 7] > 0.5).tolist())}
        tables.append(model)
    a = _attempts(views, n_eyes)  # (A, eyes, markers, columns)
    if len(a):
        chance = np.stack(
            [tables[e].probability(a[:, e, :, 3], a[:, e, :, 4], a[:, e, :, 5], a[:, e, :, 2]) for e in range(n_eyes)],
            axis=1,
        )
        hand = 1.0 - np.prod(1.0 - chance.max(axis=1), axis=1)
        info["attempts"] = len(a)
        info["calibration"] = calibration(hand.tolist(), (a[..., 7].max(axis=(1, 2)) > 0.5).tolist())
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
