"""The online estimator: the smoother equals the batch MAP, notices changes, resumes exactly; the verdicts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bodyschema.calibration import RunConfig, calibrate
from common import dh, robots, run_start
from common.changes import Change
from common.noise import GeometricNoise
from common.observation import Observation, Sample, Status
from common.priors import initial_covariance
from common.truth import draw_truth
from components.estimator.core import EKF, EKFConfig
from components.estimator.drift import RampEKF
from components.estimator.online import OnlineEstimator
from components.estimator.refine import map_cost, refine
from components.planner.core import PlannerConfig
from components.simulator.core import GeometricSimulator

A7 = dh.PARAMS_PER_LINK * 6 + dh.A  # the tool change moves the hand frame along x: the last link's a


def _stream(seed: int, n: int, change: Change | None = None) -> tuple[run_start.RunStart, list[Sample]]:
    """A geometric run's start and ``n`` samples at random joints (with the arm changed as ``change`` says)."""
    start = run_start.draw_start("thesis", seed, 0)
    sim = GeometricSimulator(draw_truth("thesis", seed, 0).arm, GeometricNoise(), change=change)
    rng = np.random.default_rng([seed, 9])
    samples = []
    for k in range(1, n + 1):
        q = start.robot.random_joints(rng)
        samples.append(Sample(q, sim.observe(q, run_start.noise_rng(seed, 0, k), seq=k)))
    return start, samples


def _estimator(start: run_start.RunStart, **kw: object) -> OnlineEstimator:
    return OnlineEstimator(start.robot, start.x0, initial_covariance(start.widths), EKFConfig(**kw))  # type: ignore[arg-type]


def test_the_smoother_is_the_batch_map_of_its_samples() -> None:
    start, samples = _stream(31, 80)
    est = _estimator(start)
    for s in samples:
        est.step(s.q, s.obs)
    assert not est.changes
    used = est.accepted_samples()
    p0 = initial_covariance(start.widths)
    ekf = EKF(start.robot, est.x.copy(), p0, est.config)
    batch = refine(ekf, start.x0, p0, used, est.config.gate_threshold)
    online_cost = map_cost(ekf, est.x, start.x0, p0, used)
    # Within the last re-solve's few samples of the optimum (a re-solve every 5 samples after 50).
    assert online_cost <= batch.cost_refined * 1.02
    thesis = _estimator(start, estimator="ekf")
    for s in samples:
        thesis.step(s.q, s.obs)
    assert map_cost(ekf, thesis.x, start.x0, p0, used) > 1.1 * batch.cost_refined  # what the smoother fixes


def test_a_tool_change_is_detected_and_its_parameter_reopened() -> None:
    start, samples = _stream(32, 90, Change("tool", 60))
    est = _estimator(start)
    for s in samples:
        est.step(s.q, s.obs)
    assert len(est.changes) >= 1
    first = est.changes[0]
    assert 59 <= first.detected_at <= 59 + 5 and first.onset == 59  # sample 60 is index 59
    assert A7 in first.params and not first.drift
    truth_after = draw_truth("thesis", 32, 0).arm.x.copy()
    truth_after[A7] += 0.02
    assert abs(est.x[A7] - truth_after[A7]) < 0.003  # re-learnt: 20 mm moved, within 3 mm


def test_no_change_is_seen_on_a_stationary_arm_and_the_nis_is_consistent() -> None:
    start, samples = _stream(33, 200)
    est = _estimator(start)
    for s in samples:
        est.step(s.q, s.obs)
    assert est.changes == []
    nis = np.array(est.nis[19:])
    assert 5.0 < nis.mean() < 7.0  # chi-square(6) has mean 6


def test_the_thesis_ekf_is_still_the_reference_by_name() -> None:
    config = RunConfig(samples=30, seed=34, ekf=EKFConfig(estimator="ekf"))
    run = calibrate(config, PlannerConfig(method="random"), 0)
    assert run.estimator is not None and np.allclose(run.estimator.process_noise, 1e-7)
    smoother = calibrate(RunConfig(samples=30, seed=34), PlannerConfig(method="random"), 0)
    assert smoother.estimator is not None and not np.any(smoother.estimator.process_noise)


def _resumed_matches(est: OnlineEstimator, start: run_start.RunStart, samples: list[Sample], at: int) -> None:
    """Checkpoint at sample ``at`` (through JSON, as the shell's state file), resume, compare every step."""
    state = json.loads(json.dumps(est.state_dict()))
    again = _estimator(start, **{})
    again.config = est.config
    again.load_state_dict(state, list(est.samples))
    for s in samples[at:]:
        a, b = est.step(s.q, s.obs), again.step(s.q, s.obs)
        assert (a.accepted, a.status, a.event) == (b.accepted, b.status, b.event)
        assert np.array_equal(est.x, again.x) and np.array_equal(est.P, again.P)
    assert [c.to_json() for c in est.changes] == [c.to_json() for c in again.changes]


def test_a_resumed_estimator_carries_on_bit_identically_through_a_change() -> None:
    start, samples = _stream(35, 75, Change("tool", 40))
    est = _estimator(start)
    for s in samples[:41]:  # mid-excursion: the detector's statistic is not zero
        est.step(s.q, s.obs)
    _resumed_matches(est, start, samples, 41)
    assert est.changes  # the change was found after the resume


def test_a_resumed_estimator_carries_on_bit_identically_while_following_a_drift() -> None:
    start, samples = _stream(36, 160, Change("drift", 30, magnitude=0.05))
    est = _estimator(start)
    k = 0
    while est.bank is None and k < 140:
        est.step(samples[k].q, samples[k].obs)
        k += 1
    assert est.bank is not None and est.changes[-1].drift  # the drift was noticed
    _resumed_matches(est, start, samples[: k + 15], k)


def test_the_gated_streak_ignores_misses_and_batch_refusals(model: robots.RobotModel) -> None:
    start = run_start.draw_start("thesis", 37, 0)
    est = _estimator(start, estimator="ekf")
    miss = Sample(np.zeros(7), Observation(np.zeros(3), np.eye(3), np.eye(6)))
    est.statuses = [Status.GATED, Status.MISS, Status.GATED, Status.REFUSED, Status.GATED, Status.MISS]
    assert est._gated_streak() == 1  # the batch's refusal ends it, the misses neither count nor end it
    est.statuses = [Status.ACCEPTED, Status.GATED, Status.MISS, Status.GATED]
    assert est._gated_streak() == 2
    est.statuses, est.samples, est.accepted, est.reasons, est.nis, est.loglik = [], [], [], [], [], []
    est.ambiguous = []
    result = est.miss(miss, "miss: no marker")
    assert result.status is Status.MISS and est.n_rejected == 1 and est.samples == [miss]


@pytest.mark.parametrize("bad", [{"window": 3}, {"estimator": "kalman"}, {"detect_cap": 1.0}])
def test_bad_estimator_settings_are_one_line_errors(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError) as err:
        EKFConfig(**bad)  # type: ignore[arg-type]
    assert "\n" not in str(err.value)


def test_invalid_observations_neither_crash_the_smoother_nor_look_like_a_change() -> None:
    start, samples = _stream(38, 60)
    est = _estimator(start)
    for k, s in enumerate(samples):
        if 30 <= k < 34:  # four malformed observations in a row (a singular covariance)
            result = est.step(s.q, Observation(s.obs.position, s.obs.rotation, np.zeros((6, 6))))
            assert result.status is Status.INVALID
        else:
            est.step(s.q, s.obs)
    assert est.changes == [] and est.bank is None
    assert sum(st is Status.INVALID for st in est.statuses) == 4


def test_the_refinement_after_a_change_stands_on_the_changed_arm() -> None:
    # The end-of-run batch (the estimator's refined model, what export writes) must not mix both arms.
    from common import metrics
    from common.changes import changed_model

    change = Change("tool", 40)
    start, samples = _stream(39, 80, change)
    est = _estimator(start)
    for s in samples:
        est.step(s.q, s.obs)
    assert est.changes
    truth = draw_truth("thesis", 39, 0)
    arm = changed_model(truth.arm, change, 80)
    refined, _ = metrics.pose_errors(arm, arm.x, est.refine().x_refined, truth.q_test)
    p0 = initial_covariance(start.widths)
    mixed = refine(EKF(start.robot, est.x.copy(), p0, est.config), start.x0, p0, est.accepted_samples())
    mixed_err, _ = metrics.pose_errors(arm, arm.x, mixed.x_refined, truth.q_test)
    assert refined < 3.0 < mixed_err


def test_the_ramp_filter_is_the_joint_kalman_update_of_parameters_and_rates() -> None:
    # One linearisation (iterations=1): the marginal update plus the rates' conditional must equal the
    # Kalman update of the joint (parameters, rates) state, which is what the ramp model claims to be.
    # (The filter's covariance update is linearised at the updated estimate, so the reference's is too.)
    start, samples = _stream(38, 3)
    p0 = initial_covariance(start.widths)
    cfg = EKFConfig(iterations=1, gate_probability=None)
    ramp = RampEKF(start.robot, start.x0, p0, p0, 1e-8, cfg, compiled=False)
    n = start.x0.size
    for s in samples:
        ramp.predict()
        z, zc, v = np.concatenate([ramp.x, ramp.v]), ramp.Z.copy(), ramp.v.copy()
        r, h, cov = ramp.residual_and_jacobian(ramp.x, s.q, s.obs)
        hz = np.hstack([h, np.zeros((6, v.size))])
        gain = zc @ hz.T @ np.linalg.inv(hz @ zc @ hz.T + cov)
        z_new = z + gain @ r
        _, h_post, _ = ramp.residual_and_jacobian(z_new[:n], s.q, s.obs)
        hz = np.hstack([h_post, np.zeros((6, v.size))])
        gain = zc @ hz.T @ np.linalg.inv(hz @ zc @ hz.T + cov)
        ikh = np.eye(z.size) - gain @ hz
        zc_new = ikh @ zc @ ikh.T + gain @ cov @ gain.T
        assert ramp.update(s.q, s.obs).accepted
        np.testing.assert_allclose(ramp.x, z_new[:n], atol=1e-10)
        np.testing.assert_allclose(ramp.v, z_new[n:], atol=1e-12)
        np.testing.assert_allclose(ramp.Z, zc_new, atol=1e-12, rtol=1e-6)


def test_the_ramp_filter_learns_a_drift_rate() -> None:
    # Every offset drifts at 0.05 deg/sample from the start; the ramp learns the rate, a still filter cannot.
    start, samples = _stream(39, 160, Change("drift", 1, magnitude=0.05))
    p0 = initial_covariance(start.widths)
    ramp = RampEKF(start.robot, start.x0, p0, p0, 0.0, EKFConfig(), compiled=True)
    for s in samples:
        ramp.step(s.q, s.obs)
    rate = np.radians(0.05)
    assert np.median(np.abs(ramp.v - rate)) < 0.2 * rate


def test_the_smoother_takes_table_4_3_at_its_predicted_angle_and_the_thesis_ekf_as_given() -> None:
    from components.estimator.core import at_predicted_angle

    start, samples = _stream(35, 3)
    s = samples[0]
    assert s.obs.noise_sigmas == GeometricNoise().sigmas  # the geometric sensor declares its model
    p0 = initial_covariance(start.widths)
    resolved = at_predicted_angle(start.robot, start.x0, p0, s.q, s.obs)
    assert resolved.noise_sigmas is None and not np.allclose(resolved.covariance, s.obs.covariance)
    np.testing.assert_array_equal(resolved.covariance[:3, :3], s.obs.covariance[:3, :3])
    plain = Observation(s.obs.position, s.obs.rotation, s.obs.covariance)
    assert at_predicted_angle(start.robot, start.x0, p0, s.q, plain) is plain
    smoother, thesis = _estimator(start), _estimator(start, estimator="ekf")
    smoother.step(s.q, s.obs)
    thesis.step(s.q, s.obs)
    # The sample as recorded (and journalled) holds the covariance the update used.
    np.testing.assert_array_equal(smoother.samples[0].obs.covariance, resolved.covariance)
    np.testing.assert_array_equal(thesis.samples[0].obs.covariance, s.obs.covariance)


def test_an_overconfident_estimate_is_no_change_and_a_real_change_still_is() -> None:
    from components.estimator import detector

    # Six observations of a two-link chain whose estimate is 5 sigmas (of its own P) off in every direction:
    # "no change, P understated" explains them; a change of one parameter (far beyond P) is a change.
    rng = np.random.default_rng(11)
    groups, p0, p_ref = detector.parameter_groups(2), np.eye(8) * 1e-2, np.eye(8) * 1e-6
    jacobians = [rng.normal(size=(6, 8)) for _ in range(6)]
    meas = np.eye(6) * 1e-6
    off = rng.normal(size=8) * 5e-3  # 5 sigmas of P in each parameter
    noise = [rng.normal(size=6) * 1e-3 for _ in jacobians]
    overconfident = [(h @ off + e, h, meas) for h, e in zip(jacobians, noise, strict=True)]
    assert detector.best_group(overconfident, p_ref, groups, p0) is None
    step = np.zeros(8)
    step[dh.OFFSET] = 0.05  # the first joint's offset, 50 sigmas of P
    changed = [(h @ step + e, h, meas) for h, e in zip(jacobians, noise, strict=True)]
    found = detector.best_group(changed, p_ref, groups, p0)
    assert found is not None and dh.OFFSET in found[3]
