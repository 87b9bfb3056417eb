"""The planner's prediction of what the vision will report at a hand pose it has not seen: whether each
marker will be found (a detection table over the hand pose's uncertainty, or the thesis's geometric gates)
and the covariance of the fused hand estimate (thesis 4.4 at the predicted view, or the corners' PnP
information), for one eye, both eyes or a camera fixed beside the arm (:class:`PredictedMarkerNoise`; the
planner's R, Section 5.3.3). The models of the noise itself are in :mod:`common.noise`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.body_occlusion import Occluder, hidden_and_near
from common.camera import CameraSpec, FixedCamera
from common.detection import DetectionModel, recalibrate, view_direction
from common.hand_map import HandMap
from common.noise import NAIVE_REFERENCE, MarkerNoise, pose_covariance_diagonal, view_geometry
from common.stereo import StereoNoise

Array = NDArray[np.float64]


def _sigma_poses(poses: Array, pose_cov: Array) -> Array:
    """The 2 x 6 unscented sigma points (kappa = 0, equal weights) of hand poses with covariance ``pose_cov``
    of (position, root-frame rotation vector): ``exp(d) T`` for ``d = +-sqrt(6) L e_k``, as ``(12, N, 4, 4)``
    (all at once: the planner predicts for a few dozen candidates at a time, where a loop over the points
    cost more in numpy's per-call overhead than in arithmetic)."""
    from common.rotations import so3_exp

    chol = np.linalg.cholesky(0.5 * (pose_cov + np.swapaxes(pose_cov, 1, 2)) + 1e-12 * np.eye(6))
    signs = np.array([1.0, -1.0])
    # d[k, sign] = sign * sqrt(6) * chol[:, :, k], in the order (k, sign) of the points.
    d = (signs[None, :, None, None] * np.sqrt(6.0)) * np.moveaxis(chol, 2, 0)[:, None]
    d = d.reshape(12, len(poses), 6)
    pts = np.broadcast_to(poses, (12, *poses.shape)).copy()
    pts[:, :, :3, 3] += d[:, :, :3]
    pts[:, :, :3, :3] = so3_exp(d[:, :, 3:]) @ poses[:, :3, :3]
    return pts


@dataclass(frozen=True)
class PredictedMarkerNoise:
    """(4.4) predicted for hand poses the camera has not seen yet (the planner's R, Section 5.3.3).

    Each marker's distance and view angle are taken from a fixed viewpoint (the eye with the neck at rest:
    the gaze moves the eye by centimetres, which one eye's prediction ignores; with both eyes, ``fixated``
    and ``eye_detection`` see each marker from where each eye will be); markers facing away from it or seen
    too obliquely to be found (view angle >= ``max_view_angle_deg``) contribute nothing, the others fuse by
    inverse variance as the vision does.
    (4.4) is least at r = 0, but a marker closer than ``min_distance`` to the eye overflows the image (the
    eye fixates the hand frame, not the marker) and the hand is in the face: such markers count as unseen.
    A hand outside the gaze range (neck + eye: azimuth within ``max_azimuth_deg`` of straight ahead,
    elevation within ``elevation_deg``; root x points backwards, z up) cannot be fixated and is unseen too.
    (So the thesis's geometry, ``detection`` None. With the detection model both edges taper instead: see
    ``beyond_range_deg`` and ``closest``, or ``fixated_near`` with ``fixated``.)
    A pose with no marker facing the eye would give no sample at all: its variance is ``unseen`` (1 m^2),
    i.e. no information; the occlusion model covers the misses geometry cannot predict. ``constant``
    replaces the model by its value at ``reference``: the Naive AL of Table 5.3.
    """

    model: MarkerNoise
    eye: Array  # (3,) root frame
    markers: tuple[Array, ...]  # marker -> hand transforms
    constant: bool = False
    reference: tuple[float, float] = NAIVE_REFERENCE  # r (m), phi (deg) of the constant variant
    unseen: float = 1.0
    min_distance: float = 0.2
    max_view_angle_deg: float = 75.0  # ArUco finds the 4x4 markers up to about here (rendered frames)
    max_azimuth_deg: float = 85.0  # neck yaw 55 + eye version 30
    elevation_deg: tuple[float, float] = (-75.0, 45.0)  # neck pitch -40..30 + eye tilt -35..15
    # With the detection model, the gaze range is no hard edge: beyond it the eye looks as far as it can
    # and the hand may still be in the image (half the field of view is 32 deg across, 25 up and down, and
    # the eye's parallax as the neck turns adds more). Measured on 500 Random attempts (worn arm, seed 7800):
    # up to 40 deg beyond the range the table alone predicts the found rate (0.44-0.60 vs 0.42-0.55 seen),
    # from 40 on it falls (0.36 found at 40-50, 0.29 at 50-60, none beyond 60). So the chance is the
    # table's up to ``beyond_range_deg[0]`` past the range, then tapers linearly to 0 at ``[1]``.
    beyond_range_deg: tuple[float, float] = (40.0, 60.0)
    # Likewise ``min_distance``: with the detection model the chance tapers from the table's at
    # ``min_distance`` to 0 at ``closest`` (the same 500 attempts: found 0.67-0.86 at 0.15-0.2 m where the
    # table says 0.67-0.71, 0.29 at 0.10-0.15 where it says 0.64). A taper rather than the table all the way
    # in: too few such views to trust, and the planner would seek them out (the information grows as 1/r^2).
    closest: float = 0.12
    # The rate at which markers are found (common.detection), in place of the hard thresholds above: None
    # keeps the thesis's geometry. With it the planner passes the hand pose's covariance (sigma points), except
    # with ``eye_detection``.
    detection: DetectionModel | None = None
    recalibration: tuple[float, float] = (0.0, 1.0)  # the run's Platt correction of the detection model
    # Both eyes: the left eye at rest (the right one is ``eye``) and the joint PnP's corner noise. A marker
    # both eyes find gives the joint PnP's information (each eye looking at the hand), one eye alone its
    # mono (4.4); the hand is seen when any marker is found by any eye (the eyes fully dependent).
    left_eye: Array | None = None
    stereo: StereoNoise | None = None
    # Where the eyes will be once the gaze fixates each hand pose (common.gaze.FixatedEyes: ``(N, 3)`` points
    # to ``(N, n_eyes, 3)``), or None. With it the near gate measures each marker's distance from there, not
    # from the eye at rest: the head turns to the hand and brings the eyes nearer (on 500 Random stereo
    # attempts, seed 7700, the distance from rest was 4.5 cm (right) and 7.1 cm (left) too long at the
    # median, 7.5 / 9.1 cm at the 90th percentile; from the fixated eyes under 1 mm, 0.5 cm at the 90th:
    # scripts/eye-distance.py). Measured from the real eye the found rate falls below 0.16 m (4000 eye views
    # of AL and Random, seed 7700: 0.73 at 0.16-0.2 m, 0.68 at 0.14-0.16, 0.56 at 0.12-0.14, 0.38 at
    # 0.10-0.12, against 0.77 at 0.2-0.25), so the taper is then ``fixated_near``: the table's chance from [1]
    # on, none at [0]. ``detection``'s own inputs stay the resting eye's (it was fitted so); with both eyes
    # ``eye_detection`` takes the fixated eyes'.
    fixated: Callable[[Array], Array] | None = None
    fixated_near: tuple[float, float] = (0.07, 0.16)
    # Both eyes: one table per eye (right, left) fitted to the views of calibration runs, each marker seen from
    # where ``fixated`` puts that eye and the hand where the planner predicts it (``visibility-fit --eyes
    # both``), in place of ``detection``'s resting-eye inputs. The resting eye's table under-predicted the
    # stereo outcomes in its middle by 0.1-0.2 (Random, 25 runs); fitted on the runs' own predictions, such
    # a table already averages over the estimate's error, so it is evaluated at the predicted pose alone (no
    # sigma points, which would count that error twice). Only views the gates leave whole (no more than
    # ``beyond_range_deg[0]`` past the gaze range, at least ``fixated_near[1]`` away) were fitted: the tapers
    # stay as they are. (The joint PnP's corner information is still taken from the resting eyes.)
    eye_detection: tuple[DetectionModel, ...] | None = None
    # The robot's own body, where it can hide the markers (common.body_occlusion: on the iCub its forearm,
    # which hid the palm in most views of the tables' middle range): the share of each marker it hides from
    # each fixated eye at the predicted pose goes into the per-eye tables fitted with it (their ``hidden``
    # weights). The share follows from the hand pose and the last joints, so the caller passes the joints.
    occluder: Occluder | None = None
    # Both eyes' tables: a monotone map of the combined chance of the hand seen (common.hand_map), fitted to
    # Random runs' outcomes, where the markers' independence gets the combination wrong; each marker's own
    # chance (the information's weight) is left as the tables give it. None: the combination as it is.
    hand_map: HandMap | None = None
    # A camera fixed beside the arm (common.camera.FixedCamera; ``eye`` is then its position): the hand is
    # reachable where its origin projects into the picture ``fov_margin_px`` from the edges, in place of the
    # gaze range (the camera does not turn to the hand).
    camera: FixedCamera | None = None
    fov_margin_px: float = 10.0
    marker_length: float = 0.03
    intrinsics: tuple[float, float, float, float] = tuple(CameraSpec().intrinsics)

    def __post_init__(self) -> None:
        if self.eye_detection is not None and (
            self.detection is None or self.fixated is None or len(self.eye_detection) != len(self.eyes)
        ):
            raise ValueError("per-eye detection tables need the detection model, the fixated eyes and one per eye")
        if self.camera is not None and (self.left_eye is not None or self.eye_detection is not None):
            raise ValueError("a fixed camera is one camera: no left eye, no per-eye tables")

    @property
    def wants_joints(self) -> bool:
        """Whether the prediction needs the candidates' joints (``joints=``): the body's occlusion is used."""
        return (
            self.occluder is not None
            and self.eye_detection is not None
            and any(t.hidden is not None for t in self.eye_detection)
        )

    @property
    def wants_pose_covariance(self) -> bool:
        return self.detection is not None and not self.constant and self.eye_detection is None

    def in_gaze_range(self, poses: Array) -> Array:
        """How far each hand pose is inside the gaze range: 1 inside, 0 outside (the thesis's geometry), or
        with the detection model the taper of ``beyond_range_deg`` past the edge."""
        if self.camera is not None:
            return np.where(self.camera.sees(poses[:, :3, 3], self.fov_margin_px), 1.0, 0.0)
        beyond = self.beyond_gaze_range(poses)
        if self.detection is None:
            return np.where(beyond > 0.0, 0.0, 1.0)
        full, none = self.beyond_range_deg
        return np.clip((none - beyond) / max(none - full, 1e-9), 0.0, 1.0)

    def beyond_gaze_range(self, poses: Array) -> Array:
        """How many degrees each hand pose ``(N, 4, 4)`` lies past the gaze range seen from ``eye`` (0 inside):
        the larger of the azimuth's and the elevation's excess."""
        d = poses[:, :3, 3] - self.eye
        azimuth = np.degrees(np.arctan2(d[:, 1], -d[:, 0]))
        elevation = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
        lo, hi = self.elevation_deg
        return np.maximum.reduce(
            [np.abs(azimuth) - self.max_azimuth_deg, lo - elevation, elevation - hi, np.zeros(len(poses))]
        )

    @property
    def eyes(self) -> tuple[Array, ...]:
        return (self.eye,) if self.left_eye is None else (self.eye, self.left_eye)

    def _sampled(self, poses: Array, pose_cov: Array | None) -> tuple[Array, Array]:
        """The hand poses the prediction averages over, ``(S, N, 4, 4)`` (the sigma points, or the poses
        themselves with S = 1), and how far each is inside the gaze range ``(S, N)``: the same for every eye
        and marker, so computed once."""
        sigma = pose_cov is not None and self.detection is not None and self.eye_detection is None
        points = _sigma_poses(poses, pose_cov) if sigma and pose_cov is not None and len(poses) else poses[None]
        return points, self.in_gaze_range(points.reshape(-1, 4, 4)).reshape(points.shape[:2])

    def _markers_seen(
        self,
        poses: Array,
        pose_cov: Array | None = None,
        eye_position: Array | None = None,
        sampled: tuple[Array, Array] | None = None,
        moved: Array | None = None,
        table: DetectionModel | None = None,
        hidden: Array | None = None,
        passing: Array | None = None,
    ) -> list[tuple[Array, Array, Array, Array]]:
        """Per marker: (probability it is found, r, phi at the pose itself) at the hand poses ``(N, 4, 4)``.

        Without a detection table: the hard thresholds (0 or 1). With one: the table's rate, averaged over
        the unscented sigma points of the hand pose when its covariance ``pose_cov`` ``(N, 6, 6)`` (position,
        root-frame rotation vector) is given (not with ``eye_detection``): what the planner's uncertainty
        about where the hand will be does to whether it will be seen. ``moved`` ``(N, 3)``: where this eye
        will be at each pose (the near gate's distance is measured from there; see ``fixated``). ``table``:
        this eye's own detection table, seen from ``moved`` (see ``eye_detection``); ``hidden`` ``(N, markers)``:
        the share of each marker the body hides from this eye (see ``occluder``), for ``table``.
        """
        at = self.eye if eye_position is None else eye_position
        eye = np.eye(4)
        eye[:3, 3] = at
        points, in_range = sampled if sampled is not None else self._sampled(poses, pose_cov)
        n_points, n = points.shape[:2]
        flat, reachable = points.reshape(-1, 4, 4), in_range.reshape(-1)
        if moved is not None:  # one row per point, as ``flat``
            moved = np.broadcast_to(moved, (n_points, n, 3)).reshape(-1, 3)
        model, seen_from = (self.detection, at) if table is None or moved is None else (table, moved)
        out = []
        for index, t_hand_marker in enumerate(self.markers):
            r, phi = view_geometry(eye, poses @ t_hand_marker)
            clear = None  # the share of the marker no link passes near (its information's weight), where known
            t_root_marker = flat @ t_hand_marker
            if model is None:
                rk, phik = view_geometry(eye, t_root_marker)
                hit = (phik < self.max_view_angle_deg) & (rk >= self.min_distance)
                chance = np.where(hit, reachable, 0.0)
            else:
                rk, phik, psik = view_direction(seen_from, t_root_marker)
                # The model, tapered past the gaze range and closer than min_distance (see the fields).
                share = None if hidden is None or model is not table else np.tile(hidden[:, index], n_points)
                found = recalibrate(model.probability(rk, phik, psik, index, share), self.recalibration)
                if moved is None:
                    rn, (none, full) = rk, (self.closest, self.min_distance)
                else:
                    rn, (none, full) = np.linalg.norm(t_root_marker[:, :3, 3] - moved, axis=1), self.fixated_near
                near = np.clip((rn - none) / max(full - none, 1e-9), 0.0, 1.0)
                chance = reachable * near * found
                if passing is not None and model is table:
                    clear = 1.0 - np.tile(passing[:, index], n_points)
            p = np.zeros(n)
            for row in chance.reshape(n_points, n):  # summed point by point, in order
                p += row
            p /= n_points
            w = p if clear is None else (chance * clear).reshape(n_points, n).mean(axis=0)
            out.append((p, r, phi, w))
        return out

    def seen_probability(self, poses: Array, pose_cov: Array | None = None, joints: Array | None = None) -> Array:
        """The predicted probability that some marker is found at each hand pose (markers independent).

        The constant variant (Naive AL) predicts nothing about visibility: 1 everywhere, so the occlusion
        model learns every miss as the thesis's does."""
        if self.constant:
            return np.ones(len(poses))
        return self._seen_from(self._per_eye(poses, pose_cov, joints=joints), len(poses))

    def _per_eye(
        self, poses: Array, pose_cov: Array | None, first_only: bool = False, joints: Array | None = None
    ) -> list[list[tuple[Array, Array, Array, Array]]]:
        """:meth:`_markers_seen` for each eye (or the first alone), the sigma points and the fixated eyes
        computed once."""
        sampled = self._sampled(poses, pose_cov)
        moved = None if self.fixated is None or self.detection is None else self.fixated(poses[:, :3, 3])
        tables = self.eye_detection or (None,) * len(self.eyes)
        # (N, eyes, markers): the share of each marker the body hides from each fixated eye, and the share it
        # passes near (found or not, its corners are then unreliable: the information is weighted by the rest)
        hidden = passing = None
        if self.wants_joints and self.occluder is not None and moved is not None:
            if joints is None or len(joints) != len(poses):
                raise ValueError("the body's occlusion needs the joints of every pose (joints=)")
            markers = np.array(self.markers)
            hidden, passing = hidden_and_near(self.occluder, poses, joints, moved, markers, self.marker_length)
        return [
            self._markers_seen(
                poses,
                pose_cov,
                eye,
                sampled,
                None if moved is None else moved[:, e],
                tables[e],
                None if hidden is None else hidden[:, e],
                None if passing is None else passing[:, e],
            )
            for e, eye in enumerate(self.eyes[:1] if first_only else self.eyes)
        ]

    def _seen_from(self, per_eye: list[list[tuple[Array, Array, Array, Array]]], n: int) -> Array:
        """:meth:`seen_probability` of ``n`` poses from each eye's per-marker chances (:meth:`_markers_seen`)."""
        unseen = np.ones(n)
        for index in range(len(self.markers)):
            # Both eyes see a marker from nearly the same place: what hides it from one (the fingers, its
            # turn away) hides it from the other, so they are taken as fully dependent (the likelier eye's
            # chance). As independent eyes they over-predicted the stereo outcomes by 0.13-0.18 (AL, 25 runs).
            p = np.max([seen[index][0] for seen in per_eye], axis=0)
            unseen *= 1.0 - p
        return 1.0 - unseen if self.hand_map is None else self.hand_map(1.0 - unseen)

    def covariance_and_seen(
        self, poses: Array, pose_cov: Array | None = None, joints: Array | None = None
    ) -> tuple[Array, Array]:
        """``(self(poses, pose_cov), self.seen_probability(poses, pose_cov))`` with each marker's chance
        computed once (the sigma points' detection model is most of either's cost)."""
        if not self.constant and self._uses_corners:
            per_eye = self._per_eye(poses, pose_cov, joints=joints)
            return self._corners(poses, pose_cov, per_eye), self._seen_from(per_eye, len(poses))
        return self(poses, pose_cov, joints), self.seen_probability(poses, pose_cov, joints)

    @property
    def _uses_corners(self) -> bool:
        return self.model.corners or (self.left_eye is not None and self.stereo is not None)

    def __call__(self, poses: Array, pose_cov: Array | None = None, joints: Array | None = None) -> Array:
        """The predicted covariance of the observation at each pose: each marker's information (the corners'
        or (4.4)'s) weighted by the probability that it is found (no information where none will be)."""
        n = len(poses)
        if not self.constant and self._uses_corners:
            return self._corners(poses, pose_cov, joints=joints)
        if not self.constant and not self.model.isotropic:
            # Each marker's full hand covariance from the eye at rest (its depth error along the line of
            # sight, the lever arm), fused by information weighted with its probability of being found.
            info = np.zeros((n, 6, 6))
            seen = self._per_eye(poses, pose_cov, first_only=True, joints=joints)[0]
            for t_hand_marker, (p, _, _, _) in zip(self.markers, seen, strict=True):
                cov = self.model.hand_covariance(self.eye, poses @ t_hand_marker, t_hand_marker)
                info += p[:, None, None] * np.linalg.inv(cov)
            seen = np.trace(info, axis1=1, axis2=2) > 0
            out = np.broadcast_to(self.unseen * np.eye(6), (n, 6, 6)).copy()
            if seen.any():
                out[seen] = np.linalg.inv(info[seen])
            return out
        if self.constant:
            var_p, var_r = self.model.variances(np.full(n, self.reference[0]), np.full(n, self.reference[1]))
        else:
            info_p, info_r = np.zeros(n), np.zeros(n)
            for p, r, phi, _ in self._per_eye(poses, pose_cov, first_only=True, joints=joints)[0]:
                vp, vr = self.model.variances(r, phi)
                info_p += p / vp
                info_r += p / vr
            var_p = np.where(info_p > 0, 1.0 / np.maximum(info_p, 1e-300), self.unseen)
            var_r = np.where(info_r > 0, 1.0 / np.maximum(info_r, 1e-300), self.unseen)
        return pose_covariance_diagonal(var_p, var_r)

    def _corners(
        self,
        poses: Array,
        pose_cov: Array | None,
        per_eye: list[list[tuple[Array, Array, Array, Array]]] | None = None,
        joints: Array | None = None,
    ) -> Array:
        """The joint PnP's information (the corner noise through ``J^T J``, each eye looking at the hand):
        per marker, both eyes' where both find it, the finding eye's alone where one does (its (4.4)
        information instead when the model is not the ``corners`` form), each weighted by its probability
        (the eyes fully dependent, the markers independent). One eye: its own, weighted the same way."""
        from common.stereo import StereoNoise, corner_information, look_at

        n = len(poses)
        corner_px = (self.stereo or StereoNoise()).sigma_px
        if self.camera is not None:  # a fixed camera keeps its own orientation; an eye turns to the hand
            cams = [np.broadcast_to(self.camera.t_base_cam, (n, 4, 4))]
        else:
            cams = [look_at(e, poses[:, :3, 3]) for e in self.eyes]
        if per_eye is None:
            per_eye = self._per_eye(poses, pose_cov, joints=joints)
        seen = per_eye
        k = np.array(self.intrinsics)
        info = np.zeros((n, 6, 6))
        for index, t_hm in enumerate(self.markers):
            p_eyes = [s[index][3] for s in seen]  # the chance of a marker whose corners are whole
            # Each eye's corner information at every pose, once (the joint PnP's is their sum).
            own_info = (
                [corner_information(poses, t_hm, self.marker_length, c, k) / corner_px**2 for c in cams]
                if self.model.corners or len(self.eyes) > 1
                else []
            )
            # The eyes fully dependent (see seen_probability): all find it with the least chance, the
            # likelier eye alone with the difference.
            both = np.zeros(n)
            if len(self.eyes) > 1:
                both = np.min(p_eyes, axis=0)
                info += both[:, None, None] * sum(own_info)
            for e, (eye, p_eye) in enumerate(zip(self.eyes, p_eyes, strict=True)):
                alone = p_eye - both
                sel = alone > 0  # with two eyes at most one per pose: its own information only where it counts
                if not sel.any():
                    continue
                own: Array
                if self.model.corners:
                    own = own_info[e][sel]
                else:
                    own = np.asarray(
                        np.linalg.inv(self.model.hand_covariance(eye, poses[sel] @ t_hm, t_hm)), dtype=float
                    )
                info[sel] += alone[sel][:, None, None] * own
        out = np.broadcast_to(self.unseen * np.eye(6), (n, 6, 6)).copy()
        ok = np.trace(info, axis1=1, axis2=2) > 0
        if ok.any():
            out[ok] = np.linalg.inv(info[ok] + 1e-12 * np.eye(6))
        return out


def without_hand_map(noise: Any) -> Any:
    """``noise`` without its hand map: the tables' own combined chance, which the run's Platt correction
    (components.planner.recalibration) learns from, as it did before there was a map. The map squeezes the
    chance into 0.85-0.91 where the planner chooses; a logistic fitted there and applied to each marker's
    chance would be steep. ``noise`` itself where it has no map."""
    return replace(noise, hand_map=None) if getattr(noise, "hand_map", None) is not None else noise
