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
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import run_start, runfile
from common.keys import Keys
from common.messages import Estimate, HandObservation, History
from common.model_io import dh_table
from common.observation import Observation, Sample, Status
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
from common.settings import EstimatorSettings
from common.settings import defaults as settings_defaults
from common.settings import keys as settings_keys
from components.estimator.core import ESTIMATORS, EKFConfig
from components.estimator.durable import Disk
from components.estimator.online import OnlineEstimator
from components.estimator.refine import RefineResult

log = logging.getLogger("bodyschema.estimator")

DEFAULTS: dict[str, Any] = settings_defaults(EstimatorSettings)
ALLOWED = settings_keys(EstimatorSettings)


class EstimatorService:
    """Sequencing, de-duplication and checkpointing around the EKF core; no Zenoh in here."""

    def __init__(self, settings: dict[str, Any], state_path: Path | None, disk: Disk | None = None) -> None:
        self.disk = disk or Disk()  # the order of its writes and fsyncs is what survives a power loss
        self.run_id = str(settings["run_id"])
        try:
            start = run_start.start_from_settings(settings)
        except ValueError as exc:
            raise ConfigError(f"estimator settings: {exc}") from None
        try:
            if settings["estimator"] not in ESTIMATORS:
                raise ValueError(f"estimator must be one of {ESTIMATORS}, not {str(settings['estimator'])[:40]!r}")
            config = EKFConfig(
                estimator=settings["estimator"],
                process_var=float(settings["process_var"]),
                residual=settings["residual"],
                iterations=int(settings["ekf_iterations"]),
                gate_probability=None if settings["gate_probability"] is None else float(settings["gate_probability"]),
                reanchor_after=int(settings["reanchor_after"]),
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"estimator settings: {exc}") from None
        self.p0 = start.covariance(settings["prior"])
        self.online = OnlineEstimator(start.robot, start.x0, self.p0, config)
        self.ekf = self.online.ekf
        self.x0, self.q0 = start.x0, start.q0
        self.samples_wanted = int(settings["samples"])
        self.run_settings = {
            k: settings.get(k)
            for k in ("run_id", "robot", "seed", "samples", "estimator", "residual", "gate_probability")
        }
        self.run_settings["rep"] = 0
        self.state_path = state_path
        self.lock = threading.Lock()  # queryables read while the loop updates
        self.last_seq = 0
        self.last_q = start.q0.copy()
        self.last_accepted, self.last_reason, self.last_status = True, "initial estimate", Status.INITIAL
        self.seqs: list[int] = []
        self.refined: RefineResult | None = None
        # The shell publishes each estimate before persisting its state (see persist); calls without it
        # (replay, tests) persist inside handle.
        self.defer_persist = False
        self.background_fsync = True  # deferred: the journal's fsync in a thread (False: at once, in order)
        self._unsynced = False
        try:
            self.state_every = int(settings["state_every"])
        except (TypeError, ValueError):
            raise ConfigError(f"state_every must be an integer, not {str(settings['state_every'])[:40]!r}") from None
        if not 1 <= self.state_every <= 10_000:
            raise ConfigError(f"state_every must be in 1..10000, not {self.state_every}")
        self._fsync_wanted = threading.Event()
        self._fsync_thread: threading.Thread | None = None
        if state_path is not None and state_path.exists():
            self._load(state_path)
        elif state_path is not None:
            # A fresh run: the state exists from the start, so the journal is never ahead of nothing.
            journal = self.journal_path
            if journal is not None and journal.exists():
                log.warning("removing %s: a journal without its state file", journal)
                self.disk.remove(journal)
            self._checkpoint()
        self.latest = self._estimate().encode()

    @property
    def samples(self) -> list[Sample]:
        return self.online.samples

    @property
    def accepted(self) -> list[bool]:
        return self.online.accepted

    @property
    def reasons(self) -> list[str]:
        return self.online.reasons

    # -- state ------------------------------------------------------------------------------------------
    # The checkpoint is two files: a journal of the samples, one line appended per sample before its
    # estimate is published (rewriting every sample each time would cost O(samples) per update), and a
    # small state file rewritten atomically every ``state_every`` samples and at the end. The state's
    # last_seq says how many journal lines it covers; loading re-applies the lines after them, which gives
    # the same estimates again (every update is deterministic). The journal is fsynced in a background
    # thread, and synchronously just before each state write, so the state never covers journal lines that
    # a power loss could take; a killed process loses nothing either way (the page cache survives it).
    @property
    def journal_path(self) -> Path | None:
        return None if self.state_path is None else self.state_path.with_suffix(".samples.jsonl")

    def _load(self, path: Path) -> None:
        try:
            state = json.loads(path.read_text())
            if state["run_id"] != self.run_id:
                raise ValueError(f"checkpoint is of run {state['run_id']!r}, not {self.run_id!r}")
            ekf = state["ekf"]
            ekf = {**ekf, "x": runfile.decode_array(ekf["x"]), "P": runfile.decode_array(ekf["P"])}
            self.last_seq = int(state["last_seq"])
            self.last_q = runfile.decode_array(state["last_q"])
            self.last_accepted, self.last_reason = bool(state["last_accepted"]), str(state["last_reason"])
            self.last_status = Status(state.get("last_status", "accepted" if self.last_accepted else "invalid"))
            self.seqs = [int(v) for v in state["seqs"]]
            journal = self.journal_path
            assert journal is not None
            lines, tail = runfile.read_journal(journal, len(self.seqs))
            record = runfile.from_json({**state["run"], "samples": lines})
            # Re-anchoring and changes alter earlier verdicts: the state holds the current ones (and the
            # smoother's window and the detector's memory; an older state has the filter and verdicts only).
            online = dict(state.get("online", {}))
            online.setdefault("accepted", state.get("accepted", record.accepted))
            online.setdefault("reasons", state.get("reasons", record.reasons))
            self.online.load_state_dict({**online, "ekf": ekf}, record.samples)
            # The journal runs ahead of the state (written every state_every samples, and a kill can come
            # between a journal append and the state write): the estimates of those samples may already be
            # out, so apply them again, in order (deterministically: the same estimates).
            if tail:
                extra = runfile.from_json({**state["run"], "samples": tail})
                rows = zip(extra.samples, extra.statuses, extra.reasons, tail, strict=True)
                for sample, status, reason, line in rows:
                    # with the observation as it came (its IPPE alternatives too), so it is applied as it was
                    sample = Sample(sample.q, runfile.input_observation(line) or sample.obs)
                    self._apply(self.last_seq + 1, sample, reason if status is Status.MISS else None)
                lines.extend(tail)
            self.disk.replace(journal, "".join(json.dumps(line) + "\n" for line in lines).encode())
            if tail:
                self._checkpoint()
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"cannot resume from checkpoint {path}: {exc}") from None
        log.info("resumed run %s from %s at sample %d", self.run_id, path, self.last_seq)

    def _append_journal(self, sample: dict[str, Any]) -> None:
        """The sample's line, written (not yet fsynced) before its estimate goes out: a kill keeps it."""
        if self.journal_path is None:
            return
        self.disk.append(self.journal_path, (json.dumps(sample) + "\n").encode())
        self._unsynced = True

    def persist(self) -> None:
        """After the estimate is published: the journal's fsync (in a background thread: a killed process
        loses nothing either way, the fsync only guards against a power loss), and every ``state_every``
        samples and at the end the state file (loading re-applies the journal lines after it)."""
        if self._unsynced and self.journal_path is not None:
            self._unsynced = False
            if self.defer_persist and self.background_fsync:
                if self._fsync_thread is None:
                    self._fsync_thread = threading.Thread(target=self._fsync_loop, name="journal-fsync", daemon=True)
                    self._fsync_thread.start()
                self._fsync_wanted.set()
            else:
                self._fsync_journal()
        if not self.defer_persist or self.last_seq % self.state_every == 0 or self.last_seq >= self.samples_wanted:
            # The journal lines the state covers reach the disk first (one fsync per state write, off the
            # publish path): after a power loss the state never claims samples the journal lost.
            self._fsync_journal()
            self._checkpoint()

    def _fsync_journal(self) -> None:
        if self.journal_path is not None:
            self.disk.sync(self.journal_path)

    def _fsync_loop(self) -> None:
        while True:
            self._fsync_wanted.wait()
            self._fsync_wanted.clear()
            try:
                self._fsync_journal()
            except OSError as exc:
                log.warning("journal fsync failed: %s", exc)

    def _checkpoint(self) -> None:
        if self.state_path is None or self.journal_path is None:
            return
        header = runfile.to_json(self.record(with_samples=False), compact=True)
        ekf_state = {
            "x": header["x"],
            "P": header["P"],
            "n_updates": self.ekf.n_updates,
            "n_rejected": self.ekf.n_rejected,
        }
        online = self.online.state_dict()
        del online["ekf"], online["accepted"], online["reasons"]  # beside it, as older states have them
        state = {
            "run_id": self.run_id,
            "ekf": ekf_state,
            "last_seq": self.last_seq,
            "last_q": runfile.encode_array(self.last_q, True),
            "last_accepted": self.last_accepted,
            "last_reason": self.last_reason,
            "last_status": self.last_status.value,
            "seqs": self.seqs,
            "accepted": self.online.accepted,
            "reasons": self.online.reasons,
            "online": online,
            "run": header,
            "journal": self.journal_path.name,
        }
        # fsynced, renamed, the directory fsynced: after a power loss the old state or the new, never a torn one
        self.disk.replace(self.state_path, json.dumps(state).encode())

    def record(self, with_samples: bool = True) -> runfile.RunRecord:
        """The run so far in the run-file format (what ``bodyschema report`` and ``export`` read)."""
        return runfile.RunRecord(
            dict(self.run_settings),
            self.x0,
            self.p0,
            self.q0,
            list(self.online.samples) if with_samples else [],
            list(self.online.accepted) if with_samples else [],
            list(self.online.reasons) if with_samples else [],
            self.ekf.x.copy(),
            self.ekf.P.copy(),
            statuses=list(self.online.statuses) if with_samples else [],
            changes=[c.to_json() for c in self.online.changes],
        )

    def refine_now(self) -> RefineResult:
        """Batch refinement over what the estimate stands on (at the end of the run, or on request)."""
        with self.lock:
            return self.online.refine()

    def refined_payload(self, result: RefineResult) -> bytes:
        """The refined model as JSON: DH table with standard deviations, and the MAP costs."""
        table = dh_table(self.ekf.model, result.x_refined, result.covariance)
        table.update(
            run_id=self.run_id,
            samples=self.last_seq,
            used=result.used,
            gated=result.gated,
            cost_online=result.cost_online,
            cost_refined=result.cost_refined,
            x=result.x_refined.tolist(),
        )
        return json.dumps(table).encode()

    def _estimate(self) -> Estimate:
        changes = self.online.changes
        last = changes[-1] if changes else None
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
            process_noise=self.online.process_noise,
            last_status=self.last_status.value,
            n_changes=len(changes),
            change_seq=0 if last is None else self.seqs[last.detected_at],
            change_onset=0 if last is None else self.seqs[last.onset],
            change_group="" if last is None else last.group,
        )

    def history(self) -> History:
        with self.lock:  # the loop appends while a query reads
            online = self.online
            qs = [sample.q.tolist() for sample in online.samples]
            statuses = [v.value for v in online.statuses]
            return History(self.run_id, list(self.seqs), qs, list(online.accepted), list(online.reasons), statuses)

    # -- the one thing it does ------------------------------------------------------------------------
    def _apply(self, seq: int, sample: Sample, miss: str | None) -> tuple[bool, str, Sample]:
        """Apply sample ``seq`` (an observation, or a miss with its reason) to the filter and the record.

        Returns the verdict and the sample as recorded: with the alternative the filter chose, if any.
        """
        with self.lock:
            if miss is None:
                result = self.online.step(sample.q, sample.obs)
                if result.event == "reanchored":
                    log.warning("%d samples in a row refused: re-anchored", self.ekf.config.reanchor_after)
                elif result.change is not None:
                    c = result.change  # sample index i is sample seq i + 1: the shell takes them in order
                    log.warning(
                        "change detected at sample %d (from sample %d on): re-opened %s", seq, c.onset + 1, c.group
                    )
            else:
                # A miss leaves the filter as it was (no predict step either), as in the in-process harness.
                result = self.online.miss(sample, miss)
            sample = self.online.samples[-1]  # with the alternative the filter chose, if any
            accepted, reason = result.accepted, result.reason
            self.last_seq, self.last_q = seq, sample.q.copy()
            self.last_accepted, self.last_reason, self.last_status = accepted, reason, result.status
            self.seqs.append(seq)
        return accepted, reason, sample

    def handle(self, obs: HandObservation) -> tuple[bytes | None, str]:
        """Apply ``obs`` if it is the next sample. Returns (estimate payload to publish or None, refusal)."""
        if obs.run_id != self.run_id:
            return None, f"observation of unknown run {obs.run_id!r}"
        if obs.seq <= self.last_seq:
            return self.latest, ""  # duplicate: re-send the estimate, apply nothing
        if obs.seq != self.last_seq + 1:
            return None, f"observation for sample {obs.seq} while waiting for {self.last_seq + 1}"
        if obs.q.size != self.online.ekf.model.n_joints:
            return None, f"observation at {obs.q.size} joints; this arm has {self.online.ekf.model.n_joints}"
        alternatives = ((obs.alt_position, obs.alt_rotation),) if obs.ok and obs.has_alternative else ()
        given = Sample(
            obs.q.copy(),
            Observation(obs.position, obs.rotation, obs.covariance, alternatives, noise_sigmas=obs.declared_noise),
        )
        accepted, reason, sample = self._apply(obs.seq, given, None if obs.ok else f"miss: {obs.reason}")
        status = self.online.statuses[-1]
        line = runfile.sample_to_json(sample, accepted, reason, compact=True, status=status, given=given.obs)
        self._append_journal(line)
        if not self.defer_persist:
            self.persist()
        self.latest = self._estimate().encode()
        if self.last_seq == self.samples_wanted:
            self.refined = self.refine_now()
            log.info(
                "run %s complete: refined over %d samples, MAP cost %.1f -> %.1f",
                self.run_id,
                self.refined.used,
                self.refined.cost_online,
                self.refined.cost_refined,
            )
        return self.latest, ""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m components.estimator", description=__doc__)
    add_common_arguments(parser)
    parser.add_argument("--state-dir", default=None, help="where the checkpoint lives (survives restarts)")
    parser.add_argument("--estimator", choices=ESTIMATORS, default=None, help="smoother (default) or ekf (thesis)")
    parser.add_argument("--process-var", type=float, default=None, help="ekf: its fixed process noise Q (3.24)")
    parser.add_argument("--ekf-iterations", type=int, default=None)
    parser.add_argument("--residual", choices=("so3", "angle_axis"), default=None)
    parser.add_argument("--prior", choices=("diagonal", "thesis"), default=None)
    parser.add_argument("--gate-probability", type=float, default=None)
    parser.add_argument("--reanchor-after", type=int, default=None)
    parser.add_argument("--state-every", type=int, default=None, help="write the state file every N samples")
    return parser


def serve(settings: dict[str, Any], shutdown: Shutdown) -> int:
    """Run the estimator until ``shutdown`` is set (or, for the planner, the run is complete)."""
    state_path = Path(settings["state_dir"]) / f"estimator-{settings['run_id']}.json"
    service = EstimatorService(settings, state_path)
    keys = Keys(settings["prefix"])
    rejected = RateLimitedLog(log)
    inbox = Inbox()
    with open_session(settings, "estimator") as session:
        session.declare_subscriber(keys.observation, inbox.callback("observation"))
        publisher = session.declare_publisher(keys.estimate)
        session.declare_queryable(keys.latest_estimate, lambda q: q.reply(keys.latest_estimate, service.latest))
        session.declare_queryable(keys.history, lambda q: q.reply(keys.history, service.history().encode()))

        # At the end of the run the refinement made then; before, one made on request: a least-squares
        # solve over the run, so a worker thread makes it and replies, not Zenoh's callback thread.
        refine_requests: queue.Queue[Any] = queue.Queue(maxsize=16)

        def refine_worker() -> None:
            while True:
                query = refine_requests.get()
                try:
                    result = service.refined or service.refine_now()
                    query.reply(keys.refined, service.refined_payload(result))
                except Exception as exc:  # a failed solve or a gone querier: one line, the next request goes on
                    log.warning("refined-model query not answered: %s", exc)
                finally:
                    query.drop()

        def on_refined(query: Any) -> None:
            try:
                refine_requests.put_nowait(query)
            except queue.Full:
                query.drop()  # the querier gets no reply and times out; the loop is not held up

        threading.Thread(target=refine_worker, name="refine", daemon=True).start()
        session.declare_queryable(keys.refined, on_refined)
        with liveliness(session, keys.alive("estimator")):
            log.info("estimator up: run %s at sample %d, prefix %s", service.run_id, service.last_seq, keys.prefix)
            publisher.put(service.latest)
            service.defer_persist = True

            def publish(payload: bytes) -> None:
                publisher.put(payload)
                service.persist()  # while the planner plans: the loop does not wait for the disk

            serve_inbox(shutdown, inbox, HandObservation.decode, service.handle, publish, rejected)
    log.info("estimator stopped at sample %d", service.last_seq)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return component_main(argv, "estimator", build_parser(), EstimatorSettings, serve)
