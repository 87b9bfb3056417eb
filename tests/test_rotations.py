from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import logm
from scipy.spatial.transform import Rotation

from common.rotations import (
    angle_axis_from_matrix,
    left_jacobian,
    left_jacobian_inv,
    matrix_from_angle_axis,
    right_jacobian_inv,
    rotation_angle,
    skew,
    so3_exp,
    so3_log,
)


def test_skew_is_cross_product(rng: np.random.Generator) -> None:
    v, w = rng.normal(size=(2, 3))
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w), atol=1e-15)


def test_exp_matches_scipy_and_log_inverts(rng: np.random.Generator) -> None:
    phi = rng.normal(size=(200, 3))
    phi *= (rng.random(200) * 3.1 / np.linalg.norm(phi, axis=1))[:, None]
    R = so3_exp(phi)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_log(R), phi, atol=1e-9)


def test_angle_axis_formula_3_25_and_symmetry_3_26(rng: np.random.Generator) -> None:
    rho = rng.normal(size=3)
    rho /= np.linalg.norm(rho)
    R = matrix_from_angle_axis(1.2, rho)
    np.testing.assert_allclose(R, so3_exp(1.2 * rho), atol=1e-14)
    np.testing.assert_allclose(matrix_from_angle_axis(-1.2, -rho), R, atol=1e-14)
    beta, axis = angle_axis_from_matrix(R)
    assert beta == pytest.approx(1.2)
    np.testing.assert_allclose(axis, rho, atol=1e-12)


def test_angle_axis_beta_zero_gives_unit_axis() -> None:
    beta, rho = angle_axis_from_matrix(np.eye(3))
    assert beta == 0.0
    assert np.linalg.norm(rho) == pytest.approx(1.0)


@pytest.mark.parametrize("rho", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.48, -0.6, 0.64]])
def test_angle_axis_beta_pi_case_3_30(rho: list[float]) -> None:
    r = np.asarray(rho) / np.linalg.norm(rho)
    R = 2 * np.outer(r, r) - np.eye(3)  # (3.30)
    beta, axis = angle_axis_from_matrix(R)
    assert beta == pytest.approx(np.pi)
    # At exactly pi the axis sign is arbitrary (R(pi, r) == R(pi, -r)); the matrix must round-trip.
    np.testing.assert_allclose(matrix_from_angle_axis(beta, axis), R, atol=1e-12)


def test_angle_axis_just_below_pi_keeps_the_sign() -> None:
    r = np.array([0.48, -0.6, 0.64])
    for beta in (np.pi - 1e-4, np.pi - 1e-7):
        b, axis = angle_axis_from_matrix(matrix_from_angle_axis(beta, r))
        assert b == pytest.approx(beta, abs=1e-7)
        np.testing.assert_allclose(axis, r, atol=1e-6)


def test_log_near_zero_is_accurate() -> None:
    phi = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(so3_log(so3_exp(phi)), phi, rtol=1e-6, atol=1e-18)


def test_left_jacobian_first_order_and_inverse(rng: np.random.Generator) -> None:
    phi = np.array([0.4, -1.1, 0.7])
    d = 1e-6 * rng.normal(size=3)
    lhs = so3_exp(phi + d)
    rhs = so3_exp(left_jacobian(phi) @ d) @ so3_exp(phi)
    np.testing.assert_allclose(lhs, rhs, atol=1e-11)
    np.testing.assert_allclose(left_jacobian(phi) @ left_jacobian_inv(phi), np.eye(3), atol=1e-12)
    # log(exp(phi) exp(d)) ~= phi + J_r^-1(phi) d
    np.testing.assert_allclose(so3_log(so3_exp(phi) @ so3_exp(d)), phi + right_jacobian_inv(phi) @ d, atol=1e-11)


def test_rotation_angle_is_the_principal_logm_metric_4_6(rng: np.random.Generator) -> None:
    Ra, Rb = Rotation.random(2, random_state=3).as_matrix()
    expected = np.sqrt(np.linalg.norm(logm(Ra.T @ Rb), "fro") ** 2 / 2)
    assert rotation_angle(Ra, Rb) == pytest.approx(expected, rel=1e-9)


def test_rpy_round_trip() -> None:
    from common.rotations import matrix_from_rpy, rpy_from_matrix

    rng = np.random.default_rng(0)
    for _ in range(50):
        rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        assert np.abs(matrix_from_rpy(rpy_from_matrix(matrix_from_rpy(rpy))) - matrix_from_rpy(rpy)).max() < 1e-12
    # URDF's fixed-axis convention: Rz(yaw) Ry(pitch) Rx(roll)
    rpy = np.array([0.3, -0.4, 1.1])
    expected = so3_exp(np.array([0, 0, rpy[2]])) @ so3_exp(np.array([0, rpy[1], 0])) @ so3_exp(np.array([rpy[0], 0, 0]))
    assert np.abs(matrix_from_rpy(rpy) - expected).max() < 1e-12
