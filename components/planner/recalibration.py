"""The run's own correction of the detection model: Platt scaling learnt from the run's outcomes.

The detection model (common.detection) is calibrated on random configurations; the planner does not choose
at random, and it chooses where the model is most optimistic, so among its chosen poses the model
over-promises (measured: predicted 0.85, found 0.64). The run corrects it by the poses it has tried:
``p' = sigmoid(alpha + beta logit(p))``, fitted by maximum a posteriori with a Gaussian prior at the
identity (``alpha = 0``, ``beta = 1``, worth ``prior_weight`` attempts), so a few outcomes move it
little and many move it as far as they say. Two numbers, learnt across all configurations at once,
where the occlusion model's joint-space kernel learns only near the poses it has seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit

from common.detection import LOGIT_EPS, logit

Array = NDArray[np.float64]


@dataclass
class VisibilityCalibration:
    """The outcomes so far (the model's probability, whether a marker was found) and the fitted map."""

    prior_weight: float = 10.0
    predicted: list[float] = field(default_factory=list)
    found: list[bool] = field(default_factory=list)
    params: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self) -> None:
        if not self.prior_weight > 0:
            raise ValueError(f"prior_weight must be > 0 (no attempts leave the map unidentified): {self.prior_weight}")

    def add(self, p: float, found: bool) -> None:
        """One attempt: the raw model's probability ``p`` for the chosen pose and the outcome."""
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"a probability is in [0, 1], not {p}")
        self.predicted.append(float(p))
        self.found.append(bool(found))
        self.params = self._fit()

    def _fit(self) -> tuple[float, float]:
        """The MAP ``(alpha, beta)``: damped Newton from the identity on the attempts the map can move.

        A probability the model gives as 0 (a hard gate: past the gaze range's taper, in the face) stays 0
        under the map (:func:`common.detection.recalibrate`), so it says nothing about the map; kept in, its
        clipped logit (-9.2) dominated the fit. One of 1 is left out alike (its clipped logit as extreme).
        The objective is convex; Newton's full step is not safe on it (nearly separable outcomes overshoot
        to a huge ``beta``, where every probability saturates and the Hessian vanishes, so it stayed there:
        measured beta 40-60 on Random's 50 attempts where the MAP is about 1), hence the halving until the
        objective falls.
        """
        p = np.array(self.predicted)
        movable = (p > LOGIT_EPS) & (p < 1.0 - LOGIT_EPS)
        x = logit(p[movable])
        y = np.array(self.found, dtype=float)[movable]
        design = np.column_stack([np.ones_like(x), x])
        prior = np.array([0.0, 1.0])
        lam = self.prior_weight * 0.25  # a logistic attempt's information at p = 1/2 is 1/4

        def objective(w: Array) -> float:
            z = design @ w
            return float(np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * lam * np.sum((w - prior) ** 2))

        w = prior.copy()
        f = objective(w)
        for _ in range(50):
            q = expit(design @ w)
            grad = design.T @ (q - y) + lam * (w - prior)
            hess = (design * (q * (1 - q))[:, None]).T @ design + lam * np.eye(2)
            step = np.linalg.solve(hess, grad)
            t = 1.0
            while t > 1e-6 and objective(w - t * step) > f:
                t *= 0.5
            f_new = objective(w - t * step)
            if f_new > f:  # no step lowers it: at the optimum to rounding
                break
            w, f_old, f = w - t * step, f, f_new
            if f_old - f < 1e-12:
                break
        return float(w[0]), float(w[1])

    def __len__(self) -> int:
        return len(self.predicted)
