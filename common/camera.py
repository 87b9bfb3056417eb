"""The robot's eye cameras as the robot knows them (Table 4.2): a pinhole model, the same for both eyes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

EYES = ("right", "left", "both")  # which eyes take the picture; "both": the right and the left (stereo)
RENDERERS = ("default", "lit")  # how the frames are drawn: components.simulator.scene.shader_dir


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
