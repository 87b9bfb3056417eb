"""Batch refinement and identifiability of a finished (or running) calibration.

The EKF linearises each sample once (or a few times) around the estimate of that moment; samples taken
early were linearised far from the final answer. The refinement re-solves the whole run as one MAP
problem, Levenberg-Marquardt on

    J(x) = (x - x0)^T P0^-1 (x - x0) + sum_k r_k(x)^T R_k^-1 r_k(x)

over the accepted samples, with the same residual model and per-sample covariances as the filter, and
the same chi-square gate re-applied at the solution. It starts from the online estimate, so it can only
lower J; if it did not, the online estimate is returned. Identifiability is judged from the stacked
Jacobian of the samples with the parameters scaled by their prior standard deviations: its rank,
condition number, and the observability indices O1 (D-optimality: geometric mean of the singular values
over sqrt(samples)) and O3 (the smallest singular value).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from common.observation import Sample
from components.estimator.core import EKF

Array = NDArray[np.float64]


@dataclass
class Identifiability:
    rank: int
    condition: float
    o1: float
    o3: float
    singular_values: Array


@dataclass
class RefineResult:
    """Online and refined estimates, their MAP cost on the run's residuals, and the refined covariance."""

    x_online: Array
    x_refined: Array
    cost_online: float
    cost_refined: float
    covariance: Array
    used: int
    gated: list[int] = field(default_factory=list)
    improved: bool = True


def _whitener(cov: Array) -> Array:
    """``W`` with ``W^T W = cov^-1`` (inverse Cholesky factor)."""
    return np.linalg.inv(np.linalg.cholesky(0.5 * (cov + cov.T)))


def stacked(ekf: EKF, x: Array, samples: list[Sample]) -> tuple[Array, Array]:
    """Whitened residuals (6 K) and Jacobian of ``r`` w.r.t. x (6 K, n) of the samples at ``x``."""
    res, jac = [], []
    for s in samples:
        r, h, cov = ekf.residual_and_jacobian(x, s.q, s.obs)
        w = _whitener(cov)
        res.append(w @ r)
        jac.append(-w @ h)  # r = z - h(x): dr/dx = -H
    if not res:
        return np.zeros(0), np.zeros((0, x.size))
    return np.concatenate(res), np.vstack(jac)


def map_cost(ekf: EKF, x: Array, x0: Array, p0: Array, samples: list[Sample]) -> float:
    """J(x): prior term plus every sample's Mahalanobis residual."""
    dx = x - x0
    r, _ = stacked(ekf, x, samples)
    return float(dx @ np.linalg.solve(p0, dx) + r @ r)


def refine(
    ekf: EKF, x0: Array, p0: Array, samples: list[Sample], gate: float | None = None, max_rounds: int = 10
) -> RefineResult:
    """LM on J from the online estimate ``ekf.x``; with a gate, drop the worst sample beyond it and re-solve.

    One sample per round: a gross outlier drags the solution, so the samples near it look bad too until
    it is gone.
    """
    w0 = _whitener(p0)
    x_online = ekf.x.copy()
    active = list(range(len(samples)))
    x = x_online.copy()
    gated: list[int] = []
    for _ in range(max_rounds):
        use = [samples[i] for i in active]

        def fun(v: Array, use: list[Sample] = use) -> Array:
            r, _ = stacked(ekf, v, use)
            return np.concatenate([w0 @ (v - x0), r])

        def jac(v: Array, use: list[Sample] = use) -> Array:
            _, j = stacked(ekf, v, use)
            return np.vstack([w0, j])

        sol = least_squares(fun, x, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=200)
        x = sol.x
        if gate is None:
            break
        # Re-apply the gate at the solution: a sample whose own residual exceeds it is an outlier.
        nis = []
        for i in active:
            r, _, cov = ekf.residual_and_jacobian(x, samples[i].q, samples[i].obs)
            nis.append(float(r @ np.linalg.solve(cov, r)))
        worst = int(np.argmax(nis)) if nis else -1
        if worst < 0 or nis[worst] <= gate:
            break
        gated.append(active.pop(worst))
    used = [samples[i] for i in active]
    # Both estimates are judged on the same samples: those the refinement kept.
    cost_online = map_cost(ekf, x_online, x0, p0, used)
    cost_refined = map_cost(ekf, x, x0, p0, used)
    _, j = stacked(ekf, x, used)
    info = w0.T @ w0 + j.T @ j
    cov_refined: Array = np.asarray(np.linalg.inv(info), dtype=float)
    cov_refined = 0.5 * (cov_refined + cov_refined.T)
    if cost_refined > cost_online:
        return RefineResult(x_online, x_online.copy(), cost_online, cost_online, ekf.P.copy(), len(used), gated, False)
    return RefineResult(x_online, x, cost_online, cost_refined, cov_refined, len(used), sorted(gated))


def identifiability(ekf: EKF, x: Array, samples: list[Sample], prior_std: Array, rtol: float = 1e-8) -> Identifiability:
    """Rank, condition number, O1 and O3 of the stacked Jacobian with parameters scaled by ``prior_std``."""
    _, j = stacked(ekf, x, samples)
    if j.size == 0:
        return Identifiability(0, float("inf"), 0.0, 0.0, np.zeros(0))
    js = j * prior_std[None, :]
    sv: Array = np.asarray(np.linalg.svd(js, compute_uv=False), dtype=float)
    rank = int(np.sum(sv > rtol * sv[0]))
    n = len(sv)
    o1 = float(np.exp(np.mean(np.log(np.maximum(sv, 1e-300)))) / np.sqrt(len(samples)))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    return Identifiability(rank, cond, o1, float(sv[n - 1]), sv)


@dataclass
class HeldOut:
    """Each sample's residual at the MAP fitted without it (k-fold), and what the declared noise explains.

    ``pose_error_mm`` / ``_deg`` estimate the model's own error at poses it was not fitted on: the RMS
    held-out residual with the declared measurement variance taken out, ``sqrt(max(0, E|r|^2 - tr R))``;
    a user without the truth reads it where a simulation would print the truth error.
    """

    folds: int
    pos_mm: Array  # per held-out sample: |position residual|
    ori_deg: Array  # |rotation residual|
    nis: Array  # r^T (R + H P H^T)^-1 r with the fold's covariance: 6 on average if model and noise are right
    pose_error_mm: float
    pose_error_deg: float
    # The same with 1.96 standard errors of the mean excess added: against noise of a few millimetres a
    # sub-millimetre model error is not resolved by tens of samples, and the bound says how far it may go.
    pose_error_upper_mm: float = float("nan")
    pose_error_upper_deg: float = float("nan")
    # ... and with 1.96 standard errors taken off (0 where the interval reaches no model error): a few
    # residuals past their declared noise (a flipped marker pose accepted) carry the mean excess, and the
    # estimate alone then reads as a model error the interval does not support (a panda 2 m from its camera:
    # 11.3 mm, interval 0-21.5, against a truth error of 0.25 mm).
    pose_error_lower_mm: float = float("nan")
    pose_error_lower_deg: float = float("nan")

    @property
    def resolved(self) -> tuple[bool, bool]:
        """Whether the interval excludes no model error (position, orientation)."""
        return self.pose_error_lower_mm > 0.0, self.pose_error_lower_deg > 0.0


def held_out(
    ekf: EKF, x0: Array, p0: Array, samples: list[Sample], folds: int = 5, gate: float | None = None
) -> HeldOut:
    """k-fold cross-validation of the MAP: fold ``f`` holds every ``folds``-th sample from ``f`` (so each fold
    spans the run), fitted on the others from ``ekf.x`` with the same prior and gate."""
    n = len(samples)
    folds = min(folds, n)
    if folds < 2:
        raise ValueError(f"a held-out check needs at least 2 samples, not {n}")
    pos, ori, nis = np.zeros(n), np.zeros(n), np.zeros(n)
    excess = np.zeros((n, 2))  # |r|^2 - tr R per sample, position (m^2) and rotation (rad^2)
    for f in range(folds):
        train = [s for i, s in enumerate(samples) if i % folds != f]
        start = EKF(ekf.model, ekf.x.copy(), ekf.P.copy(), ekf.config, ekf.compiled)
        fit = refine(start, x0, p0, train, gate)
        for i in range(f, n, folds):
            r, h, cov = ekf.residual_and_jacobian(fit.x_refined, samples[i].q, samples[i].obs)
            pos[i], ori[i] = np.linalg.norm(r[:3]) * 1e3, np.degrees(np.linalg.norm(r[3:6]))
            nis[i] = float(r @ np.linalg.solve(cov + h @ fit.covariance @ h.T, r))
            excess[i] = (r[:3] @ r[:3] - np.trace(cov[:3, :3]), r[3:6] @ r[3:6] - np.trace(cov[3:6, 3:6]))
    mean, se = excess.mean(axis=0), excess.std(axis=0, ddof=1) / np.sqrt(n)
    est, upper = np.sqrt(np.maximum(0.0, mean)), np.sqrt(np.maximum(0.0, mean + 1.96 * se))
    lower = np.sqrt(np.maximum(0.0, mean - 1.96 * se))
    return HeldOut(
        folds, pos, ori, nis, float(est[0] * 1e3), float(np.degrees(est[1])), float(upper[0] * 1e3),
        float(np.degrees(upper[1])), float(lower[0] * 1e3), float(np.degrees(lower[1])),
    )  # fmt: skip
