"""What the planner learns from each attempt, in one place for the harness and the planner shell.

Three things: the occlusion model (3.46, learning what the visibility prediction gets wrong), the poses
that gave no update (a miss, the gate's refusal: never proposed again unchanged), and the run's Platt
recalibration of the detection model. Each attempt is recorded with what the planner predicted for it
(``expected``: the noise model's probability of a seen marker as planned with, and ``raw``: the
uncorrected detection model's), so the harness and the shell learn exactly the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.observation import Status
from common.robots import Chain
from components.planner.occlusion import OcclusionModel
from components.planner.recalibration import VisibilityCalibration

Array = NDArray[np.float64]


@dataclass
class Outcomes:
    """The planner's models of past attempts; ``occlusion`` / ``calibration`` None where not used."""

    model: Chain
    occlusion: OcclusionModel | None = None
    calibration: VisibilityCalibration | None = None
    avoid: list[Array] = field(default_factory=list)

    def add(self, q: Array, status: str, expected: float = 1.0, raw: float | None = None) -> None:
        """One attempt at joints ``q`` and what became of it (a :class:`Status` value)."""
        u = self.model.normalise(q)
        seen = status != Status.MISS
        if self.occlusion is not None:
            self.occlusion.add(u, seen, expected)
        if self.calibration is not None and raw is not None:
            self.calibration.add(raw, seen)
        if status not in (Status.ACCEPTED, Status.INITIAL):
            self.avoid.append(u)

    def reset(self) -> None:
        """Forget every attempt (before the history is replayed into it)."""
        if self.occlusion is not None:
            self.occlusion = OcclusionModel(length_scale=self.occlusion.length_scale)
        if self.calibration is not None:
            self.calibration = VisibilityCalibration()
        self.avoid = []

    def correction(self, qs: Array) -> Array:
        """The occlusion model's correction of the predicted visibility at joints ``qs`` (N, n) (may exceed 1)."""
        assert self.occlusion is not None
        return self.occlusion.success_probability(self.model.normalise(qs))

    def success(self, qs: Array) -> Array:
        """:meth:`correction` clipped at 1: what the cost divides by."""
        return np.minimum(self.correction(qs), 1.0)

    @property
    def use_success(self) -> bool:
        return self.occlusion is not None and len(self.occlusion) > 0

    def avoided(self) -> Array | None:
        return np.array(self.avoid) if self.avoid else None

    def planning_noise(self, noise: Any) -> Any:
        """``noise`` as the run's recalibration corrects it (unchanged without one)."""
        if self.calibration is None:
            return noise
        return replace(noise, recalibration=self.calibration.params)
