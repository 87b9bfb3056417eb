"""Estimator shell: observations in, estimates out, state kept durably.

Each sample ``seq`` is applied exactly once: an observation for a sample already applied is a duplicate
(the estimate of that sample is re-sent, so a planner that missed it carries on), one that skips ahead
is refused. After every applied sample the state is checkpointed atomically *before* the estimate is
published, so a kill at any moment loses nothing that anybody has seen.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import run_start
from common.keys import Keys
from common.messages import Estimate, HandObservation, History, MessageError
from common.observation import Observation
from common.runtime import (
    COMMON_KEYS,
    ConfigError,
    Inbox,
    RateLimitedLog,
    Shutdown,
    add_common_arguments,
    atomic_write,
    liveliness,
    load_settings,
    open_session,
    run_main,
    setup_logging,
)
from components.estimator.core import EKF, EKFConfig, initial_covariance

log = logging.getLogger("bodyschema.estimator")

DEFAULTS: dict[str, Any] = {
    "mode": "client",
    "connect": [],
    "listen": [],
    "prefix": "bodyschema/icub",
    "robot": "thesis",
    "seed": 0,
    "run_id": "run-0",
    "samples": 50,
    "log_level": "INFO",
    "state_dir": "state",
    "ekf_iterations": 5,
    "residual": "so3",
    "prior": "diagonal",
    "gate_probability": None,
}
ALLOWED = COMMON_KEYS | {"state_dir", "ekf_iterations", "residual", "prior", "gate_probability"}


class EstimatorService:
    """Sequencing, de-duplication and checkpointing around the EKF core; no Zenoh in here."""

    def __init__(self, settings: dict[str, Any], state_path: Path | None) -> None:
        self.run_id = str(settings["run_id"])
        start = run_start.draw_start(str(settings["robot"]), int(settings["seed"]), 0)
        try:
            config = EKFConfig(
                residual=settings["residual"],
                iterations=int(settings["ekf_iterations"]),
                gate_probability=None if settings["gate_probability"] is None else float(settings["gate_probability"]),
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"estimator settings: {exc}") from None
        self.ekf = EKF(start.truth, start.x0, initial_covariance(start.widths, settings["prior"]), config)
        self.state_path = state_path
        self.last_seq = 0
        self.last_q = start.q0.copy()
        self.last_accepted, self.last_reason = True, "initial estimate"
        self.seqs: list[int] = []
        self.accepted: list[bool] = []
        self.reasons: list[str] = []
        if state_path is not None and state_path.exists():
            self._load(state_path)
        self.latest = self._estimate().encode()

    # -- state ------------------------------------------------------------------------------------------
    def _load(self, path: Path) -> None:
        try:
            state = json.loads(path.read_text())
            if state["run_id"] != self.run_id:
                raise ValueError(f"checkpoint is of run {state['run_id']!r}, not {self.run_id!r}")
            self.ekf.load_state_dict(state["ekf"])
            self.last_seq = int(state["last_seq"])
            self.last_q = np.asarray(state["last_q"], dtype=float)
            self.last_accepted, self.last_reason = bool(state["last_accepted"]), str(state["last_reason"])
            self.seqs, self.accepted, self.reasons = state["seqs"], state["accepted"], state["reasons"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"cannot resume from checkpoint {path}: {exc}") from None
        log.info("resumed run %s from %s at sample %d", self.run_id, path, self.last_seq)

    def _checkpoint(self) -> None:
        if self.state_path is None:
            return
        state = {
            "run_id": self.run_id,
            "ekf": self.ekf.state_dict(),
            "last_seq": self.last_seq,
            "last_q": self.last_q.tolist(),
            "last_accepted": self.last_accepted,
            "last_reason": self.last_reason,
            "seqs": self.seqs,
            "accepted": self.accepted,
            "reasons": self.reasons,
        }
        atomic_write(self.state_path, json.dumps(state).encode())

    def _estimate(self) -> Estimate:
        return Estimate(
            self.run_id,
            self.last_seq,
            self.last_q,
            self.ekf.x,
            self.ekf.P,
            self.ekf.n_updates,
            self.ekf.n_rejected,
            self.last_accepted,
            self.last_reason,
            time.time(),
        )

    def history(self) -> History:
        return History(self.run_id, list(self.seqs), list(self.accepted), list(self.reasons))

    # -- the one thing it does ------------------------------------------------------------------------
    def handle(self, obs: HandObservation) -> tuple[bytes | None, str]:
        """Apply ``obs`` if it is the next sample. Returns (estimate payload to publish or None, refusal)."""
        if obs.run_id != self.run_id:
            return None, f"observation of unknown run {obs.run_id!r}"
        if obs.seq <= self.last_seq:
            return self.latest, ""  # duplicate: re-send the estimate, apply nothing
        if obs.seq != self.last_seq + 1:
            return None, f"observation for sample {obs.seq} while waiting for {self.last_seq + 1}"
        if obs.ok:
            result = self.ekf.step(obs.q, Observation(obs.position, obs.rotation, obs.covariance))
            accepted, reason = result.accepted, result.reason
        else:
            self.ekf.predict()
            self.ekf.n_rejected += 1
            accepted, reason = False, f"miss: {obs.reason}"
        self.last_seq, self.last_q = obs.seq, obs.q.copy()
        self.last_accepted, self.last_reason = accepted, reason
        self.seqs.append(obs.seq)
        self.accepted.append(accepted)
        self.reasons.append(reason)
        self._checkpoint()
        self.latest = self._estimate().encode()
        return self.latest, ""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m components.estimator", description=__doc__)
    add_common_arguments(parser)
    parser.add_argument("--state-dir", default=None, help="where the checkpoint lives (survives restarts)")
    parser.add_argument("--ekf-iterations", type=int, default=None)
    parser.add_argument("--residual", choices=("so3", "angle_axis"), default=None)
    parser.add_argument("--prior", choices=("diagonal", "thesis"), default=None)
    parser.add_argument("--gate-probability", type=float, default=None)
    return parser


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    settings = load_settings(args, DEFAULTS, ALLOWED)
    setup_logging(settings["log_level"], "estimator")
    shutdown = Shutdown()
    shutdown.install()
    return serve(settings, shutdown)


def serve(settings: dict[str, Any], shutdown: Shutdown) -> int:
    """Run the estimator until ``shutdown`` is set (or, for the planner, the run is complete)."""
    state_path = Path(settings["state_dir"]) / f"estimator-{settings['run_id']}.json"
    service = EstimatorService(settings, state_path)
    keys = Keys(settings["prefix"])
    rejected = RateLimitedLog(log)
    inbox = Inbox()
    with open_session(settings) as session:
        session.declare_subscriber(keys.observation, inbox.callback("observation"))
        publisher = session.declare_publisher(keys.estimate)
        session.declare_queryable(keys.latest_estimate, lambda q: q.reply(keys.latest_estimate, service.latest))
        session.declare_queryable(keys.history, lambda q: q.reply(keys.history, service.history().encode()))
        with liveliness(session, keys.alive("estimator")):
            log.info("estimator up: run %s at sample %d, prefix %s", service.run_id, service.last_seq, keys.prefix)
            publisher.put(service.latest)
            while not shutdown.requested:
                item = inbox.get(timeout=0.2)
                if item is None:
                    continue
                try:
                    obs = HandObservation.decode(item[1])
                except MessageError as exc:
                    rejected.warning(str(exc))
                    continue
                out, refusal = service.handle(obs)
                if refusal:
                    rejected.warning(refusal)
                if out is not None:
                    publisher.put(out)
    log.info("estimator stopped at sample %d", service.last_seq)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, argv, "estimator")
