"""A run as Rerun shows it: the arm, the camera image(s), the estimate and its uncertainty, per sample.

:class:`RunView` turns the run's wire messages (exactly what a subscriber or an MCAP recording holds) into
Rerun entities on the ``sample`` timeline; :class:`LiveView` feeds it from a Zenoh subscription (on its own
thread, so a slow viewer never stalls the session) and :func:`convert` from a recording. The view is an
observer: it knows the robot's description (the nominal URDF is drawn at the commanded joints) and what
crossed the wire; the truth error is drawn only when the caller that owns the truth (``bodyschema up``)
hands in a function for it.

Entities (``ENTITIES`` names them; a test reads a saved .rrd back and finds each):

- ``world/arm``: the URDF's meshes (``world/arm/iCub/...``), posed at each target's joints by
  ``world/arm/transforms`` (named joint frames);
- ``world/fixation``: the gaze's fixation point; ``world/camera/<eye>``: the camera pose, its pinhole and
  image, and ``.../image/markers``: the ArUco markers found in it (the vision's own detector);
- ``world/hand/estimated`` / ``world/hand/observed``: the hand frame the estimate predicts at the sample's
  joints and the one the sensor reported; ``world/hand/uncertainty``: the estimate's 1-sigma position
  ellipsoid there (J P J^T);
- ``curves/*``: NIS of each observation against the estimate before it, the estimate's 1-sigma hand
  uncertainty, updates and refusals, and (with a truth) the position / orientation error;
- ``events/misses`` (each miss or refusal with its reason) and ``events/changes`` (each detected change).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bodyschema.recording import Tap
from common import dh
from common.markers import icub_hand_layout
from common.messages import CameraFrame, Estimate, HandObservation, JointTarget, MessageError, decode_any
from common.robots import Chain
from common.rotations import so3_exp, so3_log
from common.urdf_dh import icub_urdf_path

Array = NDArray[np.float64]
TruthError = Callable[[Estimate], tuple[float, float]]  # estimate -> (position mm, orientation deg)
log = logging.getLogger("bodyschema.view")

ENTITIES = (
    "world/arm/transforms",
    "world/fixation",
    "world/hand/estimated",
    "world/hand/observed",
    "world/hand/uncertainty",
    "curves/nis",
    "curves/hand_sigma_mm",
    "curves/updates",
    "events/misses",
)
CAMERA_ENTITIES = ("world/camera/{eye}", "world/camera/{eye}/image", "world/camera/{eye}/image/markers")
TRUTH_ENTITIES = ("curves/error/position_mm", "curves/error/orientation_deg")
MESH_COLOUR = "0.78 0.78 0.80 1"


def write_stl(path: Path, vertices: Array, triangles: NDArray[np.int64]) -> None:
    """A binary STL file of a triangle mesh."""
    tri = vertices[triangles]  # (m, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    record = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    record["n"], record["v"] = normals, tri
    with path.open("wb") as fh:
        fh.write(b"bodyschema viewer mesh".ljust(80, b" "))
        fh.write(np.uint32(len(tri)).tobytes())
        fh.write(record.tobytes())


def _collada_as_stl(src: Path, out: Path, y_up: bool = True) -> None:
    # Rerun draws glTF, OBJ and STL but not COLLADA, the iCub's format; Pinocchio's collision library
    # (coal, through assimp) reads it.
    import coal

    mesh = coal.MeshLoader().load(str(src), np.ones(3))
    vertices = np.array([mesh.vertex(i) for i in range(mesh.num_vertices)], dtype=float)
    if y_up:  # a Y-up file (the iCub's): the loader ignores the declaration (as SAPIEN's does), turn it Z-up
        vertices = vertices @ so3_exp(np.array([np.pi / 2, 0.0, 0.0])).T
    triangles = np.array([[t[0], t[1], t[2]] for t in (mesh.tri_indices(i) for i in range(mesh.num_tris))])
    write_stl(out, vertices, triangles.astype(np.int64))


def viewer_urdf(out_dir: Path, robot: str | None = None) -> Path:
    """The robot's URDF (the iCub's for its right-arm models and by default, else its description's) as
    Rerun can draw it: mesh paths resolved, COLLADA meshes converted to STL files in ``out_dir``, no empty
    ``<texture/>`` tags (Rerun's loader refuses them), no collision shapes."""
    from common.robots import MODELS
    from common.urdf_meshes import mesh_file, y_up_collada

    if robot is None or robot in MODELS:
        src, name = icub_urdf_path(), "icub"
    else:
        from common.description import load_description

        d = load_description(robot)
        src, name = Path(d["urdf"]), str(d["name"])
    text = re.sub(r"<collision>.*?</collision>", "", src.read_text(), flags=re.S)
    text = re.sub(r"<texture\s*/>", "", text)
    text = re.sub(r'<color rgba="[^"]*"\s*/>', f'<color rgba="{MESH_COLOUR}" />', text)  # the file's are black
    out_dir = Path(out_dir)

    def convert(m: re.Match[str]) -> str:
        mesh = mesh_file(m.group(1), src)
        if mesh.suffix.lower() != ".dae":
            return f'filename="{mesh}"'
        stl = out_dir / f"{mesh.parent.name}_{mesh.stem}.stl"  # the panda's visual and collision meshes share stems
        if not stl.exists():
            _collada_as_stl(mesh, stl, y_up_collada(mesh))
        return f'filename="{stl}"'

    text = re.sub(r'filename="([^"]+)"', convert, text)
    out = out_dir / f"{name}_view.urdf"
    out.write_text(text)
    return out


def viewer_base_link(robot: str | None) -> str:
    """The link the robot's DH model is rooted at: the iCub's root_link, or its description's base link."""
    from common.robots import MODELS

    if robot is None or robot in MODELS:
        return "root_link"
    from common.description import load_description

    return str(load_description(robot)["base_link"])


def base_in_urdf(urdf: Path, base_link: str) -> Array:
    """Where ``base_link`` (the DH model's root) sits in the URDF's own root frame, every joint at zero."""
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    return np.asarray(data.oMf[model.getFrameId(base_link)].homogeneous, dtype=float)


def position_ellipsoid(cov: Array) -> tuple[Array, Array]:
    """Half sizes (1 sigma) and the rotation (x, y, z, w quaternion) of a 3x3 position covariance."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]
    from scipy.spatial.transform import Rotation

    return np.sqrt(np.clip(w, 0.0, None)), Rotation.from_matrix(v).as_quat()


def nis(chain: Chain, est: Estimate, obs: HandObservation) -> float:
    """The observation's normalised innovation against the estimate before it (position, rotation)."""
    pose, jac = dh.pose_jacobian(obs.q[None], est.x, chain.base, chain.tool, chain.kinds)
    r = np.r_[obs.position - pose[0, :3, 3], so3_log(obs.rotation @ pose[0, :3, :3].T)]
    h = jac[0]
    s = h @ (est.P + np.diag(est.process_noise)) @ h.T + obs.covariance
    return float(r @ np.linalg.solve(s, r))


def blueprint() -> Any:
    """The layout: the 3D scene beside the camera image(s), the curves and the events."""
    import rerun.blueprint as rrb

    cameras = [rrb.Spatial2DView(origin=f"world/camera/{eye}/image", name=f"{eye} eye") for eye in ("right", "left")]
    curves = rrb.Vertical(
        rrb.TimeSeriesView(origin="curves/error", name="truth error"),
        rrb.TimeSeriesView(origin="curves/hand_sigma_mm", name="hand 1-sigma (mm)"),
        rrb.TimeSeriesView(origin="curves/nis", name="NIS"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="arm"), rrb.TextLogView(origin="events"), row_shares=[3, 1]
            ),
            rrb.Vertical(rrb.Tabs(*cameras), curves, row_shares=[1, 1]),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RunView:
    """Logs a run's messages to a Rerun recording stream (``rec``), one ``sample`` tick per sequence."""

    def __init__(
        self,
        rec: Any,
        chain: Chain,
        truth_error: TruthError | None = None,
        urdf: Path | None = None,
        base_link: str = "root_link",
    ):
        import rerun as rr
        from rerun.urdf import UrdfTree

        self.rr, self.rec, self.chain, self.truth_error = rr, rec, chain, truth_error
        self.detector: Any = None
        self.marker_length = icub_hand_layout().length
        self.previous: Estimate | None = None  # the estimate the next observation is tested against
        self.changes = 0
        self.garbage = 0
        self.joints: list[Any] = []
        rec.send_blueprint(blueprint())
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if urdf is not None:
            rec.log_file_from_path(urdf, entity_path_prefix="world/arm", static=True)
            tree = UrdfTree.from_file_path(urdf)
            self.joint_index = {n: i for i, n in enumerate(chain.joint_names)}
            self.joints = [j for j in tree.joints() if j.name in self.joint_index]
            # The URDF's frames form their own tree from its root link (the iCub's base_link -> root_link ->
            # ...); the DH model's root is the description's base link (the iCub's root_link), so the world
            # entity is put there: world -> the URDF's root is the base link's pose inverted.
            inv = np.linalg.inv(base_in_urdf(urdf, base_link))
            frame = "tf#/world"
            rec.log(
                "world/arm/root",
                rr.Transform3D(
                    translation=inv[:3, 3], mat3x3=inv[:3, :3], parent_frame=frame, child_frame=tree.root_link().name
                ),
                static=True,
            )

    def feed(self, key: str, payload: bytes) -> None:
        """One wire message; garbage is counted and logged once per kind, never raised."""
        try:
            msg = decode_any(payload)
        except MessageError as exc:
            self.garbage += 1
            log.warning("view: ignored a message on %s: %s", key, exc)
            return
        if isinstance(msg, JointTarget):
            self.target(msg)
        elif isinstance(msg, CameraFrame):
            self.frame(msg)
        elif isinstance(msg, HandObservation):
            self.observation(msg)
        elif isinstance(msg, Estimate):
            self.estimate(msg)

    def _tick(self, seq: int) -> None:
        self.rec.set_time("sample", sequence=seq)

    def target(self, msg: JointTarget) -> None:
        rr = self.rr
        self._tick(msg.seq)
        self.rec.log("world/fixation", rr.Points3D([msg.fixation], radii=0.006, colors=[255, 200, 0]))
        for joint in self.joints:
            angle = float(msg.q[self.joint_index[joint.name]])
            self.rec.log("world/arm/transforms", joint.compute_transform(angle, clamp=False))

    def frame(self, msg: CameraFrame) -> None:
        rr = self.rr
        self._tick(msg.seq)
        if self.detector is None:
            from components.vision.core import MarkerDetector

            self.detector = MarkerDetector(self.marker_length)
        for eye, pose, pixels in msg.views():
            base = f"world/camera/{eye}"
            height, width = pixels.shape[:2]
            fx, fy, cx, cy = msg.intrinsics
            self.rec.log(base, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
            self.rec.log(
                base,
                rr.Pinhole(
                    image_from_camera=[[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                    resolution=[width, height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.05,
                ),
            )
            self.rec.log(f"{base}/image", rr.Image(pixels))
            found = self.detector.detect(pixels, msg.intrinsics)
            strips = [np.vstack([m.corners, m.corners[:1]]) for m in found]
            labels = [str(m.marker_id) for m in found]
            self.rec.log(f"{base}/image/markers", rr.LineStrips2D(strips, labels=labels, colors=[0, 255, 0]))

    def observation(self, obs: HandObservation) -> None:
        rr = self.rr
        self._tick(obs.seq)
        if not obs.ok:
            self.rec.log("events/misses", rr.TextLog(f"sample {obs.seq}: miss: {obs.reason}", level="WARN"))
            return
        self.rec.log(
            "world/hand/observed",
            rr.Transform3D(translation=obs.position, mat3x3=obs.rotation),
            rr.TransformAxes3D(0.04),
        )
        if self.previous is not None and self.previous.seq < obs.seq:
            self.rec.log("curves/nis", rr.Scalars(nis(self.chain, self.previous, obs)))

    def estimate(self, est: Estimate) -> None:
        rr = self.rr
        self._tick(est.seq)
        pose, jac = dh.pose_jacobian(est.q[None], est.x, self.chain.base, self.chain.tool, self.chain.kinds)
        p = pose[0, :3, 3]
        self.rec.log(
            "world/hand/estimated", rr.Transform3D(translation=p, mat3x3=pose[0, :3, :3]), rr.TransformAxes3D(0.06)
        )
        cov = jac[0][:3] @ est.P @ jac[0][:3].T
        half, quat = position_ellipsoid(cov)
        self.rec.log(
            "world/hand/uncertainty",
            rr.Ellipsoids3D(centers=[p], half_sizes=[half], quaternions=[quat], colors=[80, 160, 255]),
        )
        self.rec.log("curves/hand_sigma_mm", rr.Scalars(float(np.sqrt(max(0.0, np.trace(cov)))) * 1e3))
        self.rec.log("curves/updates", rr.Scalars([float(est.n_updates), float(est.n_rejected)]))
        if est.seq > 0 and not est.last_accepted and est.last_status != "miss":  # misses: the observation's
            text = f"sample {est.seq}: {est.last_status}: {est.last_reason}"
            self.rec.log("events/misses", rr.TextLog(text, level="WARN"))
        if est.n_changes > self.changes:
            self.changes = est.n_changes
            text = f"sample {est.change_seq}: change detected from sample {est.change_onset} ({est.change_group})"
            self.rec.log("events/changes", rr.TextLog(text, level="INFO"))
        if self.truth_error is not None:
            pos, ori = self.truth_error(est)
            self.rec.log("curves/error/position_mm", rr.Scalars(pos))
            self.rec.log("curves/error/orientation_deg", rr.Scalars(ori))
        self.previous = est


class LiveView(Tap):
    """Feeds a :class:`RunView` with what arrives under a prefix, on the tap's own thread."""

    def __init__(self, session: Any, prefix: str, view: RunView) -> None:
        self.view = view
        self.fed = 0
        super().__init__(session, prefix, self._show)

    def _show(self, key: str, payload: bytes, _stamp_ns: int) -> None:
        try:
            self.view.feed(key, payload)
        except Exception as exc:  # a viewer problem must not end the run it watches
            log.warning("view: could not show a message on %s: %s", key, exc)
        self.fed += 1

    def close(self) -> None:
        super().close()
        self.view.rec.flush()


def open_stream(save: Path | None = None, serve: int | None = None, spawn: bool = False) -> Any:
    """A Rerun recording stream that writes ``save`` (.rrd), serves the web viewer on port ``serve`` (its
    gRPC server on ``serve + 1``), and/or spawns the native viewer."""
    import rerun as rr

    rec = rr.RecordingStream("bodyschema")
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(save)
    if serve is not None:
        uri = rec.serve_grpc(grpc_port=serve + 1)
        rr.serve_web_viewer(web_port=serve, open_browser=False, connect_to=uri)
    if spawn:
        rec.spawn()
    return rec


def convert(messages: list[tuple[str, bytes]], view: RunView) -> int:
    """Feed a recording's messages (in log order) to ``view``; the number fed."""
    for key, payload in messages:
        view.feed(key, payload)
    view.rec.flush()
    return len(messages)


def saved_entities(path: Path) -> set[str]:
    """The entity paths in a saved .rrd, read back with Rerun's own reader."""
    from rerun.chunk import RrdReader

    return {str(c.entity_path).lstrip("/") for c in RrdReader(str(path)).stream().to_chunks()}


def finish(rec: Any) -> None:
    """Flush and close a stream: a saved .rrd is complete (with its footer) after this."""
    rec.flush()
    rec.disconnect()
