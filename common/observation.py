"""The hand-pose observation every observation source produces and the estimator consumes."""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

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
    # Table 4.3's (sigma_pos, sigma_axis, sigma_angle) when the covariance is that model's at the *measured*
    # rotation (the geometric sensor): its axis noise scales with the true angle, which the sensor does not
    # know, so an estimator re-evaluates it at the angle it predicts (common.noise.GeometricNoise.covariance_at).
    # None: the covariance stands as given.
    noise_sigmas: tuple[float, float, float] | None = None

    def choose(self, index: int) -> Observation:
        """This observation (``index`` -1) or its alternative ``index``, without alternatives."""
        if index < 0:
            return replace(self, alternatives=())
        position, rotation = self.alternatives[index]
        return Observation(position, rotation, self.covariance, noise_sigmas=self.noise_sigmas)


@dataclass(frozen=True)
class Sample:
    """One applied sample: the joints and what was observed there."""

    q: Array
    obs: Observation


class Status(StrEnum):
    """What became of a sample; the estimator's logic and the messages read this, people read the reason."""

    INITIAL = "initial"  # no sample yet (the estimate of sample 0)
    ACCEPTED = "accepted"
    GATED = "gated"  # the chi-square gate refused it at its update
    REFUSED = "refused"  # a batch re-solve (re-anchoring, a change) found it beyond the gate
    INVALID = "invalid"  # unusable input, or an update that would break the state
    MISS = "miss"  # nothing was observed (no marker visible)


STATUSES: tuple[str, ...] = tuple(s.value for s in Status)
