"""The smoother's window: a Gaussian anchor for the samples already marginalised, and the MAP of the rest.

The online estimator (:mod:`components.estimator.online`) keeps every sample; those in the window are
re-solved around the current estimate (Gauss-Newton on the anchor + window cost), the oldest are folded
into the anchor (linearised at the estimate they leave with) so that the cost per sample stays bounded.
These are the numbers of that; the estimator decides when.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common import kernels
from common.observation import Sample
from components.estimator import detector
from components.estimator.core import EKF

Array = NDArray[np.float64]
# The normal equations of the samples with the given indices at a state: (J^T C^-1 J, J^T C^-1 r, cost).
Normal = Callable[[list[int], Array], tuple[Array, Array, float]]


@dataclass
class Window:
    """The anchor (older samples, marginalised: mean and information) and where the window begins."""

    x: Array
    info: Array
    start: int = 0
    since_solve: int = 0
    snapshots: deque[tuple[int, Array, Array]] = field(default_factory=lambda: deque(maxlen=detector.MAX_BACK + 2))


def inverse(a: Array) -> Array:
    """The inverse of a symmetric positive definite matrix, symmetrised."""
    inv = np.linalg.inv(a)
    return np.asarray(0.5 * (inv + inv.T), dtype=float)


def normal_equations(
    ekf: EKF, samples: Sequence[Sample], idx: list[int], x: Array, cov_inv: Callable[[int], Array]
) -> tuple[Array, Array, float]:
    """Normal equations of the samples ``idx`` at ``x`` (compiled for the so3 residual); ``cov_inv(i)`` is
    sample ``i``'s inverse measurement covariance."""
    n = x.size
    if not idx:
        return np.zeros((n, n)), np.zeros(n), 0.0
    if ekf.compiled and ekf.config.residual == "so3":
        qs = np.array([samples[i].q for i in idx])
        pos = np.array([samples[i].obs.position for i in idx])
        rot = np.array([samples[i].obs.rotation for i in idx])
        cinv = np.array([cov_inv(i) for i in idx])
        m = ekf.model
        return kernels.normal_equations_so3(qs, x, m.kinds, m.base, m.tool, pos, rot, cinv)
    jtj, jtr, cost = np.zeros((n, n)), np.zeros(n), 0.0
    for i in idx:
        r, h, cov = ekf.residual_and_jacobian(x, samples[i].q, samples[i].obs)
        ci = inverse(cov)
        jtj += h.T @ ci @ h
        jtr += h.T @ ci @ r
        cost += float(r @ ci @ r)
    return jtj, jtr, cost


def solve(
    anchor: Window, normal: Normal, idx: list[int], x_start: Array, iterations: int = 8
) -> tuple[Array | None, Array]:
    """Gauss-Newton with step halving on the anchor + window cost; (solution or None, its information)."""
    x = x_start.copy()
    jtj, jtr, cost = normal(idx, x)
    dxa = x - anchor.x
    total = cost + float(dxa @ anchor.info @ dxa)
    improved = False
    for _ in range(iterations):
        a = anchor.info + jtj
        try:
            step = np.linalg.solve(a, jtr - anchor.info @ dxa)
        except np.linalg.LinAlgError:
            break
        for _ in range(8):
            x_try = x + step
            jtj_t, jtr_t, cost_t = normal(idx, x_try)
            dxa_t = x_try - anchor.x
            total_t = cost_t + float(dxa_t @ anchor.info @ dxa_t)
            if total_t <= total:
                break
            step = 0.5 * step
        else:
            break
        converged = total - total_t <= 1e-9 * max(1.0, total)
        x, jtj, jtr, dxa, total, improved = x_try, jtj_t, jtr_t, dxa_t, total_t, True
        if converged or np.abs(step).max() < 1e-12:
            break
    if not np.all(np.isfinite(x)):
        return None, anchor.info + jtj
    return (x if improved else x_start.copy()), anchor.info + jtj


def marginalise(anchor: Window, normal: Normal, idx: list[int], x_bar: Array) -> None:
    """Fold samples ``idx`` into the anchor, linearised at ``x_bar`` (the current estimate; they leave)."""
    jtj, jtr, _ = normal(idx, x_bar)
    info = anchor.info + jtj
    anchor.x = np.asarray(np.linalg.solve(info, anchor.info @ anchor.x + jtr + jtj @ x_bar), dtype=float)
    anchor.info = np.asarray(0.5 * (info + info.T), dtype=float)
    anchor.start = idx[-1] + 1
