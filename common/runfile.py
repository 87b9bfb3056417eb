"""A calibration run on disk: what ``calibrate --out`` writes and what the estimator checkpoints.

Both hold the run's settings, the initial estimate and prior, every sample (joints, observed pose, its
covariance, accepted or not and why) and the final state, so a run can be refined, reported and exported
after the fact, by a process that never saw it live.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import robots
from common.observation import Observation, Sample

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

    @property
    def model(self) -> robots.RobotModel:
        return robots.get_model(str(self.settings.get("robot", "thesis")))

    def accepted_samples(self) -> list[Sample]:
        return [s for s, ok in zip(self.samples, self.accepted, strict=True) if ok]


def sample_to_json(s: Sample, accepted: bool, reason: str) -> dict[str, Any]:
    return {
        "q": s.q.tolist(),
        "position": s.obs.position.tolist(),
        "rotation": s.obs.rotation.tolist(),
        "covariance": s.obs.covariance.tolist(),
        "accepted": accepted,
        "reason": reason,
    }


def to_json(rec: RunRecord) -> dict[str, Any]:
    return {
        "kind": KIND,
        "version": 1,
        "settings": rec.settings,
        "x0": rec.x0.tolist(),
        "p0": rec.p0.tolist(),
        "q0": rec.q0.tolist(),
        "samples": [sample_to_json(s, a, r) for s, a, r in zip(rec.samples, rec.accepted, rec.reasons, strict=True)],
        "x": rec.x.tolist(),
        "P": rec.P.tolist(),
        "rows": rec.rows,
        "wall_s": rec.wall_s,
    }


def from_json(data: dict[str, Any]) -> RunRecord:
    if data.get("kind") != KIND or data.get("version") != 1:
        raise ValueError("not a bodyschema run file (kind/version)")
    samples, accepted, reasons = [], [], []
    for s in data["samples"]:
        obs = Observation(
            np.asarray(s["position"], float), np.asarray(s["rotation"], float), np.asarray(s["covariance"], float)
        )
        samples.append(Sample(np.asarray(s["q"], float), obs))
        accepted.append(bool(s["accepted"]))
        reasons.append(str(s["reason"]))
    return RunRecord(
        dict(data["settings"]),
        np.asarray(data["x0"], float),
        np.asarray(data["p0"], float),
        np.asarray(data["q0"], float),
        samples,
        accepted,
        reasons,
        np.asarray(data["x"], float),
        np.asarray(data["P"], float),
        list(data.get("rows", [])),
        float(data.get("wall_s", float("nan"))),
    )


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
    if "run" in data and data.get("kind") != KIND:  # an estimator checkpoint wraps the run record
        data = data["run"]
    try:
        return from_json(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a usable run file ({exc})") from None
