"""Non-parametric occlusion model (thesis 3.6, 3.42-3.47): how likely a joint configuration shows the hand.

Every sampling attempt at joints ``theta_i`` is a success or a miss. At a new configuration ``theta_*``
the counts are propagated by the squared-exponential kernel (3.47),
``K(theta_*, theta_i) = sigma exp(-1/2 (theta_* - theta_i)^T L^-2 (theta_* - theta_i))``, and the
posterior success probability is the Beta-binomial mean (3.46)

    eta(theta_*) = (sum_i K S_i + a0) / (sum_i K S_i + a0 + sum_i K U_i + b0).

The prior a0 = 1, b0 = 0 expects every configuration to show the hand until misses nearby say otherwise
(Fig. 3.10a). Joints are taken in the normalised unit cube, so ``L`` is a fraction of each joint's range.

Where the planner already predicts how likely each attempt was to show the hand (``expected``, its
detection model), the model learns what that prediction gets wrong instead of learning it again: the
denominator counts the expected successes, ``(sum K S + a0) / (sum K E + a0 + b0)``, the ratio of the
successes seen nearby to those predicted (1 without evidence; an attempt with ``E = 1`` is the thesis's
count, since then ``E = S + U``). The planner multiplies its prediction by it (and clips at 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class OcclusionModel:
    """Success/miss counts at past configurations and the kernel-extrapolated success probability."""

    length_scale: Array | float = 0.1  # the diagonal of L, in normalised joint units
    sigma: float = 1.0
    a0: float = 1.0
    b0: float = 0.0
    points: list[Array] = field(default_factory=list)
    successes: list[float] = field(default_factory=list)
    misses: list[float] = field(default_factory=list)
    expected: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.sigma <= 0 or np.any(np.asarray(self.length_scale) <= 0):
            raise ValueError("sigma and the length scales must be > 0")
        if self.a0 < 0 or self.b0 < 0 or self.a0 + self.b0 <= 0:
            raise ValueError("a0, b0 must be >= 0 with a0 + b0 > 0")
        self._cache: tuple[Array, Array, Array] | None = None
        self._fast: tuple[Array, Array, Array] | None = None

    def add(self, u: Array, success: bool, expected: float = 1.0) -> None:
        """Record one attempt at normalised joints ``u`` (predicted to succeed with probability ``expected``)."""
        if not 0.0 <= expected <= 1.0:
            raise ValueError(f"expected must be a probability, not {expected}")
        self.points.append(np.asarray(u, dtype=float).copy())
        self.successes.append(1.0 if success else 0.0)
        self.misses.append(0.0 if success else 1.0)
        self.expected.append(float(expected))
        self._cache = None
        self._fast = None

    def __len__(self) -> int:
        return len(self.points)

    def _arrays(self) -> tuple[Array, Array, Array]:
        if self._cache is None:
            scale = np.asarray(self.length_scale, dtype=float)
            # The denominator's count per attempt: E, which is S + U for the thesis's attempts (E = 1).
            others = np.array(self.expected) - np.array(self.successes)
            self._cache = (np.array(self.points) / scale, np.array(self.successes), others)
        return self._cache

    def kernel(self, u: Array) -> Array:
        """(3.47) between candidates ``u`` (N, n) and every past attempt: shape (N, M)."""
        pts, _, _ = self._arrays()
        x = np.atleast_2d(u) / np.asarray(self.length_scale, dtype=float)
        # ||x - p||^2 = |x|^2 + |p|^2 - 2 x.p: one GEMM instead of an (N, M, n) difference tensor.
        d2 = (x * x).sum(1)[:, None] + (pts * pts).sum(1)[None, :] - 2.0 * x @ pts.T
        return self.sigma * np.exp(-0.5 * np.maximum(d2, 0.0))

    def _fast_arrays(self) -> tuple[Array, Array, Array]:
        if self._fast is None:
            pts, s, m = self._arrays()
            self._fast = (pts, np.column_stack([s, m]).astype(np.float32), 0.5 * (pts * pts).sum(1)[None, :])
        return self._fast

    def success_probability(self, u: Array, fast: bool = True) -> Array:
        """(3.46) at normalised joints ``u`` (N, n)."""
        u = np.atleast_2d(u)
        if not self.points:
            return np.full(len(u), self.a0 / (self.a0 + self.b0))
        if fast:
            # -d2/2 = x.p - |x|^2/2 - |p|^2/2, exponentiated in place, then both sums in one GEMM.
            pts, counts, half_p2 = self._fast_arrays()
            x = u / np.asarray(self.length_scale, dtype=float)
            e = x @ pts.T
            e -= half_p2
            e -= 0.5 * (x * x).sum(1)[:, None]
            np.minimum(e, 0.0, out=e)
            # float32 exponentials are vectorised here and ~3x cheaper; eta stays good to ~1e-7.
            w = np.exp(e.astype(np.float32))
            sums = self.sigma * (w @ counts).astype(float)
            return (sums[:, 0] + self.a0) / (sums[:, 0] + self.a0 + sums[:, 1] + self.b0)
        k = self.kernel(u)
        _, s, m = self._arrays()
        s_star, u_star = k @ s, k @ m
        return (s_star + self.a0) / (s_star + self.a0 + u_star + self.b0)
