"""The DH kinematics against Pinocchio on example-robot-data's iCub URDF."""

from __future__ import annotations

import numpy as np
import pytest

from common import dh, robots, urdf_dh


@pytest.fixture(scope="module")
def arm() -> urdf_dh.PinocchioArm:
    return urdf_dh.PinocchioArm()


def test_urdf_limits_match_the_model(arm: urdf_dh.PinocchioArm) -> None:
    m = robots.get_model("urdf")
    np.testing.assert_allclose(arm.lower, m.lower, atol=1e-5)
    np.testing.assert_allclose(arm.upper, m.upper, atol=1e-5)


def test_stored_urdf_model_agrees_with_pinocchio_at_1000_configurations(arm: urdf_dh.PinocchioArm) -> None:
    m = robots.get_model("urdf")
    q = m.random_joints(np.random.default_rng(7), 1000)
    pos, rot = urdf_dh.pose_errors(m.fk(q, m.x), arm.fk(q))
    assert pos.max() < 1e-6 and rot.max() < 1e-6, (pos.max(), rot.max())


def test_derivation_reproduces_the_stored_model(arm: urdf_dh.PinocchioArm) -> None:
    derived = urdf_dh.derive_dh(arm, n_check=1000, seed=3)
    assert derived.max_pos_err_m < 1e-9 and derived.max_rot_err_rad < 1e-9
    stored = robots.get_model("urdf")
    q = stored.random_joints(np.random.default_rng(1), 200)
    pos, _ = urdf_dh.pose_errors(dh.forward_kinematics(q, derived.x, derived.base), stored.fk(q, stored.x))
    assert pos.max() < 1e-9


def test_table_4_1_differs_from_the_urdf_by_the_forearm_length(arm: urdf_dh.PinocchioArm) -> None:
    diffs = {name: diff for name, _, _, diff in urdf_dh.compare_tables(robots.thesis_model().x, robots.urdf_model().x)}
    assert diffs["d4"] == pytest.approx(0.1, abs=1e-3)  # mm: -137.4 in Table 4.1, -137.3 in the URDF
    others = [abs(v) for k, v in diffs.items() if k != "d4"]
    assert max(others) < 1e-3  # the rest agree to a thousandth of a mm / degree
    q = robots.thesis_model().random_joints(np.random.default_rng(2), 300)
    pos, _ = urdf_dh.pose_errors(robots.thesis_model().fk(q, robots.thesis_model().x), arm.fk(q))
    assert 1e-5 < pos.max() < 1e-3  # the thesis model is off the URDF by a fraction of a millimetre
