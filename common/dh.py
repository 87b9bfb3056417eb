"""Standard Denavit-Hartenberg kinematics (thesis 3.6-3.7) and its analytic parameter Jacobian.

The state ``x`` of the calibration is the flat vector of the chain's DH parameters, link by link:
``x.reshape(n_links, 4)`` has columns ``a, d, alpha, offset`` (metres and radians). Each link is
``T_i = Rz(q_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, the matrix of (3.7), or Hayati's form where a
link's ``kinds`` entry says so (:data:`HAYATI`). A fixed ``base`` transform
(root frame to the chain's frame 0) and ``tool`` transform (last DH frame to the observed frame) bracket
the chain. All functions are vectorised over a batch of joint configurations ``q`` of shape ``(N, n)``.

A state may end in a fixed camera's error (:data:`CAMERA_PARAMS` values after the links, issue 15): a camera
beside the arm that is not where the robot's description puts it makes every hand pose it reports off by
one rigid transform ``E = [exp(phi) | t]`` of the root frame (``E = T_nom D^-1 T_nom^-1`` for a camera at
``T_nom D``), which the state's last six values ``t, phi`` (metres, rotation vector in radians) are: the
chain is then seen through it, ``F_0 = E base``. Two of its six directions (a rotation about link 0's axis
and a shift along it) fold into link 0's offset and d: with a fixed camera nothing else tells them apart.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

PARAMS_PER_LINK = 4
PARAM_NAMES = ("a", "d", "alpha", "offset")
A, D, ALPHA, OFFSET = range(PARAMS_PER_LINK)
BETA = D  # a Hayati link's slot for its rotation about y (it has no d)
# A link's form: (3.7), or Hayati's ``Rz(q + offset) Tx(a) Rx(alpha) Ry(beta)`` for a link whose next axis
# is parallel to its own (standard DH has no common normal to follow there when the axis tilts: a tilt of
# 0.1 deg puts it metres away; Hayati's beta is the tilt itself, and the d it drops was not identifiable).
STANDARD, HAYATI = 0, 1
Kinds = NDArray[np.int64]
CAMERA_PARAMS = 6
CAMERA_NAMES = ("cam_tx", "cam_ty", "cam_tz", "cam_rx", "cam_ry", "cam_rz")


def state_size(n_links: int, camera: bool = False) -> int:
    """How many values a state of ``n_links`` links has (with a camera's error: six more)."""
    return PARAMS_PER_LINK * n_links + (CAMERA_PARAMS if camera else 0)


def split_state(x: ArrayLike, n_links: int) -> tuple[Array, Array | None]:
    """The links' parameters and the camera's error (None where the state has none); a ValueError for a state
    of another size."""
    flat = np.asarray(x, dtype=float).reshape(-1)
    n = PARAMS_PER_LINK * n_links
    if flat.size == n:
        return flat, None
    if flat.size == n + CAMERA_PARAMS:
        return flat[:n], flat[n:]
    raise ValueError(
        f"a state of {flat.size} values does not fit {n_links} links ({n}, or {n + CAMERA_PARAMS} with a camera)"
    )


def camera_transform(camera: ArrayLike) -> Array:
    """``E = [exp(phi) | t]`` of a camera error ``(t, phi)``: what the robot sees of its root frame."""
    from common.rotations import so3_exp

    c = np.asarray(camera, dtype=float)
    e = np.eye(4)
    e[:3, :3] = so3_exp(c[3:6])
    e[:3, 3] = c[:3]
    return e


def camera_error(e: ArrayLike) -> Array:
    """The six values ``(t, phi)`` of a transform ``E`` (the inverse of :func:`camera_transform`)."""
    from common.rotations import so3_log

    m = np.asarray(e, dtype=float)
    return np.concatenate([m[:3, 3], so3_log(m[:3, :3])])


def link_kinds(n_links: int, kinds: ArrayLike | None = None) -> Kinds:
    """Each link's form (:data:`STANDARD` or :data:`HAYATI`) as an int array; None: all standard."""
    if kinds is None:
        return np.zeros(n_links, dtype=np.int64)
    k = np.asarray(kinds, dtype=np.int64).reshape(-1)
    if k.shape != (n_links,) or not np.all((k == STANDARD) | (k == HAYATI)):
        raise ValueError(f"link kinds must be {n_links} values of 0 (standard) or 1 (Hayati), not {kinds}")
    return k


def length_mask(n_links: int, kinds: ArrayLike | None = None, camera: bool = False) -> NDArray[np.bool_]:
    """Boolean mask over the flat state that is True for the length parameters (a, and d of standard links;
    the camera error's shift)."""
    mask = np.zeros((n_links, PARAMS_PER_LINK), dtype=bool)
    mask[:, A] = True
    mask[:, D] = link_kinds(n_links, kinds) == STANDARD
    tail = [True, True, True, False, False, False] if camera else []
    return np.concatenate([mask.ravel(), np.array(tail, dtype=bool)])


def param_labels(n_links: int, kinds: ArrayLike | None = None, camera: bool = False) -> list[str]:
    """Human-readable names of the flat state entries, e.g. ``"d0"``, ``"offset6"``, ``"beta2"`` or
    ``"cam_tx"``."""
    k = link_kinds(n_links, kinds)
    links = [f"{'beta' if name == 'd' and k[i] == HAYATI else name}{i}" for i in range(n_links) for name in PARAM_NAMES]
    return links + (list(CAMERA_NAMES) if camera else [])


def link_transforms(q: ArrayLike, x: ArrayLike, kinds: ArrayLike | None = None) -> Array:
    """The (3.7) matrices of every link (Hayati's where ``kinds`` says): ``(N, n_links, 4, 4)`` for ``q`` of
    shape ``(N, n_links)``."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    dh = split_state(x, q.shape[-1])[0].reshape(-1, PARAMS_PER_LINK)
    hayati = link_kinds(len(dh), kinds) == HAYATI
    theta = q + dh[:, OFFSET]
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(dh[:, ALPHA]), np.sin(dh[:, ALPHA])
    out = np.zeros((*q.shape, 4, 4))
    out[..., 0, 0] = ct
    out[..., 0, 1] = -st * ca
    out[..., 0, 2] = st * sa
    out[..., 0, 3] = dh[:, A] * ct
    out[..., 1, 0] = st
    out[..., 1, 1] = ct * ca
    out[..., 1, 2] = -ct * sa
    out[..., 1, 3] = dh[:, A] * st
    out[..., 2, 1] = sa
    out[..., 2, 2] = ca
    out[..., 2, 3] = np.where(hayati, 0.0, dh[:, D])
    out[..., 3, 3] = 1.0
    if hayati.any():  # ... times Ry(beta): x' = cb x - sb z, z' = sb x + cb z
        cb, sb = np.cos(dh[hayati, BETA]), np.sin(dh[hayati, BETA])
        rot = out[..., hayati, :3, :3]
        c0, c2 = rot[..., 0].copy(), rot[..., 2].copy()
        rot[..., 0] = cb[:, None] * c0 - sb[:, None] * c2
        rot[..., 2] = sb[:, None] * c0 + cb[:, None] * c2
        out[..., hayati, :3, :3] = rot
    return out


def chain_frames(q: ArrayLike, x: ArrayLike, base: ArrayLike | None = None, kinds: ArrayLike | None = None) -> Array:
    """Frames ``F_0 .. F_n`` in the root frame (``F_0 = base``, ``F_{i+1} = F_i T_i``): ``(N, n+1, 4, 4)``;
    with a camera's error in ``x``, the root frame as that camera sees it (``F_0 = E base``)."""
    links = link_transforms(q, x, kinds)
    n_batch, n_links = links.shape[:2]
    frames = np.empty((n_batch, n_links + 1, 4, 4))
    frames[:, 0] = np.eye(4) if base is None else np.asarray(base, dtype=float)
    camera = split_state(x, n_links)[1]
    if camera is not None:
        frames[:, 0] = camera_transform(camera) @ frames[:, 0]
    for i in range(n_links):
        frames[:, i + 1] = frames[:, i] @ links[:, i]
    return frames


def forward_kinematics(
    q: ArrayLike,
    x: ArrayLike,
    base: ArrayLike | None = None,
    tool: ArrayLike | None = None,
    kinds: ArrayLike | None = None,
) -> Array:
    """Pose of the observed frame for each configuration (3.6): ``(N, 4, 4)``."""
    end = chain_frames(q, x, base, kinds)[:, -1]
    return end if tool is None else end @ np.asarray(tool, dtype=float)


def pose_jacobian(
    q: ArrayLike,
    x: ArrayLike,
    base: ArrayLike | None = None,
    tool: ArrayLike | None = None,
    kinds: ArrayLike | None = None,
) -> tuple[Array, Array]:
    """End pose and its analytic Jacobian with respect to every DH parameter.

    Returns ``(T, J)`` with ``T`` of shape ``(N, 4, 4)`` and ``J`` of shape ``(N, 6, x.size)``. Rows 0-2 are
    the derivative of the position; rows 3-5 the angular velocity ``w`` (root frame) such that
    ``R(x + dx) ~= exp([J_w dx]x) R(x)``. Each parameter moves the end as a rigid screw:

    - ``offset_i``: rotation about ``z`` of frame ``F_i`` through its origin;
    - ``d_i``: translation along that ``z``;
    - ``a_i``: translation along ``x`` of frame ``F_{i+1}`` (``Rx(alpha)`` leaves that axis alone);
    - ``alpha_i``: rotation about that ``x`` through the origin of ``F_{i+1}``.

    A Hayati link's ``a`` and ``alpha`` take the ``x`` before its ``Ry(beta)``, ``cos(beta) x_{i+1} +
    sin(beta) z_{i+1}``, and its ``beta`` is a rotation about ``y`` of ``F_{i+1}`` through its origin.

    A camera's error (``t, phi`` after the links): ``t`` shifts the end along the root's axes; ``phi`` turns
    it about the root's origin by ``w = J_l(phi) dphi``, so its columns are ``J_l``'s, crossed with the end
    less ``t`` for the position.
    """
    frames = chain_frames(q, x, base, kinds)
    n_batch = frames.shape[0]
    n_links = frames.shape[1] - 1
    end = frames[:, -1] if tool is None else frames[:, -1] @ np.asarray(tool, dtype=float)
    p_end = end[:, None, :3, 3]
    z_axes = frames[:, :-1, :3, 2]  # (N, n, 3): z of F_i
    x_axes = frames[:, 1:, :3, 0]  # x of F_{i+1}
    # Built as (N, n, 4 params, 6 rows) and transposed once: fewer, larger numpy operations.
    jac = np.zeros((n_batch, n_links, PARAMS_PER_LINK, 6))
    jac[:, :, A, :3] = x_axes
    jac[:, :, D, :3] = z_axes
    jac[:, :, ALPHA, :3] = _cross(x_axes, p_end - frames[:, 1:, :3, 3])
    jac[:, :, ALPHA, 3:] = x_axes
    jac[:, :, OFFSET, :3] = _cross(z_axes, p_end - frames[:, :-1, :3, 3])
    jac[:, :, OFFSET, 3:] = z_axes
    hayati = link_kinds(n_links, kinds) == HAYATI
    if hayati.any():
        beta = split_state(x, n_links)[0].reshape(-1, PARAMS_PER_LINK)[hayati, BETA]
        after = frames[:, 1:][:, hayati]  # F_{i+1} of the Hayati links
        x_int = np.cos(beta)[:, None] * after[..., :3, 0] + np.sin(beta)[:, None] * after[..., :3, 2]
        lever = p_end - after[..., :3, 3]
        y_axes = after[..., :3, 1]
        jac[:, hayati, A, :3] = x_int
        jac[:, hayati, ALPHA, :3] = _cross(x_int, lever)
        jac[:, hayati, ALPHA, 3:] = x_int
        jac[:, hayati, BETA, :3] = _cross(y_axes, lever)
        jac[:, hayati, BETA, 3:] = y_axes
    links = jac.reshape(n_batch, n_links * PARAMS_PER_LINK, 6).transpose(0, 2, 1)
    camera = split_state(x, n_links)[1]
    if camera is None:
        return end, links
    from common.rotations import left_jacobian

    w = left_jacobian(camera[3:6])  # (3, 3): column k is the turn of dphi_k
    cam = np.zeros((n_batch, 6, CAMERA_PARAMS))
    cam[:, :3, :3] = np.eye(3)
    lever = end[:, :3, 3] - camera[:3]
    cam[:, :3, 3:] = _cross(w.T[None, :, :], lever[:, None, :]).transpose(0, 2, 1)
    cam[:, 3:, 3:] = w
    return end, np.concatenate([links, cam], axis=2)


def _cross(u: Array, v: Array) -> Array:
    """Cross product over the last axis (np.cross is several times slower on small batches)."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def joint_jacobian(q: ArrayLike, x: ArrayLike, base: ArrayLike | None = None, kinds: ArrayLike | None = None) -> Array:
    """Geometric Jacobian with respect to the joint angles (``(N, 6, n)``, root frame): the offset columns."""
    _, jac = pose_jacobian(q, x, base, kinds=kinds)
    n = np.atleast_2d(np.asarray(q)).shape[-1]
    return jac[:, :, OFFSET : PARAMS_PER_LINK * n : PARAMS_PER_LINK]
