"""Graphical simulator core (thesis 4.3, 4.5.2): pose the rendered iCub, fixate the hand, take a picture.

The caller says where the hand should be (the current estimate's forward kinematics at the commanded
joints, as the thesis hands a rough 3-D position to the gaze controller); the eye looks there and the
picture shows wherever the true arm really is. The true kinematics are those of the rendered URDF: the
Pinocchio-checked DH table (``robots.get_model("urdf")``), or with *wear* the table derived by Pinocchio
from the worn copy the renderer loads.

A change of the arm during the run (:mod:`common.changes`) is rendered exactly as the DH truth of
:func:`common.changes.changed_model` has it (:func:`rendered_arm`): an offset or a drift turns the rendered
joint (DH ``theta = q + offset``), a tool change (and a longer ``a`` of the last link, the same thing) moves
the markers' mount along the hand frame's x, and any other longer link moves one joint origin of the
rendered URDF (:func:`length_shift`, checked against the DH truth with Pinocchio).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh, robots
from common.camera import DEFAULT_RENDERER, check_eyes
from common.changes import Change, changed_model
from common.gaze import Gaze, GazeController
from common.markers import MarkerLayout, icub_hand_layout
from common.robots import RobotModel
from common.truth import Wear
from components.simulator.scene import CameraSpec, IcubScene, JointShift

Array = NDArray[np.float64]


def eyes_of(eyes: str) -> tuple[str, ...]:
    """The eyes an ``eyes`` setting takes pictures with, the right first."""
    return ("right", "left") if check_eyes(eyes) == "both" else (eyes,)


@dataclass(frozen=True)
class GraphicalConfig:
    """What the renderer shows: camera, which eyes, optional wear of the arm, SAPIEN shader directory."""

    camera: CameraSpec = field(default_factory=CameraSpec)
    eye: str = "right"  # right, left or both
    wear: Wear | None = None
    shader: str = DEFAULT_RENDERER  # a renderer name (components.simulator.scene.RENDERERS) or a shader directory

    def __post_init__(self) -> None:
        eyes_of(self.eye)
        from components.simulator.scene import shader_dir

        shader_dir(self.shader)


@dataclass(frozen=True)
class View:
    """One eye's picture and how it was taken (the truth only for evaluation)."""

    eye: str
    pixels: NDArray[np.uint8]
    t_root_cam: Array
    intrinsics: Array
    gaze: Gaze | None  # None: a camera fixed in the world (no gaze)
    t_root_hand_true: Array
    # Per marker: (pixels shown, pixels its quad would cover if nothing hid it): for the miss causes only.
    marker_pixels: Mapping[int, tuple[int, int]] = field(default_factory=dict)


class MarkerPixels(Mapping[int, tuple[int, int]]):
    """A view's :meth:`IcubScene.marker_pixels`, read from the eye's segmentation picture when first asked.

    Only a miss needs it (its cause), and reading the picture back and filling the quads is 3-4 ms of a
    frame that the detector finds in most samples (with both eyes the right eye's is read before the left
    eye's update, so only the last eye's waits). It must be asked before that eye renders again (the
    harness and ``visibility-fit`` ask at once): later, it refuses rather than answer from another frame.
    """

    def __init__(self, scene: Any, t_root_cam: Array, intrinsics: Array, eye: str, t_observed: Array) -> None:
        # ``scene``: an IcubScene or an ArmScene (components.simulator.arm_scene): its renders and marker_pixels
        self._scene, self._t, self._k, self._eye, self._observed = scene, t_root_cam, intrinsics, eye, t_observed
        self._render = scene.renders[eye]
        self._value: dict[int, tuple[int, int]] | None = None

    def load(self) -> None:
        """Read it now (before the scene is updated for another eye)."""
        self._get()

    def _get(self) -> dict[int, tuple[int, int]]:
        if self._value is None:
            if self._scene.renders[self._eye] != self._render:
                raise RuntimeError(f"the {self._eye} eye has rendered since this frame: its segmentation is gone")
            self._value = self._scene.marker_pixels(self._t, self._k, self._eye, self._observed)
        return self._value

    def __getitem__(self, key: int) -> tuple[int, int]:
        return self._get()[key]

    def __iter__(self) -> Iterator[int]:
        return iter(self._get())

    def __len__(self) -> int:
        return len(self._get())


@dataclass(frozen=True)
class Frame:
    """The pictures of one sample, one per eye (the right first); the first view's fields by name."""

    views: tuple[View, ...]

    @property
    def pixels(self) -> NDArray[np.uint8]:
        return self.views[0].pixels

    @property
    def t_root_cam(self) -> Array:
        return self.views[0].t_root_cam

    @property
    def intrinsics(self) -> Array:
        return self.views[0].intrinsics

    @property
    def gaze(self) -> Gaze | None:
        return self.views[0].gaze

    @property
    def t_root_hand_true(self) -> Array:
        return self.views[0].t_root_hand_true

    @property
    def marker_pixels(self) -> Mapping[int, tuple[int, int]]:
        return self.views[0].marker_pixels


@dataclass(frozen=True)
class RenderedArm:
    """How the arm rendered at one sample differs from the URDF the scene loaded (a change, or nothing)."""

    joint_delta: Array = field(default_factory=lambda: np.zeros(len(robots.RIGHT_ARM_JOINTS)))  # rad
    mount: Array = field(default_factory=lambda: np.eye(4))  # observed frame in r_hand_dh_frame
    shift: JointShift | None = None  # one joint origin of the URDF moved (a longer link)


class GraphicalSimulator:
    """The rendered arm and its eye; one per process (the renderer's warm-up is paid once)."""

    def __init__(self, config: GraphicalConfig = GraphicalConfig(), layout: MarkerLayout | None = None) -> None:
        self.config = config
        self.layout = layout or icub_hand_layout()
        self.scene = IcubScene(self.layout, config.camera, config.wear, config.shader)
        self.limits = robots.get_model("urdf")  # the URDF's joint limits (wear keeps them)
        self.gaze = GazeController()
        self._changed: tuple[JointShift, IcubScene] | None = None  # the scene of a longer link, once needed

    def capture(self, q: Array, fixation: Array, arm: RenderedArm | None = None) -> Frame:
        """Move the arm to ``q`` (clipped into its limits), fixate ``fixation`` and render the eye's view.

        ``arm`` is the change of the true arm at this sample (:func:`rendered_arm`); the frame's
        ``t_root_hand_true`` is the observed frame as rendered, the truth the vision is judged by.
        """
        arm = arm or RenderedArm()
        scene = self._scene(arm.shift)
        # Pinocchio's head: the scene is posed once, below. Both eyes: the right one decides the neck, the
        # left one verges on the same point from the same head.
        eyes = eyes_of(self.config.eye)
        gazes: tuple[Gaze, ...] = (
            self.gaze.fixate_both(fixation) if len(eyes) == 2 else (self.gaze.fixate(fixation, eyes[0]),)
        )
        # No clipping after the change's delta: DH theta = q + offset, so clip(q) + delta is the changed arm.
        scene.set_arm(self.limits.clip(np.asarray(q, dtype=float)) + arm.joint_delta, gazes[0].neck, arm.mount)
        intrinsics = self.config.camera.intrinsics
        truth = scene.observed_pose()
        views = []
        shown: MarkerPixels | None = None
        for eye, gaze in zip(eyes, gazes, strict=True):
            if shown is not None:
                # Read before another eye updates the scene: SAPIEN then takes the earlier eye's picture for
                # stale (it warns; the picture is still that frame's: checked on 60 stereo views).
                shown.load()
            pixels = scene.render(gaze.t_root_cam, eye)
            shown = MarkerPixels(scene, gaze.t_root_cam, intrinsics, eye, truth)
            views.append(View(eye, pixels, gaze.t_root_cam, intrinsics, gaze, truth, shown))
        return Frame(tuple(views))

    def _scene(self, shift: JointShift | None) -> IcubScene:
        """The nominal (or worn) scene, or the one with a joint origin moved (loaded once: ~0.5 s)."""
        if shift is None:
            return self.scene
        if self._changed is None or self._changed[0] != shift:
            if self._changed is not None:
                self._changed[1].close()
            c = self.config
            self._changed = (shift, IcubScene(self.layout, c.camera, c.wear, c.shader, shift=shift))
        return self._changed[1]


def rendered_arm(change: Change | None, k: int, wear: Wear | None = None) -> RenderedArm:
    """What to render at sample ``k`` so that the picture shows ``changed_model(truth_model(wear), change, k)``."""
    truth = truth_model(wear)
    changed = changed_model(truth, change, k)
    if change is None or changed is truth:
        return RenderedArm()
    dx = changed.x - truth.x
    if change.kind in ("offset", "drift"):
        return RenderedArm(joint_delta=dx[dh.OFFSET :: dh.PARAMS_PER_LINK].copy())
    p = int(change.parameter or 0)
    last_a = dh.PARAMS_PER_LINK * (truth.n_joints - 1) + dh.A
    if p == last_a:  # tool, or a longer last link: the observed frame moves along the hand's own x
        mount = np.eye(4)
        mount[0, 3] = dx[p]
        return RenderedArm(mount=mount)
    return RenderedArm(shift=length_shift(wear, p, float(dx[p])))


@cache
def length_shift(wear: Wear | None, parameter: int, delta_m: float) -> JointShift:
    """The joint-origin move of the rendered URDF that makes DH length ``parameter`` ``delta_m`` longer.

    A longer ``d_i`` is a translation along ``z`` of DH frame ``F_i`` (before joint ``i`` turns, which it
    commutes with); a longer ``a_i`` one along ``x`` of ``F_{i+1}`` (``Rx(alpha)`` keeps that axis).
    Either frame is fixed on the parent link of the URDF joint that follows it, so the move is a constant
    vector in that link's frame: added to that joint's origin, it moves exactly the part of the arm after it.
    """
    import tempfile
    from pathlib import Path

    from common.urdf_dh import PinocchioArm, pose_errors
    from components.simulator.scene import render_urdf

    link, kind = divmod(parameter, dh.PARAMS_PER_LINK)
    if kind not in (dh.A, dh.D):
        raise ValueError(f"parameter {parameter} is not a length")
    m = link if kind == dh.D else link + 1
    if m >= len(robots.RIGHT_ARM_JOINTS):
        raise ValueError("the last link's a is the markers' mount, not a joint origin")
    truth = truth_model(wear)
    frame = dh.chain_frames(np.zeros((1, truth.n_joints)), truth.x, truth.base)[0, m]
    move_root = frame[:3, 2 if kind == dh.D else 0] * delta_m
    joint = robots.RIGHT_ARM_JOINTS[m]
    x_changed = truth.x.copy()
    x_changed[parameter] += delta_m
    with tempfile.TemporaryDirectory() as tmp:
        urdf = render_urdf(Path(tmp), wear)
        parent = re.search(rf'<joint name="{joint}" type="revolute">.*?<parent link="([^"]+)"', urdf.read_text(), re.S)
        if parent is None:
            raise ValueError(f"joint {joint} has no parent link in the URDF")
        arm = PinocchioArm(urdf)
        arm._pin.framesForwardKinematics(arm.model, arm.data, np.zeros(arm.model.nq))
        r_parent = arm.data.oMf[arm.model.getFrameId(parent.group(1))].rotation
        u = r_parent.T @ move_root
        shift = JointShift(joint, (float(u[0]), float(u[1]), float(u[2])))
        q = truth.random_joints(np.random.default_rng(0), 100)
        pos, rot = pose_errors(PinocchioArm(render_urdf(Path(tmp), wear, shift)).fk(q), truth.fk(q, x_changed))
    if pos.max() > 1e-9 or rot.max() > 1e-9:
        raise ValueError(f"the longer link is not the rendered arm ({pos.max():.2g} m off)")
    return shift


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
    return RobotModel(f"urdf-worn-{wear.seed}", nominal.base, nominal.lower, nominal.upper, x=derived.x)
