"""The detection table of a camera fixed beside a described arm (``visibility-fit --robot NAME``).

The iCub's table (:func:`bodyschema.visibility.fit_detection`) sees each marker from the resting eye in
frames that fixate the hand. A fixed camera does not turn: each marker is seen from the camera's position,
and whether the hand is in the picture at all is the field-of-view gate's business
(:meth:`common.camera.FixedCamera.sees`), so only views whose hand the gate lets through are fitted. The
rest is the same logistic model (:class:`common.detection.DetectionModel`) over the marker's distance, view
angle and direction around its normal: what the geometry gates cannot say (the panda's fingers and flange
hide its markers from some directions; the AL runs' poses the gates passed were seen 0.82 of the time).
The frames are of the nominal arm at random joints: the table is the robot's knowledge, fitted on the
robot's own model, and the runs' wear is for the runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.camera import DEFAULT_RENDERER
from common.detection import DetectionModel, view_direction

Array = NDArray[np.float64]
COLUMNS = ("r", "phi", "psi", "marker", "found")


def record_views(robot: str, frames: int, seed: int, renderer: str = DEFAULT_RENDERER) -> Array:
    """``(M, 5)`` rows of :data:`COLUMNS`: each marker of ``frames`` random configurations of the nominal arm
    whose hand the camera's field-of-view gate lets through, and whether the detector found it."""
    from common.description import described_model
    from common.marker_prediction import PredictedMarkerNoise
    from components.simulator.fixed_camera import FixedCameraSimulator
    from components.vision.core import MarkerDetector

    sim = FixedCameraSimulator(robot, shader=renderer)
    arm = described_model(robot)
    detector = MarkerDetector(sim.layout.length)
    margin = PredictedMarkerNoise.fov_margin_px
    rng = np.random.default_rng([seed, 93])
    rows: list[tuple[float, ...]] = []
    try:
        for i in range(frames):
            q = arm.random_joints(rng)
            predicted = arm.fk(q[None], arm.x)[0]
            if not sim.camera.sees(predicted[None, :3, 3], margin)[0]:
                continue
            frame = sim.capture(q)
            found = {m.marker_id for m in detector.detect(frame.pixels, frame.intrinsics) if m.reprojection_px <= 2.0}
            for index, (mid, t_hand_marker) in enumerate(sim.layout.markers.items()):
                r, phi, psi = (float(v) for v in view_direction(sim.camera.position, predicted @ t_hand_marker))
                rows.append((r, phi, psi, float(index), float(mid in found)))
            if (i + 1) % 200 == 0:
                print(f"  {i + 1}/{frames} configurations, {len(rows)} marker views", flush=True)
    finally:
        sim.close()
    return np.array(rows, dtype=float).reshape(-1, len(COLUMNS))


def fit_table(views: Array) -> tuple[DetectionModel, dict[str, Any]]:
    """The table fitted to ``views`` (facing views only carry information: the model says 0 beyond 90 deg),
    and its calibration on them."""
    from bodyschema.visibility import calibration

    facing = views[views[:, 1] < 90.0]
    if len(facing) < 50:
        raise ValueError(f"{len(facing)} views facing the camera: too few to fit a detection table (50 or more)")
    model = DetectionModel.fit(facing[:, 0], facing[:, 1], facing[:, 2], facing[:, 3], facing[:, 4])
    p = model.probability(facing[:, 0], facing[:, 1], facing[:, 2], facing[:, 3])
    cal = calibration(p.tolist(), (facing[:, 4] > 0.5).tolist())
    return model, {"views": len(views), "facing": len(facing), "calibration": cal}
