"""The compiled view kernels equal their numpy references."""

from __future__ import annotations

import numpy as np

from common.rotations import so3_exp
from common.stereo import corner_information, corner_jacobians, look_at


def test_corner_information_equals_the_jacobians_product() -> None:
    """``J^T J`` of the compiled loop is the numpy ``J``'s (corner_jacobians) at random hand poses and
    cameras, zero where a corner is behind the camera; one camera for all poses or one per pose."""
    rng = np.random.default_rng(41)
    n = 300
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = so3_exp(rng.normal(0.0, 1.5, (n, 3)))
    poses[:, :3, 3] = rng.uniform(-0.3, 0.3, (n, 3)) + np.array([0.0, 0.0, 0.3])  # some behind z = 0
    t_hm = np.eye(4)
    t_hm[:3, :3] = so3_exp(np.array([0.3, -0.2, 0.5]))
    t_hm[:3, 3] = [0.01, -0.02, 0.03]
    k = (600.0, 610.0, 320.0, 240.0)
    per_pose = look_at(np.array([0.05, -0.1, -0.6]), poses[:, :3, 3] + rng.normal(0.0, 0.05, (n, 3)))
    one = np.eye(4)
    for cams in (per_pose, one):
        _, jac, front = corner_jacobians(poses, t_hm, 0.04, cams, k)
        want = np.where(front[:, None, None], np.einsum("nki,nkj->nij", jac, jac), 0.0)
        got = corner_information(poses, t_hm, 0.04, cams, k)
        assert got.shape == (n, 6, 6)
        scale = np.abs(want).max(axis=(1, 2), keepdims=True) + 1e-300
        assert np.all(np.abs(got - want) <= 1e-9 * scale)
        assert 0 < front.sum() < n or cams is per_pose  # the one camera: both branches seen
    # a pose with its marker behind the one camera: nothing
    behind = poses[:1].copy()
    behind[0, :3, 3] = [0.0, 0.0, -0.5]
    assert not corner_information(behind, t_hm, 0.04, one, k).any()
