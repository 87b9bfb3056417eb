"""Robot models: a DH table, the base transform that carries it, and the joint limits.

Two iCub right-arm models are selectable by name:

- ``thesis``: Table 4.1 of the thesis (the older iCub simulator, identical to iKin's v1 right arm),
  behind iKin's root-to-link-0 transform with the three torso links held at zero.
- ``urdf``: the table derived from example-robot-data's ``icub.urdf`` with Pinocchio (see
  :mod:`common.urdf_dh`), stored in ``common/data/icub_urdf_right_arm.json`` and checked against the URDF
  by the test suite.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh

Array = NDArray[np.float64]

DATA_DIR = Path(__file__).with_name("data")
URDF_MODEL_FILE = DATA_DIR / "icub_urdf_right_arm.json"

RIGHT_ARM_JOINTS = (
    "r_shoulder_pitch",
    "r_shoulder_roll",
    "r_shoulder_yaw",
    "r_elbow",
    "r_wrist_prosup",
    "r_wrist_pitch",
    "r_wrist_yaw",
)
# Joint limits of the iCub right arm in degrees, as iKin's iCubArm has them. The URDF's are the same except
# shoulder pitch, whose lower limit is -95 deg there; the ``urdf`` model uses the URDF's own.
RIGHT_ARM_LIMITS_DEG = np.array(
    [[-95.5, 5.0], [0.0, 160.8], [-37.0, 100.0], [5.5, 106.0], [-50.0, 50.0], [-65.0, 10.0], [-25.0, 25.0]]
)

# Table 4.1, per link: a [mm], d [mm], alpha [deg], offset [deg].
TABLE_4_1 = np.array(
    [
        [0.0, -107.74, 90.0, -90.0],
        [0.0, 0.0, -90.0, -90.0],
        [-15.0, -152.28, -90.0, -105.0],
        [15.0, 0.0, 90.0, 0.0],
        [0.0, -137.4, 90.0, -90.0],
        [0.0, 0.0, 90.0, 90.0],
        [62.5, 16.0, 0.0, 180.0],
    ]
)

# iKin's root -> link-0 transform and torso links (a, d, alpha, offset in m / rad), torso held at zero.
_IKIN_H0 = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
_IKIN_TORSO = np.array(
    [
        [0.032, 0.0, np.pi / 2, 0.0],
        [0.0, -0.0055, np.pi / 2, -np.pi / 2],
        [-0.0233647, -0.1433, np.pi / 2, np.radians(-105.0)],
    ]
)


def table_to_state(table_mm_deg: Array) -> Array:
    """Convert a DH table in mm / degrees (rows a, d, alpha, offset) to the flat SI state vector."""
    table = np.asarray(table_mm_deg, dtype=float).copy()
    table[:, [dh.A, dh.D]] /= 1000.0
    table[:, [dh.ALPHA, dh.OFFSET]] = np.radians(table[:, [dh.ALPHA, dh.OFFSET]])
    return table.ravel()


def state_to_table(x: Array, kinds: Any = None) -> Array:
    """Convert the flat SI state's links to a DH table in mm / degrees (a Hayati link's beta in degrees; a
    camera's error after them is not a link: see :func:`camera_to_mm_deg`)."""
    flat = np.asarray(x, dtype=float).reshape(-1)
    n_links = flat.size // dh.PARAMS_PER_LINK if kinds is None else len(np.asarray(kinds).reshape(-1))
    table = dh.split_state(flat, n_links)[0].reshape(-1, dh.PARAMS_PER_LINK).copy()
    lengths = dh.length_mask(len(table), kinds).reshape(table.shape)
    return np.where(lengths, table * 1000.0, np.degrees(table))


def camera_to_mm_deg(camera: Array) -> Array:
    """A camera's error ``(t, phi)`` in mm and degrees."""
    c = np.asarray(camera, dtype=float)
    return np.concatenate([c[:3] * 1000.0, np.degrees(c[3:6])])


@dataclass(frozen=True)
class Chain:
    """A serial arm's structure: the base and tool transforms, the joint names and limits; no parameters.

    Forward kinematics takes the DH parameters explicitly: nothing here can stand in for them, so the
    estimator and the planner, which get a :class:`RobotDescription`, have no way to the parameters the
    simulator renders (those live in a :class:`RobotModel` held by the simulator and the metrics).
    """

    name: str
    base: Array  # (4, 4) root -> frame 0
    lower: Array  # joint limits, rad
    upper: Array
    joint_names: tuple[str, ...] = RIGHT_ARM_JOINTS
    tool: Array = field(default_factory=lambda: np.eye(4))
    # Each link's form (common.dh.STANDARD or HAYATI; None: all standard, as the thesis's): given as any
    # sequence, held as an int array (the compiled kernels take it so).
    kinds: Any = None
    # Whether the state ends in a fixed camera's error (common.dh.CAMERA_PARAMS values): the robot estimates
    # where its camera beside the arm is (issue 15).
    camera: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "kinds", dh.link_kinds(len(self.lower), self.kinds))

    @property
    def n_joints(self) -> int:
        return len(self.lower)

    @property
    def n_params(self) -> int:
        return dh.state_size(self.n_joints, self.camera)

    def length_mask(self) -> NDArray[np.bool_]:
        """True for the state's lengths (see :func:`common.dh.length_mask`)."""
        return dh.length_mask(self.n_joints, self.kinds, self.camera)

    def labels(self) -> list[str]:
        """The state's entries' names (see :func:`common.dh.param_labels`)."""
        return dh.param_labels(self.n_joints, self.kinds, self.camera)

    def display(self, x: Array) -> Array:
        """A state of this chain in mm and degrees, flat (the links, then a camera's error where it has one)."""
        links, camera = dh.split_state(x, self.n_joints)
        shown = state_to_table(links, self.kinds).ravel()
        return shown if camera is None else np.concatenate([shown, camera_to_mm_deg(camera)])

    def fk(self, q: Array, x: Array) -> Array:
        """Pose ``(N, 4, 4)`` of the hand frame for joints ``q`` under the DH state ``x``."""
        return dh.forward_kinematics(q, x, self.base, self.tool, self.kinds)

    def normalise(self, q: Array) -> Array:
        """Joint angles to the unit hypercube (4.1)."""
        return (np.asarray(q) - self.lower) / (self.upper - self.lower)

    def denormalise(self, u: Array) -> Array:
        """Unit-hypercube coordinates back to joint angles."""
        return self.lower + np.asarray(u) * (self.upper - self.lower)

    def clip(self, q: Array) -> Array:
        """Joint angles clipped into the limits."""
        return np.clip(q, self.lower, self.upper)

    def random_joints(self, rng: np.random.Generator, n: int | None = None) -> Array:
        """Uniform joint configurations inside the limits: ``(n_joints,)`` or ``(n, n_joints)``."""
        size = (self.n_joints,) if n is None else (n, self.n_joints)
        return self.lower + rng.random(size) * (self.upper - self.lower)

    def chain(self) -> Chain:
        """The structure alone (a model or a description without its parameters)."""
        return Chain(self.name, self.base, self.lower, self.upper, self.joint_names, self.tool, self.kinds, self.camera)


@dataclass(frozen=True, kw_only=True)
class RobotModel(Chain):
    """An arm with its DH parameters ``x``: the simulator's truth, a preset's table, a derived model."""

    x: Array  # flat DH state (n_links * 4), SI units

    def with_camera(self, error: Array | None = None) -> RobotModel:
        """This arm seen through a fixed camera: its state followed by the camera's error (common.dh; None:
        the camera where described)."""
        tail = np.zeros(dh.CAMERA_PARAMS) if error is None else np.asarray(error, dtype=float)
        return dataclasses.replace(self, camera=True, x=np.concatenate([self.x, tail]))

    def describe(self, nominal: Array | None = None) -> RobotDescription:
        """What a robot with this structure knows: the structure and ``nominal`` (default: this ``x``); a
        ``nominal`` with a camera's error (six more values) describes a robot that estimates its camera."""
        x = self.x if nominal is None else np.asarray(nominal, dtype=float)
        camera = dh.split_state(x, self.n_joints)[1] is not None
        return RobotDescription(
            self.name,
            self.base,
            self.lower,
            self.upper,
            self.joint_names,
            self.tool,
            self.kinds,
            camera,
            nominal=x.copy(),
        )


@dataclass(frozen=True, kw_only=True)
class RobotDescription(Chain):
    """What the robot knows about itself: its structure and its nominal parameters (the factory model).

    The nominal model is a belief, not the truth: the parameters being estimated are a separate value
    (the estimator's), and the rendered ones only the simulator has.
    """

    nominal: Array  # flat DH state the robot believes before calibrating (its factory kinematics)


def ikin_base() -> Array:
    """iKin's root -> shoulder transform: ``H0`` times the three torso links at zero."""
    torso = dh.chain_frames(np.zeros((1, 3)), _IKIN_TORSO.ravel(), _IKIN_H0)
    return torso[0, -1]


def _limits() -> tuple[Array, Array]:
    lim = np.radians(RIGHT_ARM_LIMITS_DEG)
    return lim[:, 0].copy(), lim[:, 1].copy()


def thesis_model() -> RobotModel:
    """Table 4.1 behind iKin's base transform."""
    lower, upper = _limits()
    return RobotModel("thesis", ikin_base(), lower, upper, x=table_to_state(TABLE_4_1))


def urdf_model(path: Path = URDF_MODEL_FILE) -> RobotModel:
    """The right arm of example-robot-data's iCub URDF as a DH model (derived by :mod:`common.urdf_dh`)."""
    try:
        data = json.loads(path.read_text())
        x = np.asarray(data["dh_si"], dtype=float).ravel()
        base = np.asarray(data["base"], dtype=float)
        lower = np.asarray(data["joint_limits_rad"]["lower"], dtype=float)
        upper = np.asarray(data["joint_limits_rad"]["upper"], dtype=float)
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"cannot read the URDF-derived DH model {path}: {exc}") from exc
    finite = all(np.all(np.isfinite(a)) for a in (x, base, lower, upper))
    if x.shape != (28,) or base.shape != (4, 4) or lower.shape != (7,) or upper.shape != (7,) or not finite:
        raise ValueError(f"{path}: expected 28 finite DH values, a 4x4 base transform and 7 joint limits")
    if np.any(lower >= upper):
        raise ValueError(f"{path}: a lower joint limit is not below its upper limit")
    return RobotModel("urdf", base, lower, upper, x=x)


MODELS = {"thesis": thesis_model, "urdf": urdf_model}
# Other names a command line takes for a model: the iCub's right arm as its URDF has it (what the graphical
# setting renders), named as the left arm's preset is.
ALIASES = {"icub-right": "urdf"}


def canonical_robot(name: str) -> str:
    """The model name for ``name`` (an alias's model; any other name as given): a command line's --robot."""
    return ALIASES.get(name, name)


@cache
def get_model(name: str) -> RobotModel:
    """Look a robot model up: ``thesis`` or ``urdf`` (the iCub right arm's), a description preset
    (:mod:`common.description`: ``panda``, ``ur5``, ...) or a description's YAML file."""
    factory = MODELS.get(canonical_robot(name))
    if factory is not None:
        return factory()
    from common.description import described_model, preset_names

    if name in preset_names() or name.endswith((".yaml", ".yml")):
        return described_model(name)
    raise ValueError(
        f"unknown robot model {name!r}; choose one of {model_names()} (icub-right: urdf) or a description's YAML file"
    )


def model_names() -> list[str]:
    """Every robot a command line may name (the YAML files aside)."""
    from common.description import preset_names

    return sorted(MODELS) + preset_names()


def initial_error_widths(
    n_links: int, linear_m: float = 0.046, angular_rad: float = np.radians(54.0), kinds: Any = None
) -> Array:
    """Per-parameter width of the uniform initial-error distribution of Table 5.2 (46 mm, 54 deg; a Hayati
    link's beta is an angle)."""
    return np.where(dh.length_mask(n_links, kinds), linear_m, angular_rad)
