"""The prior over the DH parameters (3.22-3.23): shared by the estimator (its P0) and the planner (the
criterion's per-parameter scale), so it lives here and neither imports the other."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
PriorKind = Literal["diagonal", "thesis"]


def initial_covariance(widths: Array, kind: PriorKind = "diagonal") -> Array:
    """P0 from the width ``x_u - x_l`` of each parameter's plausible interval (3.22-3.23).

    ``diagonal`` (the default) gives every parameter the variance ``(0.5 (x_u - x_l))^2`` of its own
    interval. ``thesis`` is (3.22) as written: the scalar ``e^T e`` with ``e = 0.5 (x_u - x_l)`` on the whole
    diagonal, which hands every angle the variance of all lengths and angles together.
    """
    half = 0.5 * np.asarray(widths, dtype=float)
    if kind == "diagonal":
        return np.diag(half**2)
    if kind == "thesis":
        return float(half @ half) * np.eye(half.size)
    raise ValueError(f"prior must be 'diagonal' or 'thesis', not {kind!r}")


def nominal_covariance(n_links: int, length_m: float = 0.002, angle_deg: float = 1.0, kinds: Any = None) -> Array:
    """What the robot believes of its factory model: each DH length within ``length_m`` and each angle within
    ``angle_deg`` (1 sigma), an assembled arm's tolerances. The planner predicts visibility over it while
    its own estimate is still too uncertain to say where the hand will be."""
    from common import dh

    lengths = dh.length_mask(n_links, kinds)
    return np.diag(np.where(lengths, length_m**2, np.radians(angle_deg) ** 2))
