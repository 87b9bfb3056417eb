from __future__ import annotations

import numpy as np
import pytest

from common import metrics, robots
from common.noise import GeometricNoise
from common.rotations import so3_log


def test_sampled_noise_has_table_4_3_statistics_and_the_predicted_covariance(
    model: robots.RobotModel, rng: np.random.Generator
) -> None:
    noise = GeometricNoise()
    pose = model.fk(model.random_joints(rng)[None], model.x)[0]
    samples = [noise.sample(pose, rng) for _ in range(20000)]
    dp = np.array([s[0] for s in samples]) - pose[:3, 3]
    np.testing.assert_allclose(dp.std(axis=0), 0.002, rtol=0.03)
    rot_err = np.array([so3_log(s[1] @ pose[:3, :3].T) for s in samples])
    emp = np.cov(rot_err.T)
    pred = noise.covariance(pose[:3, :3])[3:, 3:]
    # First-order prediction of the rotation-vector covariance: within 10 % in every direction.
    w = np.linalg.eigvalsh(np.linalg.solve(pred, emp))
    assert w.min() > 0.9 and w.max() < 1.1, w


def test_covariance_is_positive_definite_everywhere(model: robots.RobotModel, rng: np.random.Generator) -> None:
    poses = model.fk(model.random_joints(rng, 100), model.x)
    cov = GeometricNoise().pose_covariance(poses)
    assert cov.shape == (100, 6, 6)
    assert np.linalg.eigvalsh(cov).min() > 0
    assert np.linalg.eigvalsh(GeometricNoise().covariance(np.eye(3))).min() > 0


def test_pose_errors_zero_for_truth_and_exact_for_a_translation(
    model: robots.RobotModel, rng: np.random.Generator
) -> None:
    q = model.random_joints(rng, 50)
    assert metrics.pose_errors(model, model.x, model.x, q) == (0.0, 0.0)
    x = model.x.copy()
    x[4 * 6 + 1] += 0.003  # d6 +3 mm: a pure translation of the hand along z of frame 6
    pos, ori = metrics.pose_errors(model, model.x, x, q)
    assert pos == pytest.approx(3.0, rel=1e-9)
    assert ori == pytest.approx(0.0, abs=1e-9)
    x = model.x.copy()
    x[4 * 6 + 3] += np.radians(2.0)  # offset6 +2 deg: the hand turns 2 deg
    _, ori = metrics.pose_errors(model, model.x, x, q)
    assert ori == pytest.approx(2.0, rel=1e-6)


def test_movement_is_l1_in_degrees() -> None:
    traj = np.radians([[0, 0], [10, -5], [10, 5]])
    np.testing.assert_allclose(metrics.accumulated_movement_deg(traj), [0, 15, 25])
    assert metrics.joint_movement_deg(traj[0], traj[1]) == pytest.approx(15)


@pytest.mark.parametrize("beta_deg", [0.1, 30.0, 175.0])
def test_the_geometric_noise_covariance_is_consistent_at_every_rotation_angle(beta_deg: float) -> None:
    # The hand near the identity orientation included: there the axis noise still turns the rotation by
    # the measured angle's noise (variance sigma_angle^2 sigma_axis^2), which (beta sigma_axis)^2 left out.
    from common.rotations import so3_exp, so3_log

    noise, rng = GeometricNoise(), np.random.default_rng(21)
    pose = np.eye(4)
    pose[:3, :3] = so3_exp(np.radians(beta_deg) * np.array([0.6, 0.0, 0.8]))
    inv = np.linalg.inv(noise.pose_covariance(pose[None])[0])
    nis = []
    for _ in range(4000):
        p, rot = noise.sample(pose, rng)
        r = np.concatenate([p - pose[:3, 3], so3_log(rot @ pose[:3, :3].T)])
        nis.append(r @ inv @ r)
    assert 5.7 < np.mean(nis) < 6.3  # chi-square(6): mean 6, standard error of 4000 draws 0.055


@pytest.mark.parametrize("beta_deg", [1.0, 3.0, 10.0, 60.0])
def test_the_covariance_at_the_true_angle_about_the_measured_axis_is_consistent(beta_deg: float) -> None:
    # What the estimator uses (the angle it predicts, the axis it measures): consistent over poses near the
    # identity orientation too, where the sensor's covariance at the measured rotation is not.
    from common import kernels
    from common.rotations import so3_exp, so3_log

    noise, rng = GeometricNoise(), np.random.default_rng(22)
    nis_at_truth, nis_measured = [], []
    for _ in range(3000):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        pose = np.eye(4)
        pose[:3, :3] = so3_exp(np.radians(beta_deg) * axis)
        p, rot = noise.sample(pose, rng)
        r = np.concatenate([p - pose[:3, 3], so3_log(rot @ pose[:3, :3].T)])
        phi = kernels.rotation_vector(np.ascontiguousarray(rot))
        measured_axis = phi / np.linalg.norm(phi)
        cov = noise.covariance_at(np.radians(beta_deg), measured_axis if measured_axis @ axis >= 0 else -measured_axis)
        nis_at_truth.append(r @ np.linalg.solve(cov, r))
        nis_measured.append(r @ np.linalg.solve(noise.covariance(rot), r))
    assert 5.75 < np.mean(nis_at_truth) < 6.25, np.mean(nis_at_truth)  # chi-square(6): standard error 0.063
    if beta_deg <= 3.0:  # the sensor alone overstates the axis noise's share there
        assert np.mean(nis_measured) < 5.5
