from __future__ import annotations

import numpy as np
import pytest

from common import robots
from common.noise import GeometricNoise
from common.priors import initial_covariance
from components.estimator.core import EKF, EKFConfig
from components.planner import direct
from components.planner.core import ACost, PlannerConfig, criterion_weights, plan, search_box
from components.simulator.core import GeometricSimulator


@pytest.fixture
def trained(model: robots.RobotModel) -> tuple[EKF, np.ndarray]:
    rng = np.random.default_rng(3)
    widths = robots.initial_error_widths(7)
    p0 = initial_covariance(widths)
    ekf = EKF(model, model.x + (rng.random(28) - 0.5) * widths, p0, EKFConfig())
    sim = GeometricSimulator(model, GeometricNoise(), rng)
    for _ in range(4):
        q = model.random_joints(rng)
        ekf.step(q, sim.observe(q))
    return ekf, p0


def _cost(model: robots.RobotModel, ekf: EKF, p0: np.ndarray, criterion: str = "scaled", **kw: float) -> ACost:
    w = criterion_weights(model, p0, criterion)  # type: ignore[arg-type]
    return ACost(model, ekf.x, ekf.P + ekf.Q, w, GeometricNoise().pose_covariance, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("criterion", ["scaled", "trace"])
def test_cost_equals_the_trace_after_an_explicit_ekf_update(
    model: robots.RobotModel, trained: tuple[EKF, np.ndarray], criterion: str
) -> None:
    ekf, p0 = trained
    w = criterion_weights(model, p0, criterion)  # type: ignore[arg-type]
    cost = _cost(model, ekf, p0, criterion)
    q = model.random_joints(np.random.default_rng(9), 5)
    got = cost(q)
    for k in range(5):
        pose = model.fk(q[k][None], ekf.x)[0]
        from common.dh import pose_jacobian

        _, H = pose_jacobian(q[k][None], ekf.x, model.base)
        H = H[0]
        R = GeometricNoise().covariance(pose[:3, :3])
        P = ekf.P + ekf.Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        P_post = (np.eye(28) - K @ H) @ P @ (np.eye(28) - K @ H).T + K @ R @ K.T
        assert got[k] == pytest.approx(np.sum(w * np.diag(P_post)), rel=1e-8)


def test_weights_raw_trace_is_mm_and_rad(model: robots.RobotModel) -> None:
    p0 = initial_covariance(robots.initial_error_widths(7))
    w = criterion_weights(model, p0, "trace")
    assert w[0] == 1e6 and w[2] == 1.0
    ws = criterion_weights(model, p0, "scaled")
    assert np.sum(ws * np.diag(p0)) == pytest.approx(28.0)


def test_penalty_and_success_terms_of_3_33(model: robots.RobotModel, trained: tuple[EKF, np.ndarray]) -> None:
    ekf, p0 = trained
    q = model.random_joints(np.random.default_rng(2), 8)
    base = _cost(model, ekf, p0)(q)
    pen = _cost(model, ekf, p0, penalty_a=2.0, penalty_b=5.0)(q)
    px = model.fk(q, ekf.x)[:, 0, 3]
    np.testing.assert_allclose(pen - base, 2.0 * np.arctan(5.0 * px), rtol=1e-10)
    half = ACost(
        model,
        ekf.x,
        ekf.P + ekf.Q,
        criterion_weights(model, p0, "scaled"),
        GeometricNoise().pose_covariance,
        success=lambda qq: np.full(len(qq), 0.5),
    )(q)
    np.testing.assert_allclose(half, 2 * base, rtol=1e-12)


def test_direct_finds_the_minimum_of_a_quadratic() -> None:
    c = np.array([0.21, 0.8, 0.5, 0.33, 0.67, 0.1, 0.9])
    res = direct.minimize(lambda u: np.sum((u - c) ** 2, axis=1), 7, max_evals=3000)
    assert res.f < 1e-3
    assert res.evaluations <= 3000


def test_direct_finds_the_global_of_a_multimodal_function() -> None:
    # Branin on [-5, 10] x [0, 15]: global minimum 0.397887 at three points.
    def branin(u: np.ndarray) -> np.ndarray:
        x, y = -5 + 15 * u[:, 0], 15 * u[:, 1]
        return (y - 5.1 / (4 * np.pi**2) * x**2 + 5 / np.pi * x - 6) ** 2 + 10 * (1 - 1 / (8 * np.pi)) * np.cos(x) + 10

    for measure in ("gablonsky", "jones"):
        res = direct.minimize(branin, 2, max_evals=500, measure=measure)
        assert res.f == pytest.approx(0.397887, abs=1e-3)


def test_batched_direct_matches_nlopt_direct_l_on_a_planning_case(
    model: robots.RobotModel, trained: tuple[EKF, np.ndarray]
) -> None:
    ekf, p0 = trained
    cost = _cost(model, ekf, p0)
    q_prev = model.random_joints(np.random.default_rng(4))
    rng = np.random.default_rng(0)
    fast = plan(model, cost, q_prev, PlannerConfig(method="al", max_evals=600), rng)
    ref = plan(model, cost, q_prev, PlannerConfig(method="al", max_evals=600, optimizer="nlopt"), rng)
    assert fast.objective <= ref.objective + 1e-12 * abs(ref.objective)
    assert fast.evaluations <= 600 and ref.evaluations == 600


def test_al_decision_beats_random_points(model: robots.RobotModel, trained: tuple[EKF, np.ndarray]) -> None:
    ekf, p0 = trained
    cost = _cost(model, ekf, p0)
    d = plan(
        model,
        cost,
        model.random_joints(np.random.default_rng(1)),
        PlannerConfig(method="al", max_evals=800),
        np.random.default_rng(0),
    )
    random_costs = cost(model.random_joints(np.random.default_rng(2), 800))
    assert d.objective <= np.percentile(random_costs, 1)
    assert np.all(d.q >= model.lower) and np.all(d.q <= model.upper)


def test_ccsal_stays_in_its_box_and_ucsal_moves_less(model: robots.RobotModel, trained: tuple[EKF, np.ndarray]) -> None:
    ekf, p0 = trained
    cost = _cost(model, ekf, p0)
    q_prev = model.random_joints(np.random.default_rng(6))
    cfg = PlannerConfig(method="ccsal", delta=0.1, max_evals=400)
    lo, hi = search_box(model, q_prev, cfg)
    d = plan(model, cost, q_prev, cfg, np.random.default_rng(0))
    u = model.normalise(d.q)
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    assert np.all(np.abs(u - model.normalise(q_prev)) <= 0.1 + 1e-12)
    moves = []
    for gamma in (0.0, 1e-3):
        m = PlannerConfig(method="ucsal", gamma=gamma, max_evals=400)
        moves.append(np.abs(plan(model, cost, q_prev, m, np.random.default_rng(0)).q - q_prev).sum())
    assert moves[1] < moves[0]


def test_random_is_uniform_within_limits(model: robots.RobotModel, trained: tuple[EKF, np.ndarray]) -> None:
    ekf, p0 = trained
    rng = np.random.default_rng(0)
    qs = np.array(
        [plan(model, _cost(model, ekf, p0), model.x[:7], PlannerConfig(method="random"), rng).q for _ in range(400)]
    )
    u = model.normalise(qs)
    assert u.min() >= 0 and u.max() <= 1
    np.testing.assert_allclose(u.mean(axis=0), 0.5, atol=0.06)


def test_planner_config_validation() -> None:
    for kw in ({"method": "greedy"}, {"delta": 0.0}, {"gamma": -1.0}, {"max_evals": 1}, {"optimizer": "cma"}):
        with pytest.raises(ValueError):
            PlannerConfig(**kw)  # type: ignore[arg-type]


def test_compiled_kernels_match_the_numpy_reference(model: robots.RobotModel, trained: tuple[EKF, np.ndarray]) -> None:
    from common import dh, kernels

    ekf, p0 = trained
    q = model.random_joints(np.random.default_rng(11), 50)
    q[0] = 0.0  # include the zero pose
    poses, jac = kernels.pose_jacobian_batch(q, ekf.x, model.kinds, model.base, model.tool)
    ref_poses, ref_jac = dh.pose_jacobian(q, ekf.x, model.base)
    np.testing.assert_allclose(poses, ref_poses, atol=1e-12)
    np.testing.assert_allclose(jac, ref_jac, atol=1e-12)
    noise = GeometricNoise()
    np.testing.assert_allclose(noise.pose_covariance(poses), noise.covariance(poses[:, :3, :3]), atol=1e-14)
    # A rotation of exactly pi and one of zero: the compiled log takes the special branches.
    special = np.stack([np.eye(4), np.diag([1.0, -1.0, -1.0, 1.0])])
    np.testing.assert_allclose(noise.pose_covariance(special), noise.covariance(special[:, :3, :3]), atol=1e-14)
    fast = _cost(model, ekf, p0)
    slow = ACost(
        model, ekf.x, ekf.P + ekf.Q, criterion_weights(model, p0, "scaled"), noise.pose_covariance, compiled=False
    )
    np.testing.assert_allclose(fast(q), slow(q), rtol=1e-10)


def test_compiled_direct_is_the_numpy_direct_l(model: robots.RobotModel, trained: tuple[EKF, np.ndarray]) -> None:
    c = np.array([0.21, 0.8, 0.5, 0.33, 0.67, 0.1, 0.9])

    def f(u: np.ndarray) -> np.ndarray:
        return np.sum((u - c) ** 2, axis=1) + 0.1 * np.sin(9 * u).sum(axis=1)

    a = direct.minimize(f, 7, max_evals=1500)
    b = direct.minimize_compiled(f, 7, max_evals=1500)
    assert a.f == b.f and a.evaluations == b.evaluations and a.iterations == b.iterations
    np.testing.assert_array_equal(a.x, b.x)
    ekf, p0 = trained
    cost = _cost(model, ekf, p0)
    q_prev = model.random_joints(np.random.default_rng(8))
    d1 = plan(model, cost, q_prev, PlannerConfig(method="ucsal", max_evals=800), np.random.default_rng(0))
    d2 = plan(
        model,
        cost,
        q_prev,
        PlannerConfig(method="ucsal", max_evals=800, optimizer="direct-numpy"),
        np.random.default_rng(0),
    )
    np.testing.assert_array_equal(d1.q, d2.q)


@pytest.mark.parametrize("method", ["al", "ucsal", "ccsal"])
def test_a_pose_that_gave_no_update_is_never_proposed_again_unchanged(
    model: robots.RobotModel, trained: tuple[EKF, np.ndarray], method: str
) -> None:
    # The same estimate plans the same pose; once that pose was refused (a miss, the gate) it must not
    # come back, however many times in a row the estimate stays the same.
    ekf, p0 = trained
    q_prev = model.random_joints(np.random.default_rng(1))
    config = PlannerConfig(method=method, max_evals=600)  # type: ignore[arg-type]
    refused: list[np.ndarray] = []
    proposals = []
    for _ in range(3):
        cost = _cost(model, ekf, p0, avoid=np.array(refused) if refused else None)  # type: ignore[arg-type]
        d = plan(model, cost, q_prev, config, np.random.default_rng(0))
        proposals.append(d.q)
        refused.append(model.normalise(d.q))
    again = plan(model, _cost(model, ekf, p0), q_prev, config, np.random.default_rng(0))
    assert np.allclose(again.q, proposals[0])  # without the refusals: the very same pose
    for i, a in enumerate(proposals):
        for b in proposals[i + 1 :]:
            assert np.abs(model.normalise(a) - model.normalise(b)).max() >= 0.01


def test_the_planner_shell_avoids_what_the_estimates_say_was_refused() -> None:
    from common import run_start
    from common.messages import Estimate
    from components.planner import node as planner
    from tests.zenoh_util import settings_for

    start = run_start.draw_start("thesis", 0, 0)
    p0 = initial_covariance(start.widths)

    def estimate(seq: int, q: np.ndarray, status: str) -> Estimate:
        return Estimate("r", seq, q, start.x0, p0, 0, 0, status == "accepted", "", 0.0, last_status=status)

    def second_target(status: str) -> np.ndarray:
        service = planner.PlannerService(
            settings_for(planner.DEFAULTS, 1, run_id="r", samples=5, evals=400, method="al")
        )
        first = estimate(0, start.q0, "initial")
        service.learn(first)
        target = service.decide(first)
        assert target is not None
        # The estimate after sample 1 is unchanged (a refusal, or an update that moved nothing).
        after = estimate(1, target.q, status)
        service.learn(after)
        second = service.decide(after)
        assert second is not None
        return np.abs(start.robot.normalise(second.q) - start.robot.normalise(target.q)).max()

    assert second_target("accepted") < 1e-9  # the same estimate plans the same pose
    assert second_target("gated") >= 0.01 and second_target("miss") >= 0.01


class _Visibility:
    """A noise model with a chance of being seen: precise where seen, the chance given per candidate by
    the sign of the hand's x (0.9 where positive, 0.2 elsewhere)."""

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        return np.broadcast_to(1e-8 * np.eye(6), (len(poses), 6, 6)).copy()

    def seen_probability(self, poses: np.ndarray) -> np.ndarray:
        return np.where(poses[:, 0, 3] > 0, 0.9, 0.2)


def test_the_expected_cost_charges_an_unlikely_pose_its_chance_and_the_weighted_one_barely() -> None:
    model = robots.thesis_model()
    p0 = initial_covariance(robots.initial_error_widths(7))
    weights = criterion_weights(model, p0, "scaled")
    rng = np.random.default_rng(4)
    qs = model.random_joints(rng, 400)
    x_pos = model.fk(qs, model.x)[:, 0, 3]
    likely, unlikely = qs[x_pos > 0][:50], qs[x_pos <= 0][:50]
    noise = _Visibility()
    expected = ACost(model, model.x, p0, weights, noise, expected=True)
    weighted = ACost(model, model.x, p0, weights, noise, expected=False)
    gain_l, _ = weighted.information_gain(likely)
    # Expected posterior trace: tr P - P(seen) gain(R | seen), R | seen = R * P(seen) (here R is tiny).
    np.testing.assert_allclose(expected(likely), expected.trace_prior - 0.9 * gain_l, rtol=1e-6)
    gain_u, _ = weighted.information_gain(unlikely)
    np.testing.assert_allclose(expected(unlikely), expected.trace_prior - 0.2 * gain_u, rtol=1e-6)
    # The weighted information (what this planner did before): a precise sensor makes the chance all but
    # irrelevant, so the unlikely poses cost about what they would if certain.
    np.testing.assert_allclose(weighted(unlikely), weighted.trace_prior - gain_u, rtol=1e-6)
    # Without a visibility prediction (the geometric setting) both are the same cost.
    geo = GeometricNoise().pose_covariance
    np.testing.assert_array_equal(
        ACost(model, model.x, p0, weights, geo, expected=True)(qs[:20]),
        ACost(model, model.x, p0, weights, geo, expected=False)(qs[:20]),
    )


def test_a_pose_predicted_below_the_visibility_floor_is_chosen_only_where_none_is_above() -> None:
    model = robots.thesis_model()
    p0 = initial_covariance(robots.initial_error_widths(7))
    weights = criterion_weights(model, p0, "scaled")
    qs = model.random_joints(np.random.default_rng(5), 400)
    likely = model.fk(qs, model.x)[:, 0, 3] > 0
    noise = _Visibility()
    free = ACost(model, model.x, p0, weights, noise)
    floor = ACost(model, model.x, p0, weights, noise, min_seen=0.5)
    plain, floored = free(qs), floor(qs)
    np.testing.assert_array_equal(floored[likely], plain[likely])  # above the floor: the cost unchanged
    assert floored[~likely].min() > floored[likely].max()  # below it: after every candidate above
    # Where every candidate is below the floor the likeliest is still preferred.
    graded = ACost(model, model.x, p0, weights, noise, min_seen=0.95)(qs)
    assert graded[likely].max() < graded[~likely].min()
    # The geometric sensor predicts no visibility: the floor does nothing there.
    geo = GeometricNoise().pose_covariance
    np.testing.assert_array_equal(
        ACost(model, model.x, p0, weights, geo, min_seen=0.9)(qs[:20]), ACost(model, model.x, p0, weights, geo)(qs[:20])
    )
    with pytest.raises(ValueError, match="min_seen"):
        PlannerConfig(min_seen=1.0)


def test_ccsal_looks_beyond_its_box_when_nothing_in_it_is_likely_to_be_seen() -> None:
    model = robots.thesis_model()
    p0 = initial_covariance(robots.initial_error_widths(7))
    weights = criterion_weights(model, p0, "scaled")
    cost = ACost(model, model.x, p0, weights, _Visibility(), min_seen=0.5)  # seen 0.9 where the hand's x > 0
    config = PlannerConfig(method="ccsal", max_evals=300, min_seen=0.5)
    rng = np.random.default_rng(6)
    hidden = None
    for q in model.random_joints(rng, 400):  # a start whose whole box shows the hand at x <= 0 only
        lo, hi = search_box(model, q, config)
        box = model.denormalise(lo + rng.random((2000, 7)) * (hi - lo))
        if np.all(model.fk(box, model.x)[:, 0, 3] <= 0):
            hidden = q
            break
    assert hidden is not None
    decision = plan(model, cost, hidden, config, rng)
    assert model.fk(decision.q[None], model.x)[0, 0, 3] > 0  # left the box for a pose likely to be seen
    # Where the box holds such a pose CCSAL stays in it.
    inside = plan(model, cost, decision.q, config, rng)
    lo, hi = search_box(model, decision.q, config)
    u = model.normalise(inside.q)
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
