"""Where the markers sit on the iCub's right hand (marker -> hand transforms in ``r_hand_dh_frame``).

Marker 0 is on the palm, marker 1 on the back of the hand, each 3 cm square, their normals pointing out
of the hand on either side (along -/+ z of the hand frame), their centres 2 cm out along the hand's x.
"""

from __future__ import annotations

import numpy as np

from components.vision.core import MarkerLayout

PALM_ID, BACK_ID = 0, 1
MARKER_LENGTH = 0.03


def _pose(rot: np.ndarray, pos: list[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def icub_hand_layout() -> MarkerLayout:
    """The default two-marker layout."""
    flip = np.diag([1.0, -1.0, -1.0])  # marker z along -z of the hand: the palm side
    return MarkerLayout(
        MARKER_LENGTH,
        {
            PALM_ID: _pose(flip, [0.02, 0.0, -0.012]),
            BACK_ID: _pose(np.eye(3), [0.02, 0.0, 0.012]),
        },
    )
