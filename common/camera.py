"""The robot's eye cameras as the robot knows them (Table 4.2): a pinhole model, the same for both eyes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

EYES = ("right", "left", "both")  # which eyes take the picture; "both": the right and the left (stereo)
FIXED = "camera"  # the picture of a camera fixed beside the arm (a description's camera), not an eye's
VIEWS = (*EYES, FIXED)  # what took a frame
RENDERERS = ("lit", "sapien")  # how the frames are drawn: components.simulator.scene.shader_dir
# The one-pass lit shader: SAPIEN's own deferred pipeline ("sapien") finds the same markers as well, in 2-3x
# the time (docs/graphical/renderer.md).
DEFAULT_RENDERER: Final = "lit"


def check_eyes(eyes: object) -> str:
    """``eyes`` if it is one of :data:`EYES`, else a one-line ValueError."""
    if eyes not in EYES:
        raise ValueError(f"eyes must be one of {', '.join(EYES)}, not {str(eyes)[:40]!r}")
    return str(eyes)


@dataclass(frozen=True)
class CameraSpec:
    """Pinhole eye camera (Table 4.2); ``cx, cy`` as SAPIEN renders a 640x480 image, in OpenCV pixels."""

    width: int = 640
    height: int = 480
    fx: float = 514.681
    fy: float = 514.681
    cx: float = 319.5
    cy: float = 239.5
    near: float = 0.02
    far: float = 5.0

    @property
    def intrinsics(self) -> Array:
        return np.array([self.fx, self.fy, self.cx, self.cy])


@dataclass(frozen=True)
class FixedCamera:
    """A camera fixed in the world beside the arm (eye-to-hand), as the robot's description gives it: its
    pose in the base frame (camera -> base, OpenCV axes: x right, y down, z forward) and its pinhole."""

    t_base_cam: Array
    spec: CameraSpec = CameraSpec()

    @property
    def position(self) -> Array:
        return np.asarray(self.t_base_cam[:3, 3], dtype=float)

    def sees(self, points: Array, margin_px: float = 0.0) -> Array:
        """Whether each point ``(N, 3)`` (base frame) projects inside the picture, ``margin_px`` from its edges,
        in front of the camera."""
        p = (np.asarray(points, dtype=float) - self.t_base_cam[:3, 3]) @ self.t_base_cam[:3, :3]
        z = p[:, 2]
        s = self.spec
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = s.fx * p[:, 0] / z + s.cx, s.fy * p[:, 1] / z + s.cy
        inside = (u >= margin_px) & (u <= s.width - 1 - margin_px) & (v >= margin_px) & (v <= s.height - 1 - margin_px)
        return np.asarray((z > s.near) & inside)


def look_at(position: Array, target: Array, up: Array) -> Array:
    """Camera -> base transform (OpenCV axes) of a camera at ``position`` looking at ``target``, the picture's
    up towards ``up``; a ValueError where it looks along ``up`` or at itself."""
    position, target, up = (np.asarray(v, dtype=float) for v in (position, target, up))
    z = target - position
    if np.linalg.norm(z) < 1e-6:
        raise ValueError("the camera looks at its own position")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("the camera looks along its up direction")
    x /= np.linalg.norm(x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, np.cross(z, x), z, position
    return t
