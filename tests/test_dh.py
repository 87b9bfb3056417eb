from __future__ import annotations

import numpy as np
import pytest

from common import dh, robots
from common.rotations import so3_log


def _dh_matrix(theta: float, a: float, d: float, alpha: float) -> np.ndarray:
    """(3.7) written out element by element."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])


def test_fk_is_the_product_of_3_7_matrices(model: robots.RobotModel, rng: np.random.Generator) -> None:
    q = model.random_joints(rng, 5)
    got = model.fk(q, model.x)
    table = model.x.reshape(-1, 4)
    for k in range(5):
        T = model.base.copy()
        for i, (a, d, alpha, off) in enumerate(table):
            T = T @ _dh_matrix(q[k, i] + off, a, d, alpha)
        np.testing.assert_allclose(got[k], T, atol=1e-14)


# iKin's iCub right arm (robotology/icub-main, iKinFwd.cpp, hardware v1: D7 = -0.1373, D9 = 0.016), links 3-9:
# a (m), d (m), alpha (rad), offset (deg), joint limits (deg): an independent source for Table 4.1.
IKIN_RIGHT_ARM = [
    (0.0, -0.10774, np.pi / 2, -90.0, -95.5, 5.0),
    (0.0, 0.0, -np.pi / 2, -90.0, 0.0, 160.8),
    (-0.015, -0.15228, -np.pi / 2, -105.0, -37.0, 100.0),
    (0.015, 0.0, np.pi / 2, 0.0, 5.5, 106.0),
    (0.0, -0.1373, np.pi / 2, -90.0, -50.0, 50.0),
    (0.0, 0.0, np.pi / 2, 90.0, -65.0, 10.0),
    (0.0625, 0.016, 0.0, 180.0, -25.0, 25.0),
]


def test_the_thesis_model_is_ikins_right_arm() -> None:
    model = robots.thesis_model()
    table = model.x.reshape(-1, 4)
    ikin = np.array(IKIN_RIGHT_ARM)
    np.testing.assert_allclose(table[:, [dh.A, dh.D]], ikin[:, :2], atol=1.5e-4)  # Table 4.1 rounds d4 to 0.1 mm
    np.testing.assert_allclose(table[:, dh.ALPHA], ikin[:, 2], atol=1e-12)
    np.testing.assert_allclose(np.degrees(table[:, dh.OFFSET]), ikin[:, 3], atol=1e-9)
    np.testing.assert_allclose(np.degrees(model.lower), ikin[:, 4], atol=1e-9)
    np.testing.assert_allclose(np.degrees(model.upper), ikin[:, 5], atol=1e-9)
    # The hand at q = 0 in iKin's chain (its own base, its own table) is where Table 4.1 puts it, to 0.2 mm.
    ikin_x = np.column_stack([ikin[:, 0], ikin[:, 1], ikin[:, 2], np.radians(ikin[:, 3])]).ravel()
    hand_ikin = dh.forward_kinematics(np.zeros((1, 7)), ikin_x, robots.ikin_base())[0]
    hand = model.fk(np.zeros((1, 7)), model.x)[0]
    assert np.linalg.norm(hand[:3, 3] - hand_ikin[:3, 3]) < 2e-4
    np.testing.assert_allclose(hand[:3, :3], hand_ikin[:3, :3], atol=1e-12)


def test_parameter_jacobian_matches_central_differences(model: robots.RobotModel, rng: np.random.Generator) -> None:
    q = model.random_joints(rng, 20)
    x = model.x + 0.01 * rng.normal(size=model.n_params)
    _T, J = dh.pose_jacobian(q, x, model.base)
    h = 1e-6
    fd = np.zeros_like(J)
    for j in range(model.n_params):
        e = np.zeros(model.n_params)
        e[j] = h
        Tp, Tm = dh.forward_kinematics(q, x + e, model.base), dh.forward_kinematics(q, x - e, model.base)
        fd[:, :3, j] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        # Angular velocity in the root frame: log(R(x+h) R(x-h)^T) / 2h
        fd[:, 3:, j] = so3_log(Tp[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2)) / (2 * h)
    scale = np.abs(J).max()
    err = np.abs(fd - J).max() / scale
    assert err < 1e-6, err


def test_joint_jacobian_matches_differences_in_q(model: robots.RobotModel, rng: np.random.Generator) -> None:
    q = model.random_joints(rng, 3)
    Jq = dh.joint_jacobian(q, model.x, model.base)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        dp = (model.fk(q + dq, model.x)[:, :3, 3] - model.fk(q - dq, model.x)[:, :3, 3]) / (2 * h)
        np.testing.assert_allclose(dp, Jq[:, :3, i], atol=1e-8)


def test_state_table_round_trip_and_labels() -> None:
    x = robots.table_to_state(robots.TABLE_4_1)
    np.testing.assert_allclose(robots.state_to_table(x), robots.TABLE_4_1, atol=1e-12)
    labels = dh.param_labels(7)
    assert labels[:4] == ["a0", "d0", "alpha0", "offset0"] and len(labels) == 28
    assert dh.length_mask(7).sum() == 14


def test_joint_limits_are_the_icub_right_arm(model: robots.RobotModel) -> None:
    np.testing.assert_allclose(np.degrees(model.lower), [-95.5, 0, -37, 5.5, -50, -65, -25])
    np.testing.assert_allclose(np.degrees(model.upper), [5, 160.8, 100, 106, 50, 10, 25])
    u = model.normalise(model.upper)
    np.testing.assert_allclose(u, 1.0)
    np.testing.assert_allclose(model.denormalise(np.zeros(7)), model.lower)


def test_unknown_model_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown robot model"):
        robots.get_model("nao")


def test_hayati_links_are_their_product_and_their_jacobian_is_the_numeric_one() -> None:
    from common import kernels
    from common.rotations import so3_log

    rng = np.random.default_rng(21)
    n, kinds = 6, np.array([0, 1, 1, 0, 1, 0])
    x, q = rng.normal(size=4 * n) * 0.3, rng.normal(size=(5, n))

    def rot(axis: int, t: float) -> np.ndarray:
        m = np.eye(4)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        m[i, i], m[i, j], m[j, i], m[j, j] = np.cos(t), -np.sin(t), np.sin(t), np.cos(t)
        return m

    def shift(v: list[float]) -> np.ndarray:
        m = np.eye(4)
        m[:3, 3] = v
        return m

    links = dh.link_transforms(q, x, kinds)
    for i in range(n):
        a, d, alpha, off = x[4 * i : 4 * i + 4]
        tail = (
            shift([a, 0, 0]) @ rot(0, alpha) @ rot(1, d)
            if kinds[i]
            else shift([0, 0, d]) @ shift([a, 0, 0]) @ rot(0, alpha)
        )
        np.testing.assert_allclose(links[0, i], rot(2, q[0, i] + off) @ tail, atol=1e-12)
    base, tool = np.eye(4), np.eye(4)
    _, jac = dh.pose_jacobian(q, x, base, tool, kinds)
    eps, numeric = 1e-6, np.zeros_like(jac)
    for k in range(4 * n):
        e = np.zeros(4 * n)
        e[k] = eps
        tp, tm = dh.forward_kinematics(q, x + e, kinds=kinds), dh.forward_kinematics(q, x - e, kinds=kinds)
        numeric[:, :3, k] = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * eps)
        numeric[:, 3:, k] = [so3_log(a[:3, :3] @ b[:3, :3].T) / (2 * eps) for a, b in zip(tp, tm, strict=True)]
    np.testing.assert_allclose(jac, numeric, atol=1e-8)
    poses, compiled = kernels.pose_jacobian_batch(q, x, kinds.astype(np.int64), base, tool)
    np.testing.assert_allclose(compiled, jac, atol=1e-12)
    np.testing.assert_allclose(poses, dh.forward_kinematics(q, x, kinds=kinds), atol=1e-12)
    assert dh.param_labels(n, kinds)[5] == "beta1" and not dh.length_mask(n, kinds)[5]
    with pytest.raises(ValueError, match="link kinds"):
        dh.link_kinds(n, [0, 2, 0, 0, 0, 0])


def test_a_cameras_error_is_seen_through_and_its_jacobian_is_the_numeric_one() -> None:
    from common import kernels
    from common.rotations import so3_log

    model = robots.get_model("ur5")
    rng = np.random.default_rng(23)
    camera = np.array([0.004, -0.003, 0.002, 0.01, -0.02, 0.015])
    x, q = np.concatenate([model.x, camera]), model.random_joints(rng, 4)
    end, jac = dh.pose_jacobian(q, x, model.base, model.tool, model.kinds)
    e = dh.camera_transform(camera)
    np.testing.assert_allclose(end, e @ model.fk(q, model.x), atol=1e-12)  # the root as the camera shows it
    np.testing.assert_allclose(dh.camera_error(e), camera, atol=1e-12)
    eps, numeric = 1e-6, np.zeros_like(jac)
    for k in range(x.size):
        step = np.zeros(x.size)
        step[k] = eps
        tp, tm = model.fk(q, x + step), model.fk(q, x - step)
        numeric[:, :3, k] = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * eps)
        numeric[:, 3:, k] = [so3_log(a[:3, :3] @ b[:3, :3].T) / (2 * eps) for a, b in zip(tp, tm, strict=True)]
    np.testing.assert_allclose(jac, numeric, atol=1e-8)
    poses, compiled = kernels.pose_jacobian_batch(q, x, model.kinds, model.base, model.tool)
    np.testing.assert_allclose(compiled, jac, atol=1e-12)
    np.testing.assert_allclose(poses, end, atol=1e-12)
    r, h = kernels.so3_residual(q[0], x, model.kinds, model.base, model.tool, end[0, :3, 3], end[0, :3, :3])
    assert h.shape == (6, x.size) and np.abs(r).max() < 1e-12
    labels = dh.param_labels(model.n_joints, model.kinds, camera=True)
    assert labels[-6:] == list(dh.CAMERA_NAMES) and dh.length_mask(model.n_joints, model.kinds, True)[-6:].tolist() == [
        True, True, True, False, False, False
    ]  # fmt: skip
    seen = dh.joint_jacobian(q, x, model.base, model.kinds)
    plain = dh.joint_jacobian(q, model.x, model.base, model.kinds)
    assert seen.shape == plain.shape == (4, 6, model.n_joints)  # the joints' columns only
    np.testing.assert_allclose(seen[:, :3], e[:3, :3] @ plain[:, :3], atol=1e-12)  # turned by the camera's error
    np.testing.assert_allclose(seen[:, 3:], e[:3, :3] @ plain[:, 3:], atol=1e-12)
    with pytest.raises(ValueError, match="does not fit 6 links"):
        dh.split_state(np.zeros(27), 6)


def test_a_cameras_prior_is_its_error_drawn_in_its_own_frame() -> None:
    from common.priors import camera_prior
    from common.rotations import so3_exp

    camera = robots.get_model("panda")  # any pose 2 m off will do: the panda's described camera
    from common.description import described_camera

    t = described_camera("panda").t_base_cam
    rng = np.random.default_rng(3)
    draws = []
    for _ in range(4000):
        d = np.eye(4)
        d[:3, 3], d[:3, :3] = rng.normal(size=3) * 0.005, so3_exp(rng.normal(size=3) * np.radians(1.0))
        draws.append(dh.camera_error(t @ np.linalg.inv(d) @ np.linalg.inv(t)))
    empirical, predicted = np.cov(np.array(draws).T), camera_prior(t)
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    np.testing.assert_allclose(empirical / scale, predicted / scale, atol=0.08)  # first order, 4000 draws
    assert np.sqrt(predicted[0, 0]) > 0.02 and camera.n_joints == 7  # a 1 deg turn 2 m away: centimetres
