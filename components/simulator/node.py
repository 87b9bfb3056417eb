"""Simulator shell: joint targets in, joint states and observations out.

Geometric setting: the observation is the true hand pose with Table 4.3 noise, drawn from a stream keyed
by the sample number, so re-executing a sample after a restart gives the same observation. Graphical
setting: the SAPIEN-rendered arm is posed, the eye fixates the target's fixation point, and the image goes
out as a camera frame (with the camera pose) for the vision component. A target for
the sample just executed is a duplicate: its observation is re-sent unchanged. Targets outside the joint
limits, or further from the current pose than the arm may move in one step, are refused: the arm never
leaves its limits, whatever it is sent. A change of the true arm (``--change KIND --change-at K``,
:mod:`common.changes`) is applied from sample ``K`` on, in both settings; only the simulator has it.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from common import run_start
from common.changes import add_change_arguments, change_from_settings
from common.description import has_fixed_camera
from common.keys import Keys
from common.messages import CameraFrame, Estimate, HandObservation, JointState, JointTarget
from common.noise import GeometricNoise
from common.runtime import (
    ConfigError,
    Inbox,
    RateLimitedLog,
    Shutdown,
    add_common_arguments,
    component_main,
    liveliness,
    open_session,
    query_valid,
    retry,
    serve_inbox,
)
from common.settings import SimulatorSettings
from common.settings import defaults as settings_defaults
from common.settings import keys as settings_keys
from common.truth import draw_truth, run_wear
from components.simulator.core import GeometricSimulator

log = logging.getLogger("bodyschema.simulator")

DEFAULTS: dict[str, Any] = settings_defaults(SimulatorSettings)
ALLOWED = settings_keys(SimulatorSettings)


class SimulatorService:
    """The arm's state and the observation of each sample; no Zenoh in here."""

    def __init__(self, settings: dict[str, Any]) -> None:
        self.run_id = str(settings["run_id"])
        self.seed = int(settings["seed"])
        try:
            start = run_start.start_from_settings(settings)
        except ValueError as exc:
            raise ConfigError(f"simulator settings: {exc}") from None
        self.truth = draw_truth(str(settings["robot"]), self.seed, 0).arm
        # Typed by load_settings, or text from a recording's settings (replay): parsed the same either way.
        self.change = change_from_settings(settings)
        self.sim = GeometricSimulator(self.truth, GeometricNoise(), change=self.change)
        self.q = start.q0.copy()
        self.seq = 0
        step = settings.get("max_step_deg")
        self.max_step = np.inf if step is None else np.radians(float(step))
        self.last_outputs: tuple[bytes, bytes] | None = None
        self.graphical: Any = None
        self.wear: Any = None
        if settings["setting"] == "graphical":
            from components.simulator.graphical import GraphicalConfig, GraphicalSimulator, truth_model

            try:
                fixed = has_fixed_camera(str(settings["robot"]))
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
            if not fixed and settings["robot"] != "urdf":
                raise ConfigError("the graphical setting renders the iCub ('urdf') or a description with a camera")
            wear = run_wear(
                "graphical",
                bool(settings["wear"]),
                settings["wear_seed"],
                self.seed,
                0,
                float(settings["wear_mm"]),
                float(settings["wear_deg"]),
                float(settings["camera_mm"]),
                float(settings["camera_deg"]),
            )
            self.wear = wear
            if fixed:
                from components.simulator.arm_scene import described_truth
                from components.simulator.fixed_camera import FixedCameraSimulator

                if self.change is not None or settings["eyes"] != "right":
                    raise ConfigError("a fixed camera renders one view and no change of the arm")
                try:
                    self.truth = described_truth(str(settings["robot"]), wear)
                    self.graphical = FixedCameraSimulator(str(settings["robot"]), wear, str(settings["renderer"]))
                except ValueError as exc:  # a description whose URDF, meshes or links do not render
                    raise ConfigError(str(exc)) from None
            else:
                if wear is not None:
                    self.truth = truth_model(wear)  # the worn arm (same joint limits)
                config = GraphicalConfig(eye=settings["eyes"], wear=wear, shader=str(settings["renderer"]))
                self.graphical = GraphicalSimulator(config)  # warm-up once

    def resync(self, est: Estimate) -> None:
        """After a restart: the arm is where the last applied sample left it."""
        if est.run_id == self.run_id and est.seq > self.seq:
            self.seq, self.q = est.seq, est.q.copy()
            self.last_outputs = None  # they were of an older sample: a re-sent target must not get them

    def behind(self, target: JointTarget) -> bool:
        """A target beyond the next sample: this simulator missed samples the estimator applied (it came
        up before the estimator had the last observation of its predecessor, or while it was down)."""
        return target.run_id == self.run_id and target.seq > self.seq + 1

    def state(self) -> JointState:
        return JointState(self.run_id, self.seq, self.q, time.time())

    def handle(self, target: JointTarget) -> tuple[tuple[bytes, bytes] | None, str]:
        """Execute ``target``; returns the (joint state, observation) payloads to publish, or a refusal."""
        if target.run_id != self.run_id:
            return None, f"target of unknown run {target.run_id!r}"
        if target.seq == self.seq and self.last_outputs is not None:
            return self.last_outputs, ""  # duplicate: the same sample, re-sent as it was
        if target.seq != self.seq + 1:
            return None, f"target for sample {target.seq} while at sample {self.seq}"
        if target.q.shape != self.q.shape:
            return None, f"target for {target.q.size} joints; this arm has {self.q.size}"
        if np.any(target.q < self.truth.lower - 1e-9) or np.any(target.q > self.truth.upper + 1e-9):
            return None, "target outside the joint limits"
        if np.abs(target.q - self.q).max() > self.max_step:
            return None, f"target jumps more than {np.degrees(self.max_step):.0f} deg in one step"
        self.q = self.truth.clip(target.q)
        self.seq = target.seq
        if self.graphical is not None:
            from components.simulator.graphical import rendered_arm

            arm = None if self.change is None else rendered_arm(self.change, self.seq, self.wear)
            frame = self.graphical.capture(self.q, target.fixation, arm)
            first, *more = frame.views
            message = CameraFrame(
                self.run_id, self.seq, self.q, first.t_root_cam, frame.intrinsics, first.pixels, time.time(),
                "both" if more else first.eye,
                more[0].t_root_cam if more else np.eye(4),
                more[0].pixels if more else None,
            )  # fmt: skip
            self.last_outputs = (self.state().encode(), message.encode())
            return self.last_outputs, ""
        obs = self.sim.observe(self.q, run_start.noise_rng(self.seed, 0, self.seq), seq=self.seq)
        observation = HandObservation.of(self.run_id, self.seq, self.q, obs, "geometric", time.time())
        self.last_outputs = (self.state().encode(), observation.encode())
        return self.last_outputs, ""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m components.simulator", description=__doc__)
    add_common_arguments(parser)
    parser.add_argument("--max-step-deg", type=float, default=None, help="largest joint move per sample")
    parser.add_argument("--wear", choices=("true", "false"), default=None, help="graphical: render a worn arm (true)")
    parser.add_argument("--wear-seed", type=int, default=None, help="graphical: the wear's seed (default: --seed)")
    add_change_arguments(parser)
    return parser


def serve(settings: dict[str, Any], shutdown: Shutdown) -> int:
    """Run the simulator until ``shutdown`` is set (or, for the planner, the run is complete)."""
    service = SimulatorService(settings)
    keys = Keys(settings["prefix"])
    rejected = RateLimitedLog(log)
    inbox = Inbox()
    with open_session(settings, "simulator") as session:

        def latest() -> Estimate | None:
            est: Estimate | None = query_valid(session, keys.latest_estimate, 1.0, Estimate.decode)
            return est

        def resync() -> None:
            est = latest()
            if est is not None:
                service.resync(est)

        # Re-synchronise before taking targets: the estimator knows the last sample applied.
        first = retry(latest, attempts=3, wait=0.5, shutdown=shutdown)
        if first is not None:
            service.resync(first)

        def handle(target: JointTarget) -> tuple[tuple[bytes, bytes] | None, str]:
            # A target beyond the next sample: ask the estimator again (it may have applied the last
            # observation of this simulator's predecessor after the first query, or been down then);
            # without this, the planner's re-sent target was refused for ever (the restart race).
            if service.behind(target):
                resync()
            return service.handle(target)

        session.declare_subscriber(keys.target, inbox.callback("target"))
        state_pub = session.declare_publisher(keys.joint_state)
        # Geometric: the observation itself; graphical: the camera frame the vision turns into one.
        obs_pub = session.declare_publisher(keys.frame if service.graphical is not None else keys.observation)
        session.declare_queryable(keys.current_state, lambda q: q.reply(keys.current_state, service.state().encode()))
        with liveliness(session, keys.alive("simulator")):
            log.info("simulator up: run %s at sample %d", service.run_id, service.seq)
            if service.change is not None:
                log.info("the true arm changes: %s", service.change.describe())

            def publish(out: tuple[bytes, bytes]) -> None:
                state_pub.put(out[0])
                obs_pub.put(out[1])

            serve_inbox(shutdown, inbox, JointTarget.decode, handle, publish, rejected)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return component_main(argv, "simulator", build_parser(), SimulatorSettings, serve)
