"""Pinocchio ground truth: the iCub URDF of example-robot-data and the DH table of its right arm.

The URDF chain ``root_link -> r_hand_dh_frame`` (torso joints at zero) is written as a fixed base transform
followed by seven standard DH links. The table is derived by fitting the DH forward kinematics to
Pinocchio's at random configurations (Levenberg-Marquardt from the Table 4.1 model, which is within a
fraction of a millimetre). ``d0`` and ``offset0`` are held at their Table 4.1 values because a rotation
about and a translation along the first joint axis are indistinguishable from a change of the base
transform. The fit is exact when the URDF chain is DH-representable, which the check reports.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from common import dh, robots
from common.rotations import so3_exp, so3_log

Array = NDArray[np.float64]

URDF_RELATIVE = "cmeel.prefix/share/example-robot-data/robots/icub_description/robots/icub.urdf"
HAND_FRAME = "r_hand_dh_frame"


def example_robot_data_file(relative: str) -> Path:
    """A file of the installed example-robot-data package (``relative`` to its install prefix)."""
    try:
        path = Path(str(metadata.distribution("example-robot-data").locate_file(relative)))
    except metadata.PackageNotFoundError as exc:
        raise FileNotFoundError("example-robot-data is not installed (pip install example-robot-data)") from exc
    if not path.is_file():
        raise FileNotFoundError(f"{Path(relative).name} not found in example-robot-data ({path})")
    return path


def icub_urdf_path() -> Path:
    """Path of ``icub.urdf`` inside the installed example-robot-data package."""
    return example_robot_data_file(URDF_RELATIVE)


class PinocchioArm:
    """Forward kinematics of the URDF's right arm with Pinocchio; every other joint held at zero."""

    def __init__(self, urdf: Path | None = None, frame: str = HAND_FRAME) -> None:
        import pinocchio as pin  # imported here: only the ground-truth checks need it

        self._pin = pin
        self.model = pin.buildModelFromUrdf(str(urdf or icub_urdf_path()))
        self.data = self.model.createData()
        if not self.model.existFrame(frame):
            raise ValueError(f"frame {frame!r} not in the URDF")
        self.frame_id = self.model.getFrameId(frame)
        self.q_index = np.array(
            [self.model.joints[self.model.getJointId(name)].idx_q for name in robots.RIGHT_ARM_JOINTS]
        )
        self.lower = self.model.lowerPositionLimit[self.q_index].copy()
        self.upper = self.model.upperPositionLimit[self.q_index].copy()

    def fk(self, q_arm: Array) -> Array:
        """Poses ``(N, 4, 4)`` of the hand frame in the root frame for arm joints ``(N, 7)``."""
        q_arm = np.atleast_2d(q_arm)
        out = np.empty((len(q_arm), 4, 4))
        q = np.zeros(self.model.nq)
        for k, qa in enumerate(q_arm):
            q[self.q_index] = qa
            self._pin.framesForwardKinematics(self.model, self.data, q)
            out[k] = self.data.oMf[self.frame_id].homogeneous
        return out


@dataclass
class DerivedDH:
    """Result of :func:`derive_dh`: the model and how well it reproduces Pinocchio."""

    x: Array
    base: Array
    lower: Array
    upper: Array
    max_pos_err_m: float
    max_rot_err_rad: float
    n_check: int

    def to_json(self) -> dict[str, Any]:
        return {
            "source": "example-robot-data icub.urdf, root_link -> r_hand_dh_frame, torso at zero",
            "columns": ["a_m", "d_m", "alpha_rad", "offset_rad"],
            "dh_si": self.x.reshape(-1, 4).tolist(),
            "base": self.base.tolist(),
            "joint_limits_rad": {"lower": self.lower.tolist(), "upper": self.upper.tolist()},
            "check": {
                "configurations": self.n_check,
                "max_position_error_m": self.max_pos_err_m,
                "max_rotation_error_rad": self.max_rot_err_rad,
            },
        }


def pose_errors(t_a: Array, t_b: Array) -> tuple[Array, Array]:
    """Position (m) and rotation (rad) differences between two batches of poses."""
    pos = np.linalg.norm(t_a[:, :3, 3] - t_b[:, :3, 3], axis=-1)
    rot = np.linalg.norm(so3_log(np.swapaxes(t_a[:, :3, :3], -1, -2) @ t_b[:, :3, :3]), axis=-1)
    return pos, rot


def derive_dh(
    arm: PinocchioArm,
    n_fit: int = 300,
    n_check: int = 1000,
    seed: int = 0,
    fixed_base: robots.RobotModel | None = None,
) -> DerivedDH:
    """Fit base transform + DH table to the URDF's kinematics, then check at fresh configurations.

    With ``fixed_base`` the base transform is that model's and only the 28 DH parameters are fitted,
    starting from its table (a worn copy of an arm keeps the nominal arm's base, as the calibration does).
    """
    rng = np.random.default_rng(seed)
    start = fixed_base or robots.thesis_model()
    q_fit = arm.lower + rng.random((n_fit, 7)) * (arm.upper - arm.lower)
    target = arm.fk(q_fit)
    free = np.ones(28, dtype=bool)
    if fixed_base is None:
        free[[dh.D, dh.OFFSET]] = False  # d0 and offset0: absorbed by the base transform
    n_base = 0 if fixed_base is not None else 6

    def unpack(v: Array) -> tuple[Array, Array]:
        x = start.x.copy()
        x[free] = v[n_base:]
        base = start.base.copy()
        if n_base:
            base[:3, :3] = so3_exp(v[:3]) @ start.base[:3, :3]
            base[:3, 3] = start.base[:3, 3] + v[3:6]
        return x, base

    def residual(v: Array) -> Array:
        x, base = unpack(v)
        t = dh.forward_kinematics(q_fit, x, base)
        rot = so3_log(np.swapaxes(target[:, :3, :3], -1, -2) @ t[:, :3, :3])
        return np.concatenate([(t[:, :3, 3] - target[:, :3, 3]).ravel(), rot.ravel()])

    v0 = np.concatenate([np.zeros(n_base), start.x[free]])
    sol = least_squares(residual, v0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    x, base = unpack(sol.x)
    q_check = arm.lower + rng.random((n_check, 7)) * (arm.upper - arm.lower)
    pos, rot = pose_errors(dh.forward_kinematics(q_check, x, base), arm.fk(q_check))
    return DerivedDH(x, base, arm.lower, arm.upper, float(pos.max()), float(rot.max()), n_check)


def write_model(derived: DerivedDH, path: Path = robots.URDF_MODEL_FILE) -> None:
    """Store the derived model where :func:`common.robots.urdf_model` reads it (atomically)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(derived.to_json(), indent=2) + "\n")
    tmp.replace(path)


def compare_tables(x_a: Array, x_b: Array) -> list[tuple[str, float, float, float]]:
    """Rows ``(name, a, b, b - a)`` in mm / degrees for every parameter that differs by > 1e-6."""
    ta, tb = robots.state_to_table(x_a).ravel(), robots.state_to_table(x_b).ravel()
    names = dh.param_labels(len(x_a) // 4)
    return [(n, a, b, b - a) for n, a, b in zip(names, ta, tb, strict=True) if abs(b - a) > 1e-6]
