"""The hand-pose observation every observation source produces and the estimator consumes."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Observation:
    """A hand-pose measurement in the root frame with the covariance of its 6-D residual."""

    position: Array  # (3,) metres
    rotation: Array  # (3, 3)
    covariance: Array  # (6, 6): position, then root-frame rotation vector
    # Other poses the same image allows (a single square marker's two-fold IPPE ambiguity), as
    # (position, rotation) pairs with the same covariance: the estimator keeps the one it predicts best.
    alternatives: tuple[tuple[Array, Array], ...] = ()

    def choose(self, index: int) -> Observation:
        """This observation (``index`` -1) or its alternative ``index``, without alternatives."""
        if index < 0:
            return replace(self, alternatives=())
        position, rotation = self.alternatives[index]
        return Observation(position, rotation, self.covariance)


@dataclass(frozen=True)
class Sample:
    """One applied sample: the joints and what was observed there."""

    q: Array
    obs: Observation
