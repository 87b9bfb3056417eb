"""Any described arm rendered by SAPIEN with a camera fixed beside it (issue 15; the iCub has its own scene).

A robot description (:mod:`common.description`) with ``markers`` and a ``camera`` is all it takes: the
URDF is loaded (cleaned as SAPIEN needs it), the chain's joints are posed, the markers are drawn as textured
quads on the tip link and the camera stays where the description puts it. Nothing is simulated physically.

The *wear* moves the origins of the chain's joints after the first (seeded, uniform in +-mm and +-deg per
axis, as the iCub's): the first joint's origin is the base transform's business and the tip's attachment
the tool's, both of which the calibration's model keeps, so the worn arm is exactly a DH arm on the nominal
base and tool (:func:`worn_truth` fits and checks that table).
"""

from __future__ import annotations

import dataclasses
import tempfile
import xml.etree.ElementTree as ET
from functools import cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common import dh
from common.camera import DEFAULT_RENDERER, CameraSpec
from common.robots import RobotModel
from common.rotations import matrix_from_rpy, rpy_from_matrix, so3_exp, so3_log
from common.truth import Wear
from common.urdf_chain import ChainSpec, origin_matrix, set_origin
from common.urdf_meshes import mesh_file, y_up_collada
from components.simulator.scene import (
    MESH_COLOUR,
    SAPIEN_FROM_OPENCV,
    _pose_from_sapien,
    _pose_to_sapien,
    add_marker_quad,
    lit_scene,
    marker_quad_half,
    quad_pixels,
)

Array = NDArray[np.float64]


def clean_urdf(urdf: Path, wear: Wear | None = None, worn_joints: tuple[str, ...] = ()) -> str:
    """The URDF as SAPIEN loads it: no collision shapes (nothing is simulated), mesh paths resolved, a
    light grey for black or missing colours, Y-up meshes turned, no zero masses or inertias (PhysX refuses
    them); with ``wear`` the origins of ``worn_joints`` moved (see the module's docstring)."""
    root = ET.parse(urdf).getroot()
    for link in root.findall("link"):
        for col in link.findall("collision"):
            link.remove(col)
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is not None:
                path = mesh_file(str(mesh.get("filename", "")), urdf)
                if not path.is_file():
                    raise ValueError(f"mesh {mesh.get('filename')!r} of link {link.get('name')!r} not found ({path})")
                mesh.set("filename", str(path))
                if y_up_collada(path):
                    set_origin(visual, origin_matrix(visual.find("origin")) @ _turn_x(np.pi / 2))
            material = visual.find("material")
            if material is not None:
                for tex in material.findall("texture"):
                    material.remove(tex)
        inertial = link.find("inertial")
        if inertial is not None:
            mass = inertial.find("mass")
            if mass is not None and float(mass.get("value", "0")) <= 0.0:
                mass.set("value", "0.001")
            inertia = inertial.find("inertia")
            if inertia is not None:
                for k in ("ixx", "iyy", "izz"):
                    inertia.set(k, f"{max(abs(float(inertia.get(k, '0'))), 1e-6):g}")
                for k in ("ixy", "ixz", "iyz"):
                    inertia.set(k, "0")
    for material in root.iter("material"):
        color = material.find("color")
        if color is not None and all(float(v) < 0.05 for v in str(color.get("rgba", "0 0 0 1")).split()[:3]):
            color.set("rgba", MESH_COLOUR)
    if wear is not None:
        rng = np.random.default_rng([wear.seed, 77])
        joints = {str(j.get("name")): j for j in root.findall("joint")}
        for name in worn_joints:
            joint = joints.get(name)
            if joint is None:
                raise ValueError(f"joint {name!r} not in {urdf.name}")
            t = origin_matrix(joint.find("origin"))
            t[:3, 3] += rng.uniform(-1, 1, 3) * wear.mm * 1e-3
            rpy = rpy_from_matrix(t[:3, :3]) + np.radians(rng.uniform(-1, 1, 3) * wear.deg)
            t[:3, :3] = matrix_from_rpy(rpy)
            set_origin(joint, t)
    return ET.tostring(root, encoding="unicode")


def _turn_x(angle: float) -> Array:
    t = np.eye(4)
    t[:3, :3] = so3_exp(np.array([angle, 0.0, 0.0]))
    return t


def worn_truth(nominal: RobotModel, urdf: Path, spec: ChainSpec) -> RobotModel:
    """The DH table of the (worn) URDF's chain ``spec`` (to the observed frame, its tool included) on
    ``nominal``'s base and tool, fitted to Pinocchio's kinematics and checked to 1e-9 m / rad at fresh
    configurations."""
    from scipy.optimize import least_squares

    chain = spec.chain(urdf)
    rng = np.random.default_rng(0)
    q_fit = nominal.random_joints(rng, 300)
    target = chain.fk(q_fit)

    def residual(x: Array) -> Array:
        t = dh.forward_kinematics(q_fit, x, nominal.base, nominal.tool, nominal.kinds)
        rot = so3_log(np.swapaxes(target[:, :3, :3], -1, -2) @ t[:, :3, :3])
        return np.concatenate([(t[:, :3, 3] - target[:, :3, 3]).ravel(), rot.ravel()])

    sol = least_squares(residual, nominal.x, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=4000)
    q = nominal.random_joints(rng, 500)
    ours, theirs = dh.forward_kinematics(q, sol.x, nominal.base, nominal.tool, nominal.kinds), chain.fk(q)
    pos = float(np.abs(ours[:, :3, 3] - theirs[:, :3, 3]).max())
    rot = float(np.abs(ours[:, :3, :3] - theirs[:, :3, :3]).max())
    if pos > 1e-9 or rot > 1e-9:
        raise ValueError(f"the worn {nominal.name} is not a DH arm on its nominal base and tool ({pos:.2g} m off)")
    return dataclasses.replace(nominal, name=f"{nominal.name}-worn", x=sol.x)


def camera_truth(robot: str, wear: Wear | None) -> tuple[Array, Array]:
    """Where the scene's camera really is (camera -> base) and ``E``, the root frame as that camera shows it
    to a robot that believes its description (``E = T_described T_true^-1``, common.dh)."""
    from common.description import described_camera

    described = described_camera(robot).t_base_cam
    true = described if wear is None else described @ wear.camera_offset()
    return true, described @ np.linalg.inv(true)


@cache
def described_truth(robot: str, wear: Wear | None) -> RobotModel:
    """The DH model of the arm the scene renders for description ``robot`` (its nominal model unworn),
    seen through its camera: its state ends in the camera's error (zero where the camera is where described),
    which is what the metrics compare an estimate against (a hand pose as the camera reports it)."""
    from common import dh
    from common.description import described_model, load_description

    nominal = described_model(robot)
    camera = dh.camera_error(camera_truth(robot, wear)[1])
    if wear is None:
        return nominal.with_camera(camera)
    d = load_description(robot)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "worn.urdf"
        path.write_text(clean_urdf(d["urdf"], wear, nominal.joint_names[1:]))
        model = worn_truth(nominal, path, ChainSpec.of(d))
    return dataclasses.replace(model, name=f"{nominal.name}-worn-{wear.seed}").with_camera(camera)


class ArmScene:
    """One SAPIEN scene with a described arm, its markers on the tip link and one fixed camera."""

    def __init__(self, robot: str, wear: Wear | None = None, shader: str = DEFAULT_RENDERER) -> None:
        from common.description import described_model, load_description

        d = load_description(robot)
        if d["markers"] is None or d["camera"] is None:
            raise ValueError(f"robot {robot!r}: the graphical setting needs its description's markers and camera")
        self.layout, self.camera = d["markers"], d["camera"]
        nominal = described_model(robot)
        self._tmp = tempfile.TemporaryDirectory(prefix="bodyschema-arm-")
        self.urdf = Path(self._tmp.name) / f"{d['name']}_render.urdf"
        self.urdf.write_text(clean_urdf(d["urdf"], wear, nominal.joint_names[1:]))
        self.scene, self.robot = lit_scene(self.urdf, shader)
        self._tmp.cleanup()  # read (see components.simulator.scene.IcubScene)
        names = [j.name for j in self.robot.get_active_joints()]
        missing = [n for n in nominal.joint_names if n not in names]
        if missing:
            raise ValueError(f"joints {missing} of {robot!r} are not movable in its rendered URDF")
        self.arm_index = np.array([names.index(n) for n in nominal.joint_names])
        self.qpos = np.zeros(len(names))
        links = {link.name: link for link in self.robot.get_links()}
        for name in (d["base_link"], d["tip_link"]):
            if name not in links:
                raise ValueError(f"link {name!r} of {robot!r} is not in its rendered URDF (merged by the loader?)")
        self.base_link, self.tip_link, self.tool = links[d["base_link"]], links[d["tip_link"]], d["tool"]
        self.mount = np.eye(4)
        self.markers = {mid: add_marker_quad(self.scene, mid, self.layout.length) for mid in self.layout.markers}
        self.quad_half = marker_quad_half(self.layout.length)
        spec: CameraSpec = self.camera.spec
        self.cam = self.scene.add_camera("camera", spec.width, spec.height, 1.0, spec.near, spec.far)
        self.cam.set_focal_lengths(spec.fx, spec.fy)
        self.cam.set_principal_point(spec.cx + 0.5, spec.cy + 0.5)
        self.renders = {"camera": 0}

    def set_arm(self, q_arm: Array, mount: Array | None = None) -> None:
        """Pose the chain's joints (as given) and move the markers with the tip (``mount``: a tool change)."""
        self.qpos[self.arm_index] = q_arm
        self.mount = np.eye(4) if mount is None else np.asarray(mount, dtype=float)
        self.robot.set_qpos(self.qpos.astype(np.float32))
        t_world_observed = self.t_world_base() @ self.observed_pose()
        for mid, entity in self.markers.items():
            entity.set_pose(_pose_to_sapien(t_world_observed @ self.layout.markers[mid]))

    def t_world_base(self) -> Array:
        return _pose_from_sapien(self.base_link.entity_pose)

    def observed_pose(self) -> Array:
        """The observed frame (the tip link moved by the description's tool, then by the mount) in the base
        frame: the renderer's own truth."""
        tip = _pose_from_sapien(self.tip_link.entity_pose)
        return np.linalg.inv(self.t_world_base()) @ tip @ self.tool @ self.mount

    def render(self, t_base_cam: Array, eye: str = "camera") -> NDArray[np.uint8]:
        """RGB image (H, W, 3) of the camera at ``t_base_cam`` (OpenCV axes, camera -> base)."""
        t = self.t_world_base() @ t_base_cam
        t[:3, :3] = t[:3, :3] @ SAPIEN_FROM_OPENCV
        self.cam.entity.set_pose(_pose_to_sapien(t))
        self.scene.update_render()
        self.cam.take_picture()
        self.renders["camera"] += 1
        rgba = self.cam.get_picture("Color")
        return (np.clip(rgba[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def marker_pixels(
        self, t_base_cam: Array, intrinsics: Array, eye: str = "camera", t_observed: Array | None = None
    ) -> dict[int, tuple[int, int]]:
        """Per marker of the last render: (pixels it shows, pixels its quad would cover unhidden)."""
        observed = self.observed_pose() if t_observed is None else t_observed
        seg = self.cam.get_picture("Segmentation")[..., 1]
        return quad_pixels(seg, self.markers, self.layout, observed, t_base_cam, intrinsics, self.quad_half)

    def close(self) -> None:
        self._tmp.cleanup()


def rendered_truth(robot: str, wear: Wear | None) -> RobotModel:
    """The DH model of the arm the graphical setting renders for ``robot``: the iCub's URDF arm (``urdf``,
    worn or not) or a described arm with a camera beside it."""
    if robot == "urdf":
        from components.simulator.graphical import truth_model

        return truth_model(wear)
    return described_truth(robot, wear)
