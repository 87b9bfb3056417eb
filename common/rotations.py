"""Rotation helpers on SO(3): skew matrices, exp/log maps, angle-axis (thesis 3.25-3.30).

Every function accepts a single item or a leading batch dimension (``...``) and is pure numpy, except the
URDF roll-pitch-yaw pair, which is scipy's ``Rotation`` with fixed axes x, y, z.
Rotation vectors are ``phi = beta * rho`` with ``beta`` in [0, pi] and ``rho`` a unit axis.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# Below this angle the series expansions are used: the closed forms divide by beta or sin(beta).
_SMALL = 1e-6


def skew(v: ArrayLike) -> Array:
    """Return the skew-symmetric matrix ``[v]x`` with ``[v]x @ w == cross(v, w)`` (shape ``(..., 3, 3)``)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def matrix_from_angle_axis(beta: ArrayLike, rho: ArrayLike) -> Array:
    """Rotation matrix of angle ``beta`` about the unit axis ``rho`` (3.25); ``R(-b, -r) == R(b, r)`` (3.26)."""
    beta = np.asarray(beta, dtype=float)
    rho = np.asarray(rho, dtype=float)
    c = np.cos(beta)[..., None, None]
    s = np.sin(beta)[..., None, None]
    outer = rho[..., :, None] * rho[..., None, :]
    return c * np.eye(3) + (1.0 - c) * outer + s * skew(rho)


def so3_exp(phi: ArrayLike) -> Array:
    """Exponential map: rotation vector ``phi`` (shape ``(..., 3)``) to a rotation matrix (Rodrigues)."""
    phi = np.asarray(phi, dtype=float)
    beta = np.linalg.norm(phi, axis=-1)
    small = beta < _SMALL
    safe = np.where(small, 1.0, beta)
    # sin(b)/b and (1-cos b)/b^2, with their Taylor series near zero.
    a = np.where(small, 1.0 - beta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - beta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    k = skew(phi)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def angle_axis_from_matrix(rot: ArrayLike) -> tuple[Array, Array]:
    """Angle ``beta`` in [0, pi] and unit axis ``rho`` of a rotation matrix (3.28-3.30).

    ``beta == 0``: the axis is arbitrary and returned as ``[1, 0, 0]``. Near ``beta == pi`` the skew part
    (3.29) vanishes, so the axis is read from the symmetric part (3.30), with its sign taken from the skew
    part where that is still informative.
    """
    rot = np.asarray(rot, dtype=float)
    trace = rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2]
    beta = np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))
    vee = np.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]],
        axis=-1,
    )
    sin_b = np.sin(beta)
    rho = np.zeros((*rot.shape[:-2], 3))
    rho[...] = [1.0, 0.0, 0.0]
    generic = sin_b > 1e-3
    if np.any(generic):
        rho[generic] = vee[generic] / (2.0 * sin_b[generic][..., None])
    near_pi = (~generic) & (beta > np.pi / 2)
    if np.any(near_pi):
        r = rot[near_pi]
        # (R + I) / 2 = rho rho^T (1 - c)/2 * 2 + ... -> for beta ~ pi, rho_i^2 = (r_ii - c) / (1 - c).
        c = np.cos(beta[near_pi])[..., None]
        diag = np.stack([r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]], axis=-1)
        sq = np.clip((diag - c) / (1.0 - c), 0.0, None)
        k = np.argmax(sq, axis=-1)
        idx = np.arange(len(k))
        sym = (r + np.swapaxes(r, -1, -2)) / 2.0
        col = sym[idx, :, k]  # column k of the symmetric part: (1-c) rho rho_k (+ c on the diagonal)
        col[idx, k] = diag[idx, k] - c[:, 0]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        # The skew part still carries 2 sin(beta) rho: use it to choose between rho and -rho.
        sign = np.sign(np.sum(axis * vee[near_pi], axis=-1))
        sign[sign == 0] = 1.0
        rho[near_pi] = axis * sign[..., None]
    norm = np.linalg.norm(rho, axis=-1, keepdims=True)
    return beta, rho / norm


def so3_log(rot: ArrayLike) -> Array:
    """Principal logarithm: the rotation vector ``beta * rho`` with ``beta`` in [0, pi]."""
    rot = np.asarray(rot, dtype=float)
    beta, rho = angle_axis_from_matrix(rot)
    # Near zero, use the first-order vee of the skew part, which is exact to O(beta^3).
    vee = 0.5 * np.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]],
        axis=-1,
    )
    small = (beta < 1e-3)[..., None]
    return np.where(small, vee * (1.0 + beta[..., None] ** 2 / 6.0), beta[..., None] * rho)


def left_jacobian(phi: ArrayLike) -> Array:
    """Left Jacobian of SO(3): ``exp(phi + d) ~= exp(J_l(phi) d) exp(phi)``."""
    phi = np.asarray(phi, dtype=float)
    beta = np.linalg.norm(phi, axis=-1)
    small = beta < 1e-4
    safe = np.where(small, 1.0, beta)
    a = np.where(small, 0.5 - beta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - beta**2 / 120.0, (safe - np.sin(safe)) / safe**3)
    k = skew(phi)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def left_jacobian_inv(phi: ArrayLike) -> Array:
    """Inverse of :func:`left_jacobian` (closed form); ill-conditioned only as ``|phi| -> 2 pi``."""
    phi = np.asarray(phi, dtype=float)
    beta = np.linalg.norm(phi, axis=-1)
    small = beta < 1e-4
    safe = np.where(small, 1.0, beta)
    coef = np.where(
        small,
        1.0 / 12.0 + beta**2 / 720.0,
        (1.0 / safe**2) - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(np.minimum(safe, np.pi - 1e-9))),
    )
    k = skew(phi)
    return np.eye(3) - 0.5 * k + coef[..., None, None] * (k @ k)


def right_jacobian_inv(phi: ArrayLike) -> Array:
    """Inverse right Jacobian: ``log(exp(phi) exp(d)) ~= phi + J_r^-1(phi) d``; ``J_r(phi) = J_l(-phi)``."""
    return left_jacobian_inv(-np.asarray(phi, dtype=float))


def rotation_angle(rot_a: ArrayLike, rot_b: ArrayLike) -> Array:
    """Angle (rad) of ``R_a^T R_b``: ``sqrt(||logm(R_a^T R_b)||_F^2 / 2)`` of thesis 4.6."""
    rel = np.swapaxes(np.asarray(rot_a, dtype=float), -1, -2) @ np.asarray(rot_b, dtype=float)
    return np.linalg.norm(so3_log(rel), axis=-1)


def matrix_from_rpy(rpy: ArrayLike) -> Array:
    """Rotation matrix of URDF roll-pitch-yaw angles (fixed axes x, y, z: ``Rz(yaw) Ry(pitch) Rx(roll)``)."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_euler("xyz", np.asarray(rpy, dtype=float)).as_matrix(), dtype=float)


def rpy_from_matrix(rot: ArrayLike) -> Array:
    """URDF roll-pitch-yaw angles of a rotation matrix (inverse of :func:`matrix_from_rpy`)."""
    import warnings

    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():
        # At pitch +-90 deg only roll +- yaw is defined: SciPy sets yaw to zero (still the same rotation) and
        # warns; a URDF joint turned by a right angle (the SO-101's, a UR5's) is no error.
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        return np.asarray(Rotation.from_matrix(np.asarray(rot, dtype=float)).as_euler("xyz"), dtype=float)
