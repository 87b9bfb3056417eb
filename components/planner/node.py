"""Planner shell: estimates in, joint targets out, until the run has its samples.

The decision for sample ``seq`` depends only on the estimate of sample ``seq - 1`` (its state, and the
joints it was taken at) and on a random stream keyed by ``seq``, so a restarted planner makes the same
decision again. A target whose estimate does not come back within ``retry_s`` is re-sent unchanged; the
simulator and the estimator treat repeats as duplicates, so nothing is applied twice.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from common import kernels, run_start
from common.keys import Keys
from common.marker_prediction import without_hand_map
from common.messages import Estimate, History, JointTarget, MessageError
from common.noise import GeometricNoise
from common.priors import nominal_covariance
from common.runtime import (
    ConfigError,
    Inbox,
    RateLimitedLog,
    Shutdown,
    add_common_arguments,
    component_main,
    liveliness,
    open_session,
    parse_flag,
    query_one,
)
from common.settings import PlannerSettings
from common.settings import defaults as settings_defaults
from common.settings import keys as settings_keys
from components.planner.core import (
    ACost,
    PlannerConfig,
    criterion_weights,
    default_gamma,
    fixation_point,
    plan,
    prediction_state,
)
from components.planner.occlusion import OcclusionModel
from components.planner.outcomes import Outcomes
from components.planner.recalibration import VisibilityCalibration

log = logging.getLogger("bodyschema.planner")

DEFAULTS: dict[str, Any] = settings_defaults(PlannerSettings)
ALLOWED = settings_keys(PlannerSettings)


class PlannerService:
    """Turns the estimate of sample ``seq`` into the target of sample ``seq + 1``; no Zenoh in here."""

    def __init__(self, settings: dict[str, Any]) -> None:
        self.run_id = str(settings["run_id"])
        self.seed = int(settings["seed"])
        self.samples = int(settings["samples"])
        if self.samples < 1:
            raise ConfigError("samples must be >= 1")
        try:
            start = run_start.start_from_settings(settings)
        except ValueError as exc:
            raise ConfigError(f"planner settings: {exc}") from None
        self.model = start.robot
        try:
            cfg = PlannerConfig(
                method=settings["method"],
                max_evals=int(settings["evals"]),
                criterion=settings["criterion"],
                penalty_a=float(settings["penalty_a"]),
                penalty_b=float(settings["penalty_b"]),
                visibility_use=settings["visibility_use"],
                min_seen=float(settings["min_seen"]),
            )
            gamma = settings["gamma"]
            if gamma is None:
                gamma = default_gamma(str(settings["setting"]), str(settings["eyes"]))
            cfg = replace(cfg, gamma=float(gamma))
            if settings["delta"] is not None:
                cfg = replace(cfg, delta=float(settings["delta"]))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"planner settings: {exc}") from None
        self.config = cfg
        self.weights = criterion_weights(self.model, start.covariance(settings["prior"]), cfg.criterion)
        self.graphical = settings["setting"] == "graphical"
        self.noise: Any = GeometricNoise().pose_covariance
        self.outcomes = Outcomes(self.model)
        self.p_nominal: np.ndarray | None = None  # the factory model's tolerances (graphical visibility)
        self.visibility = "geometry"
        self.occlusion_seq = 0  # the outcome models hold the attempts of samples 1..occlusion_seq
        # Per planned sample: the detection model's probability of a marker, as planned with (the occlusion
        # model's expectation) and raw (the run's recalibration learns from it).
        self.expected: dict[int, float] = {}
        self.raw_expected: dict[int, float] = {}
        if self.graphical:
            if settings["noise_use"] not in ("full", "naive-al"):
                raise ConfigError(f"noise_use must be full or naive-al, not {str(settings['noise_use'])[:40]!r}")
            try:
                length = float(settings["occlusion_length"])
                use_occlusion = parse_flag(settings["occlusion"])
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"planner occlusion settings: {exc}") from None
            if not 0.0 < length <= 10.0:
                raise ConfigError(f"occlusion_length must be in (0, 10], not {length}")
            # Imported here: the geometric setting needs neither Pinocchio's head nor OpenCV (~100 MiB).
            from common.planner_noise import robot_marker_noise

            self.visibility = str(settings["visibility"])
            naive = settings["noise_use"] == "naive-al"
            try:
                # A camera beside the arm where the robot's description has one, else the iCub's eyes.
                self.noise = robot_marker_noise(
                    str(settings["robot"]), str(settings["eyes"]), self.visibility, naive=naive
                )
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
            detection = self.noise.detection
            self.p_nominal = nominal_covariance(self.model.n_joints, kinds=self.model.kinds, camera=start.camera_prior)
            self.outcomes = Outcomes(
                self.model,
                OcclusionModel(length_scale=length) if use_occlusion else None,
                VisibilityCalibration() if detection is not None else None,
            )

    def needs_history(self, est: Estimate) -> bool:
        """Whether the occlusion model lacks attempts before ``est`` (after a restart or a lost estimate)."""
        return self.outcomes.occlusion is not None and est.seq > self.occlusion_seq + 1

    def learn(self, est: Estimate, history: History | None = None) -> None:
        """Record the attempts up to ``est.seq`` (the occlusion model; the poses that gave no update): from
        the history, or from ``est``."""
        if est.seq <= self.occlusion_seq:
            return
        # History.decode holds every joint vector to one length: the first says whether it is this arm's.
        fits = history is not None and (not history.qs or len(history.qs[0]) == self.model.n_joints)
        if history is not None and history.run_id == self.run_id and fits:
            self.outcomes.reset()
            self.occlusion_seq = 0
            for seq, q, status in zip(history.seqs, history.qs, history.statuses, strict=True):
                if seq == self.occlusion_seq + 1 and seq <= est.seq:
                    self._outcome(seq, np.asarray(q), status)
                    self.occlusion_seq = seq
        if est.seq > self.occlusion_seq + 1 and self.outcomes.occlusion is None:
            # Without an occlusion model nothing waits for the history: the poses before a gap are lost
            # to the avoid list (a restarted planner re-plans from the estimate, which they did not move).
            self.occlusion_seq = est.seq - 1
        if est.seq == self.occlusion_seq + 1:
            self._outcome(est.seq, est.q, est.last_status)
            self.occlusion_seq = est.seq

    def _outcome(self, seq: int, q: np.ndarray, status: str) -> None:
        # What the detection model predicted when it chose this pose (1 where it did not: the thesis's).
        self.outcomes.add(q, status, self.expected.get(seq, 1.0), self.raw_expected.get(seq))

    def decide(self, est: Estimate) -> JointTarget | None:
        """The target of sample ``est.seq + 1``, or None when the run has all its samples."""
        if est.seq >= self.samples:
            return None
        # The estimator's predict step adds its Q before the update; the cost predicts from the same P + Q,
        # with the Q the estimator publishes (its own, whichever estimator and settings it runs).
        p_pred = est.P + np.diag(est.process_noise)
        cfg = self.config
        x_noise = prediction_state(self.model, est.x, est.P, est.q) if self.graphical else None
        cost = ACost(
            self.model,
            est.x,
            p_pred,
            self.weights,
            self.outcomes.planning_noise(self.noise),
            cfg.penalty_a,
            cfg.penalty_b,
            self.outcomes.success if self.outcomes.use_success else None,
            x_noise=x_noise,
            avoid=self.outcomes.avoided(),
            p_noise=self.p_nominal,
            expected=cfg.visibility_use == "expected",
            min_seen=cfg.min_seen,
        )
        seq = est.seq + 1
        decision = plan(self.model, cost, est.q, self.config, run_start.planner_rng(self.seed, 0, seq))
        if self.graphical:
            fixation = fixation_point(self.model, est.x, est.P, decision.q)
            if self.visibility != "geometry":  # the detection tables (either set) predict it
                self.expected[seq] = float(cost.seen_probability(decision.q[None])[0])
                self.raw_expected[seq] = float(cost.seen_probability(decision.q[None], without_hand_map(self.noise))[0])
        else:
            poses, _ = kernels.pose_jacobian_batch(
                decision.q[None], est.x, self.model.kinds, self.model.base, self.model.tool
            )
            fixation = poses[0, :3, 3]
        return JointTarget(self.run_id, seq, decision.q, fixation, time.time())


def _seq_of(payload: bytes | None) -> int:
    """Sample number of an estimate payload; -1 for none or an invalid one."""
    if payload is None:
        return -1
    try:
        return Estimate.decode(payload).seq
    except MessageError:
        return -1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m components.planner", description=__doc__)
    add_common_arguments(parser)
    parser.add_argument("--method", choices=("random", "al", "ucsal", "ccsal"), default=None)
    parser.add_argument("--gamma", type=float, default=None)
    parser.add_argument("--delta", type=float, default=None)
    parser.add_argument("--evals", type=int, default=None)
    parser.add_argument("--criterion", choices=("scaled", "trace"), default=None)
    parser.add_argument("--visibility-use", choices=("expected", "weighted"), default=None)
    parser.add_argument("--min-seen", type=float, default=None, help="graphical: least predicted visibility")
    parser.add_argument("--retry-s", type=float, default=None, help="re-send a target after this long")
    parser.add_argument("--occlusion-length", type=float, default=None, help="graphical: occlusion kernel scale")
    parser.add_argument(
        "--visibility", choices=("detection", "body", "geometry"), default=None, help="graphical: visibility model"
    )
    parser.add_argument("--noise-use", choices=("full", "naive-al"), default=None, help="graphical: Table 5.3")
    return parser


def serve(settings: dict[str, Any], shutdown: Shutdown) -> int:
    """Run the planner until ``shutdown`` is set (or, for the planner, the run is complete)."""
    service = PlannerService(settings)
    try:
        retry_s = float(settings["retry_s"])
        exit_when_done = parse_flag(settings["exit_when_done"])  # "false" from the environment is false
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"planner settings: {exc}") from None
    keys = Keys(settings["prefix"])
    rejected = RateLimitedLog(log)
    inbox = Inbox()
    with open_session(settings, "planner") as session:
        session.declare_subscriber(keys.estimate, inbox.callback("estimate"))
        publisher = session.declare_publisher(keys.target)
        with liveliness(session, keys.alive("planner")):
            log.info(
                "planner up: run %s, method %s, %d samples", service.run_id, service.config.method, service.samples
            )
            target: JointTarget | None = None
            sent_at = 0.0
            last_query = 0.0
            done = False
            while not shutdown.requested:
                item = inbox.get(timeout=0.1)
                payload = item[1] if item else None
                now = time.monotonic()
                if payload is None:
                    # Nothing new. At start-up, or when the target in flight got no estimate back within
                    # retry_s, ask the estimator where the run stands; re-send the target if it is still due.
                    if (target is not None and now - sent_at <= retry_s) or now - last_query < 1.0:
                        continue
                    last_query = now
                    payload = query_one(session, keys.latest_estimate, timeout=1.0)
                    if target is not None and _seq_of(payload) < target.seq:
                        log.info("no estimate for sample %d yet: re-sending its target", target.seq)
                        publisher.put(target.encode())
                        sent_at = time.monotonic()
                        continue
                    if payload is None:
                        continue
                try:
                    est = Estimate.decode(payload)
                except MessageError as exc:
                    rejected.warning(str(exc))
                    continue
                if est.run_id != service.run_id:
                    rejected.warning(f"estimate of unknown run {est.run_id!r}")
                    continue
                if est.x.size != service.model.n_params:
                    # Most likely the estimator and this planner disagree on camera_estimate (a fixed camera's
                    # pose in the state: six values more); `up` sets it for every component.
                    rejected.warning(
                        f"estimate of {est.x.size} parameters; this robot has {service.model.n_params} "
                        "(is camera_estimate the same for the estimator and the planner?)"
                    )
                    continue
                if target is not None and est.seq < target.seq:
                    continue  # the estimate the target in flight was planned from, or older
                if est.seq >= service.samples:
                    if not done:
                        log.info("run %s complete: %d samples, %d updates", est.run_id, est.seq, est.n_updates)
                        done = True
                    if exit_when_done:
                        break
                    continue
                if service.needs_history(est):
                    raw = query_one(session, keys.history, timeout=2.0)
                    try:
                        service.learn(est, History.decode(raw) if raw is not None else None)
                    except MessageError as exc:
                        rejected.warning(f"estimator history: {exc}")
                    if service.needs_history(est):
                        log.warning("no history up to sample %d yet: waiting", est.seq)
                        continue
                else:
                    service.learn(est)
                t0 = time.perf_counter()
                new_target = service.decide(est)
                if new_target is None:
                    continue
                target = new_target
                publisher.put(target.encode())
                sent_at = time.monotonic()
                log.debug("sample %d: planned in %.1f ms", target.seq, (time.perf_counter() - t0) * 1e3)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return component_main(argv, "planner", build_parser(), PlannerSettings, serve)
