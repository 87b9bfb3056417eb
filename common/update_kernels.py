"""Compiled (numba) kernels of the estimator's re-linearisation: the so3 residual of one sample and its
Jacobian, the iterated EKF update, and the normal equations over a window (components.estimator). They call
the chain's kernels in :mod:`common.kernels`; the tests hold them to the numpy reference to 1e-9.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from common.kernels import Kinds, _chain, _jacobian, _log_so3

Array = NDArray[np.float64]


@njit(cache=True)
def so3_residual(
    q: Array, x: Array, kinds: Kinds, base: Array, tool: Array, position: Array, rotation: Array
) -> tuple[Array, Array]:
    """The estimator's default residual at one sample: ``[p_meas - p, log(R_meas R^T)]`` and ``H = dh/dx``.

    ``H``'s rotation rows are ``J_r^-1(r_rot) J_w`` (see components.estimator.core).
    """
    n = q.shape[0]
    frames = np.empty((n + 1, 4, 4))
    end = np.empty((4, 4))
    _chain(q, x, kinds, base, tool, frames, end)
    n_x = x.shape[0]
    jac = np.empty((6, n_x))
    _jacobian(frames, end, x, kinds, jac)
    res = np.empty(6)
    for i in range(3):
        res[i] = position[i] - end[i, 3]
    rel = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            s = 0.0
            for k in range(3):
                s += rotation[r, k] * end[c, k]
            rel[r, c] = s
    phi = np.empty(3)
    _log_so3(rel, phi)
    res[3], res[4], res[5] = phi[0], phi[1], phi[2]
    # J_r^-1(phi) = J_l^-1(-phi) = I + K/2 + coef K^2 with K = [phi]x
    b2 = phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2
    b = math.sqrt(b2)
    if b < 1e-4:
        coef = 1.0 / 12.0 + b2 / 720.0
    else:
        coef = 1.0 / b2 - (1.0 + math.cos(b)) / (2.0 * b * math.sin(min(b, math.pi - 1e-9)))
    kx = np.zeros((3, 3))
    kx[0, 1], kx[0, 2], kx[1, 0], kx[1, 2], kx[2, 0], kx[2, 1] = -phi[2], phi[1], phi[2], -phi[0], -phi[1], phi[0]
    jri = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            kk = 0.0
            for m in range(3):
                kk += kx[r, m] * kx[m, c]
            jri[r, c] = (1.0 if r == c else 0.0) + 0.5 * kx[r, c] + coef * kk
    h = np.empty((6, n_x))
    for c in range(n_x):
        for r in range(3):
            h[r, c] = jac[r, c]
        for r in range(3):
            h[3 + r, c] = jri[r, 0] * jac[3, c] + jri[r, 1] * jac[4, c] + jri[r, 2] * jac[5, c]
    return res, h


@njit(cache=True)
def iterated_update_so3(
    x_prior: Array,
    p_prior: Array,
    q: Array,
    kinds: Kinds,
    base: Array,
    tool: Array,
    position: Array,
    rotation: Array,
    cov: Array,
    iterations: int,
    gate: float,
    residual0: Array,
    h0: Array,
) -> tuple[Array, Array, float, Array, int]:
    """The estimator's iterated update with the so3 residual (see components.estimator.core.EKF.update).

    ``residual0`` and ``h0`` are the residual and Jacobian at ``x_prior`` (the caller has them already).
    Returns (x, P, NIS of the first linearisation, first residual, status): status 0 accepted, 1 gated,
    2 singular innovation covariance.
    """
    n = x_prior.shape[0]
    cov_inv = np.linalg.inv(cov)
    p_inv = np.linalg.inv(p_prior)
    x_iter = x_prior.copy()
    residual, h = residual0.copy(), h0.copy()
    first = residual.copy()
    nis = 0.0
    gain = np.zeros((n, 6))
    for it in range(iterations):
        ph_t = p_prior @ h.T
        s = h @ ph_t + cov
        if np.linalg.det(s) <= 0.0:
            return x_prior, p_prior, math.inf, first, 2
        s_inv = np.linalg.inv(s)
        if it == 0:
            nis = float(residual @ s_inv @ residual)
            if not nis <= gate:
                return x_prior, p_prior, nis, first, 1
        gain = ph_t @ s_inv
        x_next = x_prior + gain @ (residual + h @ (x_iter - x_prior))
        # Every Gauss-Newton step, the last one too, is halved while the MAP cost of the sample does not drop.
        dx = x_iter - x_prior
        cost_now = residual @ cov_inv @ residual + dx @ p_inv @ dx
        step = x_next - x_iter
        r_try, h_try = so3_residual(q, x_iter + step, kinds, base, tool, position, rotation)
        for _ in range(6):
            dx_try = x_iter + step - x_prior
            if r_try @ cov_inv @ r_try + dx_try @ p_inv @ dx_try <= cost_now:
                break
            step = 0.5 * step
            r_try, h_try = so3_residual(q, x_iter + step, kinds, base, tool, position, rotation)
        x_iter = x_iter + step
        residual, h = r_try, h_try
        if it + 1 == iterations or np.abs(step).max() < 1e-12:
            break
    gain = p_prior @ h.T @ np.linalg.inv(h @ p_prior @ h.T + cov)
    ikh = np.eye(n) - gain @ h
    p_new = ikh @ p_prior @ ikh.T + gain @ cov @ gain.T
    p_new = 0.5 * (p_new + p_new.T)
    return x_iter, p_new, nis, first, 0


@njit(cache=True)
def normal_equations_so3(
    qs: Array, x: Array, kinds: Kinds, base: Array, tool: Array, positions: Array, rotations: Array, cov_invs: Array
) -> tuple[Array, Array, float]:
    """Gauss-Newton normal equations of many samples at ``x`` with the so3 residual ``r = z - h(x)``.

    Returns ``(sum H^T R^-1 H, sum H^T R^-1 r, sum r^T R^-1 r)``: one compiled pass over the samples
    instead of one Python call per sample, which is what lets the smoother re-linearise a window of a
    few hundred samples in about a millisecond.
    """
    n = x.shape[0]
    jtj = np.zeros((n, n))
    jtr = np.zeros(n)
    cost = 0.0
    for i in range(qs.shape[0]):
        r, h = so3_residual(qs[i], x, kinds, base, tool, positions[i], rotations[i])
        wh = cov_invs[i] @ h
        wr = cov_invs[i] @ r
        jtj += h.T @ wh
        jtr += h.T @ wr
        cost += r @ wr
    return jtj, jtr, cost
