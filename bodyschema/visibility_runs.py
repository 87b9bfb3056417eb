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
fitted; the gates' tapers were measured on their own (common.marker_prediction.PredictedMarkerNoise).

Each view also records the share of the marker the robot's forearm hides from that eye at the predicted
pose (common.body_occlusion, the nominal URDF's mesh), which the tables weigh (their ``hidden`` weights):
without it the forearm's occlusion of the palm was averaged into the tables' view-angle and direction
terms and Random's middle visibility bins were 0.1-0.15 off (session 14: refitted on the 30 Random runs
of seed 7710, lit frames; on 1500 held-out attempts, seeds 14000 and 14100, the log-likelihood of the hand
seen per attempt went from -0.467 to -0.275 and every bin came within 0.07).

The default tables' combined chance of the hand seen is mapped to what Random runs saw
(:func:`record_hand_chances`, ``visibility-map``, common.hand_map): each eye's table is calibrated on its
own views, their combination (markers independent) was not.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.camera import DEFAULT_RENDERER
from common.detection import EYE_TABLES, DetectionModel, view_direction
from common.marker_prediction import PredictedMarkerNoise

Array = NDArray[np.float64]
COLUMNS = ("attempt", "eye", "marker", "r", "phi", "psi", "whole", "found", "beyond", "hidden")


def record_run_views(runs: int, seed: int, samples: int = 50, renderer: str = DEFAULT_RENDERER) -> Array:
    """``(M, 10)`` rows of :data:`COLUMNS`, one per eye and marker of every attempt of ``runs`` Random stereo
    calibrations (graphical, worn arms, seed ``seed``, repetitions 0..runs-1)."""
    from bodyschema.calibration import RunConfig, calibrate
    from common.body_occlusion import hidden_fraction, icub_forearm
    from common.detection import stored_detection
    from common.gaze import FixatedEyes, HeadKinematics, rest_eyes
    from common.marker_prediction import PredictedMarkerNoise
    from common.markers import icub_hand_layout
    from common.noise import MarkerNoise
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
    forearm = icub_forearm()
    t_markers = np.array([t for _, t in markers])
    rows: list[tuple[float, ...]] = []

    def sink(k: int, q: Array, frame: Any, predicted: Array | None) -> None:
        if predicted is None:
            return
        attempt = len(rows) // (len(frame.views) * len(markers))
        moved = fixated(predicted[None, :3, 3])[0]
        # the share the forearm hides of each marker from each fixated eye, at the pose the planner predicted
        hidden = hidden_fraction(forearm, predicted[None], q[None], moved[None], t_markers, layout.length)[0]
        beyond = float(gates.beyond_gaze_range(predicted[None])[0])
        reach = float(gates.in_gaze_range(predicted[None])[0])
        for e, view in enumerate(frame.views):
            found = {m.marker_id for m in detector.detect(view.pixels, view.intrinsics) if m.reprojection_px <= 2.0}
            for index, (mid, t_hand_marker) in enumerate(markers):
                t_root_marker = predicted @ t_hand_marker
                r, phi, psi = (float(v) for v in view_direction(moved[e], t_root_marker))
                whole = reach >= 1.0 and r >= gates.fixated_near[1]
                share = float(hidden[e, index])
                rows.append((attempt, e, index, r, phi, psi, float(whole), float(mid in found), beyond, share))

    for rep in range(runs):
        calibrate(config, PlannerConfig("random"), rep, frame_sink=sink)
        print(f"  {rep + 1}/{runs} runs, {len(rows)} eye-marker views", flush=True)
    return np.array(rows, dtype=float).reshape(-1, len(COLUMNS))


NEAR = PredictedMarkerNoise.fixated_near  # the near gate's taper from the fixated eye (m): none, full
TAPER_START = PredictedMarkerNoise.beyond_range_deg  # the gaze range's taper the fit starts from (deg)
MIN_BEYOND = 20  # attempts past the gaze range below which the taper is not fitted (the start is kept)


def fit_eye_tables(
    views: Array, fit_taper: bool = False, rounds: int = 5, body: bool = False
) -> tuple[tuple[DetectionModel, ...], tuple[float, float], dict[str, Any]]:
    """One table per eye (``body``: with the body's occlusion, the ``hidden`` column) and the gaze range's
    taper, fitted to :func:`record_run_views`' rows; and how well
    they predict the hand seen (some marker found by some eye), combined as ``PredictedMarkerNoise`` combines
    them (a marker's chance the likelier eye's, times the near gate's and the gaze range's tapers, markers
    independent).

    Each eye's table is fitted to its views the gates leave whole (at most the taper's first angle past the
    gaze range, at least ``NEAR[1]`` from the fixated eye); the taper (the tables' chance up to ``full`` deg
    past the range, falling linearly to none at ``none``) by maximum likelihood of the hand seen over all
    attempts, the tables given; the two alternately until the taper stays put (``fit_taper``; else the taper
    measured on mono attempts, :data:`TAPER_START`, and the tables on the views it leaves whole).

    Measured, not kept as the default (session 11): fitted on the 30 Random runs of seed 7710 the taper is
    28 to 63 deg (was 40 to 60). The held-out log-likelihood of the hand seen barely moved (seed 6000: -535.7
    to -533.4; 7700: -218.6 to -218.7), Random's visibility bin 0.2-0.3 came within 0.03 (was -0.11) but
    0.4-0.5 stayed at -0.155, and AL ended significantly worse in the stereo protocol (25 worn arms, seed
    6000: 0.074 against 0.056 mm at 50 samples, paired p 0.015; 0.132 against 0.103 at 20, p 0.03) with
    its 0.9-1.0 bin at -0.11 (was -0.09).

    Tried and not kept (session 10): refining the two tables jointly on that hand-level outcome. It raised
    the held-out log-likelihood of the hand seen on the tables alone (seed 6000: -497.5 to -465.0; 7700:
    -197.3 to -189.9), but in the stereo protocol (25 worn arms, seed 6000) AL ended worse (0.08 against 0.06
    mm at 50 samples) with a visibility bin off by +0.17: the refined tables are what the max over the eyes
    needs, no longer each eye's chance, which the predicted stereo information also weighs.
    """
    taper = TAPER_START
    a = _attempts(views, len(EYE_TABLES))  # (A, eyes, markers, columns)
    tables = _fit_tables(views, taper[0], body)
    for _ in range(rounds if fit_taper else 0):
        fitted = fit_gaze_taper(a, tables, taper)
        if fitted == taper:
            break
        taper = fitted
        tables = _fit_tables(views, taper[0], body)
    info = _fit_report(views, a, tables, taper)
    return tables, taper, info


def _fit_tables(views: Array, full: float, body: bool = False) -> tuple[DetectionModel, ...]:
    """Each eye's table from its views at most ``full`` deg past the gaze range and not in the near taper."""
    tables = []
    for e in range(len(EYE_TABLES)):
        v = views[(views[:, 1] == e) & (views[:, 8] <= full) & (views[:, 3] >= NEAR[1])]
        tables.append(DetectionModel.fit(v[:, 3], v[:, 4], v[:, 5], v[:, 2], v[:, 7], hidden=v[:, 9] if body else None))
    return tuple(tables)


def marker_chances(attempts: Array, tables: tuple[DetectionModel, ...]) -> Array:
    """``(A, markers)``: each marker's chance in each of ``attempts`` ``(A, eyes, markers, columns)``, the
    likelier eye's table times the near gate's taper (before the gaze range's)."""
    a = attempts
    near = np.clip((a[..., 3] - NEAR[0]) / (NEAR[1] - NEAR[0]), 0.0, 1.0)
    per_eye = [
        t.probability(a[:, e, :, 3], a[:, e, :, 4], a[:, e, :, 5], a[:, e, :, 2], a[:, e, :, 9])
        for e, t in enumerate(tables)
    ]
    return np.asarray((near * np.stack(per_eye, axis=1)).max(axis=1))


def hand_chance(attempts: Array, tables: tuple[DetectionModel, ...], taper: tuple[float, float]) -> Array:
    """The chance that some marker is found by some eye in each of ``attempts`` ``(A, eyes, markers,
    columns)``, as ``PredictedMarkerNoise`` predicts it at the predicted pose (no sigma points)."""
    if not len(attempts):
        return np.zeros(0)
    return _with_taper(marker_chances(attempts, tables), attempts[:, 0, 0, 8], taper)


def _with_taper(markers: Array, beyond: Array, taper: tuple[float, float]) -> Array:
    full, none = taper
    reach = np.clip((none - beyond) / (none - full), 0.0, 1.0)
    return np.asarray(1.0 - np.prod(1.0 - reach[:, None] * markers, axis=1))


def fit_gaze_taper(
    attempts: Array, tables: tuple[DetectionModel, ...], start: tuple[float, float] = TAPER_START
) -> tuple[float, float]:
    """The gaze range's taper (``full``, ``none``: deg past the range) most likely to give the attempts' hand
    outcomes with ``tables``, on a 1-degree grid (full 0..80, none full+1..120); ``start`` when fewer than
    :data:`MIN_BEYOND` attempts lie past the range (too few to fit: the taper would chase noise)."""
    beyond = attempts[:, 0, 0, 8] if len(attempts) else np.zeros(0)
    past = attempts[beyond > 0.0]
    if len(past) < MIN_BEYOND:
        return start
    seen = past[..., 7].max(axis=(1, 2)) > 0.5
    markers, beyond = marker_chances(past, tables), past[:, 0, 0, 8]
    best, best_ll = start, -np.inf
    for full in range(0, 81):
        for none in range(full + 1, 121):
            p = np.clip(_with_taper(markers, beyond, (float(full), float(none))), 1e-9, 1.0 - 1e-9)
            ll = float(np.sum(np.where(seen, np.log(p), np.log1p(-p))))
            if ll > best_ll + 1e-9:
                best, best_ll = (float(full), float(none)), ll
    return best


def _fit_report(
    views: Array, attempts: Array, tables: tuple[DetectionModel, ...], taper: tuple[float, float]
) -> dict[str, Any]:
    """Each eye's table against its own whole views, and the hand seen against the prediction over every
    attempt (and over those past the gaze range)."""
    from bodyschema.visibility import calibration

    info: dict[str, Any] = {}
    for e, name in enumerate(EYE_TABLES):
        v = views[(views[:, 1] == e) & (views[:, 8] <= taper[0]) & (views[:, 3] >= NEAR[1]) & (views[:, 4] < 90.0)]
        p = tables[e].probability(v[:, 3], v[:, 4], v[:, 5], v[:, 2], v[:, 9])
        info[name] = {"whole views": len(v), "calibration": calibration(p.tolist(), (v[:, 7] > 0.5).tolist())}
    hand, seen = hand_chance(attempts, tables, taper), attempts[..., 7].max(axis=(1, 2)) > 0.5
    past = attempts[:, 0, 0, 8] > 0.0 if len(attempts) else np.zeros(0, dtype=bool)
    info["attempts"] = len(attempts)
    info["calibration"] = calibration(hand.tolist(), seen.tolist())
    info["past the gaze range"] = {
        "attempts": int(past.sum()),
        "predicted": float(hand[past].mean()) if past.any() else None,
        "seen": float(seen[past].mean()) if past.any() else None,
    }
    return info


def _attempts(views: Array, n_eyes: int) -> Array:
    """``(A, eyes, markers, columns)``: the attempts whose every eye-marker view is present."""
    n_markers = int(views[:, 2].max()) + 1 if len(views) else 0
    out = []
    for attempt in np.unique(views[:, 0]):
        rows = views[views[:, 0] == attempt]
        if len(rows) != n_eyes * n_markers:
            continue
        grid = np.full((n_eyes, n_markers, views.shape[1]), np.nan)
        grid[rows[:, 1].astype(int), rows[:, 2].astype(int)] = rows
        if np.all(np.isfinite(grid)):
            out.append(grid)
    return np.array(out).reshape(-1, n_eyes, n_markers, views.shape[1])


HAND_COLUMNS = ("seed", "run", "sample", "predicted", "seen")


def record_hand_chances(
    runs: int, seeds: tuple[int, ...], samples: int = 50, renderer: str = DEFAULT_RENDERER
) -> Array:
    """``(A, 5)`` rows of :data:`HAND_COLUMNS`, one per attempt of ``runs`` Random stereo calibrations per
    seed (graphical, worn arms, the default tables): the planner's chance of the hand seen before the hand
    map (common.hand_map; before the run's own Platt correction too, which moves little over Random's poses)
    and whether the hand was seen (no miss). Random's poses do not depend on the prediction, so the runs are
    those the planner makes with any map; ``visibility-map`` fits the map to them."""
    from bodyschema.calibration import RunConfig, calibrate
    from common.planner_noise import robot_marker_noise
    from components.planner.core import PlannerConfig

    noise = robot_marker_noise("urdf", "both", "detection", hand_map=False)
    rows: list[tuple[float, ...]] = []
    for seed in seeds:
        config = RunConfig(
            robot="urdf", setting="graphical", samples=samples, seed=seed, eyes="both", renderer=renderer
        )
        for rep in range(runs):
            chances: dict[int, float] = {}
            sink = partial(_record_chance, noise, chances)
            run = calibrate(config, PlannerConfig("random"), rep, frame_sink=sink)
            for k in sorted(chances):
                seen = run.rows[k]["misses"] == run.rows[k - 1]["misses"]
                rows.append((float(seed), float(rep), float(k), chances[k], float(seen)))
            print(f"  seed {seed}: {rep + 1}/{runs} runs, {len(rows)} attempts", flush=True)
    return np.array(rows, dtype=float).reshape(-1, len(HAND_COLUMNS))


def _record_chance(
    noise: Any, chances: dict[int, float], k: int, q: Array, frame: Any, predicted: Array | None
) -> None:
    """A frame sink: the noise model's chance of the hand seen at the pose the planner predicted for attempt
    ``k``."""
    if predicted is not None:
        chances[k] = float(noise.seen_probability(predicted[None])[0])
