"""Recorded calibration data on disk: images with the joint angles and the camera pose of each (issue 15).

A dataset folder holds what a robot and a camera give, and nothing of the truth::

    DIR/
      robot.txt       one line: a robot preset name (`bodyschema robots`) or a description YAML's path
                      (relative to DIR or absolute)
      camera.yaml     the camera's intrinsics in OpenCV's calibration YAML (image_width, image_height,
                      camera_matrix, distortion_coefficients); images are undistorted before detection
      markers.yaml    the marker layout: side length (m) and, per ArUco id (4x4_50), its pose in the observed
                      frame (the description's tip link moved by its ``tool``, where it has one: not the
                      description's ``markers``, which are given on the tip link): position (m) and rotation
                      vector (rad)
      views.csv       one line per image: sample, time (s), q1..qn (rad), image (a path relative to DIR),
                      cam_x, cam_y, cam_z (m), cam_rx, cam_ry, cam_rz (rad): the camera's pose in the robot's
                      root frame (OpenCV axes: x right, y down, z forward). Several lines with one sample:
                      the views of one moment (two eyes); a fixed camera repeats its pose on every line.
      images/         any OpenCV-readable files

`dataset-from-run` writes one from a rendered run (with its truth in ``truth.json`` beside, for the metrics
only: `calibrate --dataset` never reads it, `report --truth` does). Every malformed file is one line
naming it (:class:`DatasetError`).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.markers import MarkerLayout
from common.rotations import so3_exp, so3_log

Array = NDArray[np.float64]
CAMERA_FILE, MARKERS_FILE, VIEWS_FILE, ROBOT_FILE, TRUTH_FILE = (
    "camera.yaml",
    "markers.yaml",
    "views.csv",
    "robot.txt",
    "truth.json",
)
POSE_COLUMNS = ("cam_x", "cam_y", "cam_z", "cam_rx", "cam_ry", "cam_rz")


class DatasetError(ValueError):
    """A dataset file that cannot be used, named in one line."""


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics, image size and distortion (OpenCV's model)."""

    width: int
    height: int
    matrix: Array  # 3x3
    distortion: Array  # k1 k2 p1 p2 [k3 ...]

    @property
    def intrinsics(self) -> Array:
        return np.array([self.matrix[0, 0], self.matrix[1, 1], self.matrix[0, 2], self.matrix[1, 2]])


@dataclass(frozen=True)
class ViewRecord:
    """One image of one sample."""

    sample: int
    time: float
    q: Array
    image: Path
    t_root_cam: Array


@dataclass(frozen=True)
class Dataset:
    """A dataset folder, read and checked."""

    root: Path
    robot: str
    camera: Camera
    layout: MarkerLayout
    views: tuple[ViewRecord, ...]

    def samples(self) -> list[tuple[int, float, Array, list[ViewRecord]]]:
        """The views grouped by sample, in file order: (sample, time, q, views)."""
        out: list[tuple[int, float, Array, list[ViewRecord]]] = []
        for v in self.views:
            if out and out[-1][0] == v.sample:
                out[-1][3].append(v)
            else:
                out.append((v.sample, v.time, v.q, [v]))
        return out

    def image(self, view: ViewRecord) -> NDArray[np.uint8]:
        """The view's picture, RGB, undistorted with the camera's coefficients."""
        bgr = cv2.imread(str(self.root / view.image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"{view.image}: not an image OpenCV can read")
        if bgr.shape[1] != self.camera.width or bgr.shape[0] != self.camera.height:
            raise DatasetError(f"{view.image}: {bgr.shape[1]}x{bgr.shape[0]}, the camera's images are "
                               f"{self.camera.width}x{self.camera.height}")  # fmt: skip
        if np.any(self.camera.distortion != 0):
            bgr = cv2.undistort(bgr, self.camera.matrix, self.camera.distortion)
        return np.ascontiguousarray(bgr[:, :, ::-1])


def pose_from_row(values: Sequence[float]) -> Array:
    """The 4x4 pose of position (m) + rotation vector (rad)."""
    t = np.eye(4)
    t[:3, 3] = values[:3]
    t[:3, :3] = so3_exp(np.asarray(values[3:6], dtype=float))
    return t


def row_from_pose(t: Array) -> list[float]:
    return [*(float(v) for v in t[:3, 3]), *(float(v) for v in so3_log(t[:3, :3]))]


# -- writing ------------------------------------------------------------------------------------------------
def write_camera(path: Path, camera: Camera) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", int(camera.width))
    fs.write("image_height", int(camera.height))
    fs.write("camera_matrix", np.asarray(camera.matrix, dtype=float))
    fs.write("distortion_coefficients", np.asarray(camera.distortion, dtype=float).reshape(1, -1))
    fs.release()


def write_layout(path: Path, layout: MarkerLayout) -> None:
    rows = {str(mid): row_from_pose(t) for mid, t in layout.markers.items()}
    markers = {mid: {"position": r[:3], "rotation": r[3:]} for mid, r in rows.items()}
    import yaml

    path.write_text(yaml.safe_dump({"length": float(layout.length), "markers": markers}, sort_keys=False))


class DatasetWriter:
    """Writes a dataset folder view by view (``dataset-from-run``)."""

    def __init__(self, root: Path, robot: str, camera: Camera, layout: MarkerLayout, n_joints: int) -> None:
        self.root = root
        (root / "images").mkdir(parents=True, exist_ok=True)
        (root / ROBOT_FILE).write_text(robot + "\n")
        write_camera(root / CAMERA_FILE, camera)
        write_layout(root / MARKERS_FILE, layout)
        self.n_joints = n_joints
        self._fh = (root / VIEWS_FILE).open("w", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(["sample", "time", *(f"q{i + 1}" for i in range(n_joints)), "image", *POSE_COLUMNS])

    def add(
        self, sample: int, time_s: float, q: Array, name: str, pixels: NDArray[np.uint8], t_root_cam: Array
    ) -> None:
        image = Path("images") / f"{sample:05d}-{name}.png"
        if not cv2.imwrite(str(self.root / image), np.ascontiguousarray(pixels[:, :, ::-1])):
            raise OSError(f"could not write {self.root / image}")
        row = [sample, f"{time_s:.6f}", *(repr(float(v)) for v in q), str(image)]
        self._csv.writerow(row + [repr(v) for v in row_from_pose(t_root_cam)])
        self._fh.flush()

    def close(self, truth: dict[str, Any] | None = None) -> None:
        self._fh.close()
        if truth is not None:  # for the metrics only
            (self.root / TRUTH_FILE).write_text(json.dumps(truth, indent=2) + "\n")


# -- reading ------------------------------------------------------------------------------------------------
def read_camera(path: Path) -> Camera:
    if not path.is_file():
        raise DatasetError(f"{path}: missing (the camera's intrinsics, OpenCV calibration YAML)")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error:
        raise DatasetError(f"{path}: not an OpenCV YAML file") from None
    try:
        if not fs.isOpened():
            raise DatasetError(f"{path}: not an OpenCV YAML file")
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
        k, d = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    finally:
        fs.release()
    if k is None or np.shape(k) != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise DatasetError(f"{path}: camera_matrix must be a 3x3 matrix with positive focal lengths")
    if not (w >= 1 and h >= 1):
        raise DatasetError(f"{path}: image_width and image_height must be positive")
    dist = np.zeros(5) if d is None else np.asarray(d, dtype=float).ravel()
    if not np.all(np.isfinite(dist)) or dist.size not in (4, 5, 8, 12, 14):
        raise DatasetError(f"{path}: distortion_coefficients must be 4, 5, 8, 12 or 14 finite numbers")
    return Camera(int(w), int(h), np.asarray(k, dtype=float), dist)


def read_layout(path: Path) -> MarkerLayout:
    import yaml

    if not path.is_file():
        raise DatasetError(f"{path}: missing (the marker layout)")
    try:
        data = yaml.safe_load(path.read_text())
        length = float(data["length"])
        markers = {
            int(mid): pose_from_row([*map(float, m["position"]), *map(float, m["rotation"])])
            for mid, m in dict(data["markers"]).items()
        }
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        form = "{id: {position: [3], rotation: [3]}}"
        raise DatasetError(f"{path}: needs length and markers: {form} ({exc})") from None
    if not (0 < length < 1) or not markers or any(not np.all(np.isfinite(t)) for t in markers.values()):
        raise DatasetError(f"{path}: a length in (0, 1) m and at least one marker with finite numbers")
    return MarkerLayout(length, markers)


def read_dataset(root: Path, n_joints: int | None = None) -> Dataset:
    """Read and check a dataset folder (``n_joints``: the robot's, to check the rows against)."""
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder")
    robot_file = root / ROBOT_FILE
    if not robot_file.is_file():
        raise DatasetError(f"{robot_file}: missing (one line: a preset name or a description YAML)")
    robot = robot_file.read_text().strip()
    if robot.endswith((".yaml", ".yml")) and not Path(robot).is_absolute():
        robot = str((root / robot).resolve())
    camera = read_camera(root / CAMERA_FILE)
    layout = read_layout(root / MARKERS_FILE)
    views_file = root / VIEWS_FILE
    if not views_file.is_file():
        raise DatasetError(f"{views_file}: missing (one line per image)")
    views: list[ViewRecord] = []
    with views_file.open(newline="") as fh:
        reader = csv.DictReader(fh)
        fields = reader.fieldnames or []
        joints = [f for f in fields if f.startswith("q") and f[1:].isdigit()]
        missing = [c for c in ("sample", "time", "image", *POSE_COLUMNS) if c not in fields]
        if missing or not joints:
            columns = ", ".join(("sample", "time", "q1..qn", "image", *POSE_COLUMNS))
            raise DatasetError(f"{views_file}: needs the columns {columns}")
        if n_joints is not None and len(joints) != n_joints:
            raise DatasetError(f"{views_file}: {len(joints)} joint columns, the robot has {n_joints} joints")
        for line, row in enumerate(reader, start=2):
            try:
                q = np.array([float(row[j]) for j in sorted(joints, key=lambda j: int(j[1:]))])
                pose = [float(row[c]) for c in POSE_COLUMNS]
                sample, time_s = int(row["sample"]), float(row["time"])
            except (TypeError, ValueError):
                raise DatasetError(f"{views_file}:{line}: a number is malformed") from None
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(pose)) and np.isfinite(time_s)):
                raise DatasetError(f"{views_file}:{line}: numbers must be finite")
            image = Path(row["image"] or "")
            if image.is_absolute() or ".." in image.parts or not (root / image).is_file():
                raise DatasetError(f"{views_file}:{line}: image {row['image']!r} is not a file inside {root}")
            if views and views[-1].sample == sample and not np.array_equal(views[-1].q, q):
                raise DatasetError(f"{views_file}:{line}: the views of sample {sample} give different joints")
            views.append(ViewRecord(sample, time_s, q, image, pose_from_row(pose)))
    if not views:
        raise DatasetError(f"{views_file}: no views")
    return Dataset(root, robot, camera, layout, tuple(views))
