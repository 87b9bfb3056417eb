"""A calibration run on disk: what ``calibrate --out`` writes and what the estimator checkpoints.

Both hold the run's settings, the initial estimate and prior, every sample (joints, observed pose, its
covariance, accepted or not and why) and the final state, so a run can be refined, reported and exported
after the fact, by a process that never saw it live.
"""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh, robots
from common.observation import Observation, Sample, Status

Array = NDArray[np.float64]
KIND = "bodyschema-run"


@dataclass
class RunRecord:
    settings: dict[str, Any]
    x0: Array
    p0: Array
    q0: Array
    samples: list[Sample]
    accepted: list[bool]
    reasons: list[str]
    x: Array
    P: Array
    rows: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = float("nan")
    statuses: list[Status] = field(default_factory=list)  # per sample; derived from the reasons if not given
    changes: list[dict[str, Any]] = field(default_factory=list)  # the estimator's detected changes

    def __post_init__(self) -> None:
        if not self.statuses:
            self.statuses = [status_from_reason(r, a) for r, a in zip(self.reasons, self.accepted, strict=True)]

    @property
    def model(self) -> robots.RobotModel:
        """The run's robot; one whose state ends in its fixed camera's error (common.dh) says so, its
        nominal camera where described."""
        model = robots.get_model(str(self.settings.get("robot", "thesis")))
        if self.x0.size == dh.state_size(model.n_joints, camera=True):
            return model.with_camera()
        return model

    def accepted_samples(self) -> list[Sample]:
        return [s for s, ok in zip(self.samples, self.accepted, strict=True) if ok]


def encode_array(a: Array, compact: bool) -> Any:
    """Nested lists (readable), or base64 of the float64 bytes (exact and ~100x faster to write)."""
    if not compact:
        return np.asarray(a).tolist()
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"shape": list(a.shape), "f8": base64.b64encode(a.tobytes()).decode()}


def decode_array(v: Any) -> Array:
    if isinstance(v, dict):
        raw = base64.b64decode(v["f8"], validate=True)
        shape = tuple(int(n) for n in v["shape"])
        if len(raw) != 8 * int(np.prod(shape)):
            raise ValueError("array payload does not match its shape")
        return np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)
    return np.asarray(v, dtype=float)


def status_from_reason(reason: str, accepted: bool) -> Status:
    """The status of a sample written before statuses were recorded (older run files and journals)."""
    if accepted:
        return Status.ACCEPTED
    if reason.startswith("miss"):
        return Status.MISS
    if reason.startswith("gated in re-anchoring") or reason.startswith("refused"):
        return Status.REFUSED
    if reason.startswith("gated"):
        return Status.GATED
    return Status.INVALID


def sample_to_json(
    s: Sample,
    accepted: bool,
    reason: str,
    compact: bool = False,
    status: Status | None = None,
    given: Observation | None = None,
) -> dict[str, Any]:
    """One sample's line; ``given``, the observation as it came when it had IPPE alternatives (the sample
    holds the one the filter chose), so that re-applying the line (a resumed estimator) chooses alike."""
    line = {
        "q": encode_array(s.q, compact),
        "position": encode_array(s.obs.position, compact),
        "rotation": encode_array(s.obs.rotation, compact),
        "covariance": encode_array(s.obs.covariance, compact),
        "accepted": accepted,
        "reason": reason,
        "status": (status or status_from_reason(reason, accepted)).value,
    }
    if given is not None and given.alternatives:
        line["given"] = {
            "position": encode_array(given.position, compact),
            "rotation": encode_array(given.rotation, compact),
            "alternatives": [[encode_array(p, compact), encode_array(r, compact)] for p, r in given.alternatives],
        }
    return line


def input_observation(line: dict[str, Any]) -> Observation | None:
    """The observation as it came, from a line :func:`sample_to_json` wrote with ``given`` (else None)."""
    given = line.get("given")
    if not given:
        return None
    alternatives = tuple((decode_array(p), decode_array(r)) for p, r in given["alternatives"])
    return Observation(
        decode_array(given["position"]), decode_array(given["rotation"]), decode_array(line["covariance"]), alternatives
    )


def to_json(rec: RunRecord, compact: bool = False) -> dict[str, Any]:
    samples = zip(rec.samples, rec.accepted, rec.reasons, rec.statuses, strict=True)
    return {
        "kind": KIND,
        "version": 1,
        "settings": rec.settings,
        "x0": encode_array(rec.x0, compact),
        "p0": encode_array(rec.p0, compact),
        "q0": encode_array(rec.q0, compact),
        "samples": [sample_to_json(s, a, r, compact, st) for s, a, r, st in samples],
        "changes": rec.changes,
        "x": encode_array(rec.x, compact),
        "P": encode_array(rec.P, compact),
        "rows": rec.rows,
        "wall_s": rec.wall_s,
        "link_kinds": [int(k) for k in rec.model.kinds],  # the state's meaning: a Hayati link's d slot is beta
    }


def from_json(data: dict[str, Any]) -> RunRecord:
    if data.get("kind") != KIND or data.get("version") != 1:
        raise ValueError("not a bodyschema run file (kind/version)")
    _check_link_kinds(data)
    samples, accepted, reasons, statuses = [], [], [], []
    for s in data["samples"]:
        obs = Observation(decode_array(s["position"]), decode_array(s["rotation"]), decode_array(s["covariance"]))
        samples.append(Sample(decode_array(s["q"]), obs))
        accepted.append(bool(s["accepted"]))
        reasons.append(str(s["reason"]))
        status = s.get("status")
        statuses.append(status_from_reason(reasons[-1], accepted[-1]) if status is None else Status(status))
    return RunRecord(
        dict(data["settings"]),
        decode_array(data["x0"]),
        decode_array(data["p0"]),
        decode_array(data["q0"]),
        samples,
        accepted,
        reasons,
        decode_array(data["x"]),
        decode_array(data["P"]),
        list(data.get("rows", [])),
        float(data.get("wall_s", float("nan"))),
        statuses,
        [dict(c) for c in data.get("changes", [])],
    )


def _check_link_kinds(data: dict[str, Any]) -> None:
    """A run's state means what its robot's links' forms say (common.dh): one written with other forms (before
    the UR5's and SO-101's parallel axes took Hayati's, its d1, d2 were lengths) is refused, not misread."""
    try:
        model = robots.get_model(str(dict(data["settings"]).get("robot", "thesis")))
    except (ValueError, KeyError, TypeError):
        return  # the robot itself is what is wrong: said where it is rebuilt
    written = data.get("link_kinds", [0] * model.n_joints)
    kinds = [int(k) for k in model.kinds]
    if [int(k) for k in written] != kinds:
        raise ValueError(
            f"the run's link forms {written} are not robot {model.name!r}'s {kinds} (written by an older "
            "bodyschema: a Hayati link's beta sits where its d was); run it again"
        )


def read_journal(path: Path, n: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """An estimator journal in one pass: its first ``n`` sample lines (the state's), and the complete lines
    after them (written after the state; a torn last line is left out)."""
    head: list[dict[str, Any]] = []
    tail: list[dict[str, Any]] = []
    if n == 0 and not path.exists():
        return head, tail
    with path.open() as fh:
        for raw in fh:
            if len(head) < n:
                head.append(json.loads(raw))
                continue
            try:
                tail.append(json.loads(raw))
            except json.JSONDecodeError:
                break
    if len(head) < n:
        raise ValueError(f"journal {path} holds {len(head)} samples, the state says {n}")
    return head, tail


def load(path: Path) -> RunRecord:
    """Read a run file, a directory holding ``run.json``, or an estimator checkpoint."""
    if path.is_dir():
        path = path / "run.json"
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not JSON: {exc.msg}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a run file")
    if "run" in data and data.get("kind") != KIND:  # an estimator checkpoint: header + sample journal
        try:
            samples, _ = read_journal(path.with_name(str(data["journal"])), len(data["seqs"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: cannot read its sample journal ({exc})") from None
        state, data = data, {**data["run"], "samples": samples}
    else:
        state = None
    try:
        record = from_json(data)
        if state is not None:
            # The journal has each sample's verdict as it was given; re-anchoring and changes alter earlier
            # verdicts afterwards, and the state holds the current ones.
            n = len(record.samples)
            record.accepted = [bool(v) for v in state.get("accepted", record.accepted)]
            record.reasons = [str(v) for v in state.get("reasons", record.reasons)]
            online = state.get("online", {})
            statuses = online.get("statuses")
            record.statuses = (
                [Status(v) for v in statuses]
                if statuses is not None
                else [status_from_reason(r, a) for r, a in zip(record.reasons, record.accepted, strict=True)]
            )
            record.changes = [dict(c) for c in online.get("changes", [])]
            if not len(record.accepted) == len(record.reasons) == len(record.statuses) == n:
                raise ValueError("the state's verdicts do not match its journal")
        return record
    except (KeyError, TypeError, ValueError, binascii.Error) as exc:
        raise ValueError(f"{path}: not a usable run file ({exc})") from None
