"""The graphical setting's world (thesis 4.3, 4.5.2): the iCub of example-robot-data rendered by SAPIEN.

The whole body is loaded (so that it can hide the hand), the right arm is set to the commanded joints,
two ArUco markers are drawn as textured quads on the palm and the back of the hand, and an eye camera
in the head looks at a fixation point. Nothing is simulated physically: the articulation is posed and
rendered, which is what the calibration needs and costs no physics step.

SAPIEN's URDF loader refuses the URDF as shipped (empty ``<texture/>`` tags, zero inertias of the frame
links, ``package://`` mesh paths), and its material colours are black; :func:`render_urdf` writes a
cleaned copy. The optional *wear* perturbs the arm's joint origins in that copy (seeded), so that the
rendered arm differs from the nominal model, as a real robot's does; a :class:`JointShift` moves one joint
origin on top of that (a link made longer, issue 11), and a *mount* transform moves the markers and the
observed frame on the hand (the tool change).
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.camera import DEFAULT_RENDERER, RENDERERS, CameraSpec
from common.markers import DICTIONARY, MarkerLayout
from common.robots import RIGHT_ARM_JOINTS
from common.rotations import matrix_from_rpy, rpy_from_matrix, so3_exp
from common.truth import Wear
from common.urdf_dh import icub_urdf_path

Array = NDArray[np.float64]

PACKAGE_PREFIX = "package://example-robot-data/robots/icub_description/"
HAND_LINK = "r_hand"
# r_hand -> r_hand_dh_frame, the URDF's fixed joint (read from the file at load time).
MESH_COLOUR = "0.78 0.78 0.80 1"
# Axes of a SAPIEN camera (x forward, y left, z up) in OpenCV camera axes (x right, y down, z forward).
SAPIEN_FROM_OPENCV = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class JointShift:
    """One arm joint's origin moved by ``xyz`` (metres, in its parent link's frame): what is after it moves."""

    joint: str
    xyz: tuple[float, float, float]


def _clean_urdf_text(text: str, mesh_root: Path) -> str:
    # Collision shapes are not needed (nothing is simulated) and only slow the loading down.
    text = re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)
    text = re.sub(r"<texture\s*/>", "", text)
    text = re.sub(r'<color rgba="[^"]*"\s*/>', f'<color rgba="{MESH_COLOUR}" />', text)
    text = text.replace(PACKAGE_PREFIX, str(mesh_root) + "/")
    # PhysX refuses zero masses and inertias (the frame links have them); nothing here is simulated.
    text = re.sub(r'<mass value="0(\.0*)?"\s*/>', '<mass value="0.001" />', text)

    def fix_inertia(m: re.Match[str]) -> str:
        vals = {k: float(v) for k, v in re.findall(r'(i[xyz]{2})="([^"]*)"', m.group(0))}
        diag = {k: max(abs(vals.get(k, 0.0)), 1e-6) for k in ("ixx", "iyy", "izz")}
        return '<inertia ixx="{ixx:g}" ixy="0" ixz="0" iyy="{iyy:g}" iyz="0" izz="{izz:g}" />'.format(**diag)

    text = re.sub(r"<inertia [^>]*/>", fix_inertia, text)

    # The .dae files are Y-up; SAPIEN's importer ignores the declaration, so the Y-up -> Z-up turn
    # (+90 deg about x) goes into every visual origin instead.
    def turn_visual(m: re.Match[str]) -> str:
        rpy = np.array([float(v) for v in m.group(2).split()])
        rot = matrix_from_rpy(rpy) @ so3_exp(np.array([np.pi / 2, 0.0, 0.0]))
        return m.group(1) + " ".join(f"{v:.9g}" for v in rpy_from_matrix(rot)) + '"'

    return re.sub(r'(<visual>\s*<origin xyz="[^"]*" rpy=")([^"]*)"', turn_visual, text)


def _apply_wear(text: str, wear: Wear) -> str:
    rng = np.random.default_rng([wear.seed, 77])
    for name in RIGHT_ARM_JOINTS[1:]:  # the first joint's origin is the base transform's business
        pattern = re.compile(rf'(<joint name="{name}" type="revolute">\s*<origin xyz=")([^"]*)(" rpy=")([^"]*)"')
        m = pattern.search(text)
        if m is None:
            raise ValueError(f"joint {name} not found in the URDF")
        xyz = np.array([float(v) for v in m.group(2).split()]) + rng.uniform(-1, 1, 3) * wear.mm * 1e-3
        rpy = np.array([float(v) for v in m.group(4).split()]) + np.radians(rng.uniform(-1, 1, 3) * wear.deg)
        new = m.group(1) + " ".join(f"{v:.9g}" for v in xyz) + m.group(3) + " ".join(f"{v:.9g}" for v in rpy) + '"'
        text = text[: m.start()] + new + text[m.end() :]
    return text


def _apply_shift(text: str, shift: JointShift) -> str:
    pattern = re.compile(rf'(<joint name="{re.escape(shift.joint)}" type="revolute">\s*<origin xyz=")([^"]*)"')
    m = pattern.search(text)
    if m is None:
        raise ValueError(f"joint {shift.joint} not found in the URDF")
    xyz = np.array([float(v) for v in m.group(2).split()]) + np.asarray(shift.xyz, dtype=float)
    return text[: m.start()] + m.group(1) + " ".join(f"{v:.17g}" for v in xyz) + '"' + text[m.end() :]


def render_urdf(out_dir: Path, wear: Wear | None = None, shift: JointShift | None = None) -> Path:
    """Write the cleaned (optionally worn, then shifted) iCub URDF into ``out_dir``; meshes stay where they are."""
    src = icub_urdf_path()
    text = _clean_urdf_text(src.read_text(), src.parent.parent)
    if wear is not None:
        text = _apply_wear(text, wear)
    if shift is not None:
        text = _apply_shift(text, shift)
    name = "icub_render" if wear is None else f"icub_worn_{wear.seed}"
    out = Path(out_dir) / (name + ("" if shift is None else "_changed") + ".urdf")
    out.write_text(text)
    return out


def hand_frame_offset(urdf_text: str) -> Array:
    """The fixed transform r_hand -> r_hand_dh_frame from the URDF."""
    m = re.search(
        r'<joint name="r_hand_dh_frame_fixed_joint" type="fixed">\s*<origin xyz="([^"]*)" rpy="([^"]*)"', urdf_text
    )
    if m is None:
        raise ValueError("r_hand_dh_frame_fixed_joint not in the URDF")
    t = np.eye(4)
    t[:3, :3] = matrix_from_rpy([float(v) for v in m.group(2).split()])
    t[:3, 3] = [float(v) for v in m.group(1).split()]
    return t


def marker_texture(marker_id: int, side: int) -> NDArray[np.uint8]:
    """RGBA image of a marker with its white quiet zone (one cell wide on each side)."""
    import cv2

    border = side // 6
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(DICTIONARY), marker_id, side)
    tile = np.full((side + 2 * border, side + 2 * border), 255, np.uint8)
    tile[border : border + side, border : border + side] = marker
    rgba = np.empty((*tile.shape, 4), np.uint8)
    rgba[..., :3] = tile[..., None]
    rgba[..., 3] = 255
    return rgba


def _pose_to_sapien(t: Array):
    import sapien

    return sapien.Pose(np.asarray(t, dtype=np.float32))


def _pose_from_sapien(pose) -> Array:
    return np.asarray(pose.to_transformation_matrix(), dtype=float)


LIT_SHADER = Path(__file__).with_name("shaders") / "lit"


def shader_dir(renderer: str) -> str:
    """SAPIEN's camera shader directory for a renderer name.

    ``sapien``: SAPIEN's deferred pipeline (image-based light, shadow-capable, three passes). ``lit`` (the
    default): ours (``shaders/lit``), one forward pass of the scene's ambient and directional lights on
    Lambertian surfaces (no shadows are cast here and the markers are matte; what it leaves out is SAPIEN's
    image-based light and specular term, so its frames are darker, the background black instead of grey);
    on lavapipe the colour picture costs a third to a half of SAPIEN's (``bodyschema bench``), with the markers found
    as often and measured as well (``bodyschema vision-accuracy --renderer``, docs/graphical/renderer.md).
    Another value is a shader directory.
    """
    if renderer == "sapien":
        return "default"  # SAPIEN's own name for its deferred pipeline
    if renderer == "lit":
        if not (LIT_SHADER / "gbuffer.frag").is_file():
            raise ValueError(f"the lit renderer's shaders are missing from {LIT_SHADER} (a broken install)")
        return str(LIT_SHADER)
    if Path(renderer).is_dir():
        return renderer
    raise ValueError(f"renderer must be one of {', '.join(RENDERERS)} or a shader directory, not {renderer[:60]!r}")


# The lights of every rendered scene; the lit shader (shaders/lit/gbuffer.frag) holds the same as constants.
AMBIENT_LIGHT = (0.45, 0.45, 0.45)
DIRECTIONAL_LIGHTS = (((0.6, 0.3, -1.0), (0.9, 0.9, 0.9)), ((-0.4, -0.5, -0.3), (0.35, 0.35, 0.35)))


def lit_scene(urdf: Path, shader: str) -> tuple[Any, Any]:
    """A SAPIEN scene with the lights every rendered setting uses and the (cleaned) URDF loaded, its root
    fixed at the origin: ``(scene, articulation)``."""
    import sapien

    sapien.render.set_log_level("error")
    # Set every time: the shader directory is SAPIEN's global, and the cameras added later take it.
    sapien.render.set_camera_shader_dir(shader_dir(shader))
    scene = sapien.Scene()
    scene.set_ambient_light(list(AMBIENT_LIGHT))
    for direction, colour in DIRECTIONAL_LIGHTS:
        scene.add_directional_light(list(direction), list(colour))
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    robot = loader.load(str(urdf))
    robot.set_root_pose(sapien.Pose())
    return scene, robot


QUAD_TILE = 240  # marker texture side (px); the quiet zone adds a sixth on each side


def marker_quad_half(length: float) -> float:
    """Half the side of a marker's quad (the marker of side ``length`` and its quiet zone)."""
    return length / 2 * (QUAD_TILE + 2 * (QUAD_TILE // 6)) / QUAD_TILE


def add_marker_quad(scene: Any, marker_id: int, length: float) -> Any:
    """A textured quad of marker ``marker_id`` (side ``length``, with its quiet zone) added to a SAPIEN scene;
    its entity, posed by the caller."""
    import sapien

    tile = marker_texture(marker_id, QUAD_TILE)
    h = marker_quad_half(length)
    vertices = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float32)
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    normals = np.tile(np.array([[0, 0, 1]], np.float32), (4, 1))
    triangles = np.array([[0, 3, 2], [0, 2, 1]], np.uint32)
    material = sapien.render.RenderMaterial(base_color=[1, 1, 1, 1], roughness=0.9, specular=0.1)
    material.base_color_texture = sapien.render.RenderTexture2D(tile, "R8G8B8A8Unorm", filter_mode="linear")
    shape = sapien.render.RenderShapeTriangleMesh(vertices, triangles, normals, uvs, material)
    body = sapien.render.RenderBodyComponent()
    body.attach(shape)
    entity = sapien.Entity()
    entity.add_component(body)
    entity.name = f"marker_{marker_id}"
    scene.add_entity(entity)
    return entity


def quad_pixels(
    seg: Any,
    markers: dict[int, Any],
    layout: MarkerLayout,
    t_observed: Array,
    t_root_cam: Array,
    intrinsics: Array,
    quad_half: float,
) -> dict[int, tuple[int, int]]:
    """Per marker: (pixels the segmentation ``seg`` shows of its entity, pixels its quad would cover if
    nothing hid it), the quad's corners projected from the observed frame ``t_observed``."""
    import cv2

    h_img, w_img = seg.shape
    fx, fy, cx, cy = intrinsics
    cam_from_root = np.linalg.inv(t_root_cam)
    a = quad_half
    quad = np.array([[-a, a, 0, 1], [a, a, 0, 1], [a, -a, 0, 1], [-a, -a, 0, 1]], dtype=float).T
    out = {}
    for mid, entity in markers.items():
        shown = int((seg == entity.per_scene_id).sum())
        corners = cam_from_root @ t_observed @ layout.markers[mid] @ quad
        if np.any(corners[2] <= 1e-3):
            out[mid] = (shown, 0)
            continue
        uv = np.stack([fx * corners[0] / corners[2] + cx, fy * corners[1] / corners[2] + cy], axis=1)
        mask = np.zeros((h_img, w_img), np.uint8)
        cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1)
        out[mid] = (shown, int(mask.sum()))
    return out


class IcubScene:
    """One SAPIEN scene with the posed iCub, the two hand markers and the right (and left) eye camera."""

    def __init__(
        self,
        layout: MarkerLayout,
        camera: CameraSpec | None = None,
        wear: Wear | None = None,
        shader: str = DEFAULT_RENDERER,
        work_dir: Path | None = None,
        shift: JointShift | None = None,
    ) -> None:

        camera = camera or CameraSpec()
        self.camera_spec = camera
        self.layout = layout
        self.mount = np.eye(4)  # observed frame (and markers) in r_hand_dh_frame: moved by a tool change
        self._tmp = tempfile.TemporaryDirectory(prefix="bodyschema-scene-")
        self.urdf = render_urdf(Path(work_dir or self._tmp.name), wear, shift)
        self.t_hand_link_dh = hand_frame_offset(self.urdf.read_text())
        self.scene, self.robot = lit_scene(self.urdf, shader)
        # SAPIEN has read the URDF (its meshes are the description's own files), so the folder goes now: at
        # exit it would not, in an experiment's worker, which is terminated (133 were left under /tmp).
        self._tmp.cleanup()
        names = [j.name for j in self.robot.get_active_joints()]
        self.arm_index = np.array([names.index(n) for n in RIGHT_ARM_JOINTS])
        self.neck_index = np.array([names.index(n) for n in ("neck_pitch", "neck_roll", "neck_yaw")])
        self.qpos = np.zeros(len(names))
        links = {link.name: link for link in self.robot.get_links()}
        self.hand_link = links[HAND_LINK]
        self.head_link = links["head"]
        self.markers = {mid: add_marker_quad(self.scene, mid, layout.length) for mid in layout.markers}
        self.quad_half = marker_quad_half(layout.length)
        self.cameras = {
            eye: self.scene.add_camera(f"{eye}_eye", camera.width, camera.height, 1.0, camera.near, camera.far)
            for eye in ("right", "left")
        }
        self.renders = dict.fromkeys(self.cameras, 0)  # pictures taken per eye (MarkerPixels checks its own)
        for cam in self.cameras.values():
            cam.set_focal_lengths(camera.fx, camera.fy)
            cam.set_principal_point(camera.cx + 0.5, camera.cy + 0.5)

    def set_arm(self, q_arm: Array, neck: Array | None = None, mount: Array | None = None) -> None:
        """Pose the right arm (and the neck: pitch, roll, yaw) and move the markers with the hand.

        ``q_arm`` is rendered as given (no clipping: a changed joint offset may take it past a limit).
        ``mount`` is where the markers' mount puts the observed frame in r_hand_dh_frame (None: there).
        """
        self.qpos[self.arm_index] = q_arm
        if neck is not None:
            self.qpos[self.neck_index] = neck
        self.mount = np.eye(4) if mount is None else np.asarray(mount, dtype=float)
        self.robot.set_qpos(self.qpos.astype(np.float32))
        t_observed = self.observed_pose()
        for mid, entity in self.markers.items():
            entity.set_pose(_pose_to_sapien(t_observed @ self.layout.markers[mid]))

    def hand_pose(self) -> Array:
        """The rendered hand frame (r_hand_dh_frame) in the root frame: the renderer's own truth."""
        return _pose_from_sapien(self.hand_link.entity_pose) @ self.t_hand_link_dh

    def observed_pose(self) -> Array:
        """The frame the markers are laid out in (the hand frame, moved by the mount): what the vision sees."""
        return self.hand_pose() @ self.mount

    def head_pose(self) -> Array:
        return _pose_from_sapien(self.head_link.entity_pose)

    def render(self, t_root_cam: Array, eye: str = "right") -> NDArray[np.uint8]:
        """RGB image (H, W, 3) of the camera at ``t_root_cam`` (OpenCV axes, camera -> root)."""
        cam = self.cameras[eye]
        t = t_root_cam.copy()
        t[:3, :3] = t_root_cam[:3, :3] @ SAPIEN_FROM_OPENCV
        cam.entity.set_pose(_pose_to_sapien(t))
        self.scene.update_render()
        cam.take_picture()
        self.renders[eye] += 1
        rgba = cam.get_picture("Color")
        return (np.clip(rgba[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def marker_pixels(
        self, t_root_cam: Array, intrinsics: Array, eye: str = "right", t_observed: Array | None = None
    ) -> dict[int, tuple[int, int]]:
        """Per marker of the last :meth:`render`: (pixels it shows, pixels its quad would cover unhidden).

        The first from the renderer's segmentation, the second by filling the quad's projected corners;
        where the first falls short of the second, the body hides the marker. For evaluation only (truth).
        ``t_observed``: the observed frame as it was rendered (default: as the scene is posed now).
        """
        observed = self.observed_pose() if t_observed is None else t_observed
        seg = self.cameras[eye].get_picture("Segmentation")[..., 1]
        return quad_pixels(seg, self.markers, self.layout, observed, t_root_cam, intrinsics, self.quad_half)

    def close(self) -> None:
        self._tmp.cleanup()
