"""The markers on the hand: the layout type (which marker, where on the hand) and the iCub's layout.

Shared by the simulator (which draws them), the vision (which finds them) and the planner (which predicts
how they are seen), so it lives here and none of them imports another.

Where the markers sit on the iCub's right hand (marker -> hand transforms in ``r_hand_dh_frame``).

Marker 0 is on the palm, marker 1 on the back of the hand, each 3 cm square (4 cm with its white quiet
zone), on the two large faces of the URDF's hand (a 69 x 65 x 24 mm box whose faces lie at y = 8.4 mm
and y = 32.4 mm of the hand frame), 36 mm out from the wrist along -x (clear of the forearm), 0.3 mm proud
of the faces so that the renderer draws them above the surface. Their normals point out of the hand:
along -y (palm) and +y (back) of the hand frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
DICTIONARY = 0  # OpenCV's cv2.aruco.DICT_4X4_50 (checked where OpenCV is imported)
PALM_ID, BACK_ID = 0, 1
MARKER_LENGTH = 0.03


@dataclass(frozen=True)
class MarkerLayout:
    """The hand's markers: side length and, per marker id, its pose in the hand frame (marker -> hand)."""

    length: float = 0.03
    markers: dict[int, Array] = field(default_factory=dict)


def _pose(rot: np.ndarray, pos: list[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def icub_hand_layout() -> MarkerLayout:
    """The default two-marker layout."""
    x, y, z = np.eye(3)
    palm = np.column_stack([x, z, -y])  # marker z (its normal) along -y of the hand
    back = np.column_stack([x, -z, y])  # ... along +y
    return MarkerLayout(
        MARKER_LENGTH,
        {
            PALM_ID: _pose(palm, [-0.036, 0.0081, -0.016]),
            BACK_ID: _pose(back, [-0.036, 0.0327, -0.016]),
        },
    )
