"""Calibration from a recorded dataset (`calibrate --dataset DIR`): the vision, the online estimator and the
batch MAP on images that were taken, not rendered here.

The robot's nominal model is the starting estimate, with a prior of its factory tolerances (2 mm / 1 deg
per DH parameter, ``--prior nominal``, the default) or the thesis's wide one around it (46 mm / 54 deg
widths, ``--prior wide``). Each sample's views go through the same detector and hand estimate as the
graphical setting's (OpenCV's ArUco, the joint PnP over every view's corners), then the online estimator in
file order; a sample whose images show no usable marker is a miss. The result is a run file that `report`
(with a held-out check in place of the truth) and `export` read like any other.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import block_diag

from bodyschema.dataset import Dataset
from common import dh, robots
from common.noise import MarkerNoise
from common.observation import Observation, Sample
from common.priors import camera_prior, initial_covariance, nominal_covariance
from common.runfile import RunRecord
from components.estimator.core import EKFConfig
from components.estimator.online import OnlineEstimator

Array = NDArray[np.float64]
PRIORS = ("nominal", "wide")


@dataclass(frozen=True)
class DatasetResult:
    record: RunRecord
    misses: int
    wall_s: float


def observe(ds: Dataset, views: list[Any], noise: MarkerNoise, detector: Any) -> Observation | str:
    """One sample's observation from its images (``detector``: a vision MarkerDetector), or why there is none."""
    from common.stereo import StereoNoise
    from components.vision.core import estimate_hand_views

    k = ds.camera.intrinsics
    found = [(detector.detect(ds.image(v), k), v.t_root_cam) for v in views]
    est = estimate_hand_views(found, k, ds.layout, noise, StereoNoise())
    return est if isinstance(est, str) else est.observation()


def fixed_camera_pose(ds: Dataset) -> Array | None:
    """The one pose of a camera fixed beside the arm (one view a sample, the same pose on every line), else
    None (the eyes of a head, or a camera that moved)."""
    poses = np.array([v.t_root_cam for v in ds.views])
    if len(poses) != len(ds.samples()) or not np.allclose(poses, poses[0], atol=1e-9):
        return None
    return np.asarray(poses[0], dtype=float)


def calibrate_dataset(
    ds: Dataset,
    ekf: EKFConfig | None = None,
    prior: str = "nominal",
    noise: MarkerNoise | None = None,
    camera: bool = True,
) -> DatasetResult:
    """The online estimate over the dataset's samples in order, recorded as a run file. ``camera``: where the
    images come from one camera fixed beside the arm, its pose error is estimated with the links (common.dh;
    the pose the dataset gives is where the robot believes it, within common.priors.camera_prior)."""
    ekf = ekf or EKFConfig()
    noise = noise or MarkerNoise()
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, not {prior!r}")
    t0 = time.perf_counter()
    model = robots.get_model(ds.robot)
    robot = model.describe(model.x)  # what the robot knows: its nominal model
    x0 = model.x.copy()
    widths = robots.initial_error_widths(model.n_joints, kinds=model.kinds)
    wide = initial_covariance(np.where(widths > 0, widths, 1e-6))
    p0 = nominal_covariance(model.n_joints, kinds=model.kinds) if prior == "nominal" else wide
    fixed = fixed_camera_pose(ds) if camera else None
    if fixed is not None:
        x0 = np.concatenate([x0, np.zeros(dh.CAMERA_PARAMS)])
        robot = model.describe(x0)
        p0 = block_diag(p0, camera_prior(fixed))
    from components.vision.core import MarkerDetector

    est = OnlineEstimator(robot, x0, p0, ekf)
    detector = MarkerDetector(ds.layout.length)
    misses = 0
    samples = ds.samples()
    for _sample, _t, q, views in samples:
        obs = observe(ds, views, noise, detector)
        if isinstance(obs, str):
            misses += 1
            est.miss(Sample(q.copy(), Observation(np.zeros(3), np.eye(3), np.eye(6))), f"miss: {obs}")
        else:
            est.step(q, obs)
    wall = time.perf_counter() - t0
    settings = {
        "run_id": f"dataset-{ds.root.name}",
        "robot": ds.robot,
        "setting": "dataset",
        "dataset": str(ds.root),
        "method": "recorded",
        "samples": len(samples),
        "seed": 0,
        "rep": 0,
        "prior": prior,
        "residual": ekf.residual,
        "gate_probability": ekf.gate_probability,
        "estimator": ekf.estimator,
        "camera_estimate": fixed is not None,
        "camera_pose": None if fixed is None else fixed.tolist(),  # what the camera error is relative to
    }
    record = RunRecord(
        settings,
        x0,
        p0,
        samples[0][2].copy(),
        list(est.samples),
        list(est.accepted),
        list(est.reasons),
        est.x.copy(),
        est.P.copy(),
        [],
        wall,
        statuses=list(est.statuses),
        changes=[c.to_json() for c in est.changes],
    )
    return DatasetResult(record, misses, wall)
