"""Graphical simulator core for an arm with a camera fixed beside it (issue 15): pose, take a picture.

The iCub's eyes fixate where the estimate puts the hand (:mod:`components.simulator.graphical`); a camera
on a tripod does not move, so the picture shows the true arm wherever it is, in the picture or not. The true
kinematics are the rendered URDF's (:func:`components.simulator.arm_scene.described_truth`, worn or not).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.camera import DEFAULT_RENDERER, FIXED
from common.description import described_model
from common.truth import Wear
from components.simulator.arm_scene import ArmScene, camera_truth
from components.simulator.graphical import Frame, MarkerPixels, RenderedArm, View

Array = NDArray[np.float64]
EYE = FIXED  # the one view's name in a Frame


class FixedCameraSimulator:
    """The rendered arm of a description and its fixed camera; one per process and arm."""

    def __init__(self, robot: str, wear: Wear | None = None, shader: str = DEFAULT_RENDERER) -> None:
        self.robot = robot
        self.scene = ArmScene(robot, wear, shader)
        self.layout = self.scene.layout
        self.camera = self.scene.camera  # where the description puts it: what the robot knows
        # Where it really is, and the root frame as it shows it (camera_truth): the simulator's alone.
        self.t_cam_true, self._seen_root = camera_truth(robot, wear)
        self.limits = described_model(robot)  # the URDF's joint limits (wear keeps them)

    def capture(self, q: Array, fixation: Array | None = None, arm: RenderedArm | None = None) -> Frame:
        """Move the arm to ``q`` (clipped into its limits) and take the camera's picture (``fixation`` is
        ignored: the camera does not turn). ``arm``: only a tool change (its mount) is rendered."""
        arm = arm or RenderedArm(joint_delta=np.zeros(self.limits.n_joints))
        if arm.shift is not None or np.any(arm.joint_delta):
            raise ValueError("a fixed-camera arm renders no joint or link change (only a tool change)")
        self.scene.set_arm(self.limits.clip(np.asarray(q, dtype=float)), arm.mount)
        truth = self.scene.observed_pose()
        intrinsics = self.camera.spec.intrinsics
        pixels = self.scene.render(self.t_cam_true, EYE)
        shown = MarkerPixels(self.scene, self.t_cam_true, intrinsics, EYE, truth)
        # The view carries the camera pose the robot knows (the vision puts the hand into the root frame with
        # it) and, for the evaluation, the true hand as that camera shows it (the same picture either way).
        seen = self._seen_root @ truth
        return Frame((View(EYE, pixels, self.camera.t_base_cam, intrinsics, None, seen, shown),))

    def close(self) -> None:
        self.scene.close()
