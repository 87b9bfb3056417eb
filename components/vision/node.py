"""Vision shell: camera frames in, hand observations (or misses) out.

In the geometric setting the simulator publishes hand poses itself and no frame arrives; the vision
component then only keeps its liveliness token. In the graphical setting every frame becomes exactly one
observation of the same sample: a hand pose with the (4.4) covariance (a frame of both eyes: the joint
PnP's), or a miss with its reason.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from common.description import described_layout
from common.keys import Keys
from common.markers import icub_hand_layout
from common.messages import CameraFrame, HandObservation
from common.noise import MarkerNoise
from common.runtime import (
    ConfigError,
    Inbox,
    RateLimitedLog,
    Shutdown,
    add_common_arguments,
    component_main,
    liveliness,
    open_session,
    serve_inbox,
)
from common.settings import VisionSettings
from common.settings import defaults as settings_defaults
from common.settings import keys as settings_keys
from common.stereo import StereoNoise
from components.vision.core import MarkerDetector, estimate_hand_views

log = logging.getLogger("bodyschema.vision")

DEFAULTS: dict[str, Any] = settings_defaults(VisionSettings)
ALLOWED = settings_keys(VisionSettings)


class VisionService:
    """Frame -> observation with the pose-dependent covariance; no Zenoh in here."""

    def __init__(self, settings: dict[str, Any]) -> None:
        self.run_id = str(settings["run_id"])
        # The iCub's hand, or a described arm's markers (the geometric setting sends no frames to look at).
        graphical = settings["setting"] == "graphical"
        try:
            self.layout = described_layout(str(settings["robot"])) if graphical else icub_hand_layout()
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self.detector = MarkerDetector(self.layout.length)
        self.noise = MarkerNoise()
        self.stereo = StereoNoise()  # the joint PnP's corner noise, for frames of both eyes

    def handle(self, frame: CameraFrame) -> tuple[bytes | None, str]:
        if frame.run_id != self.run_id:
            return None, f"frame of unknown run {frame.run_id!r}"
        if frame.seq < 1:
            return None, "frame with sample number 0"
        views = [(self.detector.detect(pixels, frame.intrinsics), pose) for _, pose, pixels in frame.views()]
        est = estimate_hand_views(views, frame.intrinsics, self.layout, self.noise, self.stereo)
        if isinstance(est, str):
            obs = HandObservation(
                self.run_id, frame.seq, frame.q, False, np.zeros(3), np.eye(3), np.eye(6), "vision", est, time.time()
            )
        else:
            pose = est.t_root_hand
            alt = est.alternatives[0] if est.alternatives else None
            obs = HandObservation(
                self.run_id,
                frame.seq,
                frame.q,
                True,
                pose[:3, 3],
                pose[:3, :3],
                est.covariance,
                "vision",
                "",
                time.time(),
                alt is not None,
                alt[:3, 3] if alt is not None else np.zeros(3),
                alt[:3, :3] if alt is not None else np.eye(3),
            )
        return obs.encode(), ""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m components.vision", description=__doc__)
    add_common_arguments(parser)
    return parser


def serve(settings: dict[str, Any], shutdown: Shutdown) -> int:
    """Run the vision component until ``shutdown`` is set."""
    service = VisionService(settings)
    keys = Keys(settings["prefix"])
    rejected = RateLimitedLog(log)
    inbox = Inbox(maxsize=8)  # frames are large: keep few, drop the oldest work rather than memory
    with open_session(settings, "vision") as session:
        session.declare_subscriber(keys.frame, inbox.callback("frame"))
        publisher = session.declare_publisher(keys.observation)
        with liveliness(session, keys.alive("vision")):
            log.info("vision up: run %s", service.run_id)
            serve_inbox(shutdown, inbox, CameraFrame.decode, service.handle, publisher.put, rejected)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return component_main(argv, "vision", build_parser(), VisionSettings, serve)
