"""Planner core: where to move the arm next (thesis 3.5, 3.31-3.37, 4.1).

The cost of a candidate joint configuration is the A-optimality criterion (3.32): the trace of the
parameter covariance the EKF would have after a sample there, computed without the sample itself
(Fig. 3.6). With ``P`` the predicted covariance, ``H`` the measurement Jacobian and ``R`` the predicted
measurement noise at the candidate, the posterior is ``P - P H^T S^-1 H P`` with ``S = H P H^T + R``, so

    tr(W P+) = tr(W P) - tr(S^-1 H (P W P) H^T)

where ``W`` weights the parameters and ``P W P`` is computed once per decision. The candidate batch then
costs two GEMMs and a batch of 6x6 solves. ``W`` is either the raw trace in mm^2 and rad^2 (the thesis),
in which the lengths dominate and the angles are all but ignored, or the trace of the covariance scaled by
the prior standard deviations (``scaled``), in which every parameter counts by its relative uncertainty.

(3.33) divides by the predicted detection probability ``eta`` and adds ``a * arctan(b * p_x)``; UCSAL
(3.34) adds ``gamma * ||theta - theta_prev||^2`` (3.35, degrees); CCSAL (3.36-3.37) searches the box
``theta_prev +- delta`` in normalised joints. All are minimised with DIRECT on the unit hypercube (4.1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from common import dh, kernels
from common.robots import Chain, RobotDescription
from components.planner import direct

Array = NDArray[np.float64]
Method = Literal["random", "al", "ucsal", "ccsal"]
Criterion = Literal["trace", "scaled"]
Optimizer = Literal["direct", "direct-numpy", "direct-original", "nlopt"]
METHODS: tuple[str, ...] = ("random", "al", "ucsal", "ccsal")

# UCSAL's movement weight (deg^-2) where none is given: the thesis's 3e-7 in the geometric setting. In the
# graphical one a sample is worth less against its movement (the vision's corner covariance is the PnP's
# own), and 3e-7 stalled UCSAL after about 20 samples (0.41 mm at 20 and at 50, worse than Random). 3e-8,
# chosen on development seeds (7600), still stalled on the protocol's after 20 (0.22 mm at 50 against
# Random's 0.20); 1e-8, chosen on the same development seeds (0.18 against 0.21 mm at 50 for 14 % more
# movement), is measured on the protocol's in docs/graphical/ucsal-gamma.md.
DEFAULT_GAMMA = {"geometric": 3e-7, "graphical": 1e-8}
# With both eyes a sample tells more (the joint PnP's depth), so the posterior is tighter and each later
# sample's A-optimality gain smaller against the same movement: at 1e-8 UCSAL all but stopped moving after
# 20 samples (50 worn arms, seed 13300: 3342 deg by 20, 3655 by 50; 0.121 mm at 50 against Random's 0.131,
# n.s.). 3e-9, chosen on the development seeds (7600, docs/graphical/ucsal-gamma.md): on those 50 arms 0.086 mm
# at 50 (p 1e-5 against Random), on 30 fresh ones (13500) 0.097 against 0.141 (docs/graphical/stereo-50/).
GAMMA_BOTH_EYES = 3e-9


def default_gamma(setting: str, eyes: str = "right") -> float:
    """UCSAL's gamma for ``setting`` (and, graphical, ``eyes``) when none is given."""
    if setting == "graphical" and eyes == "both":
        return GAMMA_BOTH_EYES
    return DEFAULT_GAMMA.get(setting, DEFAULT_GAMMA["geometric"])


NoiseModel = Callable[[Array], Array]  # poses (N, 4, 4) -> measurement covariances (N, 6, 6)
SuccessModel = Callable[[Array], Array]  # joints (N, n) -> detection probability (N,)


@dataclass(frozen=True)
class PlannerConfig:
    """Joint-selection settings; ``gamma`` weighs degrees^2, ``delta`` is a fraction of each joint's range."""

    method: Method = "al"
    gamma: float = 3e-7
    delta: float = 0.2
    max_evals: int = 2000
    criterion: Criterion = "scaled"
    penalty_a: float = 0.0
    penalty_b: float = 10.0  # 1/m
    optimizer: Optimizer = "direct"
    # How a pose's chance of being seen enters the cost. "weighted" (default): each marker's information
    # weighted by its chance (R = (sum p_m I_m)^-1), under which an unlikely pose loses little when the
    # measurement is far more precise than the prediction; "expected": the expected posterior trace,
    # tr P - P(seen) * gain(R | seen) (a sample either comes or does not). Measured on the worn arm (25
    # runs, docs/graphical/expected-cost): "expected" is no more accurate (AL at 50: 0.25 vs 0.31 mm, p 0.05)
    # and discards more (AL 27 vs 15 of 50, p 0.001): it seeks the poses that are informative when seen.
    visibility_use: Literal["expected", "weighted"] = "weighted"
    # A chance constraint: candidates predicted to be seen with less than this probability (the detection
    # model times the occlusion model's correction) are ranked after every other; 0 turns it off. A miss
    # costs a movement and teaches nothing, and A-optimality alone takes a 50 % pose if it is informative.
    # Chosen on development seeds (7600, worn arm, 10 x 50): AL discarded 11.5 of 50 with 0.8 against 25.5
    # without, and was more accurate at 20 and 50 samples (0.32 / 0.14 mm against 0.67 / 0.19).
    min_seen: float = 0.8

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, not {self.method!r}")
        if self.criterion not in ("trace", "scaled"):
            raise ValueError(f"criterion must be 'trace' or 'scaled', not {self.criterion!r}")
        if self.optimizer not in ("direct", "direct-numpy", "direct-original", "nlopt"):
            raise ValueError(
                f"optimizer must be one of direct, direct-numpy, direct-original, nlopt, not {self.optimizer!r}"
            )
        if not (np.isfinite(self.gamma) and self.gamma >= 0):
            raise ValueError(f"gamma must be a finite number >= 0, not {self.gamma}")
        if not (0.0 < self.delta <= 1.0):
            raise ValueError(f"delta must be in (0, 1], not {self.delta}")
        if not (10 <= self.max_evals <= 1_000_000):
            raise ValueError(f"max_evals must be in 10..1000000, not {self.max_evals}")
        if self.penalty_a < 0 or self.penalty_b < 0:
            raise ValueError("penalty_a and penalty_b must be >= 0")
        if self.visibility_use not in ("expected", "weighted"):
            raise ValueError(f"visibility_use must be expected or weighted, not {self.visibility_use!r}")
        if not (0.0 <= self.min_seen < 1.0):
            raise ValueError(f"min_seen must be in [0, 1), not {self.min_seen}")


def criterion_weights(model: Chain, p0: Array, criterion: Criterion) -> Array:
    """Diagonal of ``W``: ``trace`` in mm^2 + rad^2 (thesis), or ``scaled`` by the prior variances."""
    if criterion == "trace":
        return np.where(model.length_mask(), 1e6, 1.0)
    return 1.0 / np.diag(p0)


AVOID_RADIUS = 0.01  # 1 % of each joint's range: about 2 deg on the iCub's arm
AVOID_PENALTY = 1e3


class ACost:
    """The batched cost (3.33) of candidate joint configurations for one decision."""

    def __init__(
        self,
        model: Chain,
        x: Array,
        p_pred: Array,
        weights: Array,
        noise: NoiseModel,
        penalty_a: float = 0.0,
        penalty_b: float = 10.0,
        success: SuccessModel | None = None,
        compiled: bool = True,
        x_noise: Array | None = None,
        avoid: Array | None = None,
        p_noise: Array | None = None,
        avoid_radius: float = AVOID_RADIUS,
        expected: bool = False,
        min_seen: float = 0.0,
    ) -> None:
        self.model, self.x, self.P = model, x, p_pred
        # Poses that gave no update (a miss, the gate's refusal): the same estimate would choose them again
        # and learn nothing again, so a candidate within ``avoid_radius`` (normalised, every joint) of one is
        # ranked after every other candidate.
        self.avoid = None if avoid is None or len(avoid) == 0 else np.atleast_2d(np.asarray(avoid, dtype=float))
        self.avoid_radius = avoid_radius
        # The noise (and visibility) is predicted at the poses of ``x_noise`` when given: the robot's
        # nominal model while the estimate is still too uncertain to say where the hand will be.
        self.x_noise = x_noise
        # ... with this covariance of its parameters (the factory model's tolerances), for a noise model that
        # predicts visibility over the hand pose's uncertainty (the estimate's own P when x_noise is None).
        self.p_noise = p_noise
        self.compiled = compiled
        self.noise, self.success = noise, success
        # The expected posterior trace (PlannerConfig.visibility_use), where the noise model predicts
        # visibility: the gain given a seen sample, times the chance of one (the occlusion model's too).
        predicts = getattr(noise, "seen_probability", None) is not None
        self.expected = expected and predicts
        # PlannerConfig.min_seen, where the noise model predicts visibility (the geometric sensor sees all). A
        # hand map (both eyes' tables: common.hand_map) maps the floor as it maps the chance, so the map, which
        # makes the chance mean what it says, passes the candidates the floor was chosen to pass (where the
        # occlusion model's correction is 1; below it the floor is stricter: the map tops out at 0.908, so a
        # sure pose is under the floor with a correction under 0.93, where 0.8 was enough before). Measured
        # (AL, 10 worn stereo arms, seed 13700): the floor at 0.8 of the mapped chance (about 0.74 of the
        # tables') discarded 14 of 50 samples at the median against 11 before the map.
        hand_map = getattr(noise, "hand_map", None)
        floor = float(hand_map(min_seen)) if hand_map is not None and min_seen > 0 else min_seen
        self.min_seen = floor if predicts else 0.0
        self.penalty_a, self.penalty_b = penalty_a, penalty_b
        self.pwp = (p_pred * weights) @ p_pred  # P W P, once per decision
        self.trace_prior = float(np.sum(weights * np.diag(p_pred)))

    def information_gain(self, q: Array) -> tuple[Array, Array]:
        """``tr(S^-1 H P W P H^T)`` per candidate and the predicted poses (given a seen sample when
        ``expected``: then the sample's chance of being seen is applied by the caller)."""
        gain, poses, _ = self._gain(q)
        return gain, poses

    def _gain(self, q: Array) -> tuple[Array, Array, Array | None]:
        """The gain, the poses and (``expected`` or ``min_seen``) each candidate's chance of a seen sample."""
        q = np.ascontiguousarray(q)
        if self.compiled:
            poses, jac = kernels.pose_jacobian_batch(q, self.x, self.model.kinds, self.model.base, self.model.tool)
        else:
            poses, jac = dh.pose_jacobian(q, self.x, self.model.base, self.model.tool, self.model.kinds)
        inputs = self._noise_inputs(q, poses, jac)
        seen: Array | None = None
        if self.expected or self.min_seen > 0:
            both: Any = getattr(self.noise, "covariance_and_seen", None)
            joints = self._joints(self.noise, q)
            if both is not None:
                noise, found = both(*inputs, **joints)
            else:
                predict: Any = getattr(self.noise, "seen_probability")  # noqa: B009 (the protocol has none)
                noise, found = self.noise(*inputs, **joints), predict(*inputs, **joints)
            found = np.asarray(found, dtype=np.float64)
            if self.expected:
                # R given a seen sample: the chance-weighted information (sum p_m I_m) divided by the chance,
                # the markers' own (before a hand map, which the information's weights never see).
                hand_map = getattr(self.noise, "hand_map", None)
                own = found if hand_map is None else hand_map.inverse(found)
                given = own > 1e-9
                noise = np.array(noise, dtype=float)
                noise[given] *= own[given][:, None, None]
            seen = found if self.success is None else found * self.success(q)
        else:
            noise = self.noise(*inputs, **self._joints(self.noise, q))
        if self.compiled:
            return np.asarray(kernels.aopt_gain_batch(jac, self.P, self.pwp, noise)), poses, seen
        n, m, p = jac.shape
        flat = jac.reshape(n * m, p)
        jt = np.swapaxes(jac, 1, 2)
        s = (flat @ self.P).reshape(n, m, p) @ jt + noise
        b = (flat @ self.pwp).reshape(n, m, p) @ jt
        return np.asarray(np.trace(np.linalg.solve(s, b), axis1=1, axis2=2)), poses, seen

    @staticmethod
    def _joints(noise: Any, q: Array) -> dict[str, Array]:
        """The candidates' joints as a keyword where the noise model asks for them (the body's occlusion
        follows from the last joints: common.marker_prediction.PredictedMarkerNoise.occluder)."""
        return {"joints": q} if getattr(noise, "wants_joints", False) else {}

    def _noise_inputs(self, q: Array, poses: Array, jac: Array) -> tuple[Array, ...]:
        """The poses to predict the noise at, and their covariance where the noise model uses it."""
        if not getattr(self.noise, "wants_pose_covariance", False):
            if self.x_noise is None:
                return (poses,)
            return (dh.forward_kinematics(q, self.x_noise, self.model.base, self.model.tool, self.model.kinds),)
        if self.x_noise is None:
            return poses, np.einsum("nij,jk,nlk->nil", jac, self.P, jac, optimize=True)
        q = np.ascontiguousarray(q)
        poses_n, jac_n = kernels.pose_jacobian_batch(
            q, self.x_noise, self.model.kinds, self.model.base, self.model.tool
        )
        if self.p_noise is None:
            return (poses_n,)
        return poses_n, np.einsum("nij,jk,nlk->nil", jac_n, self.p_noise, jac_n, optimize=True)

    def shortfall(self, q: Array) -> Array:
        """How far below the visibility floor each candidate ``q`` (N, n) is predicted (0 where it is not,
        or without a floor)."""
        if self.min_seen <= 0:
            return np.zeros(len(q))
        _, _, seen = self._gain(q)
        return np.zeros(len(q)) if seen is None else np.maximum(self.min_seen - seen, 0.0)

    def seen_probability(self, q: Array, noise: NoiseModel | None = None) -> Array:
        """The noise model's (or ``noise``'s) probability that the hand is seen at joints ``q`` (N, n) (1
        without one)."""
        model = self.noise if noise is None else noise
        predict = getattr(model, "seen_probability", None)
        if predict is None:
            return np.ones(len(q))
        poses, jac = kernels.pose_jacobian_batch(
            np.ascontiguousarray(q), self.x, self.model.kinds, self.model.base, self.model.tool
        )
        return np.asarray(predict(*self._noise_inputs(q, poses, jac), **self._joints(model, q)), dtype=float)

    def __call__(self, q: Array) -> Array:
        """Cost (3.33) for joints ``q`` of shape ``(N, n)``."""
        gain, poses, seen = self._gain(q)
        if self.expected and seen is not None:  # the expected posterior trace: no gain with chance 1 - seen
            cost = self.trace_prior - seen * gain
        else:
            cost = self.trace_prior - gain
            if self.success is not None:
                cost = cost / np.maximum(self.success(q), 1e-6)
        if self.min_seen > 0 and seen is not None:
            # Below the floor: after every candidate above it, the less visible the later (so that where
            # none reaches it the search still ends at the likeliest to be seen; graded only roughly where the
            # cost is divided by a tiny success). ``seen`` clips the occlusion correction at 1 before the
            # product, as the cost does; the recorded prediction clips after it (a little higher where the
            # correction exceeds 1).
            short = self.min_seen - seen
            cost = np.where(short > 0, cost + AVOID_PENALTY * (abs(self.trace_prior) + 1.0) * (1.0 + short), cost)
        if self.penalty_a:
            cost = cost + self.penalty_a * np.arctan(self.penalty_b * poses[:, 0, 3])
        if self.avoid is not None:
            u = self.model.normalise(q)
            near = np.zeros(len(u), dtype=bool)
            for a in self.avoid:
                near |= np.abs(u - a).max(axis=1) < self.avoid_radius
            cost = np.where(near, cost + AVOID_PENALTY * (abs(self.trace_prior) + 1.0), cost)
        return cost


@dataclass(frozen=True)
class Decision:
    """The chosen joints, the value of the minimised objective there, and the evaluations it took."""

    q: Array
    objective: float
    evaluations: int


def search_box(model: Chain, q_prev: Array, config: PlannerConfig) -> tuple[Array, Array]:
    """Normalised search bounds: the whole cube, or CCSAL's box ``u_prev +- delta`` clipped to it (3.36)."""
    if config.method != "ccsal":
        return np.zeros(model.n_joints), np.ones(model.n_joints)
    u_prev = model.normalise(q_prev)
    return np.clip(u_prev - config.delta, 0.0, 1.0), np.clip(u_prev + config.delta, 0.0, 1.0)


def plan(
    model: Chain,
    cost: ACost,
    q_prev: Array,
    config: PlannerConfig,
    rng: np.random.Generator,
) -> Decision:
    """Choose the next joint configuration by the configured method."""
    if config.method == "random":
        return Decision(model.random_joints(rng), float("nan"), 0)
    lo, hi = search_box(model, q_prev, config)
    decision = _search(model, cost, q_prev, config, lo, hi)
    short = cost.shortfall(decision.q[None])[0] if config.method == "ccsal" else 0.0
    if short > 0:
        # Nothing in CCSAL's box is likely enough to be seen (a start where the hand is hidden, say: measured,
        # one worn-arm run in 25 never saw it in 50 samples): look for the hand in the whole joint space, and
        # take that pose if it is likelier to be seen. A robot that cannot see its hand learns nothing.
        wide = _search(model, cost, q_prev, config, np.zeros(model.n_joints), np.ones(model.n_joints))
        if cost.shortfall(wide.q[None])[0] < short:
            return Decision(wide.q, wide.objective, decision.evaluations + wide.evaluations)
    return decision


def _search(model: Chain, cost: ACost, q_prev: Array, config: PlannerConfig, lo: Array, hi: Array) -> Decision:
    """DIRECT over the normalised box ``lo..hi`` of the method's objective."""
    span = hi - lo
    q_prev_deg = np.degrees(q_prev)

    def objective(u: Array) -> Array:
        q = model.denormalise(lo + u * span)
        value = cost(q)
        if config.method == "ucsal":
            value = value + config.gamma * np.sum((np.degrees(q) - q_prev_deg) ** 2, axis=1)
        return value

    if config.optimizer == "nlopt":
        result = direct.minimize_nlopt(lambda u: float(objective(u[None])[0]), model.n_joints, config.max_evals)
    elif config.optimizer == "direct":
        result = direct.minimize_compiled(objective, model.n_joints, config.max_evals)
    else:
        local = config.optimizer == "direct-numpy"
        result = direct.minimize(
            objective,
            model.n_joints,
            config.max_evals,
            eps=0.0 if local else 1e-4,
            locally_biased=local,
            measure="gablonsky" if local else "jones",
        )
    q = model.clip(model.denormalise(lo + result.x * span))
    return Decision(q, result.f, result.evaluations)


def hand_position_std(model: Chain, x: Array, p: Array, q: Array) -> float:
    """The filter's 1-sigma uncertainty (m, per axis) of the hand position it predicts at joints ``q``."""
    _, jac = dh.pose_jacobian(q[None], x, model.base, model.tool, model.kinds)
    jp = jac[0, :3]
    return float(np.sqrt(np.trace(jp @ p @ jp.T) / 3.0))


def prediction_state(robot: RobotDescription, x: Array, p: Array, q: Array, max_std_m: float = 0.02) -> Array | None:
    """The DH state to predict visibility and noise with: None (the estimate itself) once it is good,
    else the robot's nominal model (see :func:`fixation_point`)."""
    return None if hand_position_std(robot, x, p, q) <= max_std_m else robot.nominal


def fixation_point(robot: RobotDescription, x: Array, p: Array, q: Array, max_std_m: float = 0.02) -> Array:
    """Where the eye should look for the hand at joints ``q``: the estimate's prediction, once it is good.

    While the filter's own 1-sigma uncertainty of the predicted hand position exceeds ``max_std_m`` (at the
    start the initial error is tens of centimetres, more than the image spans), the robot's nominal model
    (its factory kinematics) is the better guess; the thesis's gaze controller uses it throughout.
    """
    state = prediction_state(robot, x, p, q, max_std_m)
    return robot.fk(q[None], x if state is None else state)[0, :3, 3]
