"""The planner's prediction of the marker noise and visibility for a setting, built in one place.

The harness's graphical sensor, the planner's shell and the planning bench all need the same
:class:`common.marker_prediction.PredictedMarkerNoise` for a robot / eyes / visibility / noise setting: for the iCub
the eyes at rest, the hand's markers, the detection table (mono) or each eye's table with its own gaze-range
taper (both eyes), the fixating head and the stereo noise; for a described arm its camera, markers and the
camera's table. Built here so the three cannot drift apart. (``visibility-fit --eyes both`` builds only
the planner's gates, at their defaults, to mark which views they leave whole.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from common.camera import FixedCamera, check_eyes
from common.detection import (
    EYE_BODY_DETECTION_FILE,
    DetectionModel,
    stored_camera_detection,
    stored_detection,
    stored_eye_detection,
    stored_eye_gaze_taper,
    stored_eye_hand_map,
)
from common.marker_prediction import PredictedMarkerNoise
from common.markers import MarkerLayout, icub_hand_layout
from common.noise import MarkerNoise
from common.stereo import StereoNoise

if TYPE_CHECKING:
    from common.gaze import HeadKinematics

# detection: the fitted tables; body: with both eyes, the tables fitted with the share of each marker the
# forearm hides (common.body_occlusion; measured, not the default: docs/graphical/stereo-body/); geometry: the
# thesis's hard gates.
VISIBILITIES = ("detection", "body", "geometry")


def _check_visibility(visibility: str) -> None:
    if visibility not in VISIBILITIES:
        raise ValueError(f"visibility must be detection, body or geometry, not {str(visibility)[:40]!r}")


def fixed_camera_noise(
    camera: FixedCamera,
    layout: MarkerLayout,
    detection: DetectionModel | None = None,
    *,
    naive: bool = False,
    marker_noise: MarkerNoise | None = None,
) -> PredictedMarkerNoise:
    """The prediction for an arm seen by a camera fixed beside it (a description's ``camera``): each marker
    from the camera's position, the hand reachable where it projects into the picture, and whether a marker
    is found by the camera's ``detection`` table (``visibility-fit --robot``) over the hand pose's
    uncertainty, or by the thesis's geometry gates (None)."""
    fx, fy, cx, cy = (float(v) for v in camera.spec.intrinsics)
    return PredictedMarkerNoise(
        marker_noise or MarkerNoise(),
        camera.position,
        tuple(layout.markers.values()),
        constant=naive,
        detection=detection,
        marker_length=layout.length,
        camera=camera,
        intrinsics=(fx, fy, cx, cy),
    )


def planner_marker_noise(
    eyes: str,
    visibility: str,
    *,
    naive: bool = False,
    marker_noise: MarkerNoise | None = None,
    head: HeadKinematics | None = None,
    layout: MarkerLayout | None = None,
    hand_map: bool = True,
) -> PredictedMarkerNoise:
    """The prediction an ``eyes`` (right / left / both) and ``visibility`` (detection: the fitted tables;
    geometry: the thesis's hard gates) setting plans with; ``naive`` is Table 5.3's constant noise (Naive AL).
    ``hand_map``: the default stereo tables' map of the hand's chance (common.hand_map) where it applies;
    False leaves it out without reading it (``visibility-map`` records the chance it maps).

    With both eyes and the detection tables, each eye's table is evaluated from where the fixating head puts
    it, and the gaze range tapers as fitted with those tables (``visibility-fit --eyes both``). Raises
    ValueError (one line) for an unknown setting or an unreadable stored table.
    """
    check_eyes(eyes)
    _check_visibility(visibility)
    # Imported here: Pinocchio's head is only needed once a graphical prediction is built.
    from common.body_occlusion import icub_forearm
    from common.gaze import HeadKinematics, planner_fixated_eyes, rest_eyes

    head = head or HeadKinematics()
    layout = layout or icub_hand_layout()
    eye, left_eye = rest_eyes(eyes, head)
    detection = stored_detection() if visibility != "geometry" else None
    both = left_eye is not None and detection is not None
    body = visibility == "body"
    if body and not both:
        raise ValueError("visibility body is fitted for both eyes (--eyes both) only")
    tables = (stored_eye_detection(EYE_BODY_DETECTION_FILE) if body else stored_eye_detection()) if both else None
    # The forearm's mesh, with the tables fitted with the share of each marker it hides (and only with them).
    occluder = None
    if body and tables is not None:
        if any(t.hidden is None for t in tables):
            raise ValueError(f"{EYE_BODY_DETECTION_FILE.name} has no occlusion weights (visibility-fit --body)")
        occluder = icub_forearm()
    return PredictedMarkerNoise(
        marker_noise or MarkerNoise(),
        eye,
        tuple(layout.markers.values()),
        constant=naive,
        detection=detection,
        left_eye=left_eye,
        stereo=StereoNoise() if left_eye is not None else None,
        marker_length=layout.length,
        fixated=planner_fixated_eyes(eyes, head) if detection is not None else None,
        eye_detection=tables,
        occluder=occluder,
        # Not for the constant variant: it predicts no chance, so there is nothing to map (and its floor would
        # be mapped for the occlusion model's correction alone).
        hand_map=stored_eye_hand_map() if hand_map and both and not body and not naive else None,
        beyond_range_deg=(
            (stored_eye_gaze_taper(EYE_BODY_DETECTION_FILE) if body else stored_eye_gaze_taper())
            if both
            else PredictedMarkerNoise.beyond_range_deg
        ),
    )


def camera_detection(robot: str, visibility: str) -> DetectionModel | None:
    """The table a fixed camera's ``visibility`` setting plans with: ``detection``, the robot's committed table
    (a ValueError where none was fitted); ``geometry``, none (the thesis's gates)."""
    _check_visibility(visibility)
    if visibility == "geometry":
        return None
    if visibility == "body":
        raise ValueError("visibility body is fitted for the iCub's eyes (--eyes both) only")
    table = stored_camera_detection(robot)
    if table is None:
        raise ValueError(
            f"robot {robot!r}'s camera has no fitted detection table (visibility-fit --robot): use geometry"
        )
    return table


def robot_marker_noise(
    robot: str,
    eyes: str,
    visibility: str,
    *,
    naive: bool = False,
    marker_noise: MarkerNoise | None = None,
    head: HeadKinematics | None = None,
    hand_map: bool = True,
) -> PredictedMarkerNoise:
    """The prediction ``robot`` plans with: its fixed camera's (:func:`fixed_camera_noise` with the camera's
    table, or the gates) where its description has one, else the iCub's eyes' (:func:`planner_marker_noise`;
    ``head``: the iCub's, loaded already). A ValueError (one line) for a setting the robot cannot take."""
    from common.description import described_camera, described_layout, has_fixed_camera

    if not has_fixed_camera(robot):
        return planner_marker_noise(
            eyes, visibility, naive=naive, marker_noise=marker_noise, head=head, hand_map=hand_map
        )
    if eyes != "right":
        raise ValueError("a fixed camera is one camera: eyes is for the iCub only")
    table = camera_detection(robot, visibility)
    layout = described_layout(robot)
    return fixed_camera_noise(described_camera(robot), layout, table, naive=naive, marker_noise=marker_noise)
