"""Compiled (numba) kernels for the two hot paths: the planner's cost over a batch of candidates and the
estimator's re-linearisation of one sample (DIRECT's bookkeeping is in :mod:`common.direct_kernels`).
The estimator's kernels call the chain's, so they stay in this file: numba's on-disk cache is checked
against the file that defines a function only, and a kernel calling into another file would keep its
compiled copy of the old code after an edit there.

They compute exactly what the numpy reference code computes (:func:`common.dh.pose_jacobian`, the
geometric noise covariance of :mod:`common.noise`, the A-optimality gain of
:class:`components.planner.core.ACost`); the tests hold them to the reference to 1e-9. The point is the
call overhead: numpy spends most of its time dispatching small arrays, a compiled loop does not.
``cache=True`` keeps the compiled code on disk, so only the first process on a machine compiles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

Array = NDArray[np.float64]
Kinds = NDArray[np.int64]  # each link's form: 0 standard DH, 1 Hayati (common.dh)


@njit(cache=True, fastmath=False)
def _chain(q: Array, x: Array, kinds: Kinds, base: Array, tool: Array, frames: Array, end: Array) -> None:
    """Fill ``frames`` (n+1, 4, 4) with F_0..F_n and ``end`` (4, 4) with F_n @ tool (``kinds``: each link's
    form, common.dh.STANDARD or HAYATI)."""
    n = q.shape[0]
    for r in range(4):
        for c in range(4):
            frames[0, r, c] = base[r, c]
    if x.shape[0] > 4 * n:  # a fixed camera's error (t, phi) after the links: F_0 = E base (common.dh)
        e = np.eye(4)
        _exp_so3(x[4 * n + 3 : 4 * n + 6], e)
        e[0, 3], e[1, 3], e[2, 3] = x[4 * n], x[4 * n + 1], x[4 * n + 2]
        for r in range(4):
            for c in range(4):
                s = 0.0
                for k in range(4):
                    s += e[r, k] * base[k, c]
                frames[0, r, c] = s
    for i in range(n):
        a, d, al, off = x[4 * i], x[4 * i + 1], x[4 * i + 2], x[4 * i + 3]
        ct, st = math.cos(q[i] + off), math.sin(q[i] + off)
        ca, sa = math.cos(al), math.sin(al)
        # link matrix (3.7), row-major, bottom row implicit
        m00, m01, m02, m03 = ct, -st * ca, st * sa, a * ct
        m10, m11, m12, m13 = st, ct * ca, -ct * sa, a * st
        m20, m21, m22, m23 = 0.0, sa, ca, d
        if kinds[i] == 1:  # Hayati: no d, then Ry(beta) with beta in d's slot (x' = cb x - sb z, z' = sb x + cb z)
            cb, sb = math.cos(d), math.sin(d)
            m00, m02 = cb * m00 - sb * m02, sb * m00 + cb * m02
            m10, m12 = cb * m10 - sb * m12, sb * m10 + cb * m12
            m20, m22 = cb * m20 - sb * m22, sb * m20 + cb * m22
            m23 = 0.0
        for r in range(3):
            f0, f1, f2, f3 = frames[i, r, 0], frames[i, r, 1], frames[i, r, 2], frames[i, r, 3]
            frames[i + 1, r, 0] = f0 * m00 + f1 * m10 + f2 * m20
            frames[i + 1, r, 1] = f0 * m01 + f1 * m11 + f2 * m21
            frames[i + 1, r, 2] = f0 * m02 + f1 * m12 + f2 * m22
            frames[i + 1, r, 3] = f0 * m03 + f1 * m13 + f2 * m23 + f3
        frames[i + 1, 3, 0] = 0.0
        frames[i + 1, 3, 1] = 0.0
        frames[i + 1, 3, 2] = 0.0
        frames[i + 1, 3, 3] = 1.0
    for r in range(4):
        for c in range(4):
            s = 0.0
            for k in range(4):
                s += frames[n, r, k] * tool[k, c]
            end[r, c] = s


@njit(cache=True)
def _jacobian(frames: Array, end: Array, x: Array, kinds: Kinds, jac: Array) -> None:
    """The (6, 4n) parameter Jacobian from the chain frames (see common.dh.pose_jacobian)."""
    n = frames.shape[0] - 1
    px, py, pz = end[0, 3], end[1, 3], end[2, 3]
    for i in range(n):
        zx, zy, zz = frames[i, 0, 2], frames[i, 1, 2], frames[i, 2, 2]
        ox, oy, oz = frames[i, 0, 3], frames[i, 1, 3], frames[i, 2, 3]
        xx, xy, xz = frames[i + 1, 0, 0], frames[i + 1, 1, 0], frames[i + 1, 2, 0]
        qx, qy, qz = frames[i + 1, 0, 3], frames[i + 1, 1, 3], frames[i + 1, 2, 3]
        c = 4 * i
        if kinds[i] == 1:  # Hayati: a and alpha act before Ry(beta), along cb x_{i+1} + sb z_{i+1}
            cb, sb = math.cos(x[c + 1]), math.sin(x[c + 1])
            xx = cb * xx + sb * frames[i + 1, 0, 2]
            xy = cb * xy + sb * frames[i + 1, 1, 2]
            xz = cb * xz + sb * frames[i + 1, 2, 2]
        # a: translation along x_{i+1}
        jac[0, c], jac[1, c], jac[2, c] = xx, xy, xz
        jac[3, c], jac[4, c], jac[5, c] = 0.0, 0.0, 0.0
        vx, vy, vz = px - qx, py - qy, pz - qz
        if kinds[i] == 1:
            # beta: rotation about y_{i+1} through o_{i+1}
            yx, yy, yz = frames[i + 1, 0, 1], frames[i + 1, 1, 1], frames[i + 1, 2, 1]
            jac[0, c + 1] = yy * vz - yz * vy
            jac[1, c + 1] = yz * vx - yx * vz
            jac[2, c + 1] = yx * vy - yy * vx
            jac[3, c + 1], jac[4, c + 1], jac[5, c + 1] = yx, yy, yz
        else:
            # d: translation along z_i
            jac[0, c + 1], jac[1, c + 1], jac[2, c + 1] = zx, zy, zz
            jac[3, c + 1], jac[4, c + 1], jac[5, c + 1] = 0.0, 0.0, 0.0
        # alpha: rotation about x_{i+1} through o_{i+1}
        jac[0, c + 2] = xy * vz - xz * vy
        jac[1, c + 2] = xz * vx - xx * vz
        jac[2, c + 2] = xx * vy - xy * vx
        jac[3, c + 2], jac[4, c + 2], jac[5, c + 2] = xx, xy, xz
        # offset: rotation about z_i through o_i
        vx, vy, vz = px - ox, py - oy, pz - oz
        jac[0, c + 3] = zy * vz - zz * vy
        jac[1, c + 3] = zz * vx - zx * vz
        jac[2, c + 3] = zx * vy - zy * vx
        jac[3, c + 3], jac[4, c + 3], jac[5, c + 3] = zx, zy, zz
    if x.shape[0] > 4 * n:  # the camera's error: t along the root's axes, phi turns about its origin
        c = 4 * n
        w = np.empty((3, 3))
        _left_jacobian(x[c + 3 : c + 6], w)
        lx, ly, lz = px - x[c], py - x[c + 1], pz - x[c + 2]
        for k in range(3):
            for r in range(6):
                jac[r, c + k] = 0.0
            jac[k, c + k] = 1.0
            wx, wy, wz = w[0, k], w[1, k], w[2, k]
            jac[0, c + 3 + k] = wy * lz - wz * ly
            jac[1, c + 3 + k] = wz * lx - wx * lz
            jac[2, c + 3 + k] = wx * ly - wy * lx
            jac[3, c + 3 + k], jac[4, c + 3 + k], jac[5, c + 3 + k] = wx, wy, wz


@njit(cache=True)
def _exp_so3(phi: Array, out: Array) -> None:
    """Fill the top-left 3x3 of ``out`` with ``exp([phi]x)`` (Rodrigues)."""
    b2 = phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2
    b = math.sqrt(b2)
    if b < 1e-8:
        a, c = 1.0, 0.5
    else:
        a, c = math.sin(b) / b, (1.0 - math.cos(b)) / b2
    _identity_plus_skew(phi, a, c, out)


@njit(cache=True)
def _identity_plus_skew(phi: Array, a: float, c: float, out: Array) -> None:
    """Fill the top-left 3x3 of ``out`` with ``I + a K + c K^2``, ``K = [phi]x``: the closed form that
    exp(K) and the left Jacobian share (each with its own coefficients)."""
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2], k[1, 0], k[1, 2], k[2, 0], k[2, 1] = -phi[2], phi[1], phi[2], -phi[0], -phi[1], phi[0]
    for r in range(3):
        for col in range(3):
            kk = 0.0
            for m in range(3):
                kk += k[r, m] * k[m, col]
            out[r, col] = (1.0 if r == col else 0.0) + a * k[r, col] + c * kk


@njit(cache=True)
def pose_jacobian_batch(q: Array, x: Array, kinds: Kinds, base: Array, tool: Array) -> tuple[Array, Array]:
    """Poses (N, 4, 4) and parameter Jacobians (N, 6, x.size) for joint configurations (N, n)."""
    n_batch, n = q.shape
    poses = np.empty((n_batch, 4, 4))
    jac = np.empty((n_batch, 6, x.shape[0]))
    frames = np.empty((n + 1, 4, 4))
    for k in range(n_batch):
        _chain(q[k], x, kinds, base, tool, frames, poses[k])
        _jacobian(frames, poses[k], x, kinds, jac[k])
    return poses, jac


@njit(cache=True)
def _log_so3(r: Array, out: Array) -> None:
    """Principal rotation vector of a 3x3 rotation matrix (as common.rotations.so3_log)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cb = min(1.0, max(-1.0, 0.5 * (tr - 1.0)))
    beta = math.acos(cb)
    vx, vy, vz = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    sb = math.sin(beta)
    if beta < 1e-3:
        f = 0.5 * (1.0 + beta * beta / 6.0)
        out[0], out[1], out[2] = vx * f, vy * f, vz * f
        return
    if sb > 1e-3:
        f = beta / (2.0 * sb)
        out[0], out[1], out[2] = vx * f, vy * f, vz * f
        return
    # near pi: the axis from the symmetric part, its sign from the skew part
    d0, d1, d2 = (r[0, 0] - cb) / (1.0 - cb), (r[1, 1] - cb) / (1.0 - cb), (r[2, 2] - cb) / (1.0 - cb)
    k = 0
    if d1 > d0 and d1 >= d2:
        k = 1
    elif d2 > d0 and d2 > d1:
        k = 2
    ax = 0.5 * (r[0, k] + r[k, 0])
    ay = 0.5 * (r[1, k] + r[k, 1])
    az = 0.5 * (r[2, k] + r[k, 2])
    if k == 0:
        ax = r[0, 0] - cb
    elif k == 1:
        ay = r[1, 1] - cb
    else:
        az = r[2, 2] - cb
    nrm = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / nrm, ay / nrm, az / nrm
    if ax * vx + ay * vy + az * vz < 0.0:
        ax, ay, az = -ax, -ay, -az
    out[0], out[1], out[2] = beta * ax, beta * ay, beta * az


@njit(cache=True)
def rotation_vector(r: Array) -> Array:
    """:func:`common.rotations.so3_log` of one rotation matrix, compiled (a few microseconds)."""
    out = np.empty(3)
    _log_so3(r, out)
    return out


@njit(cache=True)
def _left_jacobian(phi: Array, out: Array) -> None:
    b2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    b = math.sqrt(b2)
    if b < 1e-4:
        ca = 0.5 - b2 / 24.0
        cb = 1.0 / 6.0 - b2 / 120.0
    else:
        ca = (1.0 - math.cos(b)) / b2
        cb = (b - math.sin(b)) / (b2 * b)
    _identity_plus_skew(phi, ca, cb, out)


@njit(cache=True)
def geometric_covariance_batch(
    poses: Array, sigma_pos: float, sigma_axis: float, sigma_angle: float, floor: float
) -> Array:
    """The Table 4.3 noise mapped onto the 6-D residual at each pose (as common.noise.GeometricNoise)."""
    n = poses.shape[0]
    out = np.zeros((n, 6, 6))
    phi = np.empty(3)
    jl = np.empty((3, 3))
    cphi = np.empty((3, 3))
    for k in range(n):
        _log_so3(poses[k, :3, :3], phi)
        beta = math.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2)
        if beta > 0.0:
            rx, ry, rz = phi[0] / beta, phi[1] / beta, phi[2] / beta
        else:
            rx, ry, rz = 1.0, 0.0, 0.0
        rho = (rx, ry, rz)
        perp = (beta**2 + sigma_angle**2) * sigma_axis**2  # E[(beta + e)^2] sigma_axis^2, e the angle noise
        for r in range(3):
            for c in range(3):
                o = rho[r] * rho[c]
                cphi[r, c] = sigma_angle**2 * o + perp * ((1.0 if r == c else 0.0) - o)
        _left_jacobian(phi, jl)
        for r in range(3):
            for c in range(3):
                s = 0.0
                for a in range(3):
                    for b in range(3):
                        s += jl[r, a] * cphi[a, b] * jl[c, b]
                out[k, 3 + r, 3 + c] = s + (floor if r == c else 0.0)
            out[k, r, r] = sigma_pos**2
    return out


@njit(cache=True)
def _cholesky_solve_trace(s: Array, b: Array) -> float:
    """tr(S^-1 B) for a 6x6 SPD S by Cholesky, or inf when S is not positive definite."""
    m = s.shape[0]
    low = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = s[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            if i == j:
                if acc <= 0.0:
                    return math.inf
                low[i, i] = math.sqrt(acc)
            else:
                low[i, j] = acc / low[j, j]
    total = 0.0
    y = np.empty(m)
    for col in range(m):
        for i in range(m):  # forward: L y = b[:, col]
            acc = b[i, col]
            for k in range(i):
                acc -= low[i, k] * y[k]
            y[i] = acc / low[i, i]
        for i in range(m - 1, -1, -1):  # back: L^T z = y, keep z[col]
            acc = y[i]
            for k in range(i + 1, m):
                acc -= low[k, i] * y[k]
            y[i] = acc / low[i, i]
        total += y[col]
    return total


@njit(cache=True, fastmath=True)
def aopt_gain_batch(jac: Array, p: Array, pwp: Array, noise: Array) -> Array:
    """``tr(S^-1 H (P W P) H^T)`` with ``S = H P H^T + R`` for each candidate's ``H`` and ``R``."""
    n_batch, m, n_par = jac.shape
    out = np.empty(n_batch)
    hp = np.empty((m, n_par))
    hm = np.empty((m, n_par))
    s = np.empty((m, m))
    b = np.empty((m, m))
    for k in range(n_batch):
        h = jac[k]
        hp[:] = 0.0
        hm[:] = 0.0
        for r in range(m):
            for t in range(n_par):  # row-major inner loops over c: contiguous, vectorised
                hv = h[r, t]
                if hv == 0.0:
                    continue
                for c in range(n_par):
                    hp[r, c] += hv * p[t, c]
                    hm[r, c] += hv * pwp[t, c]
        for r in range(m):
            for c in range(r, m):
                a1 = 0.0
                a2 = 0.0
                for t in range(n_par):
                    a1 += hp[r, t] * h[c, t]
                    a2 += hm[r, t] * h[c, t]
                s[r, c] = a1 + noise[k, r, c]
                s[c, r] = s[r, c]
                b[r, c] = a2
                b[c, r] = a2
        out[k] = _cholesky_solve_trace(s, b)
    return out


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


def warm_up() -> None:
    """Compile every kernel once (numba caches the machine code beside this file for later processes)."""
    from common import robots

    model = robots.thesis_model()
    q = np.zeros((2, 7))
    kinds = model.kinds
    poses, jac = pose_jacobian_batch(q, model.x, kinds, model.base, model.tool)
    cov = geometric_covariance_batch(poses, 0.002, 0.08, 0.087, 1e-10)
    p = np.eye(28) * 1e-4
    aopt_gain_batch(jac, p, p, cov)
    lmin = np.zeros(4, dtype=np.int64)
    levels = np.zeros((4, 7), dtype=np.int64)
    centres = np.full((4, 7), 0.5)
    values = np.zeros(4)
    rotation_vector(np.ascontiguousarray(poses[0, :3, :3]))

    from common import body_occlusion, view_kernels
    from common.direct_kernels import direct_divide, direct_l_select, direct_sample

    sel = direct_l_select(lmin, values, 1)
    pair_rect, pair_dim, batch = direct_sample(sel, levels, centres, 2)
    direct_divide(sel, pair_rect, pair_dim, batch, np.zeros(len(batch)), levels, lmin, centres, values, 1)
    r0, h0 = so3_residual(q[0], model.x, kinds, model.base, model.tool, poses[0, :3, 3], poses[0, :3, :3])
    iterated_update_so3(
        model.x, p, q[0], kinds, model.base, model.tool, poses[0, :3, 3], poses[0, :3, :3], cov[0], 2, 1e9, r0, h0
    )
    normal_equations_so3(q, model.x, kinds, model.base, model.tool, poses[:, :3, 3], poses[:, :3, :3], cov)

    view_kernels.warm_up()
    body_occlusion.warm_up()


if __name__ == "__main__":
    warm_up()
