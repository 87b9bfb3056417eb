"""The eye camera's pose: a gaze controller that fixates a point, within the neck and eye ranges (4.3.1).

The thesis points the iCub's eyes at the roughly known hand with the Cartesian gaze controller of [31],
which moves the neck and the eyes. Here the neck (pitch and yaw; roll held at zero) turns the head
towards the fixation point as far as its URDF limits allow, and the eye turns the rest of the way
within its own range (version and tilt relative to the head, iCub's +-30 deg and -35..+15 deg); a
point outside both ranges is looked at as nearly as they allow, and may then leave the image.

The head's kinematics come from the URDF (Pinocchio, the same file the rendered robot is loaded from):
the eyes sit at fixed points of the ``head`` link, 68 mm apart, in front of the neck, as on the iCub's
face mesh. Cameras use OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from common.camera import check_eyes
from common.rotations import matrix_from_angle_axis
from common.urdf_dh import icub_urdf_path

Array = NDArray[np.float64]

NECK_JOINTS = ("neck_pitch", "neck_roll", "neck_yaw")
# Eye centres in the head link frame (from the face mesh: root (-0.063, +-0.034, 0.340) at neck zero).
EYE_IN_HEAD = {"right": np.array([-0.0552, -0.1052, 0.034]), "left": np.array([-0.0552, -0.1052, -0.034])}
FORWARD_IN_HEAD = np.array([-1.0, 0.0, 0.0])  # the face looks along -x of the head link
UP_IN_HEAD = np.array([0.0, -1.0, 0.0])


@dataclass(frozen=True)
class EyeRange:
    """How far an eye turns relative to the head (degrees): version (left/right) and tilt (up/down)."""

    version_deg: float = 30.0
    tilt_up_deg: float = 15.0
    tilt_down_deg: float = 35.0


@dataclass(frozen=True)
class Gaze:
    """One gaze solution: neck joints (pitch, roll, yaw), eye angles (version, tilt) and the camera pose."""

    neck: Array
    version_deg: float
    tilt_deg: float
    t_root_cam: Array
    on_target: bool  # False if the ranges did not let the eye look exactly at the point


class HeadKinematics:
    """Pose of the ``head`` link in the root frame as a function of the neck joints (Pinocchio)."""

    def __init__(self, urdf: Path | None = None) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = pin.buildModelFromUrdf(str(urdf or icub_urdf_path()))
        self.data = self.model.createData()
        self.frame_id = self.model.getFrameId("head")
        self.q_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in NECK_JOINTS])
        self.lower = self.model.lowerPositionLimit[self.q_index].copy()
        self.upper = self.model.upperPositionLimit[self.q_index].copy()
        self.q = self._pin.neutral(self.model)

    def head_pose(self, neck: Array) -> Array:
        self.q[self.q_index] = neck
        self._pin.framesForwardKinematics(self.model, self.data, self.q)
        return np.asarray(self.data.oMf[self.frame_id].homogeneous, dtype=float)


def eye_in_root(t_root_head: Array, eye: str = "right") -> Array:
    """Centre of ``eye`` in the root frame, given the head link's pose (``(4, 4)``, or ``(N, 4, 4)``: ``(N, 3)``)."""
    return np.asarray(t_root_head[..., :3, :3] @ EYE_IN_HEAD[eye] + t_root_head[..., :3, 3])


def look_rotation(forward: Array, up: Array) -> Array:
    """Camera -> root rotation (OpenCV axes) looking along ``forward`` with image-up near ``up``."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, up + np.array([0.0, 0.0, 1e-3]))
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


class GazeController:
    """Fixates points with the neck first and the eye for the rest (see the module docstring)."""

    def __init__(self, head: HeadKinematics | None = None, eye_range: EyeRange = EyeRange()) -> None:
        self.head = head or HeadKinematics()
        self.eye_range = eye_range

    def fixate(self, point: Array, eye: str = "right", neck: Array | None = None) -> Gaze:
        """The gaze that looks at ``point`` (root frame, metres) with ``eye``; with ``neck`` given (the other
        eye's solution: both eyes sit in one head) only the eye turns."""
        point = np.asarray(point, dtype=float)
        if neck is not None:
            return self._eye_turn(point, eye, np.asarray(neck, dtype=float))
        lo, hi = self.head.lower[[0, 2]], self.head.upper[[0, 2]]

        def residual(v: Array) -> Array:
            neck = np.array([v[0], 0.0, v[1]])
            t = self.head.head_pose(neck)
            to_point = point - eye_in_root(t, eye)
            return t[:3, :3] @ FORWARD_IN_HEAD - to_point / max(float(np.linalg.norm(to_point)), 1e-9)

        # From the neutral neck every time, not from the last solution: the same point gives the same gaze
        # whatever was looked at before (a restarted or replayed simulator renders identical frames).
        start = np.clip(np.zeros(2), lo, hi)
        sol = least_squares(residual, start, bounds=(lo, hi), xtol=1e-10, ftol=1e-10, max_nfev=50)
        return self._eye_turn(point, eye, np.array([sol.x[0], 0.0, sol.x[1]]))

    def fixate_both(self, point: Array) -> tuple[Gaze, Gaze]:
        """The right eye's gaze at ``point`` and the left eye's from the same head (vergence on the point)."""
        right = self.fixate(point, "right")
        return right, self.fixate(point, "left", neck=right.neck)

    def _eye_turn(self, point: Array, eye: str, neck: Array) -> Gaze:
        """With the head posed by ``neck``, the eye turns towards ``point`` as far as its range allows."""
        t_head = self.head.head_pose(neck)
        rot = t_head[:3, :3]
        eye_pos = eye_in_root(t_head, eye)
        # The remaining turn, in the head frame: version about the head's up, tilt about its side.
        d = rot.T @ (point - eye_pos)
        fwd, up = FORWARD_IN_HEAD, UP_IN_HEAD
        side = np.cross(fwd, up)
        version = np.degrees(np.arctan2(d @ side, d @ fwd))
        tilt = np.degrees(np.arctan2(d @ up, np.hypot(d @ fwd, d @ side)))
        r = self.eye_range
        version_c = float(np.clip(version, -r.version_deg, r.version_deg))
        tilt_c = float(np.clip(tilt, -r.tilt_down_deg, r.tilt_up_deg))
        on_target = abs(version_c - version) < 1e-6 and abs(tilt_c - tilt) < 1e-6
        v, t_ = np.radians(version_c), np.radians(tilt_c)
        direction = np.cos(t_) * (np.cos(v) * fwd + np.sin(v) * side) + np.sin(t_) * up
        t_cam = np.eye(4)
        t_cam[:3, :3] = look_rotation(rot @ direction, rot @ up)
        t_cam[:3, 3] = eye_pos
        return Gaze(neck, version_c, tilt_c, t_cam, on_target)


def neutral_eye_position(eye: str = "right", head: HeadKinematics | None = None) -> Array:
    """The eye centre with the neck at zero: the planner's fixed viewpoint for predicting the noise."""
    return eye_in_root((head or HeadKinematics()).head_pose(np.zeros(3)), eye)


def rest_eyes(eyes: str, head: HeadKinematics | None = None) -> tuple[Array, Array | None]:
    """The eyes at rest an ``eyes`` setting predicts from: the only eye (or the right one of both), and the
    left one when both see."""
    check_eyes(eyes)
    head = head or HeadKinematics()
    if eyes == "both":
        return neutral_eye_position("right", head), neutral_eye_position("left", head)
    return neutral_eye_position(eyes, head), None


class FixatedEyes:
    """Where the eyes will be once the gaze fixates each of many points: :meth:`GazeController.fixate`'s
    neck solution (and :meth:`~GazeController.fixate_both`'s for both eyes) for ``(N, 3)`` points at once.

    The planner predicts visibility for thousands of candidate poses per decision; one bounded
    ``least_squares`` each (as the simulator solves its one gaze) would cost seconds. The head's pose is a
    product of fixed transforms and the two neck rotations (roll held at zero, the torso at rest), read once
    from the same URDF through Pinocchio, so a projected Gauss-Newton on (pitch, yaw) runs for all points in
    numpy; it converges to the simulator's solution (a test holds the eyes to 1e-5 m where the neck is inside
    its limits; with the neck at a limit, the hand beyond the gaze's reach, convergence is slow and the two
    may differ by centimetres, where the gaze-range taper predicts the hand unseen anyway).
    Why it matters: turning to the hand moves the eyes by centimetres (the distance to the hand 4.5 cm
    (right eye) and 7.1 cm (left) shorter than from rest at the median of 500 Random stereo attempts:
    scripts/eye-distance.py), which decides whether a marker near the face is found.
    """

    def __init__(self, eyes: str, head: HeadKinematics | None = None, iterations: int = 30) -> None:
        import pinocchio as pin

        check_eyes(eyes)
        head = head or HeadKinematics()
        self.eyes: tuple[str, ...] = ("right", "left") if eyes == "both" else (eyes,)
        self.iterations = iterations
        self.lower, self.upper = head.lower[[0, 2]].copy(), head.upper[[0, 2]].copy()
        model, data = head.model, head.model.createData()
        joints = [model.getJointId(n) for n in NECK_JOINTS]
        q0 = pin.neutral(model)
        pin.forwardKinematics(model, data, q0)
        # T_root_head(pitch, yaw) = before @ R(a_pitch, pitch) @ between @ R(a_yaw, yaw) @ after (roll = 0).
        self._before = np.asarray((data.oMi[model.parents[joints[0]]] * model.jointPlacements[joints[0]]).homogeneous)
        self._between = np.asarray((model.jointPlacements[joints[1]] * model.jointPlacements[joints[2]]).homogeneous)
        self._after = np.asarray(model.frames[head.frame_id].placement.homogeneous)
        self._axes = [self._axis(model, j, q0) for j in (joints[0], joints[2])]

    @staticmethod
    def _axis(model: object, joint: int, q0: Array) -> Array:
        """A revolute joint's axis in its own frame, read off a small turn (any Pinocchio revolute type)."""
        import pinocchio as pin

        m = model  # pinocchio.Model
        data = m.createData()  # type: ignore[attr-defined]
        q = q0.copy()
        q[m.joints[joint].idx_q] = 0.1  # type: ignore[attr-defined]
        pin.forwardKinematics(m, data, q)
        rot = np.asarray(data.oMi[m.parents[joint]].rotation @ m.jointPlacements[joint].rotation).T  # type: ignore[attr-defined]
        turn = pin.log3(rot @ data.oMi[joint].rotation)
        return np.asarray(turn, dtype=float) / 0.1

    def head_poses(self, neck: Array) -> Array:
        """``(N, 4, 4)`` head poses for neck ``(N, 2)`` (pitch, yaw; rad)."""
        out = self._before @ _rotations(self._axes[0], neck[:, 0]) @ self._between
        return np.asarray(out @ _rotations(self._axes[1], neck[:, 1]) @ self._after)

    def _residual(self, neck: Array, points: Array) -> Array:
        t = self.head_poses(neck)
        to_point = points - eye_in_root(t, self.eyes[0])
        unit = to_point / np.maximum(np.linalg.norm(to_point, axis=1, keepdims=True), 1e-9)
        return np.asarray(t[:, :3, :3] @ FORWARD_IN_HEAD - unit)

    def necks(self, points: Array) -> Array:
        """``(N, 2)`` neck (pitch, yaw) fixating each point with the first eye, from the neutral neck."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        v = np.clip(np.zeros((len(points), 2)), self.lower, self.upper)
        todo = np.arange(len(points))  # the points not converged yet (a hand within reach takes a few steps)
        h = 1e-6
        for _ in range(self.iterations):
            if len(todo) == 0:
                break
            vt, pt = v[todo], points[todo]
            # The residual and its two forward differences in one batch (a few dozen points per call: numpy's
            # per-call overhead, not the arithmetic, is what three calls cost).
            both = self._residual(
                np.concatenate([vt, vt + h * np.eye(2)[0], vt + h * np.eye(2)[1]]), np.tile(pt, (3, 1))
            )
            r, r0, r1 = np.split(both, 3)
            jac = np.stack([(r0 - r) / h, (r1 - r) / h], axis=2)
            jtj = np.einsum("nki,nkj->nij", jac, jac) + 1e-9 * np.eye(2)
            grad = np.einsum("nki,nk->ni", jac, r)
            # A coordinate at its bound that descent pushes outwards is held there and the step solved for the
            # other alone (clipping the joint step instead stops short of the bounded minimum).
            held = ((vt <= self.lower) & (grad > 0)) | ((vt >= self.upper) & (grad < 0))
            free = (~held).astype(float)
            jtj = jtj * free[:, :, None] * free[:, None, :] + np.eye(2) * (1.0 - free)[:, :, None]
            step = -np.linalg.solve(jtj, (grad * free)[..., None])[..., 0]
            new = np.clip(vt + step, self.lower, self.upper)
            v[todo] = new
            todo = todo[np.max(np.abs(new - vt), axis=1) >= 1e-9]
        return v

    def __call__(self, points: Array) -> Array:
        """``(N, n_eyes, 3)``: each eye's centre (the order of ``eyes``) when the gaze fixates each point."""
        t = self.head_poses(self.necks(points))
        return np.stack([eye_in_root(t, e) for e in self.eyes], 1)


def _rotations(axis: Array, angles: Array) -> Array:
    """``(N, 4, 4)`` homogeneous rotations by ``angles`` (rad) about the unit ``axis``."""
    out = np.tile(np.eye(4), (len(angles), 1, 1))
    out[:, :3, :3] = matrix_from_angle_axis(angles, axis)
    return out


def planner_fixated_eyes(eyes: str, head: HeadKinematics | None = None) -> FixatedEyes | None:
    """The fixated eyes an ``eyes`` setting's planner predicts its near gate from (``PredictedMarkerNoise.
    fixated``): with both eyes, where the fixating head puts them; with one, None (the eye at rest, with which
    its gates were measured and meet their calibration: docs/graphical/visibility.md)."""
    check_eyes(eyes)
    return FixatedEyes(eyes, head) if eyes == "both" else None
