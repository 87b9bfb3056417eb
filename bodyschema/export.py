"""Export a calibrated arm: a DH table with units and standard deviations (YAML / JSON), an iKin-style
parameter block, and a copy of the iCub URDF whose right arm follows the calibrated DH model.

The URDF rewrite keeps every link's visuals, collisions and inertias where the calibrated geometry puts
them. Each right-arm link group (the links rigidly attached between two arm joints) is attached to its DH
frame by the transform it has in the nominal model; the calibrated DH frames then place the groups. The
arm joints become rotations about z of their DH frame (a URDF joint turns about an axis through its
child's origin, which the calibrated geometry generally moves off the nominal axis), so each arm joint's
child link gets a new frame on the axis, and what hangs on that link is re-expressed in it.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from common import dh, robots, urdf_dh
from common.model_io import dh_table, ikin_block
from common.rotations import rpy_from_matrix
from common.runtime import write_text_atomic
from common.urdf_chain import ChainSpec, origin_matrix, set_origin

Array = NDArray[np.float64]


def write_dh(table: dict[str, Any], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    yml, js = out_dir / "dh.yaml", out_dir / "dh.json"
    write_text_atomic(yml, yaml.safe_dump(table, sort_keys=False))
    write_text_atomic(js, json.dumps(table, indent=2) + "\n")
    return [yml, js]


def _link_of(joint: ET.Element, tag: str) -> str:
    """The ``link`` attribute of a joint's ``parent`` or ``child`` element."""
    el = joint.find(tag)
    name = None if el is None else el.get("link")
    if name is None:
        raise ValueError(f"URDF joint {joint.get('name')!r} has no {tag} link")
    return name


def calibrated_urdf(
    model: robots.RobotModel,
    x: Array,
    urdf_in: Path | None = None,
    nominal: robots.RobotModel | None = None,
    arm_joints: tuple[str, ...] = robots.RIGHT_ARM_JOINTS,
    base_link: str | None = None,
) -> str:
    """The URDF (default the iCub's) with the chain of ``arm_joints`` moved to the calibrated DH model
    ``(model.base, x)``; ``nominal`` is the DH form of that URDF's chain (default the iCub right arm's), both
    relative to ``base_link`` (default the URDF's root)."""
    import pinocchio as pin

    path = urdf_in or urdf_dh.icub_urdf_path()
    tree = ET.parse(path)
    root = tree.getroot()
    joints = {str(j.get("name")): j for j in root.findall("joint")}
    links = {str(link.get("name")): link for link in root.findall("link")}
    children: dict[str, list[ET.Element]] = {}
    for j in joints.values():
        children.setdefault(_link_of(j, "parent"), []).append(j)

    pmodel = pin.buildModelFromUrdf(str(path))
    pdata = pmodel.createData()
    pin.framesForwardKinematics(pmodel, pdata, pin.neutral(pmodel))

    def world_old(link: str) -> Array:
        return np.asarray(pdata.oMf[pmodel.getFrameId(link)].homogeneous)

    nominal = nominal or robots.urdf_model(robots.URDF_MODEL_FILE)
    n = len(arm_joints)
    # The DH models are relative to the base link; the links' poses below are in the URDF's root frame.
    w_base = np.eye(4) if base_link is None else world_old(base_link)
    f_nom = w_base @ dh.chain_frames(np.zeros((1, n)), nominal.x, nominal.base, nominal.kinds)[0]
    f_cal = w_base @ dh.chain_frames(np.zeros((1, n)), x, model.base, model.kinds)[0]
    arm = list(arm_joints)
    arm_child = {_link_of(joints[n], "child"): i for i, n in enumerate(arm)}

    # World pose at q = 0 of every link under the arm in the calibrated model, and the new frames.
    w_new: dict[str, Array] = {}
    elements_shift: dict[str, Array] = {}

    def place(link: str, group: int) -> None:
        c = np.linalg.inv(f_nom[group + 1]) @ world_old(link)  # how the link hangs on its DH frame
        w = f_cal[group + 1] @ c
        if link in arm_child:
            frame = f_cal[group]  # on the joint axis, z along it
            elements_shift[link] = np.linalg.inv(frame) @ w
            w = frame
        w_new[link] = w
        for j in children.get(link, []):
            child = _link_of(j, "child")
            place(child, arm_child.get(child, group))

    place(_link_of(joints[arm[0]], "child"), 0)
    for link, shift in elements_shift.items():
        for tag in ("inertial", "visual", "collision"):
            for el in links[link].findall(tag):
                set_origin(el, shift @ origin_matrix(el.find("origin")))
    for name, j in joints.items():
        parent = _link_of(j, "parent")
        child = _link_of(j, "child")
        if child not in w_new:
            continue
        w_parent = w_new.get(parent)
        if w_parent is None:
            w_parent = world_old(parent)
        set_origin(j, np.linalg.inv(w_parent) @ w_new[child])
        if name in arm:
            axis = j.find("axis")
            if axis is None:
                axis = ET.SubElement(j, "axis")
            axis.set("xyz", "0 0 1")
    ET.indent(tree)
    return ET.tostring(root, encoding="unicode")


# The iCub right arm's chain in its URDF, as (base link, tip link, joints held): what urdf_dh.PinocchioArm is.
ICUB_RIGHT_CHAIN = ChainSpec("root_link", urdf_dh.HAND_FRAME, ("torso_pitch", "torso_roll", "torso_yaw"))


def check_urdf(
    urdf_path: Path,
    model: robots.RobotModel,
    x: Array,
    n: int = 1000,
    seed: int = 0,
    chain: ChainSpec = ICUB_RIGHT_CHAIN,
) -> tuple[float, float]:
    """Max position (m) and rotation (rad) difference between the URDF (Pinocchio) and the DH model;
    ``chain``: where the arm runs in that URDF, its observed frame included (a description's
    ``ChainSpec.of``)."""
    q = model.random_joints(np.random.default_rng(seed), n)
    fk = chain.chain(urdf_path).fk(q)
    pos, rot = urdf_dh.pose_errors(fk, dh.forward_kinematics(q, x, model.base, model.tool, model.kinds))
    return float(pos.max()), float(rot.max())


def joint_origins(urdf_text: str, names: set[str] | None = None) -> dict[str, dict[str, list[float]]]:
    """The origins (xyz m, rpy rad) and axes of the joints ``names`` (default all) in a URDF: the overlay for
    xacro users."""
    root = ET.fromstring(urdf_text)
    out: dict[str, dict[str, list[float]]] = {}
    for j in root.findall("joint"):
        name = str(j.get("name"))
        if names is not None and name not in names:
            continue
        t = origin_matrix(j.find("origin"))
        entry = {"xyz": [float(v) for v in t[:3, 3]], "rpy": [float(v) for v in rpy_from_matrix(t[:3, :3])]}
        axis = j.find("axis")
        if axis is not None:
            entry["axis"] = [float(v) for v in str(axis.get("xyz", "1 0 0")).split()]
        out[name] = entry
    return out


def export_all(
    model: robots.RobotModel,
    x: Array,
    cov: Array | None,
    out_dir: Path,
    robot: str | None = None,
    camera_pose: Array | None = None,
) -> dict[str, Any]:
    """Write dh.yaml, dh.json, ikin.ini, the calibrated URDF and the joint-origin overlay; check the URDF.

    ``robot`` is the run's robot setting: a description (a preset or a YAML file) exports that URDF's chain;
    the iCub right arm's models (``thesis``, ``urdf``, the default) the iCub URDF. A state with a fixed
    camera's error (common.dh) exports the links as the arm and the camera's calibrated pose on its own
    (camera.yaml): the error is the camera's, not the arm's; ``camera_pose`` is the pose that error is
    relative to (a dataset's; default the robot description's camera)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = write_dh(dh_table(model, x, cov), out_dir)
    x, camera = dh.split_state(x, model.n_joints)
    if camera is not None:
        written.append(write_camera(camera, _camera_reference(robot, camera_pose), out_dir))
    described = robot is not None and robot not in robots.MODELS
    if described:
        from common.description import described_model, load_description

        d = load_description(str(robot))
    ikin: Path | None = None  # iKin's links are standard DH: a Hayati link's beta is no D
    if not np.any(model.kinds == dh.HAYATI):
        ikin = out_dir / "ikin.ini"
        write_text_atomic(ikin, ikin_block(model, x, d["tool"] if described else None))
    if not described:
        source = urdf_dh.icub_urdf_path()
        text = calibrated_urdf(model, x, source)
        urdf, chain, names = out_dir / "icub_calibrated.urdf", ICUB_RIGHT_CHAIN, set(robots.RIGHT_ARM_JOINTS)
    else:
        source = d["urdf"]
        text = calibrated_urdf(model, x, source, described_model(robot), model.joint_names, d["base_link"])
        urdf, chain = out_dir / f"{d['name']}_calibrated.urdf", ChainSpec.of(d)
        names = set(model.joint_names)
    write_text_atomic(urdf, text)
    overlay = out_dir / "joint_origins.yaml"
    # Every joint whose origin the calibration rewrote (the arm's, and the fixed ones hanging on its links).
    changed = names | _rewritten(text, Path(source).read_text())
    write_text_atomic(overlay, yaml.safe_dump({"joints": joint_origins(text, changed)}, sort_keys=True))
    pos, rot = check_urdf(urdf, model, x, chain=chain)
    return {
        "files": [str(p) for p in [*written, ikin, urdf, overlay] if p is not None],
        "urdf_check": {"max_pos_m": pos, "max_rot_rad": rot},
    }


def _camera_reference(robot: str | None, camera_pose: Array | None) -> Array | None:
    """The camera pose a state's camera error is relative to: the run's own (a dataset's), else the robot
    description's camera, else None (unknown: the error alone is written)."""
    if camera_pose is not None:
        return np.asarray(camera_pose, dtype=float).reshape(4, 4)
    from common.description import has_fixed_camera

    if robot is None or robot in robots.MODELS or not has_fixed_camera(robot):
        return None
    from common.description import described_camera

    return described_camera(robot).t_base_cam


def write_camera(camera: Array, reference: Array | None, out_dir: Path) -> Path:
    """camera.yaml: where the calibration puts the fixed camera (camera -> base, OpenCV axes), from its
    estimated error ``E`` and the pose ``T`` the robot believed (``reference``): ``T_calibrated = E^-1 T``
    (common.dh); without a reference, the error alone."""
    from common.rotations import rpy_from_matrix

    e = dh.camera_transform(camera)
    data: dict[str, Any] = {
        "frame": "camera -> base (OpenCV axes: x right, y down, z forward)",
        "error": {
            "convention": "E = [exp(r) | t]: the root frame as the camera showed it; calibrated = E^-1 believed",
            "t_m": camera[:3].tolist(),
            "r_rad": camera[3:6].tolist(),
        },
    }
    if reference is not None:
        calibrated = np.linalg.inv(e) @ reference
        data["believed"] = {"xyz": reference[:3, 3].tolist(), "rpy": rpy_from_matrix(reference[:3, :3]).tolist()}
        data["calibrated"] = {
            "xyz": calibrated[:3, 3].tolist(),
            "rpy": rpy_from_matrix(calibrated[:3, :3]).tolist(),
            "matrix": calibrated.tolist(),
        }
    data.update(
        {
            "note": "a turn about link 0's axis and a shift along it cannot be told from link 0's offset and d with "
            "one fixed camera: the calibration splits them by their priors, and the arm and the camera together "
            "are what it measured",
        }
    )
    path = out_dir / "camera.yaml"
    write_text_atomic(path, yaml.safe_dump(data, sort_keys=False))
    return path


def _rewritten(new_text: str, old_text: str) -> set[str]:
    """The joints whose origin differs between two URDFs (by more than 1e-12), or that only the new one has."""
    new_o = joint_origins(new_text)
    old_o = joint_origins(old_text)
    return {
        n
        for n in new_o
        if n not in old_o
        or not np.allclose(new_o[n]["xyz"], old_o[n]["xyz"], atol=1e-12)
        or not np.allclose(new_o[n]["rpy"], old_o[n]["rpy"], atol=1e-12)
    }
