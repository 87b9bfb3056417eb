"""What the online estimator reports of a sample and of a change it detected."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from common.observation import Status

# The samples the filter judged (an invalid one is no observation: the detectors and the watch skip it).
OBSERVED = (Status.ACCEPTED, Status.GATED, Status.REFUSED)


@dataclass(frozen=True)
class ChangeEvent:
    """A detected change: when it was detected, where it began, which parameters were re-opened."""

    detected_at: int  # index of the sample that made the detector fire (0-based, in ``samples``)
    onset: int  # index of the first sample the change is thought to explain
    params: tuple[int, ...]  # the re-opened parameters (indices into the DH state)
    group: str  # their name, e.g. "offset 4" or "link 3"
    drift: bool = False  # a change soon after another: a drift, followed by the bank of random-walk filters

    def to_json(self) -> dict[str, Any]:
        return {
            "detected_at": self.detected_at,
            "onset": self.onset,
            "params": list(self.params),
            "group": self.group,
            "drift": self.drift,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ChangeEvent:
        return cls(
            int(d["detected_at"]),
            int(d["onset"]),
            tuple(int(p) for p in d["params"]),
            str(d["group"]),
            bool(d.get("drift", False)),
        )


@dataclass
class StepResult:
    """What one sample did to the estimator."""

    accepted: bool
    status: Status
    reason: str = ""
    nis: float = float("nan")
    alternative: int = -1
    event: str = ""  # "" | "reanchored" | "change" | "relinearised"
    change: ChangeEvent | None = None
