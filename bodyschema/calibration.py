"""One calibration run in-process: planner core -> simulator core -> estimator core, per iteration.

This is the loop of Fig. 4.6 with the same cores the Zenoh components wrap. A run is fully determined by
its settings and seed: the true model, the initial estimate, the initial arm pose, the test
configurations and the noise are drawn from streams keyed by ``(seed, repetition)``, so every method
sees the same robot, start and test set in the same repetition (common random numbers).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from bodyschema.visibility import CAUSES, cause_of, miss_cause
from common import metrics, robots, run_start
from common.camera import DEFAULT_RENDERER, RENDERERS, check_eyes
from common.changes import Change, changed_model
from common.description import has_fixed_camera
from common.marker_prediction import without_hand_map
from common.noise import NAIVE_REFERENCE, GeometricNoise, MarkerNoise
from common.observation import Observation, Sample
from common.planner_noise import VISIBILITIES, planner_marker_noise
from common.priors import PriorKind, nominal_covariance
from common.rotations import so3_exp
from common.run_start import RunStart
from common.stereo import StereoNoise
from common.truth import CAMERA_DEG, CAMERA_MM, RunTruth, Wear, draw_truth, run_wear
from components.estimator.core import EKF, EKFConfig
from components.estimator.online import OnlineEstimator
from components.estimator.refine import identifiability
from components.planner.core import (
    ACost,
    PlannerConfig,
    criterion_weights,
    fixation_point,
    plan,
    prediction_state,
)
from components.planner.occlusion import OcclusionModel
from components.planner.outcomes import Outcomes
from components.planner.recalibration import VisibilityCalibration
from components.simulator.core import GeometricSimulator

Array = NDArray[np.float64]
Setting = Literal["geometric", "graphical"]
NoiseUse = Literal["full", "naive-ekf", "naive-al"]
Visibility = Literal["detection", "body", "geometry"]
NOISE_USES: tuple[str, ...] = ("full", "naive-ekf", "naive-al")


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines one run besides the planner settings."""

    robot: str = "thesis"
    samples: int = 50
    linear_width_m: float = 0.046  # Table 5.2
    angular_width_deg: float = 54.0
    n_test: int = 300
    prior: PriorKind = "diagonal"
    ekf: EKFConfig = field(default_factory=EKFConfig)
    noise: GeometricNoise = field(default_factory=GeometricNoise)
    seed: int = 0
    outlier_fraction: float = 0.0  # gross outliers injected into the observations (flipped / wrong poses)
    setting: Setting = "geometric"
    # Graphical setting: the marker noise model (4.4) and where it is used (Table 5.3: ``naive-ekf`` uses a
    # constant R in the filter and the planner, ``naive-al`` the model in the filter only), the occlusion
    # model in the planner, the rendered arm's wear (common.truth.run_wear: worn unless ``wear`` is off, the
    # thesis's case of nominal = truth; repetition ``rep`` wears with seed ``(wear_seed or seed) + rep``).
    marker_noise: MarkerNoise = field(default_factory=MarkerNoise)
    noise_use: NoiseUse = "full"
    occlusion: bool = True
    occlusion_length: float = 0.2
    # How the planner predicts whether a pose shows a marker: "detection" (the rendered-frame detection
    # table over the hand pose's uncertainty, common.detection; with both eyes a table per eye fitted to
    # runs' views) or "geometry" (the thesis's hard thresholds).
    visibility: Visibility = "detection"
    wear: bool = True
    wear_seed: int | None = None
    eyes: str = "right"  # graphical: right, left (mono, the thesis's) or both (stereo: the joint PnP)
    renderer: str = DEFAULT_RENDERER  # graphical: the lit shader or SAPIEN's pipeline (components.simulator.scene)
    wear_mm: float = 2.0
    wear_deg: float = 1.0
    # An arm with a camera beside it (graphical): the rendered camera is off its described pose by up to
    # camera_mm / camera_deg per axis (part of the wear, so only where the arm is worn), and the robot
    # estimates that error with its links unless camera_estimate is off (common.dh, issue 15).
    camera_mm: float = CAMERA_MM
    camera_deg: float = CAMERA_DEG
    camera_estimate: bool = True
    # The true arm changes from sample ``change.at`` on (common.changes); repetition ``rep`` of an experiment
    # uses seed ``change.seed + rep``. The errors are measured against the arm as it is at each sample.
    change: Change | None = None

    def __post_init__(self) -> None:
        if self.setting not in ("geometric", "graphical"):
            raise ValueError(f"setting must be 'geometric' or 'graphical', not {self.setting!r}")
        robots.get_model(self.robot)  # an unknown robot or a bad description file: one line, now
        if self.setting == "graphical" and self.robot != "urdf":
            if not has_fixed_camera(self.robot):
                raise ValueError(
                    "the graphical setting renders the iCub ('urdf') or a description with markers and a camera"
                )
            from common.planner_noise import robot_marker_noise

            robot_marker_noise(self.robot, self.eyes, self.visibility)  # one camera and its table, or one line now
            if self.change is not None:
                raise ValueError("a change of the arm is rendered for the iCub only (robot 'urdf')")
        Wear(0, self.wear_mm, self.wear_deg, self.camera_mm, self.camera_deg)  # out of range: one line, now
        if self.noise_use not in NOISE_USES:
            raise ValueError(f"noise_use must be one of {NOISE_USES}, not {self.noise_use!r}")
        check_eyes(self.eyes)
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {', '.join(RENDERERS)}, not {self.renderer[:40]!r}")
        if self.renderer != DEFAULT_RENDERER and self.setting != "graphical":
            raise ValueError(f"a renderer other than the default ({DEFAULT_RENDERER}) needs the graphical setting")
        if self.eyes != "right" and self.setting != "graphical":
            raise ValueError("eyes other than the right one need the graphical setting")
        if self.visibility not in VISIBILITIES:
            raise ValueError(f"visibility must be one of {', '.join(VISIBILITIES)}, not {self.visibility!r}")
        if self.visibility == "body" and (self.setting, self.robot, self.eyes) != ("graphical", "urdf", "both"):
            raise ValueError("visibility body is the iCub's both eyes' (--setting graphical --eyes both) only")
        if not 0.0 < self.occlusion_length <= 10.0:
            raise ValueError(f"occlusion_length must be in (0, 10], not {self.occlusion_length}")
        if not 1 <= self.samples <= 10_000:
            raise ValueError(f"samples must be in 1..10000, not {self.samples}")
        if not 1 <= self.n_test <= 100_000:
            raise ValueError(f"n_test must be in 1..100000, not {self.n_test}")
        if self.linear_width_m < 0 or self.angular_width_deg < 0:
            raise ValueError("initial error widths must be >= 0")
        if not 0.0 <= self.outlier_fraction < 1.0:
            raise ValueError(f"outlier_fraction must be in [0, 1), not {self.outlier_fraction}")
        if self.change is not None and self.change.at > self.samples:
            raise ValueError(f"the change at sample {self.change.at} is beyond the run's {self.samples} samples")


def run_change(config: RunConfig, rep: int) -> Change | None:
    """The change of repetition ``rep``: the configured one with seed ``seed + rep`` (rep 0: as configured)."""
    return None if config.change is None else config.change.for_repetition(rep)


def estimates_camera(config: RunConfig) -> bool:
    """Whether the robot's state holds its fixed camera's pose error (a graphical arm with a camera beside it)."""
    return config.camera_estimate and config.setting == "graphical" and has_fixed_camera(config.robot)


def draw_start(config: RunConfig, rep: int) -> RunStart:
    """What the robot knows at the start of repetition ``rep`` (see :mod:`common.run_start`)."""
    return run_start.draw_start(
        config.robot,
        config.seed,
        rep,
        config.linear_width_m,
        config.angular_width_deg,
        config.setting,
        estimates_camera(config),
    )


def repetition_wear(config: RunConfig, rep: int) -> Wear | None:
    """The wear of the arm rendered in repetition ``rep`` (None: the unworn URDF, or the geometric setting)."""
    c = config
    return run_wear(c.setting, c.wear, c.wear_seed, c.seed, rep, c.wear_mm, c.wear_deg, c.camera_mm, c.camera_deg)


def draw_run_truth(config: RunConfig, rep: int) -> RunTruth:
    """The arm the simulator renders in repetition ``rep`` (for the simulator and the metrics only)."""
    wear = repetition_wear(config, rep)
    if wear is not None:
        label = f"worn arm (wear seed {wear.seed}, {wear.mm:g} mm / {wear.deg:g} deg)"
        if has_fixed_camera(config.robot):
            known = "estimated" if estimates_camera(config) else "not estimated"
            label += f", its camera up to {wear.camera_mm:g} mm / {wear.camera_deg:g} deg off ({known})"
        from components.simulator.arm_scene import rendered_truth

        return draw_truth(config.robot, config.seed, rep, config.n_test, rendered_truth(config.robot, wear), label)
    label = "nominal = truth (unworn URDF, --no-wear)" if config.setting == "graphical" else ""
    return draw_truth(config.robot, config.seed, rep, config.n_test, label=label)


@dataclass
class CalibrationRun:
    """Everything one run produced: per-iteration rows, the applied samples, the filter, the draws."""

    rows: list[dict[str, Any]]
    samples: list[Sample]
    accepted: list[bool]
    reasons: list[str]
    start: RunStart
    truth: RunTruth
    p0: Array
    ekf: EKF
    wall_s: float
    estimator: OnlineEstimator | None = None


def run_calibration(
    config: RunConfig, planner: PlannerConfig, rep: int, refine_at_end: bool = False
) -> list[dict[str, Any]]:
    """Run one calibration; one row per iteration (0 = before the first sample).

    With ``refine_at_end`` the last row also holds the errors after the batch refinement.
    """
    run = calibrate(config, planner, rep)
    if refine_at_end:
        assert run.estimator is not None  # the samples since the last detected change, on the anchor
        result = run.estimator.refine()
        truth = changed_model(run.truth.arm, run_change(config, rep), config.samples)  # the arm at the end
        pos, ori = metrics.pose_errors(truth, truth.x, result.x_refined, run.truth.q_test)
        ident = identifiability(run.ekf, result.x_refined, accepted_samples(run), np.sqrt(np.diag(run.p0)))
        run.rows[-1].update(
            pos_refined_mm=pos,
            ori_refined_deg=ori,
            rank=ident.rank,
            condition=ident.condition,
            o1=ident.o1,
            o3=ident.o3,
        )
    return run.rows


def maybe_outlier(obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    """With probability ``fraction``, a gross ArUco-style error: the pose flipped or the corners wrong.

    A flip turns the hand by 180 deg about an axis in the marker plane (IPPE's ambiguity) and moves it by
    the marker's depth error; wrong corners put it 5-20 cm away with a rotation error of 20-90 deg.
    """
    if rng.random() >= fraction:
        return obs
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    if rng.random() < 0.5:
        angle, offset = np.pi, rng.normal(0.0, 0.02, 3)
    else:
        angle = np.radians(rng.uniform(20, 90))
        direction = rng.normal(size=3)
        offset = direction / np.linalg.norm(direction) * rng.uniform(0.05, 0.20)
    rotation = so3_exp(angle * axis) @ obs.rotation
    return Observation(obs.position + offset, rotation, obs.covariance)


def accepted_samples(run: CalibrationRun) -> list[Sample]:
    return [s for s, ok in zip(run.samples, run.accepted, strict=True) if ok]


class GeometricSensor:
    """The geometric setting: the true hand pose with Table 4.3 noise; it never misses."""

    def __init__(self, config: RunConfig, truth: robots.RobotModel, rep: int) -> None:
        self.config, self.rep = config, rep
        self.sim = GeometricSimulator(truth, config.noise, change=run_change(config, rep))

    def planner_noise(self) -> Any:
        return self.config.noise.pose_covariance

    p_nominal = None
    detection = None  # no visibility to predict

    def prediction_state(self, ekf: EKF, q: Array) -> Array | None:
        return None

    def seen_probability(self, q: Array, cost: ACost, outcomes: Outcomes) -> tuple[float, float, float]:
        return 1.0, 1.0, 1.0  # Table 4.3's sensor sees every pose

    def measure(self, q: Array, ekf: EKF, k: int) -> tuple[Observation | None, str, dict[str, float]]:
        return self.sim.observe(q, run_start.noise_rng(self.config.seed, self.rep, k), seq=k), "", {}


# (sample, joints, components.simulator.graphical.Frame, the hand pose (4, 4) the planner predicted there)
FrameSink = Callable[[int, Array, Any, Array | None], None]


@lru_cache(maxsize=2)
def _graphical_simulator(wear: Wear | None, eyes: str = "right", renderer: str = DEFAULT_RENDERER) -> Any:
    """One scene per process, wear and eyes (SAPIEN's warm-up, ~5-10 s, is paid once a process; a scene for
    another wear ~0.1 s, so each repetition's arm gets its own)."""
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator

    return GraphicalSimulator(GraphicalConfig(eye=eyes, wear=wear, shader=renderer))


class GraphicalSensor:
    """The graphical setting: render the eye's view of the true arm, find the markers, estimate the hand.

    The eye fixates where the current estimate puts the hand. The covariance handed to the filter is the
    (4.4) model at the seen markers, or a constant ``sigma^2 I`` for the Naive EKF of Table 5.3.
    """

    def __init__(
        self,
        config: RunConfig,
        robot: robots.RobotDescription,
        wear: Wear | None,
        change: Change | None = None,
        frame_sink: FrameSink | None = None,
        camera_prior: Array | None = None,
    ) -> None:
        from components.vision.core import MarkerDetector

        # The robot's side (fixation, predictions) sees only its description; the renderer holds the truth.
        self.config, self.robot, self.change = config, robot, change
        self.frame_sink = frame_sink  # every rendered frame (dataset-from-run, visibility-fit --eyes both)
        self.wear = wear
        self.sim = self._simulator()
        self.layout = self.sim.layout
        self.detector = MarkerDetector(self.layout.length)
        self.noise = self._prediction()
        self.eye, self.detection = self.noise.eye, self.noise.detection
        self.predicted: Array | None = None  # the hand pose the planner predicted for the latest chosen pose
        # the factory model's tolerances, and a fixed camera's where the state holds its pose (RunStart's)
        self.p_nominal = nominal_covariance(robot.n_joints, kinds=robot.kinds, camera=camera_prior)

    def _simulator(self) -> Any:
        return _graphical_simulator(self.wear, self.config.eyes, self.config.renderer)

    def _prediction(self) -> Any:
        """What the planner predicts the eyes will see (:func:`common.planner_noise.planner_marker_noise`)."""
        return planner_marker_noise(
            self.config.eyes,
            self.config.visibility,
            naive=self.config.noise_use != "full",
            marker_noise=self.config.marker_noise,
            head=self.sim.gaze.head,
            layout=self.layout,
        )

    def planner_noise(self) -> Any:
        return self.noise

    def rendered_arm(self, k: int) -> Any:
        """How the arm rendered at sample ``k`` differs from the scene's (the run's change)."""
        from components.simulator.graphical import rendered_arm

        return rendered_arm(self.change, k, self.wear)

    def prediction_state(self, ekf: EKF, q: Array) -> Array | None:
        """Visibility and noise are predicted with the nominal model until the estimate is good."""
        return prediction_state(self.robot, ekf.x, ekf.P, q)

    def seen_probability(self, q: Array, cost: ACost, outcomes: Outcomes) -> tuple[float, float, float]:
        """What the planner predicted for the pose it chose: the raw detection model's probability of a
        seen marker (the recalibration learns from it), its noise model's as planned with, and that times
        the occlusion model's correction (clipped at 1)."""
        if self.frame_sink is not None:  # only the sink reads it
            x = cost.x if cost.x_noise is None else cost.x_noise
            self.predicted = self.robot.fk(q[None], x)[0]
        raw = float(cost.seen_probability(q[None], without_hand_map(self.noise))[0])
        p = float(cost.seen_probability(q[None])[0])
        eta = float(outcomes.correction(q[None])[0]) if outcomes.use_success else 1.0
        return raw, p, min(1.0, p * eta)

    def measure(self, q: Array, ekf: EKF, k: int) -> tuple[Observation | None, str, dict[str, float]]:
        from components.vision.core import estimate_hand_views

        t0 = time.perf_counter()
        fixation = fixation_point(self.robot, ekf.x, ekf.P, q)
        frame = self.sim.capture(q, fixation, self.rendered_arm(k))
        if self.frame_sink is not None:
            self.frame_sink(k, q, frame, self.predicted)
        t1 = time.perf_counter()
        views = [(self.detector.detect(v.pixels, v.intrinsics), v.t_root_cam) for v in frame.views]
        est = estimate_hand_views(views, frame.intrinsics, self.layout, self.config.marker_noise, StereoNoise())
        timing = {"render_ms": (t1 - t0) * 1e3, "detect_ms": (time.perf_counter() - t1) * 1e3}
        if isinstance(est, str):
            cause = min((miss_cause(v, self.layout) for v in frame.views), key=CAUSES.index)
            return None, f"{est} (truth: {cause})", timing
        naive = self.config.noise_use == "naive-ekf"
        cov = self.config.marker_noise.covariance(*NAIVE_REFERENCE) if naive else None
        return est.observation(cov), "", timing


class FixedCameraSensor(GraphicalSensor):
    """The graphical setting for an arm with a camera fixed beside it (a description's ``markers`` and
    ``camera``, issue 15): the camera's picture of the true arm, wherever the estimate puts the hand; the
    planner predicts from the camera's position and field of view, with the camera's detection table where
    one is fitted, else the thesis's geometry gates."""

    def _simulator(self) -> Any:
        if self.change is not None:
            raise ValueError("a change of the arm is rendered for the iCub only (robot 'urdf')")
        return _fixed_camera_simulator(self.config.robot, self.wear, self.config.renderer)

    def _prediction(self) -> Any:
        from common.planner_noise import robot_marker_noise

        c = self.config
        return robot_marker_noise(
            c.robot, c.eyes, c.visibility, naive=c.noise_use != "full", marker_noise=c.marker_noise
        )

    def rendered_arm(self, k: int) -> Any:
        return None


@lru_cache(maxsize=2)
def _fixed_camera_simulator(robot: str, wear: Wear | None, renderer: str = DEFAULT_RENDERER) -> Any:
    """One scene per process, arm and wear (as :func:`_graphical_simulator`)."""
    from components.simulator.fixed_camera import FixedCameraSimulator

    return FixedCameraSimulator(robot, wear, renderer)


def calibrate(
    config: RunConfig, planner: PlannerConfig, rep: int, frame_sink: FrameSink | None = None
) -> CalibrationRun:
    """The loop of Fig. 4.6 with the in-process cores (graphical: ``frame_sink`` gets every frame)."""
    t_start = time.perf_counter()
    start = draw_start(config, rep)
    robot = start.robot  # what the planner and the estimator know
    run_truth = draw_run_truth(config, rep)
    truth = run_truth.arm  # what the simulator renders and the metrics measure against
    p0 = start.covariance(config.prior)
    estimator = OnlineEstimator(robot, start.x0, p0, config.ekf)
    ekf = estimator.ekf
    change = run_change(config, rep)
    sensor: GeometricSensor | GraphicalSensor
    if config.setting == "graphical" and has_fixed_camera(config.robot):
        wear = repetition_wear(config, rep)
        sensor = FixedCameraSensor(config, robot, wear, change, frame_sink, start.camera_prior)
    elif config.setting == "graphical":
        sensor = GraphicalSensor(config, robot, repetition_wear(config, rep), change, frame_sink)
    else:
        sensor = GeometricSensor(config, truth, rep)
    use_occlusion = config.setting == "graphical" and config.occlusion
    detection = sensor.detection is not None
    outcomes = Outcomes(
        robot,
        OcclusionModel(length_scale=config.occlusion_length) if use_occlusion else None,
        VisibilityCalibration() if detection else None,
    )

    weights = criterion_weights(robot, p0, planner.criterion)
    q = start.q0.copy()
    movement = 0.0
    misses = 0
    rows = [_row(0, changed_model(truth, change, 0), ekf, run_truth, movement, weights, misses)]
    for k in range(1, config.samples + 1):
        t0 = time.perf_counter()
        cost = ACost(
            robot,
            ekf.x,
            ekf.P + np.diag(estimator.process_noise),  # the covariance the estimator's next update starts from
            weights,
            outcomes.planning_noise(sensor.planner_noise()),
            planner.penalty_a,
            planner.penalty_b,
            success=outcomes.success if outcomes.use_success else None,
            x_noise=sensor.prediction_state(ekf, q),
            avoid=outcomes.avoided(),
            p_noise=sensor.p_nominal,
            expected=planner.visibility_use == "expected",
            min_seen=planner.min_seen,
        )
        decision = plan(robot, cost, q, planner, run_start.planner_rng(config.seed, rep, k))
        t1 = time.perf_counter()
        movement += metrics.joint_movement_deg(q, decision.q)
        q = decision.q
        p_raw, p_geo, p_seen = sensor.seen_probability(q, cost, outcomes)
        obs, miss_reason, timing = sensor.measure(q, ekf, k)
        t2 = time.perf_counter()
        nis, rejected, event, reopened = float("nan"), 0, "", ""
        if obs is None:
            misses += 1
            # recorded as the vision component's miss message carries it, so harness and shell runs agree
            estimator.miss(Sample(q.copy(), Observation(np.zeros(3), np.eye(3), np.eye(6))), f"miss: {miss_reason}")
        else:
            if config.outlier_fraction:
                obs = maybe_outlier(obs, config.outlier_fraction, np.random.default_rng([config.seed, rep, 3, k]))
            result = estimator.step(q, obs)
            nis, rejected, event = result.nis, int(not result.accepted), result.event
            reopened = "" if result.change is None else result.change.group
        # As the planner shell learns from the estimate's last status; with the detection model the occlusion
        # model learns what that prediction gets wrong.
        outcomes.add(q, estimator.statuses[-1], p_geo if detection else 1.0, p_raw)
        t3 = time.perf_counter()
        row = _row(k, changed_model(truth, change, k), ekf, run_truth, movement, weights, misses)  # the arm at k
        row.update(
            plan_ms=(t1 - t0) * 1e3,
            update_ms=(t3 - t2) * 1e3,
            iteration_ms=(t3 - t0) * 1e3,  # plan + move and observe (render, detect) + update
            evaluations=decision.evaluations,
            nis=nis,
            rejected=rejected,
            event=event,
            reopened=reopened,
            miss="" if obs is not None else miss_reason,
            miss_cause="" if obs is not None else cause_of(miss_reason),
            p_seen=p_seen,
            **timing,
        )
        rows.append(row)
    return CalibrationRun(
        rows,
        estimator.samples,
        estimator.accepted,
        estimator.reasons,
        start,
        run_truth,
        p0,
        ekf,
        time.perf_counter() - t_start,
        estimator,
    )


def _row(
    k: int, truth: robots.RobotModel, ekf: EKF, run_truth: RunTruth, movement: float, weights: Array, misses: int
) -> dict[str, Any]:
    pos, ori = metrics.pose_errors(truth, truth.x, ekf.x, run_truth.q_test)
    return {
        "iteration": k,
        "movement_deg": movement,
        "pos_err_mm": pos,
        "ori_err_deg": ori,
        "discarded": ekf.n_rejected,  # samples that moved the arm but did not update the filter (misses too)
        "misses": misses,
        "trace": float(np.sum(weights * np.diag(ekf.P))),
        "plan_ms": 0.0,
        "update_ms": 0.0,
        "iteration_ms": 0.0,
        "evaluations": 0,
        "nis": float("nan"),
        "rejected": 0,
    }


def describe(config: RunConfig, planner: PlannerConfig) -> dict[str, Any]:
    """Plain-dict view of the settings, for result files (with what the change's seed picked)."""
    change = None if config.change is None else config.change.describe()
    return {"run": asdict(config), "planner": asdict(planner), "change": change}
