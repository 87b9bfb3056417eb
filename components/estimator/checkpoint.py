"""The online estimator's checkpoint: everything but the samples (the journal holds those), so that a
restarted estimator resumes bit-identically, detector, drift bank and window included."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from common.observation import Sample, Status
from common.runfile import decode_array, encode_array, status_from_reason
from components.estimator.drift import WATCH_RATES, DriftBank
from components.estimator.events import OBSERVED, ChangeEvent

if TYPE_CHECKING:
    from components.estimator.online import OnlineEstimator


def dump(est: OnlineEstimator) -> dict[str, Any]:
    """Everything but the samples (those are in the journal), to resume bit-identically."""
    w = est.window
    return {
        "ekf": est.ekf.state_dict(),
        "Q": encode_array(np.diag(est.ekf.Q), True),
        "accepted": list(est.accepted),
        "reasons": list(est.reasons),
        "statuses": [s.value for s in est.statuses],
        "nis": [None if math.isnan(v) else v for v in est.nis],
        "loglik": [None if math.isnan(v) else v for v in est.loglik],
        "ambiguous": list(est.ambiguous),
        "changes": [c.to_json() for c in est.changes],
        "cusum": [est.cusum, est.cusum_start],
        "bank": None if est.bank is None else est.bank.state_dict(),
        "watch": None if est.watch is None else est.watch.state_dict(),
        "anchor_x": encode_array(w.x, True),
        "anchor_info": encode_array(w.info, True),
        "window_start": w.start,
        "since_solve": w.since_solve,
        # base64 of the float64 bytes: exact, and the state file is written every few samples
        "snapshots": [[i, encode_array(x, True), encode_array(p, True)] for i, x, p in w.snapshots],
    }


def load(est: OnlineEstimator, state: dict[str, Any], samples: list[Sample]) -> None:
    """Restore :meth:`state_dict` output with the journal's samples; refuses what does not fit."""
    n = len(samples)
    est.ekf.load_state_dict(state["ekf"])
    q = decode_array(state["Q"]) if "Q" in state else np.diag(est.ekf.Q)
    if q.shape != (est.x0.size,) or not np.all(np.isfinite(q)) or np.any(q < 0):
        raise ValueError("checkpoint's process noise does not fit the model")
    est.ekf.Q = np.diag(q)
    est.samples = list(samples)
    est._cinv = {}
    est.accepted = [bool(v) for v in state["accepted"]]
    est.reasons = [str(v) for v in state["reasons"]]
    statuses = state.get("statuses")
    if statuses is None:
        est.statuses = [status_from_reason(r, a) for r, a in zip(est.reasons, est.accepted, strict=True)]
    else:
        est.statuses = [Status(v) for v in statuses]
    est.nis = [float("nan") if v is None else float(v) for v in state.get("nis", [None] * n)]
    est.loglik = [float("nan") if v is None else float(v) for v in state.get("loglik", [None] * n)]
    est.ambiguous = [bool(v) for v in state.get("ambiguous", [False] * n)]
    est._observed = sum(st in OBSERVED for st in est.statuses)
    if not (
        len(est.accepted)
        == len(est.reasons)
        == len(est.statuses)
        == len(est.nis)
        == len(est.loglik)
        == len(est.ambiguous)
        == n
    ):
        raise ValueError("checkpoint's verdicts do not match its samples")
    est.changes = [ChangeEvent.from_json(c) for c in state.get("changes", [])]
    cusum, start = state.get("cusum", [0.0, n])
    est.cusum, est.cusum_start = float(cusum), int(start)
    est.bank = None
    if state.get("bank") is not None:
        est.bank = DriftBank(est.ekf.model, est.ekf.x, est.ekf.P, est.p0, est.config, est.ekf.compiled)
        est.bank.load_state_dict(state["bank"])
    est.watch = None
    if state.get("watch") is not None:
        m, cfg = est.ekf.model, est.config
        est.watch = DriftBank(m, est.ekf.x, est.ekf.P, est.p0, cfg, est.ekf.compiled, rates=WATCH_RATES)
        est.watch.load_state_dict(state["watch"])
    w = est.window
    if "anchor_x" in state:
        w.x = decode_array(state["anchor_x"])
        w.info = decode_array(state["anchor_info"])
        w.start, w.since_solve = int(state["window_start"]), int(state["since_solve"])
        w.snapshots.clear()
        for i, x, p in state["snapshots"]:
            w.snapshots.append((int(i), decode_array(x), decode_array(p)))
    if w.x.shape != est.x0.shape or w.info.shape != est.p0.shape or not 0 <= w.start <= n:
        raise ValueError("checkpoint's window does not fit the model")
