"""The robot's model of its own body hiding the markers (common.body_occlusion, issue 12)."""

from __future__ import annotations

import numpy as np
import pytest

from common.body_occlusion import Occluder, hidden_and_near, hidden_fraction, icub_forearm, marker_grid, voxelise
from common.detection import DetectionModel, stored_eye_detection
from common.marker_prediction import PredictedMarkerNoise
from common.noise import MarkerNoise


def _plate(x0: float, x1: float, z: float) -> np.ndarray:
    """A square plate x0..x1 by -0.1..0.1 at height z: two triangles."""
    a, b, c, d = [x0, -0.1, z], [x1, -0.1, z], [x1, 0.1, z], [x0, 0.1, z]
    return np.array([[a, b, c], [a, c, d]], dtype=float)


def test_a_plate_between_the_eye_and_the_marker_hides_what_it_covers() -> None:
    # The occluder's frame is the hand's (no joints between them); the eye 1 m above the marker at the origin.
    poses, q, eyes, marker = np.eye(4)[None], np.zeros((1, 1)), np.array([[[0.0, 0.0, 1.0]]]), np.eye(4)
    # 5 cm above the marker the grid's three columns (1 cm apart) pass at x = -9.5, 0, 9.5 mm.
    for x0, x1, expected in ((-0.2, 0.2, 1.0), (0.3, 0.5, 0.0), (-0.2, -0.0045, 1 / 3), (-0.2, 0.0045, 2 / 3)):
        occ = Occluder("plate", _plate(x0, x1, 0.05), ())
        for exact in (True, False):
            h = hidden_fraction(occ, poses, q, eyes, marker[None], 0.03, exact=exact)[..., 0]
            # through the grid the plate is 2-4 mm larger (two cells at most)
            assert h.shape == (1, 1) and h[0, 0] == pytest.approx(expected), (x0, x1, exact)
    # A plate behind the marker, or (its triangles) under the last millimetres before it, hides nothing.
    for z, exact in ((-0.5, False), (-0.5, True), (0.001, True)):
        plate = Occluder("plate", _plate(-0.2, 0.2, z), ())
        assert hidden_fraction(plate, poses, q, eyes, marker[None], 0.03, exact=exact)[0, 0, 0] == 0


def test_the_occluder_follows_the_joints_between_it_and_the_hand() -> None:
    # The plate hangs from a joint turning about x at the hand: turned by 180 deg it swings below the marker.
    steps = ((np.eye(4), np.array([1.0, 0.0, 0.0]), 0),)
    occ = Occluder("plate", _plate(-0.2, 0.2, 0.5), steps)
    poses, eyes = np.tile(np.eye(4), (2, 1, 1)), np.tile([[0.0, 0.0, 1.0]], (2, 1, 1))
    h = hidden_fraction(occ, poses, np.array([[0.0], [np.pi]]), eyes, np.eye(4)[None], 0.03)[..., 0]
    np.testing.assert_allclose(h[:, 0], [1.0, 0.0])


def test_a_quarter_turn_and_an_offset_move_the_occluder_as_the_chain_says() -> None:
    # The plate (in the link's frame) at z = 0.5 above the hand; the joint sits 0.2 m along x and turns the
    # hand by q about z: T_link_hand = Trans(0.2, 0, 0) Rz(q). At q = 90 deg the hand's origin is at
    # (0.2, 0, 0) of the link, its x along the link's y: a plate over x in [0.1, 0.3], y in [-0.1, 0.1] of the
    # link covers it, and one over x in [-0.1, 0.1] (over the hand were T inverted or the steps reversed) not.
    origin = np.eye(4)
    origin[0, 3] = 0.2
    steps = ((origin, np.array([0.0, 0.0, 1.0]), 0),)
    poses, eyes, q = np.eye(4)[None], np.array([[[0.0, 0.0, 1.0]]]), np.array([[np.pi / 2]])
    over = Occluder("plate", _plate(0.1, 0.3, 0.5), steps)
    beside = Occluder("plate", _plate(-0.1, 0.1, 0.5), steps)
    assert hidden_fraction(over, poses, q, eyes, np.eye(4)[None], 0.03, exact=True)[0, 0, 0] == 1.0
    assert hidden_fraction(beside, poses, q, eyes, np.eye(4)[None], 0.03, exact=True)[0, 0, 0] == 0.0
    np.testing.assert_allclose(over.link_from_hand(q)[0, :3, 3], [0.2, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(over.link_from_hand(q)[0, :3, 0], [0.0, 1.0, 0.0], atol=1e-12)


def test_the_forearm_is_posed_as_pinocchio_poses_the_urdf() -> None:
    from common.robots import RIGHT_ARM_JOINTS
    from common.urdf_dh import PinocchioArm

    forearm, rng = icub_forearm(), np.random.default_rng(3)
    q = rng.uniform(-0.8, 0.8, (20, len(RIGHT_ARM_JOINTS)))
    root_forearm, root_hand = PinocchioArm(frame="r_forearm").fk(q), PinocchioArm().fk(q)
    np.testing.assert_allclose(forearm.link_from_hand(q), np.linalg.inv(root_forearm) @ root_hand, atol=1e-9)
    # The posed mesh spans the forearm from the elbow to the wrist (0.137 m along its -y in the URDF).
    extent = forearm.triangles.reshape(-1, 3)
    assert -0.145 < extent[:, 1].min() < -0.13 and extent[:, 1].max() < 0.01


def test_the_grid_hides_at_least_what_the_forearms_triangles_hide() -> None:
    forearm = icub_forearm()
    assert forearm.triangles.shape[1:] == (3, 3) and len(forearm.triangles) > 1000
    assert [index for _, _, index in forearm.steps if index >= 0] == [5, 6]  # wrist pitch and yaw
    rng = np.random.default_rng(11)
    # Markers on a hand frame at the origin, eyes around it, the wrist anywhere in its range.
    n = 400
    q = np.zeros((n, 7))
    q[:, 5], q[:, 6] = rng.uniform(-1.1, 0.2, n), rng.uniform(-0.45, 0.45, n)
    eyes = rng.normal(size=(n, 1, 3))
    eyes *= 0.35 / np.linalg.norm(eyes, axis=2, keepdims=True)
    poses = np.tile(np.eye(4), (n, 1, 1))
    palm = np.eye(4)
    palm[:3, 3] = [-0.03, 0.0, 0.02]
    exact = hidden_fraction(forearm, poses, q, eyes, palm[None], 0.03, exact=True)
    grid = hidden_fraction(forearm, poses, q, eyes, palm[None], 0.03)
    assert np.all(grid >= exact - 1e-12)
    hidden, near = hidden_and_near(forearm, poses, q, eyes, palm[None], 0.03)  # the segments built once
    np.testing.assert_array_equal(hidden, grid)
    np.testing.assert_array_equal(near, hidden_fraction(forearm, poses, q, eyes, palm[None], 0.03, near=True))
    assert 0.05 < (exact > 0).mean() < 0.95  # the test does cover views the forearm cuts
    assert (grid > exact).mean() < 0.25  # and the grid's margin is small


def test_voxelise_fills_the_inside_of_a_closed_mesh() -> None:
    # A 4 cm cube of 12 triangles: the grid is solid at its centre, empty a cell beyond its margin.
    v = np.array([[x, y, z] for x in (0, 0.04) for y in (0, 0.04) for z in (0, 0.04)], dtype=float)
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
             (0, 6, 4), (1, 5, 7), (1, 7, 3)]  # fmt: skip
    vox = voxelise(v[np.array(faces)])
    centre = np.floor((np.array([0.02, 0.02, 0.02]) - vox.origin) / vox.pitch).astype(int)
    assert vox.solid[tuple(centre)]
    outside = np.floor((np.array([0.045, 0.02, 0.02]) - vox.origin) / vox.pitch).astype(int)
    assert not vox.solid[tuple(outside)]
    assert marker_grid(0.03).shape == (9, 3)


def _occluding_noise(hidden_weights: np.ndarray) -> PredictedMarkerNoise:
    from common.gaze import HeadKinematics, planner_fixated_eyes, rest_eyes
    from common.markers import icub_hand_layout

    head = HeadKinematics()
    eye, left = rest_eyes("both", head)
    right_t, left_t = stored_eye_detection()
    tables = tuple(DetectionModel(t.weights, t.views, hidden_weights) for t in (right_t, left_t))
    layout = icub_hand_layout()
    from common.detection import stored_detection

    return PredictedMarkerNoise(
        MarkerNoise(), eye, tuple(layout.markers.values()), detection=stored_detection(), left_eye=left,
        fixated=planner_fixated_eyes("both", head), eye_detection=tables, occluder=icub_forearm(),
        marker_length=layout.length,
    )  # fmt: skip


def test_the_prediction_takes_the_forearms_occlusion_with_the_joints() -> None:
    from common.robots import get_model

    model = get_model("urdf")
    rng = np.random.default_rng(5)
    q = model.random_joints(rng, 300)
    poses = model.fk(q, model.x)
    blind = _occluding_noise(np.array([-30.0, 0.0]))  # a hidden marker is never found
    assert blind.wants_joints
    with pytest.raises(ValueError, match="joints"):
        blind.seen_probability(poses)
    p_blind = blind.seen_probability(poses, joints=q)
    p_open = _occluding_noise(np.zeros(2)).seen_probability(poses, joints=q)
    assert np.all(p_blind <= p_open + 1e-12)
    assert (p_blind < p_open - 0.05).mean() > 0.05  # the forearm hides the palm in some of these poses
    # The covariance with the seen chance agrees with the chance alone.
    cov, seen = blind.covariance_and_seen(poses, joints=q)
    np.testing.assert_allclose(seen, p_blind, rtol=1e-12)
    assert cov.shape == (300, 6, 6)
