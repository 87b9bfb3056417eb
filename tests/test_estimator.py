from __future__ import annotations

import numpy as np
import pytest

from bodyschema.calibration import RunConfig, run_calibration
from common import robots
from common.noise import GeometricNoise
from common.observation import Observation
from common.priors import initial_covariance
from components.estimator.core import EKF, EKFConfig
from components.planner.core import PlannerConfig
from components.simulator.core import GeometricSimulator


def _filter(model: robots.RobotModel, rng: np.random.Generator, **kw: object) -> EKF:
    """A filter for the update mathematics: the gate off unless a test asks for it."""
    kw.setdefault("gate_probability", None)
    widths = robots.initial_error_widths(7)
    x0 = model.x + (rng.random(28) - 0.5) * widths
    return EKF(model, x0, initial_covariance(widths), EKFConfig(**kw))  # type: ignore[arg-type]


def _trained(
    model: robots.RobotModel, rng: np.random.Generator, n: int, **kw: object
) -> tuple[EKF, GeometricSimulator]:
    """A filter after ``n`` random geometric samples, and the simulator that made them."""
    ekf = _filter(model, rng, **kw)
    sim = GeometricSimulator(model, GeometricNoise(), rng)
    for _ in range(n):
        q = model.random_joints(rng)
        ekf.step(q, sim.observe(q))
    return ekf, sim


def test_initial_covariance_variants() -> None:
    widths = robots.initial_error_widths(7)
    p_diag = initial_covariance(widths)
    assert p_diag[0, 0] == pytest.approx(0.023**2)
    assert p_diag[2, 2] == pytest.approx(np.radians(27) ** 2)
    p_thesis = initial_covariance(widths, "thesis")
    np.testing.assert_allclose(np.diag(p_thesis), np.sum((0.5 * widths) ** 2))
    with pytest.raises(ValueError):
        initial_covariance(widths, "bogus")  # type: ignore[arg-type]


@pytest.mark.parametrize("residual", ["so3", "angle_axis"])
def test_measurement_jacobian_matches_residual_differences(
    model: robots.RobotModel, rng: np.random.Generator, residual: str
) -> None:
    ekf = _filter(model, rng, residual=residual)
    sim = GeometricSimulator(model, GeometricNoise(), rng)
    q = model.random_joints(rng)
    obs = sim.observe(q)
    _r0, H, _ = ekf.residual_and_jacobian(ekf.x, q, obs)
    h = 1e-6
    for j in range(28):
        e = np.zeros(28)
        e[j] = h
        rp, _, _ = ekf.residual_and_jacobian(ekf.x + e, q, obs)
        rm, _, _ = ekf.residual_and_jacobian(ekf.x - e, q, obs)
        # residual = z - h(x): its derivative is -H
        np.testing.assert_allclose(-(rp - rm) / (2 * h), H[:, j], atol=2e-6)


def test_update_reduces_error_and_keeps_p_symmetric_positive_definite(
    model: robots.RobotModel, rng: np.random.Generator
) -> None:
    ekf = _filter(model, rng)
    sim = GeometricSimulator(model, GeometricNoise(), rng)
    err0 = np.abs(ekf.x - model.x).sum()
    for _ in range(30):
        q = model.random_joints(rng)
        res = ekf.step(q, sim.observe(q))
        assert res.accepted
        np.testing.assert_array_equal(ekf.P, ekf.P.T)
        assert np.linalg.eigvalsh(ekf.P).min() > 0
    assert np.abs(ekf.x - model.x).sum() < 0.3 * err0
    assert ekf.n_updates == 30


def test_random_with_iterated_ekf_reaches_5mm_5deg_after_50_samples() -> None:
    """Issue 2: from the Table 5.2 initial errors, Random + IEKF is below 5 mm and 5 deg after 50 samples."""
    config = RunConfig(samples=50, seed=0, n_test=300)
    finals = [run_calibration(config, PlannerConfig(method="random"), rep)[-1] for rep in range(4)]
    pos = np.mean([r["pos_err_mm"] for r in finals])
    ori = np.mean([r["ori_err_deg"] for r in finals])
    assert pos < 5.0 and ori < 5.0, (pos, ori)
    first = run_calibration(config, PlannerConfig(method="random"), 0)[0]
    assert first["pos_err_mm"] > 50  # it did start far away


def test_single_step_ekf_is_worse_than_iterated_from_large_errors() -> None:
    # The thesis filters alone (the smoother re-solves the batch): no gate, hence no re-anchoring either.
    plain = RunConfig(samples=30, seed=1, ekf=EKFConfig(estimator="ekf", iterations=1, gate_probability=None))
    iterated = RunConfig(samples=30, seed=1, ekf=EKFConfig(estimator="ekf", iterations=5, gate_probability=None))
    p = np.median([run_calibration(plain, PlannerConfig(method="random"), r)[-1]["pos_err_mm"] for r in range(4)])
    i = np.median([run_calibration(iterated, PlannerConfig(method="random"), r)[-1]["pos_err_mm"] for r in range(4)])
    assert i < p


def test_non_finite_and_malformed_observations_are_refused(model: robots.RobotModel, rng: np.random.Generator) -> None:
    ekf = _filter(model, rng)
    x, P = ekf.x.copy(), ekf.P.copy()
    good = GeometricSimulator(model, GeometricNoise(), rng).observe(model.random_joints(rng))
    q = model.random_joints(rng)
    bad_cases = [
        (q, Observation(np.array([np.nan, 0, 0]), good.rotation, good.covariance), "non-finite"),
        (q, Observation(good.position, 2 * good.rotation, good.covariance), "not a rotation"),
        (q, Observation(good.position, good.rotation, -good.covariance), "positive definite"),
        (np.zeros(6), good, "shape"),
        (np.full(7, np.inf), good, "non-finite"),
    ]
    for qq, obs, reason in bad_cases:
        res = ekf.update(qq, obs)
        assert not res.accepted and reason in res.reason
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)
    assert ekf.n_rejected == len(bad_cases)


def test_gate_refuses_a_gross_outlier(model: robots.RobotModel, rng: np.random.Generator) -> None:
    ekf, sim = _trained(model, rng, 30, gate_probability=0.999)
    q = model.random_joints(rng)
    obs = sim.observe(q)
    outlier = Observation(obs.position + np.array([0.1, 0, 0]), obs.rotation, obs.covariance)
    res = ekf.update(q, outlier)
    assert not res.accepted and "gated" in res.reason
    assert res.nis > EKFConfig(gate_probability=0.999).gate_threshold  # type: ignore[operator]
    assert ekf.update(q, obs).accepted


def test_checkpoint_round_trip_is_bit_identical(model: robots.RobotModel, rng: np.random.Generator) -> None:
    ekf = _filter(model, rng)
    sim = GeometricSimulator(model, GeometricNoise(), np.random.default_rng(5))
    qs = model.random_joints(rng, 6)
    obs = [sim.observe(q) for q in qs]
    for q, o in zip(qs[:3], obs[:3], strict=True):
        ekf.step(q, o)
    clone = EKF(model, np.zeros(28), np.eye(28))
    clone.load_state_dict(ekf.state_dict())
    for q, o in zip(qs[3:], obs[3:], strict=True):
        ekf.step(q, o)
        clone.step(q, o)
    np.testing.assert_array_equal(ekf.x, clone.x)
    np.testing.assert_array_equal(ekf.P, clone.P)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="process_var"):
        EKFConfig(process_var=1e-3)
    with pytest.raises(ValueError, match="residual"):
        EKFConfig(residual="quat")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="iterations"):
        EKFConfig(iterations=0)


def test_compiled_residual_matches_numpy(model: robots.RobotModel, rng: np.random.Generator) -> None:
    fast = _filter(model, rng)
    slow = EKF(model, fast.x, fast.P, fast.config, compiled=False)
    sim = GeometricSimulator(model, GeometricNoise(), rng)
    for _ in range(20):
        q = model.random_joints(rng)
        obs = sim.observe(q)
        r1, h1, _ = fast.residual_and_jacobian(fast.x, q, obs)
        r2, h2, _ = slow.residual_and_jacobian(fast.x, q, obs)
        np.testing.assert_allclose(r1, r2, atol=1e-12)
        np.testing.assert_allclose(h1, h2, atol=1e-10)
    for _ in range(10):
        q = model.random_joints(rng)
        obs = sim.observe(q)
        assert fast.step(q, obs).accepted and slow.step(q, obs).accepted
        # the covariance too, at every step (the last Gauss-Newton step and its Jacobian included)
        np.testing.assert_allclose(fast.P, slow.P, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(fast.x, slow.x, atol=1e-9)


def test_robust_inflation_limits_an_outlier_and_both_paths_agree(model: robots.RobotModel) -> None:
    rng = np.random.default_rng(4)
    base, sim = _trained(model, rng, 25, inflate_probability=0.99)
    q = model.random_joints(rng)
    obs = sim.observe(q)
    outlier = Observation(obs.position + np.array([0.15, 0.0, 0.0]), obs.rotation, obs.covariance)
    plain = EKF(model, base.x, base.P, EKFConfig(gate_probability=None))
    robust = EKF(model, base.x, base.P, base.config)
    slow = EKF(model, base.x, base.P, base.config, compiled=False)
    for f in (plain, robust, slow):
        assert f.step(q, outlier).accepted
    moved_plain = np.abs(plain.x - base.x).max()
    moved_robust = np.abs(robust.x - base.x).max()
    assert moved_robust < 0.2 * moved_plain  # the inflated R keeps the outlier from dragging the state
    np.testing.assert_allclose(robust.x, slow.x, atol=1e-9)


def test_the_filter_keeps_the_alternative_it_predicts_better(model: robots.RobotModel) -> None:
    from common.rotations import so3_exp

    rng = np.random.default_rng(2)
    q = model.random_joints(rng)
    truth = model.fk(q[None], model.x)[0]
    x0 = model.x + rng.normal(0.0, 1e-4, model.n_params)  # an estimate close to the truth
    p0 = np.eye(model.n_params) * 1e-6
    cov = np.diag([4e-6] * 3 + [1e-4] * 3)
    flipped = so3_exp(np.array([0.0, 1.7, 0.0])) @ truth[:3, :3]  # the mirrored pose, 100 deg off
    obs = Observation(truth[:3, 3] + 0.05, flipped, cov, ((truth[:3, 3].copy(), truth[:3, :3].copy()),))
    ekf = EKF(model, x0, p0, EKFConfig())
    result = ekf.step(q, obs)
    assert result.accepted and result.alternative == 0
    plain = EKF(model, x0, p0, EKFConfig()).step(q, obs.choose(-1))
    assert not plain.accepted  # the primary alone is gated
