"""A pinhole camera that paints ArUco markers into an image at known poses (no renderer needed)."""

from __future__ import annotations

import cv2
import numpy as np

from common.markers import DICTIONARY


def paint_marker(
    image: np.ndarray, marker_id: int, length: float, t_cam_marker: np.ndarray, intrinsics: np.ndarray
) -> None:
    """Warp the marker (with its white border) into ``image`` (H, W, 3) in place."""
    side = 240
    border = side // 6  # quiet zone as wide as one marker cell
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(DICTIONARY), marker_id, side)
    tile = np.full((side + 2 * border, side + 2 * border), 255, np.uint8)
    tile[border : border + side, border : border + side] = marker
    h = length / 2 * (side + 2 * border) / side
    corners3 = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)
    fx, fy, cx, cy = intrinsics
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    rvec = cv2.Rodrigues(t_cam_marker[:3, :3])[0]
    img_pts, _ = cv2.projectPoints(corners3, rvec, t_cam_marker[:3, 3], k, None)
    n = tile.shape[0]
    # Pixel centres: the tile's outer edge is at -0.5 and n - 0.5.
    src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], dtype=np.float32)
    warp = cv2.getPerspectiveTransform(src, img_pts.reshape(4, 2).astype(np.float32))
    size = (image.shape[1], image.shape[0])
    painted = cv2.warpPerspective(tile, warp, size, flags=cv2.INTER_LINEAR, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(tile, 255), warp, size, flags=cv2.INTER_NEAREST, borderValue=0)
    image[mask > 0] = painted[mask > 0][:, None]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera -> root transform of a camera at ``eye`` looking at ``target`` (OpenCV axes, root z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([x, y, z])
    t[:3, 3] = eye
    return t
