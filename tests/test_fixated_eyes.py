"""Where the eyes will be when they fixate the hand (common.gaze.FixatedEyes), and the planner's near gate."""

from __future__ import annotations

import numpy as np
import pytest

from common import robots
from common.detection import stored_detection
from common.gaze import FixatedEyes, GazeController, planner_fixated_eyes, rest_eyes
from common.marker_prediction import PredictedMarkerNoise
from common.noise import MarkerNoise


@pytest.fixture(scope="module")
def gaze() -> GazeController:
    return GazeController()


def _hand_positions(n: int, seed: int) -> np.ndarray:
    arm = robots.get_model("urdf")
    rng = np.random.default_rng(seed)
    q = np.array([arm.random_joints(rng) for _ in range(n)])
    return np.asarray(arm.fk(q, arm.x)[:, :3, 3])


def test_the_vectorised_fixation_puts_the_eyes_where_the_simulators_gaze_does(gaze: GazeController) -> None:
    points = _hand_positions(120, 41)
    fixated = FixatedEyes("both", gaze.head)(points)
    ref = np.array([[g.t_root_cam[:3, 3] for g in gaze.fixate_both(p)] for p in points])
    necks = np.array([gaze.fixate_both(p)[0].neck[[0, 2]] for p in points])
    f = FixatedEyes("both", gaze.head)
    inside = np.all((necks > f.lower + 1e-6) & (necks < f.upper - 1e-6), axis=1)
    err = np.linalg.norm(fixated - ref, axis=2).max(axis=1)
    assert inside.sum() > 20  # the neck is often at a limit, the eye turning the rest of the way
    assert err[inside].max() < 1e-5  # the same bounded least-squares solution
    # With the neck at a limit (the hand beyond the gaze's reach) the solution converges slowly: near enough.
    assert np.percentile(err, 95) < 1e-3
    # The eyes do move: centimetres from their rest positions.
    rest = np.stack(rest_eyes("both", gaze.head), axis=0)  # type: ignore[arg-type]
    assert np.median(np.linalg.norm(fixated - rest[None], axis=2)) > 0.02


def test_one_eye_fixates_by_itself_and_the_planner_moves_only_both_eyes(gaze: GazeController) -> None:
    points = _hand_positions(30, 42)
    left = FixatedEyes("left", gaze.head)(points)
    assert left.shape == (30, 1, 3)
    ref = np.array([gaze.fixate(p, "left").t_root_cam[:3, 3] for p in points])
    assert np.percentile(np.linalg.norm(left[:, 0] - ref, axis=1), 90) < 1e-5
    assert planner_fixated_eyes("right") is None and planner_fixated_eyes("left") is None
    assert isinstance(planner_fixated_eyes("both", gaze.head), FixatedEyes)
    with pytest.raises(ValueError):
        FixatedEyes("three")


def test_the_near_gate_measures_from_where_the_eye_will_be() -> None:
    # A marker facing the eye 0.3 m away at rest; if fixating brings the eye to 0.1 m of it, the chance is the
    # near gate's taper of the table's: (0.1 - none) / (full - none) of it (fixated_near = (none, full)).
    eye = np.zeros(3)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = [[-0.3, 0.0, 0.0], [-0.3, 0.02, 0.0], [-0.3, 0.0, 0.02]]
    poses[:, :3, :3] = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).T  # normal towards +x: the eye
    markers = (np.eye(4),)
    det = stored_detection()
    at_rest = PredictedMarkerNoise(MarkerNoise(), eye, markers, detection=det)

    def closer(points: np.ndarray) -> np.ndarray:
        return np.asarray(points + np.array([0.1, 0.0, 0.0]))[:, None, :]

    moved = PredictedMarkerNoise(MarkerNoise(), eye, markers, detection=det, fixated=closer)
    p_rest, p_moved = at_rest.seen_probability(poses), moved.seen_probability(poses)
    none, full = moved.fixated_near
    taper = (0.1 - none) / (full - none)
    assert 0.1 < taper < 0.9
    assert np.all(p_rest > 0.3)
    np.testing.assert_allclose(p_moved, taper * p_rest, rtol=1e-9)
    # The covariance follows the same chances (less information where the marker is less likely found).
    assert np.all(np.trace(moved(poses), axis1=1, axis2=2) > np.trace(at_rest(poses), axis1=1, axis2=2))
