"""The prior over the DH parameters (3.22-3.23): shared by the estimator (its P0) and the planner (the
criterion's per-parameter scale), so it lives here and neither imports the other."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import block_diag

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


def nominal_covariance(
    n_links: int, length_m: float = 0.002, angle_deg: float = 1.0, kinds: Any = None, camera: Array | None = None
) -> Array:
    """What the robot believes of its factory model: each DH length within ``length_m`` and each angle within
    ``angle_deg`` (1 sigma), an assembled arm's tolerances; ``camera``: a fixed camera's prior (6x6) where the
    state holds its error. The planner predicts visibility over it while its own estimate is still too
    uncertain to say where the hand will be."""
    from common import dh

    lengths = dh.length_mask(n_links, kinds)
    p = np.diag(np.where(lengths, length_m**2, np.radians(angle_deg) ** 2))
    return p if camera is None else np.asarray(block_diag(p, camera), dtype=float)


# What a robot believes of a camera fixed beside it (1 sigma per axis of the camera's frame): a pose taken
# with a tape and a level. (The simulator's camera errors are common.truth's, drawn on their own.)
CAMERA_PRIOR_MM, CAMERA_PRIOR_DEG = 5.0, 1.0


def camera_prior(
    t_base_cam: Array, sigma_m: float = CAMERA_PRIOR_MM / 1000.0, sigma_deg: float = CAMERA_PRIOR_DEG
) -> Array:
    """The 6x6 prior of a fixed camera's error in the state's form (``t, phi`` of ``E``, common.dh) for a camera
    believed at ``t_base_cam`` within ``sigma_m`` and ``sigma_deg`` per axis of its own frame.

    ``E = T D^-1 T^-1`` for a camera at ``T D``; to first order ``phi_E = -R phi_D`` and ``t_E = -R d - [c]x R
    phi_D`` (``T = [R | c]``): a turn of the camera moves the root it shows by its lever ``c``, so the shift
    and the turn are correlated (a camera 2 m away that turns 1 deg shows the root 35 mm off)."""
    from common.rotations import skew

    t = np.asarray(t_base_cam, dtype=float)
    r, c = t[:3, :3], t[:3, 3]
    jac = np.zeros((6, 6))
    jac[:3, :3] = -r
    jac[:3, 3:] = -skew(c) @ r
    jac[3:, 3:] = -r
    sigma = np.diag(np.concatenate([np.full(3, sigma_m**2), np.full(3, np.radians(sigma_deg) ** 2)]))
    return jac @ sigma @ jac.T
