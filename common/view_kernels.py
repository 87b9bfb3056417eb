"""Compiled (numba) kernels of the planner's view prediction: a marker's corner information in a view.

The planner predicts the vision's information at every candidate of a DIRECT batch (a few dozen poses, each
marker, each eye) once per batch, a hundred batches per decision. numpy's version
(:func:`common.stereo.corner_information`) spends most of its time dispatching small arrays (a dozen
einsums and temporaries of shape ``(N, 4, 2, 3)``); the loop below computes the same ``J^T J`` per pose in
registers. ``tests/test_view_kernels.py`` holds it to the numpy reference to 1e-9 (relative);
``cache=True`` keeps the machine code on disk, as :mod:`common.kernels` does.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

Array = NDArray[np.float64]


@njit(cache=True)
def corner_information_batch(poses: Array, local: Array, cams: Array, intrinsics: Array) -> Array:
    """``J^T J`` ``(N, 6, 6)`` of a marker's four corners (``local`` ``(3, 4)``: the corners in the hand frame)
    seen by cameras ``cams`` ``(N, 4, 4)`` (camera -> root, OpenCV axes) at hand poses ``(N, 4, 4)``, per unit
    pixel variance, w.r.t. the hand's ``(dp, dtheta)`` (root frame); zero where a corner lies behind the
    camera (depth <= 1 mm), as :func:`common.stereo.corner_information`."""
    n = poses.shape[0]
    fx, fy = intrinsics[0], intrinsics[1]
    out = np.zeros((n, 6, 6))
    jrow = np.zeros((2, 6))
    for i in range(n):
        info = np.zeros((6, 6))
        front = True
        for c in range(4):
            # a = R c (hand origin -> corner, root frame); w = a + p; xc = Rc^T (w - cam)
            a0 = poses[i, 0, 0] * local[0, c] + poses[i, 0, 1] * local[1, c] + poses[i, 0, 2] * local[2, c]
            a1 = poses[i, 1, 0] * local[0, c] + poses[i, 1, 1] * local[1, c] + poses[i, 1, 2] * local[2, c]
            a2 = poses[i, 2, 0] * local[0, c] + poses[i, 2, 1] * local[1, c] + poses[i, 2, 2] * local[2, c]
            d0 = a0 + poses[i, 0, 3] - cams[i, 0, 3]
            d1 = a1 + poses[i, 1, 3] - cams[i, 1, 3]
            d2 = a2 + poses[i, 2, 3] - cams[i, 2, 3]
            x = cams[i, 0, 0] * d0 + cams[i, 1, 0] * d1 + cams[i, 2, 0] * d2
            y = cams[i, 0, 1] * d0 + cams[i, 1, 1] * d1 + cams[i, 2, 1] * d2
            z = cams[i, 0, 2] * d0 + cams[i, 1, 2] * d1 + cams[i, 2, 2] * d2
            if not z > 1e-3:  # behind the camera, or not a number: nothing (as the reference)
                front = False
                break
            # d(uv)/d(xc) Rc^T: rows g_u = (fx/z) (r0 - x/z r2), g_v = (fy/z) (r1 - y/z r2), r_k = Rc[:, k]
            for k in range(3):
                jrow[0, k] = fx / z * (cams[i, k, 0] - x / z * cams[i, k, 2])
                jrow[1, k] = fy / z * (cams[i, k, 1] - y / z * cams[i, k, 2])
            # d(world)/d(dtheta) = -[a]x: g . (dtheta x a) = dtheta . (a x g)
            for r in range(2):
                g0, g1, g2 = jrow[r, 0], jrow[r, 1], jrow[r, 2]
                jrow[r, 3] = a1 * g2 - a2 * g1
                jrow[r, 4] = a2 * g0 - a0 * g2
                jrow[r, 5] = a0 * g1 - a1 * g0
            for r in range(2):
                for p in range(6):
                    for q in range(6):
                        info[p, q] += jrow[r, p] * jrow[r, q]
        if front:
            out[i] = info
    return out


def warm_up() -> None:
    """Compile the kernels once (``python -m common.kernels`` calls this too), through the callers' own
    paths: one camera for every pose and a camera per pose."""
    from common.stereo import corner_information

    poses = np.tile(np.eye(4), (2, 1, 1))
    cams = np.tile(np.eye(4), (2, 1, 1))
    cams[:, 2, 3] = -0.5
    for c in (cams, cams[0]):
        corner_information(poses, np.eye(4), 0.04, c, np.array([500.0, 500.0, 320.0, 240.0]))
