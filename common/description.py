"""Robot descriptions as data: a URDF, the links the chain runs between, the joints held still.

A description is a small YAML file (the presets are in ``common/data/robots/``; ``--robot FILE.yaml`` reads
any other)::

    name: panda
    urdf: example-robot-data:panda_description/urdf/panda.urdf   # or a path, relative to the YAML file
    base_link: panda_link0        # the frame the calibration measures in
    tip_link: panda_hand_tcp      # the link that carries the observed frame
    tool: {xyz: [0, 0, 0], rpy: [0, 0, 0]}   # optional: the observed frame in the tip link's (m, rad, URDF's rpy)
    hold: []                      # joints on the path kept at zero (an iCub's torso)
    markers:                      # the graphical setting: ArUco markers (DICT_4X4_50) on the observed frame
      length: 0.05                # the black square's side (m)
      poses:                      # marker id -> where it sits in the tip link's frame (m), its normal, its up
        0: {position: [0.034, 0.0, -0.075], normal: [1, 0, 0], up: [0, 0, 1]}
    camera:                       # the graphical setting: a camera fixed beside the arm, in the base frame
      position: [1.1, 0.0, 0.7]
      look_at: [0.4, 0.0, 0.3]
      up: [0, 0, 1]               # optional (default +z); width, height, fx, fy, cx, cy optional too

Its kinematic model is the chain's exact standard-DH form (:func:`common.urdf_chain.dh_from_chain`) as a
:class:`common.robots.RobotModel`: the nominal parameters a robot of this description believes. The
iCub's right arm keeps its thesis presets (``thesis``, ``urdf``) so that its results stay comparable.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from common.camera import CameraSpec, FixedCamera, look_at
from common.markers import MarkerLayout
from common.robots import RobotModel

PRESET_DIR = Path(__file__).with_name("data") / "robots"
ERD_PREFIX = "example-robot-data:"
KEYS = {"name", "urdf", "base_link", "tip_link", "tool", "hold", "markers", "camera"}
CAMERA_KEYS = {"position", "look_at", "up", "width", "height", "fx", "fy", "cx", "cy"}


def preset_names() -> list[str]:
    """The descriptions shipped with bodyschema."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _resolve_urdf(value: str, relative_to: Path) -> Path:
    if value.startswith(ERD_PREFIX):
        from common.urdf_dh import example_robot_data_file

        try:
            return example_robot_data_file("cmeel.prefix/share/example-robot-data/robots/" + value[len(ERD_PREFIX) :])
        except FileNotFoundError as exc:
            raise ValueError(f"URDF {value!r}: {exc}") from None
    else:
        path = Path(value) if Path(value).is_absolute() else relative_to / value
    if not path.is_file():
        raise ValueError(f"URDF {value!r} not found ({path})")
    return path


def load_description(source: str) -> dict[str, Any]:
    """A preset's name or a YAML file, read and checked; the URDF path resolved."""
    path = PRESET_DIR / f"{source}.yaml" if source in preset_names() else Path(source)
    if not path.is_file():
        raise ValueError(f"unknown robot {source!r}: not a preset ({', '.join(preset_names())}) nor a YAML file")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read the robot description {path}: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a robot description is a mapping of {sorted(KEYS)}")
    unknown = set(data) - KEYS
    missing = {"urdf", "base_link", "tip_link"} - set(data)
    if unknown or missing:
        raise ValueError(f"{path}: " + (f"unknown keys {sorted(unknown)}" if unknown else f"missing {sorted(missing)}"))
    for key in ("urdf", "base_link", "tip_link"):
        if not isinstance(data[key], str) or not data[key]:
            raise ValueError(f"{path}: {key} must be a non-empty string")
    hold = data.get("hold") or []
    if not isinstance(hold, list) or not all(isinstance(h, str) for h in hold):
        raise ValueError(f"{path}: hold must be a list of joint names")
    tool = np.eye(4) if data.get("tool") is None else _tool(data["tool"], path)
    markers = None if data.get("markers") is None else _markers(data["markers"], path)
    if markers is not None:  # given on the tip link, used on the observed frame
        inv = np.linalg.inv(tool)
        markers = MarkerLayout(markers.length, {mid: inv @ t for mid, t in markers.markers.items()})
    return {
        "name": str(data.get("name") or path.stem),
        "urdf": _resolve_urdf(data["urdf"], path.parent),
        "base_link": data["base_link"],
        "tip_link": data["tip_link"],
        "tool": tool,
        "hold": tuple(hold),
        "markers": markers,
        "camera": None if data.get("camera") is None else _camera(data["camera"], path),
    }


def _tool(data: Any, path: Path) -> NDArray[np.float64]:
    """The ``tool`` section: the observed frame in the tip link's frame, as a URDF origin (xyz m, rpy rad)."""
    from common.rotations import matrix_from_rpy

    if not isinstance(data, dict) or not set(data) <= {"xyz", "rpy"} or not data:
        raise ValueError(f"{path}: tool must be a mapping of xyz (m) and rpy (rad)")
    t = np.eye(4)
    t[:3, 3] = _vector(data.get("xyz", [0.0, 0.0, 0.0]), "tool xyz", path)
    rpy = _vector(data.get("rpy", [0.0, 0.0, 0.0]), "tool rpy", path)
    if np.any(np.abs(t[:3, 3]) > 2.0) or np.any(np.abs(rpy) > 2 * np.pi):
        raise ValueError(f"{path}: tool xyz must be within 2 m and rpy within 2 pi rad")
    t[:3, :3] = matrix_from_rpy(rpy)
    return t


def _vector(value: Any, what: str, path: Path, n: int = 3) -> NDArray[np.float64]:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{path}: {what} must be {n} finite numbers, not {str(value)[:40]!r}")
    return v


def _markers(data: Any, path: Path) -> MarkerLayout:
    """The ``markers`` section: each marker's pose in the tip link's frame from its position, normal and up."""
    if not isinstance(data, dict) or set(data) != {"length", "poses"}:
        raise ValueError(f"{path}: markers must be a mapping of length and poses")
    length = data["length"]
    if isinstance(length, bool) or not isinstance(length, int | float) or not 0.005 <= float(length) <= 0.5:
        raise ValueError(f"{path}: markers.length must be in 0.005..0.5 m, not {str(length)[:20]!r}")
    poses = data["poses"]
    if not isinstance(poses, dict) or not poses:
        raise ValueError(f"{path}: markers.poses must map marker ids (0..49) to poses")
    markers: dict[int, NDArray[np.float64]] = {}
    for mid, pose in poses.items():
        if isinstance(mid, bool) or not isinstance(mid, int) or not 0 <= mid < 50:
            raise ValueError(f"{path}: marker id {str(mid)[:20]!r} is not in 0..49 (DICT_4X4_50)")
        if not isinstance(pose, dict) or set(pose) != {"position", "normal", "up"}:
            raise ValueError(f"{path}: marker {mid} needs position, normal and up")
        where = f"marker {mid}"
        position = _vector(pose["position"], f"{where} position", path)
        normal, up = _vector(pose["normal"], f"{where} normal", path), _vector(pose["up"], f"{where} up", path)
        if np.linalg.norm(normal) < 1e-9:
            raise ValueError(f"{path}: {where} normal is zero")
        z = normal / np.linalg.norm(normal)
        y = up - (up @ z) * z
        if np.linalg.norm(y) < 1e-6:
            raise ValueError(f"{path}: {where} up is along its normal")
        y /= np.linalg.norm(y)
        t = np.eye(4)
        t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = np.cross(y, z), y, z, position
        markers[mid] = t
    return MarkerLayout(float(length), markers)


def _camera(data: Any, path: Path) -> FixedCamera:
    """The ``camera`` section: a camera fixed in the base frame, looking at a point."""
    if not isinstance(data, dict) or not {"position", "look_at"} <= set(data) <= CAMERA_KEYS:
        raise ValueError(
            f"{path}: camera must be a mapping of position and look_at (optional: up, width, height, fx, fy, cx, cy)"
        )
    position = _vector(data["position"], "camera position", path)
    target = _vector(data["look_at"], "camera look_at", path)
    up = _vector(data.get("up", [0.0, 0.0, 1.0]), "camera up", path)
    pinhole: dict[str, Any] = {}
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        if key in data:
            value = data[key]
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"{path}: camera {key} must be a positive number, not {str(value)[:20]!r}")
            if key in ("width", "height") and (not isinstance(value, int) or not 16 <= value <= 8192):
                raise ValueError(f"{path}: camera {key} must be a whole number of pixels in 16..8192, not {value}")
            pinhole[key] = int(value) if key in ("width", "height") else float(value)
    spec = CameraSpec(**pinhole)
    if not (0 < spec.cx < spec.width and 0 < spec.cy < spec.height):
        raise ValueError(
            f"{path}: camera cx, cy ({spec.cx}, {spec.cy}) must lie inside the {spec.width} x {spec.height} picture"
        )
    try:
        return FixedCamera(look_at(position, target, up), spec)
    except ValueError as exc:
        raise ValueError(f"{path}: camera: {exc}") from None


@cache
def described_model(source: str) -> RobotModel:
    """The nominal DH model of a description (a preset's name or a YAML file)."""
    from common.urdf_chain import ChainSpec, dh_from_chain

    d = load_description(source)
    chain = ChainSpec.of(d).chain(d["urdf"])
    form = dh_from_chain(chain)
    return RobotModel(
        d["name"],
        form.base,
        chain.lower,
        chain.upper,
        joint_names=chain.joint_names,
        tool=form.tool,
        kinds=parallel_links(form.x),
        x=form.x,
    )


def parallel_links(x: NDArray[np.float64], tolerance: float = 1e-9) -> NDArray[np.int64]:
    """Each link's form for a nominal DH state: Hayati's where the link's next axis is parallel to its own
    (``sin(alpha) = 0``; the last link's next frame is the tool's, on its own axis), standard elsewhere. At the
    nominal the two forms are the same transform (:func:`common.urdf_chain.dh_from_chain` sets such a link's
    d to 0, and its beta is 0): what changes is what a wear can move."""
    from common import dh

    table = np.asarray(x, dtype=float).reshape(-1, dh.PARAMS_PER_LINK)  # a preset's nominal: links only
    kinds = np.where(np.abs(np.sin(table[:, dh.ALPHA])) < tolerance, dh.HAYATI, dh.STANDARD).astype(np.int64)
    kinds[-1] = dh.STANDARD
    if np.any(np.abs(table[kinds == dh.HAYATI, dh.D]) > 1e-12):
        raise ValueError("a link whose next axis is parallel has a d: the chain's DH form puts it at 0")
    return kinds


def has_fixed_camera(robot: str) -> bool:
    """Whether ``robot`` is a description with markers and a fixed camera (the graphical setting's arms
    other than the iCub, whose eyes are in its head); a bad description raises ValueError."""
    from common.robots import MODELS

    if robot in MODELS:
        return False
    d = load_description(robot)
    return d["markers"] is not None and d["camera"] is not None


def described_layout(robot: str) -> MarkerLayout:
    """The markers the vision looks for on ``robot``: the iCub's hand layout for its models, else its
    description's (a ValueError where it has none)."""
    from common.markers import icub_hand_layout
    from common.robots import MODELS

    if robot in MODELS:
        return icub_hand_layout()
    layout = load_description(robot)["markers"]
    if layout is None:
        raise ValueError(f"robot {robot!r} has no markers in its description (the graphical setting needs them)")
    return layout


def described_camera(robot: str) -> FixedCamera:
    """The camera fixed beside ``robot`` (a ValueError where its description has none)."""
    camera = load_description(robot)["camera"]
    if camera is None:
        raise ValueError(f"robot {robot!r} has no camera in its description")
    return camera
