"""Graphical simulator core (thesis 4.3, 4.5.2): pose the rendered iCub, fixate the hand, take a picture.

The caller says where the hand should be (the current estimate's forward kinematics at the commanded
joints, as the thesis hands a rough 3-D position to the gaze controller); the eye looks there and the
picture shows wherever the true arm really is. The true kinematics are those of the rendered URDF: the
Pinocchio-checked DH table (``robots.get_model("urdf")``), or with *wear* the table derived by Pinocchio
from the worn copy the renderer loads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np
from numpy.typing import NDArray

from common import robots
from common.robots import RobotModel
from components.simulator.gaze import Gaze, GazeController
from components.simulator.scene import CameraSpec, IcubScene, Wear
from components.vision.core import MarkerLayout
from components.vision.layout import icub_hand_layout

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GraphicalConfig:
    """What the renderer shows: camera, which eye, optional wear of the arm, SAPIEN shader directory."""

    camera: CameraSpec = field(default_factory=CameraSpec)
    eye: str = "right"
    wear: Wear | None = None
    shader: str = "default"

    def __post_init__(self) -> None:
        if self.eye not in ("right", "left"):
            raise ValueError(f"eye must be 'right' or 'left', not {self.eye!r}")


@dataclass(frozen=True)
class Frame:
    """One picture and everything known about how it was taken (the truth only for evaluation)."""

    pixels: NDArray[np.uint8]
    t_root_cam: Array
    intrinsics: Array
    gaze: Gaze
    t_root_hand_true: Array


class GraphicalSimulator:
    """The rendered arm and its eye; one per process (the renderer's warm-up is paid once)."""

    def __init__(self, config: GraphicalConfig = GraphicalConfig(), layout: MarkerLayout | None = None) -> None:
        self.config = config
        self.layout = layout or icub_hand_layout()
        self.scene = IcubScene(self.layout, config.camera, config.wear, config.shader)
        self.gaze = GazeController()

    def capture(self, q: Array, fixation: Array) -> Frame:
        """Move the arm to ``q`` (clipped into its limits), fixate ``fixation`` and render the eye's view."""
        gaze = self.gaze.fixate(fixation, self.config.eye)  # Pinocchio's head: the scene is posed once, below
        self.scene.set_arm(q, gaze.neck)
        pixels = self.scene.render(gaze.t_root_cam, self.config.eye)
        return Frame(pixels, gaze.t_root_cam, self.config.camera.intrinsics, gaze, self.scene.hand_pose())


def truth_model(wear: Wear | None) -> RobotModel:
    """The DH model of the arm the renderer shows."""
    if wear is None:
        return robots.get_model("urdf")
    return _worn_model(wear)


@cache
def _worn_model(wear: Wear) -> RobotModel:
    import tempfile
    from pathlib import Path

    from common.urdf_dh import PinocchioArm, derive_dh
    from components.simulator.scene import render_urdf

    nominal = robots.get_model("urdf")
    with tempfile.TemporaryDirectory() as tmp:
        # The worn arm keeps the nominal base transform (the calibration's model does): only the table moves.
        derived = derive_dh(PinocchioArm(render_urdf(Path(tmp), wear)), n_check=200, fixed_base=nominal)
    if derived.max_pos_err_m > 1e-9 or derived.max_rot_err_rad > 1e-9:
        raise ValueError(f"the worn arm is not a DH arm on the nominal base ({derived.max_pos_err_m:.2g} m off)")
    return RobotModel(f"urdf-worn-{wear.seed}", derived.x, nominal.base, nominal.lower, nominal.upper)
