"""One calibration run in-process: planner core -> simulator core -> estimator core, per iteration.

This is the loop of Fig. 4.6 with the same cores the Zenoh components wrap. A run is fully determined by
its settings and seed: the true model, the initial estimate, the initial arm pose, the test
configurations and the noise are drawn from streams keyed by ``(seed, repetition)``, so every method
sees the same robot, start and test set in the same repetition (common random numbers).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import metrics, robots, run_start
from common.noise import GeometricNoise
from common.observation import Observation, Sample
from common.rotations import so3_exp
from common.run_start import RunStart
from components.estimator.core import EKF, EKFConfig, PriorKind, initial_covariance
from components.estimator.refine import consecutive_gated, identifiability, reanchor, refine
from components.planner.core import ACost, PlannerConfig, criterion_weights, plan
from components.simulator.core import GeometricSimulator

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines one run besides the planner settings."""

    robot: str = "thesis"
    samples: int = 50
    linear_width_m: float = 0.046  # Table 5.2
    angular_width_deg: float = 54.0
    n_test: int = 300
    prior: PriorKind = "diagonal"
    ekf: EKFConfig = field(default_factory=EKFConfig)
    noise: GeometricNoise = field(default_factory=GeometricNoise)
    seed: int = 0
    outlier_fraction: float = 0.0  # gross outliers injected into the observations (flipped / wrong poses)

    def __post_init__(self) -> None:
        if not 1 <= self.samples <= 10_000:
            raise ValueError(f"samples must be in 1..10000, not {self.samples}")
        if not 1 <= self.n_test <= 100_000:
            raise ValueError(f"n_test must be in 1..100000, not {self.n_test}")
        if self.linear_width_m < 0 or self.angular_width_deg < 0:
            raise ValueError("initial error widths must be >= 0")
        if not 0.0 <= self.outlier_fraction < 1.0:
            raise ValueError(f"outlier_fraction must be in [0, 1), not {self.outlier_fraction}")


def draw_start(config: RunConfig, rep: int) -> RunStart:
    """The draws of repetition ``rep`` (see :mod:`common.run_start`)."""
    return run_start.draw_start(
        config.robot, config.seed, rep, config.linear_width_m, config.angular_width_deg, config.n_test
    )


@dataclass
class CalibrationRun:
    """Everything one run produced: per-iteration rows, the applied samples, the filter, the draws."""

    rows: list[dict[str, Any]]
    samples: list[Sample]
    accepted: list[bool]
    reasons: list[str]
    start: RunStart
    p0: Array
    ekf: EKF
    wall_s: float


def run_calibration(
    config: RunConfig, planner: PlannerConfig, rep: int, refine_at_end: bool = False
) -> list[dict[str, Any]]:
    """Run one calibration; one row per iteration (0 = before the first sample).

    With ``refine_at_end`` the last row also holds the errors after the batch refinement.
    """
    run = calibrate(config, planner, rep)
    if refine_at_end:
        result = refine(run.ekf, run.start.x0, run.p0, accepted_samples(run), config.ekf.gate_threshold)
        truth = run.start.truth
        pos, ori = metrics.pose_errors(truth, truth.x, result.x_refined, run.start.q_test)
        ident = identifiability(run.ekf, result.x_refined, accepted_samples(run), np.sqrt(np.diag(run.p0)))
        run.rows[-1].update(
            pos_refined_mm=pos,
            ori_refined_deg=ori,
            rank=ident.rank,
            condition=ident.condition,
            o1=ident.o1,
            o3=ident.o3,
        )
    return run.rows


def maybe_outlier(obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    """With probability ``fraction``, a gross ArUco-style error: the pose flipped or the corners wrong.

    A flip turns the hand by 180 deg about an axis in the marker plane (IPPE's ambiguity) and moves it by
    the marker's depth error; wrong corners put it 5-20 cm away with a rotation error of 20-90 deg.
    """
    if rng.random() >= fraction:
        return obs
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    if rng.random() < 0.5:
        angle, offset = np.pi, rng.normal(0.0, 0.02, 3)
    else:
        angle = np.radians(rng.uniform(20, 90))
        direction = rng.normal(size=3)
        offset = direction / np.linalg.norm(direction) * rng.uniform(0.05, 0.20)
    rotation = so3_exp(angle * axis) @ obs.rotation
    return Observation(obs.position + offset, rotation, obs.covariance)


def accepted_samples(run: CalibrationRun) -> list[Sample]:
    return [s for s, ok in zip(run.samples, run.accepted, strict=True) if ok]


def calibrate(config: RunConfig, planner: PlannerConfig, rep: int) -> CalibrationRun:
    """The loop of Fig. 4.6 with the in-process cores."""
    t_start = time.perf_counter()
    start = draw_start(config, rep)
    truth = start.truth
    p0 = initial_covariance(start.widths, config.prior)
    ekf = EKF(truth, start.x0, p0, config.ekf)
    sim = GeometricSimulator(truth, config.noise)
    weights = criterion_weights(truth, p0, planner.criterion)
    q = start.q0.copy()
    movement = 0.0
    rows = [_row(0, truth, ekf, start, movement, weights)]
    samples: list[Sample] = []
    accepted: list[bool] = []
    reasons: list[str] = []
    for k in range(1, config.samples + 1):
        t0 = time.perf_counter()
        cost = ACost(
            truth, ekf.x, ekf.P + ekf.Q, weights, config.noise.pose_covariance, planner.penalty_a, planner.penalty_b
        )
        decision = plan(truth, cost, q, planner, run_start.planner_rng(config.seed, rep, k))
        t1 = time.perf_counter()
        movement += metrics.joint_movement_deg(q, decision.q)
        q = decision.q
        obs = sim.observe(q, run_start.noise_rng(config.seed, rep, k))
        if config.outlier_fraction:
            obs = maybe_outlier(obs, config.outlier_fraction, np.random.default_rng([config.seed, rep, 3, k]))
        result = ekf.step(q, obs)
        t2 = time.perf_counter()
        samples.append(Sample(q.copy(), obs))
        accepted.append(result.accepted)
        reasons.append(result.reason)
        every = config.ekf.reanchor_after
        if every and config.ekf.gate_probability is not None and consecutive_gated(reasons) >= every:
            reanchor(ekf, start.x0, p0, samples, accepted, reasons)
        row = _row(k, truth, ekf, start, movement, weights)
        row.update(
            plan_ms=(t1 - t0) * 1e3,
            update_ms=(t2 - t1) * 1e3,
            evaluations=decision.evaluations,
            nis=result.nis,
            rejected=int(not result.accepted),
        )
        rows.append(row)
    return CalibrationRun(rows, samples, accepted, reasons, start, p0, ekf, time.perf_counter() - t_start)


def _row(
    k: int, truth: robots.RobotModel, ekf: EKF, start: RunStart, movement: float, weights: Array
) -> dict[str, Any]:
    pos, ori = metrics.pose_errors(truth, truth.x, ekf.x, start.q_test)
    return {
        "iteration": k,
        "movement_deg": movement,
        "pos_err_mm": pos,
        "ori_err_deg": ori,
        "discarded": ekf.n_rejected,
        "trace": float(np.sum(weights * np.diag(ekf.P))),
        "plan_ms": 0.0,
        "update_ms": 0.0,
        "evaluations": 0,
        "nis": float("nan"),
        "rejected": 0,
    }


def describe(config: RunConfig, planner: PlannerConfig) -> dict[str, Any]:
    """Plain-dict view of the settings, for result files."""
    return {"run": asdict(config), "planner": asdict(planner)}
