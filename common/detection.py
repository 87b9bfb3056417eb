"""How likely a hand marker is found, as the planner can predict it: a logistic model of the view from the
eye at rest, fitted to rendered frames (``bodyschema visibility-fit``).

The planner sees a candidate pose from a fixed viewpoint (the eye with the neck at rest) and cannot know
what the real picture will hide: the gaze moves the eye by centimetres, the hand's own fingers and thumb
hide the palm's marker from some directions, ArUco loses a marker that is small or oblique. Rendered
frames show that whether a marker facing the eye is found depends on its view angle ``phi``, on the
direction ``psi`` it is seen from around its normal (the fingers sit on one side: 45 % of the palm views
from one quarter were hidden, under 10 % from another), on its distance, and on which marker it is. The
model is a logistic regression on a few smooth features of those (``features``), fitted by Newton's
method with a small ridge, so that a predicted probability means what it says on average over the
configurations it was fitted on. A marker facing away (``phi >= 90``) is never found.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit

from common.hand_map import HandMap

Array = NDArray[np.float64]
DETECTION_FILE = Path(__file__).with_name("data") / "marker_detection.json"
# Both eyes: a table per eye, fitted to the views of calibration runs from the fixated eyes
# (``bodyschema visibility-fit --eyes both``; common.marker_prediction.PredictedMarkerNoise.eye_detection).
EYE_DETECTION_FILE = Path(__file__).with_name("data") / "marker_detection_eyes.json"
# ... and the tables fitted with the share of each marker the robot's forearm hides (``visibility-fit --eyes
# both --body``; the planner's ``visibility body``).
EYE_BODY_DETECTION_FILE = Path(__file__).with_name("data") / "marker_detection_eyes_body.json"
EYE_TABLES = ("right", "left")
BASE_FEATURES = 9  # everything but the markers' own columns
N_FEATURES = 11  # two markers' table


def features(r: Array, phi_deg: Array, psi_deg: Array, marker: Array, n_markers: int = 2) -> Array:
    """``(N, n_features(n_markers))``: view angle (to its square), the view direction around the normal (first
    and second harmonics), the distance (to its square), and per marker after the first its own shift and
    slope in the view angle (an indicator each: with two markers, as the iCub's and the panda's, the marker's
    index and its slope, the columns every stored two-marker table was fitted with).

    The direction only shifts the logit (no interaction with the view angle): where the fit has few views
    from a direction it cannot invent a slope that makes an oblique marker likely to be found."""
    p = np.asarray(phi_deg, dtype=float) / 90.0
    s = np.radians(np.asarray(psi_deg, dtype=float))
    rr = np.asarray(r, dtype=float)
    m = np.asarray(marker, dtype=float)
    cols = [
        np.ones_like(p),
        p,
        p * p,
        np.cos(s),
        np.sin(s),
        np.cos(2 * s),
        np.sin(2 * s),
        rr,
        rr * rr,
    ]
    for j in range(1, n_markers):
        own = (m == j).astype(float)
        cols += [own, own * p]
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


HIDDEN_FEATURES = 2


def hidden_features(hidden: Array) -> Array:
    """``(..., 2)``: the share ``h`` of a marker the body hides, and whether any of it is hidden (ArUco
    loses a marker with a corner or an edge covered: the found rate falls from the first covered point)."""
    h = np.asarray(hidden, dtype=float)
    return np.stack([h, (h > 0.0).astype(float)], axis=-1)


def n_features(n_markers: int) -> int:
    """How many weights a table of ``n_markers`` markers has (:func:`features`)."""
    return BASE_FEATURES + 2 * (n_markers - 1)


def view_direction(t_root_eye_position: Array, t_root_marker: Array) -> tuple[Array, Array, Array]:
    """Distance ``r``, view angle ``phi`` (deg, from the normal) and the direction ``psi`` (deg, about the
    normal, from the marker's x) at which the eye sees each marker ``(..., 4, 4)``."""
    d = t_root_eye_position - t_root_marker[..., :3, 3]
    local = np.einsum("...ji,...j->...i", t_root_marker[..., :3, :3], d)  # R^T d: the eye in the marker frame
    r = np.linalg.norm(local, axis=-1)
    phi = np.degrees(np.arccos(np.clip(local[..., 2] / np.maximum(r, 1e-12), -1.0, 1.0)))
    psi = np.degrees(np.arctan2(local[..., 1], local[..., 0]))
    return r, phi, psi


@dataclass(frozen=True)
class DetectionModel:
    """Logistic weights over :func:`features`, and how many views they were fitted on."""

    weights: Array
    views: int = 0
    # Weights of the body's occlusion (:func:`hidden_features` of the share of the marker the robot's own
    # mesh hides, common.body_occlusion), or None for a table fitted without it.
    hidden: Array | None = None

    def __post_init__(self) -> None:
        n = self.weights.shape[0] if self.weights.ndim == 1 else 0
        if n < N_FEATURES or (n - BASE_FEATURES) % 2 or not np.all(np.isfinite(self.weights)):
            raise ValueError(f"detection weights must be {BASE_FEATURES} + 2 per marker after the first finite numbers")
        hidden = self.hidden
        if hidden is not None and (hidden.shape != (HIDDEN_FEATURES,) or not np.all(np.isfinite(hidden))):
            raise ValueError(f"the occlusion weights must be {HIDDEN_FEATURES} finite numbers")

    @property
    def n_markers(self) -> int:
        return (len(self.weights) - BASE_FEATURES) // 2 + 1

    def probability(
        self, r: Array, phi_deg: Array, psi_deg: Array, marker: Array | int = 0, hidden: Array | None = None
    ) -> Array:
        """The probability that marker ``marker`` (its index in the layout) seen so is found; ``hidden``: the
        share of it the body hides (taken as none where not given; ignored by a table without its weights)."""
        z = features(r, phi_deg, psi_deg, np.asarray(marker), self.n_markers) @ self.weights
        if self.hidden is not None and hidden is not None:
            z = z + hidden_features(hidden) @ self.hidden
        p = 1.0 / (1.0 + np.exp(-np.clip(z, -30.0, 30.0)))
        return np.where(np.asarray(phi_deg) < 90.0, p, 0.0)

    @classmethod
    def fit(
        cls,
        r: Array,
        phi_deg: Array,
        psi_deg: Array,
        marker: Array,
        found: Array,
        ridge: float = 1e-2,
        hidden: Array | None = None,
    ) -> DetectionModel:
        """Maximum-likelihood (ridge-penalised) logistic fit to per-marker outcomes facing the eye (as many
        markers as the largest index says, two at least); with ``hidden`` (each view's share of the marker
        the body hides) the occlusion weights too."""
        facing = np.asarray(phi_deg) < 90.0
        markers = np.asarray(marker)
        n_markers = max(2, int(markers.max()) + 1) if markers.size else 2
        x = features(r, phi_deg, psi_deg, markers, n_markers)
        if hidden is not None:
            x = np.concatenate([x, hidden_features(hidden)], axis=1)
        x = x[facing]
        y = np.asarray(found, dtype=float)[facing]
        k = x.shape[1]
        if len(y) < k:
            raise ValueError(f"{len(y)} views facing the eye are too few to fit {k} weights")
        w = np.zeros(k)
        for _ in range(50):
            p = 1.0 / (1.0 + np.exp(-np.clip(x @ w, -30.0, 30.0)))
            grad = x.T @ (y - p) - ridge * w
            hess = (x * (p * (1 - p))[:, None]).T @ x + ridge * np.eye(k)
            step = np.linalg.solve(hess, grad)
            w = w + step
            if np.abs(step).max() < 1e-9:
                break
        if hidden is not None:
            return cls(w[:-HIDDEN_FEATURES], len(y), w[-HIDDEN_FEATURES:])
        return cls(w, len(y))

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"weights": self.weights.tolist(), "views": self.views}
        if self.hidden is not None:
            out["hidden"] = self.hidden.tolist()
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> DetectionModel:
        try:
            hidden = None if data.get("hidden") is None else np.asarray(data["hidden"], dtype=float)
            return cls(np.asarray(data["weights"], dtype=float), int(data.get("views", 0)), hidden)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a marker detection model: {exc}") from None


@cache
def stored_detection(path: Path = DETECTION_FILE) -> DetectionModel:
    """The model fitted to rendered frames and committed with the code."""
    try:
        return DetectionModel.from_json(json.loads(path.read_text()))
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read the marker detection model {path}: {exc}") from None


@cache
def stored_eye_detection(path: Path = EYE_DETECTION_FILE) -> tuple[DetectionModel, ...]:
    """The per-eye tables (right, left) fitted to runs' views from the fixated eyes, committed with the code."""
    try:
        data = json.loads(path.read_text())
        return tuple(DetectionModel.from_json(data[eye]) for eye in EYE_TABLES)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"cannot read the per-eye marker detection tables {path}: {exc}") from None


@cache
def stored_eye_gaze_taper(path: Path = EYE_DETECTION_FILE) -> tuple[float, float]:
    """The gaze range's taper fitted with the per-eye tables (``PredictedMarkerNoise.beyond_range_deg``: the
    tables' chance up to the first angle past the range, none from the second on)."""
    try:
        full, none = (float(v) for v in json.loads(path.read_text())["beyond_range_deg"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"cannot read the per-eye tables' gaze taper in {path}: {exc}") from None
    if not 0.0 <= full < none <= 180.0:
        raise ValueError(f"the gaze taper in {path} must be 0 <= full < none <= 180 deg, not {full}, {none}")
    return full, none


@cache
def stored_eye_hand_map(path: Path = EYE_DETECTION_FILE) -> HandMap | None:
    """The map of the hand's combined chance fitted with the per-eye tables (``visibility-map``), or None
    where the file has none (the combination is then used as it is)."""
    try:
        data = json.loads(path.read_text())
        return None if "hand_map" not in data else HandMap.from_json(data["hand_map"])
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        raise ValueError(f"cannot read the hand map in {path}: {exc}") from None


def camera_table_path(robot: str) -> Path:
    """Where a described robot's fixed-camera detection table is committed (``visibility-fit --robot``)."""
    from common.description import load_description

    return DETECTION_FILE.with_name(f"marker_detection_{load_description(robot)['name']}.json")


def stored_camera_detection(robot: str) -> DetectionModel | None:
    """The committed detection table of ``robot``'s fixed camera, or None where none was fitted."""
    path = camera_table_path(robot)
    if not path.is_file():
        return None
    try:
        return DetectionModel.from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"cannot read the fixed camera's detection table {path}: {exc}") from None


LOGIT_EPS = 1e-4  # probabilities are clipped to [eps, 1 - eps] before the logit


def logit(p: Array) -> Array:
    q = np.clip(np.asarray(p, dtype=float), LOGIT_EPS, 1.0 - LOGIT_EPS)
    return np.log(q / (1.0 - q))


def recalibrate(p: Array, params: tuple[float, float]) -> Array:
    """``sigmoid(alpha + beta logit(p))`` (a run's Platt correction of the model, see
    components.planner.recalibration); exactly ``p`` at the identity ``(0, 1)``, and 0 stays 0."""
    alpha, beta = params
    p = np.asarray(p, dtype=float)
    if alpha == 0.0 and beta == 1.0:
        return p
    out = expit(alpha + beta * logit(p))  # the logistic without exp's overflow far in the tails
    return np.where(p > 0.0, out, 0.0)
