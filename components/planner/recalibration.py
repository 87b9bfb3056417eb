"""The run's own correction of the detection model: Platt scaling learnt from every outcome.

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

from common.detection import logit

Array = NDArray[np.float64]


@dataclass
class VisibilityCalibration:
    """The outcomes so far (the model's probability, whether a marker was found) and the fitted map."""

    prior_weight: float = 10.0
    predicted: list[float] = field(default_factory=list)
    found: list[bool] = field(default_factory=list)
    params: tuple[float, float] = (0.0, 1.0)

    def add(self, p: float, found: bool) -> None:
        """One attempt: the raw model's probability ``p`` for the chosen pose and the outcome."""
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"a probability is in [0, 1], not {p}")
        self.predicted.append(float(p))
        self.found.append(bool(found))
        self.params = self._fit()

    def _fit(self) -> tuple[float, float]:
        x = logit(np.array(self.predicted))
        y = np.array(self.found, dtype=float)
        design = np.column_stack([np.ones_like(x), x])
        w = np.array(self.params, dtype=float)
        prior = np.array([0.0, 1.0])
        lam = self.prior_weight * 0.25  # a logistic attempt's information at p = 1/2 is 1/4
        for _ in range(30):
            p = 1.0 / (1.0 + np.exp(-np.clip(design @ w, -30.0, 30.0)))
            grad = design.T @ (y - p) - lam * (w - prior)
            hess = (design * (p * (1 - p))[:, None]).T @ design + lam * np.eye(2)
            step = np.linalg.solve(hess, grad)
            w = w + step
            if np.abs(step).max() < 1e-10:
                break
        return float(w[0]), float(w[1])

    def __len__(self) -> int:
        return len(self.predicted)
