"""A client session that follows a run of the system: joint states, observations, estimates."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np


class RunWatcher:
    """A client session that follows the run: joint states for the movement, the final estimate."""

    def __init__(self, endpoint: str, prefix: str, credentials: Path | None = None) -> None:
        import zenoh

        from common import access
        from common.keys import Keys
        from common.runtime import zenoh_config

        self.keys = Keys(prefix)
        auth = None
        if credentials is not None:
            auth = access.client_auth("observer", access.read_password(credentials / "observer.secret"))
        self.session = zenoh.open(zenoh_config("client", [endpoint], [], auth))
        self.states: dict[int, Any] = {}
        self.latest_seq = 0
        self.latest: Any = None  # the newest estimate (for the progress line)
        self.misses = 0
        self.arrivals: dict[int, float] = {}
        self.estimates_taken = 0  # every sample on the estimate key, valid or not (what a recorder sees too)
        self.by_seq: dict[int, Any] = {}  # the estimate after each sample (the next observation's prior)
        self.observations: dict[int, Any] = {}  # each sample's first valid observation
        self.session.declare_subscriber(self.keys.joint_state, self._on_state)
        self.session.declare_subscriber(self.keys.observation, self._on_observation)
        self.session.declare_subscriber(self.keys.estimate, self._on_estimate)

    def _on_estimate(self, sample: Any) -> None:
        from common.messages import Estimate, MessageError

        self.estimates_taken += 1
        try:
            est = Estimate.decode(sample.payload.to_bytes())
        except MessageError:
            return
        if est.seq > self.latest_seq:
            self.latest = est
            if est.last_status == "miss":
                self.misses += 1
        self.latest_seq = max(self.latest_seq, est.seq)
        self.arrivals.setdefault(est.seq, time.perf_counter())
        self.by_seq.setdefault(est.seq, est)

    def _on_observation(self, sample: Any) -> None:
        from common.messages import HandObservation, MessageError

        try:
            obs = HandObservation.decode(sample.payload.to_bytes())
        except MessageError:
            return
        self.observations.setdefault(obs.seq, obs)

    def nis(self, seq: int, chain: Any) -> float | None:
        """Sample ``seq``'s observation against the estimate before it (None for a miss or when unseen)."""
        from bodyschema.view import nis

        obs, prior = self.observations.get(seq), self.by_seq.get(seq - 1)
        if obs is None or prior is None or not obs.ok:
            return None
        return nis(chain, prior, obs)

    def iteration_ms(self) -> float:
        """Median time between consecutive estimates: one loop iteration (plan, move, observe, update)."""
        times = [self.arrivals[k] for k in sorted(self.arrivals)]
        return float(np.median(np.diff(times)) * 1e3) if len(times) > 2 else float("nan")

    def _on_state(self, sample: Any) -> None:
        from common.messages import JointState, MessageError

        try:
            state = JointState.decode(sample.payload.to_bytes())
        except MessageError:
            return
        self.states.setdefault(state.seq, state.q)  # a re-sent sample moves the arm only once

    def final_estimate(self, timeout: float = 5.0) -> Any:
        from common.messages import Estimate
        from common.runtime import query_valid

        return query_valid(self.session, self.keys.latest_estimate, timeout, Estimate.decode)

    def refined_x(self, n_params: int, timeout: float = 30.0) -> Any:
        from common.runtime import query_valid

        def decode(payload: bytes) -> Any:
            x = np.asarray(json.loads(payload)["x"], dtype=float)
            if x.shape != (n_params,) or not np.all(np.isfinite(x)):
                raise ValueError(f"refined model: x is not a finite vector of {n_params} parameters")
            return x

        return query_valid(self.session, self.keys.refined, timeout, decode)

    def history(self, timeout: float = 5.0) -> Any:
        from common.messages import History
        from common.runtime import query_valid

        return query_valid(self.session, self.keys.history, timeout, History.decode)

    def close(self) -> None:
        self.session.close()
