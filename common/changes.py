"""Changes of the true arm at a given sample (issue 11): the arm being calibrated does not stay as it was.

A real arm is knocked, re-assembled or slowly wears while it works; the calibration should notice and
follow. A :class:`Change` says what happens to the *true* arm and from which sample on; the simulators
(geometric and graphical) apply it, and the error metrics are measured against the arm as it is at each
sample (:func:`changed_model`). The estimator and the planner never learn of it: they see only what the
sensors report.

Samples are numbered as on the wire and in the harness loop (``for k in range(1, samples + 1)``); row 0
of a run is before the first sample. A change *at* ``K`` holds from sample ``K`` on: sample ``K`` is the
first one taken with the changed arm. Kinds (magnitudes in the unit named, defaults in brackets):

- ``offset``: one joint's offset grows by [2] deg (the joint picked by the seed), as after a re-zeroed
  encoder;
- ``length``: one link length (a DH ``a`` or ``d`` entry that is a link, picked by the seed) grows by [5]
  mm in magnitude: the link gets longer;
- ``tool``: the observed frame moves [20] mm along the hand frame's own x axis (in the graphical setting
  the markers' mount shifts on the hand);
- ``drift``: every joint offset drifts by [0.01] deg per sample from sample ``K`` on (``K`` sees one step).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass
from dataclasses import replace as dc_replace
from typing import Any

import numpy as np

from common import dh
from common.robots import RIGHT_ARM_JOINTS, TABLE_4_1, RobotModel

KINDS: tuple[str, ...] = ("offset", "length", "tool", "drift")
DEFAULT_MAGNITUDE = {"offset": 2.0, "length": 5.0, "tool": 20.0, "drift": 0.01}
UNITS = {"offset": "deg", "length": "mm", "tool": "mm", "drift": "deg/sample"}
# Largest |magnitude| per kind: a change, not a different robot. A length may shrink, but by less than the
# shortest link (10 mm), so that it stays the same link.
LIMITS = {"offset": 45.0, "length": 50.0, "tool": 100.0, "drift": 1.0}
MIN_LINK_M = 0.010
# The links: the a / d entries of Table 4.1 that are at least 10 mm long (d0, a2, d2, a3, d4, a6, d6). The
# others are zero there, within 1e-7 mm in the URDF table and a few millimetres of fit in a worn arm's
# table; fixing the candidates by the table keeps the pick of a seed the same for every model of the arm.
_TABLE_SI = np.abs(np.asarray(TABLE_4_1, dtype=float).ravel()) / 1000.0
LINK_CANDIDATES: tuple[int, ...] = tuple(
    int(i) for i in np.flatnonzero(dh.length_mask(len(TABLE_4_1)) & (_TABLE_SI >= MIN_LINK_M))
)
_PICK_STREAM = 11  # the seed sequence's second word: apart from the start (0), noise (1), planner (2), outliers (3)
_NONE = (None, "", "none", "None")


@dataclass(frozen=True)
class Change:
    """What happens to the true arm, from which sample on; ``magnitude`` None is the kind's default."""

    kind: str
    at: int
    seed: int = 0
    magnitude: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"change kind must be one of {', '.join(KINDS)}, not {str(self.kind)[:40]!r}")
        if isinstance(self.at, bool) or not isinstance(self.at, int | np.integer) or self.at < 1:
            raise ValueError(f"the change's sample (--change-at) must be an integer >= 1, not {self.at!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"the change's seed (--change-seed) must be an integer >= 0, not {self.seed!r}")
        if self.magnitude is not None:
            m = self.magnitude
            limit, unit = LIMITS[self.kind], UNITS[self.kind]
            if isinstance(m, bool) or not isinstance(m, int | float) or not math.isfinite(m) or m == 0:
                raise ValueError(f"the change's magnitude (--change-magnitude) must be a non-zero number, not {m!r}")
            low = -MIN_LINK_M * 1000.0 if self.kind == "length" else -limit
            if not low < m <= limit:
                raise ValueError(f"a {self.kind} change's magnitude must be in ({low:g}, {limit:g}] {unit}, not {m:g}")

    @property
    def value(self) -> float:
        """The magnitude in the kind's unit (deg, mm, mm, deg/sample)."""
        return float(DEFAULT_MAGNITUDE[self.kind] if self.magnitude is None else self.magnitude)

    @property
    def joint(self) -> int | None:
        """The joint whose offset changes (``offset``), picked by the seed."""
        if self.kind != "offset":
            return None
        return int(np.random.default_rng([self.seed, _PICK_STREAM]).integers(len(RIGHT_ARM_JOINTS)))

    @property
    def parameter(self) -> int | None:
        """Index in the flat DH state of the one parameter the change moves (None for ``drift``: all offsets)."""
        n_links = len(RIGHT_ARM_JOINTS)
        if self.kind == "offset":
            return dh.PARAMS_PER_LINK * int(self.joint or 0) + dh.OFFSET
        if self.kind == "length":
            rng = np.random.default_rng([self.seed, _PICK_STREAM])
            return LINK_CANDIDATES[int(rng.integers(len(LINK_CANDIDATES)))]
        if self.kind == "tool":
            return dh.PARAMS_PER_LINK * (n_links - 1) + dh.A  # see changed_model
        return None

    def for_repetition(self, rep: int) -> Change:
        """The change of repetition ``rep`` of an experiment: seed ``seed + rep`` (rep 0 is the change itself)."""
        return dc_replace(self, seed=self.seed + int(rep))

    def describe(self) -> dict[str, Any]:
        """Plain-dict view for run files: the settings and what the seed picked."""
        out: dict[str, Any] = {"kind": self.kind, "at": int(self.at), "seed": int(self.seed)}
        out.update(magnitude=self.value, unit=UNITS[self.kind])
        labels = dh.param_labels(len(RIGHT_ARM_JOINTS))
        if self.kind == "offset":
            out.update(joint=RIGHT_ARM_JOINTS[int(self.joint or 0)], parameter=labels[int(self.parameter or 0)])
        elif self.kind == "length":
            out.update(parameter=labels[int(self.parameter or 0)], direction="longer (same sign as the length)")
        elif self.kind == "tool":
            out.update(axis="x of the hand frame", parameter=labels[int(self.parameter or 0)])
        else:
            out.update(parameter="every offset", growth="(k - at + 1) * magnitude at sample k >= at")
        return out


def change_from_description(data: Mapping[str, Any] | None) -> Change | None:
    """The change a run file recorded (:meth:`Change.describe`), or None where it recorded none."""
    if not data:
        return None
    return Change(str(data["kind"]), int(data["at"]), int(data.get("seed", 0)), float(data["magnitude"]))


def changed_model(truth: RobotModel, change: Change | None, k: int) -> RobotModel:
    """The true arm as it is when sample ``k`` is taken (``k = 0``: before the first sample).

    Every kind is a change of the DH state ``x`` alone; base, tool and joint limits stay, so the metrics'
    forward kinematics of an estimate (which use the model's base and tool) stay what they were.
    """
    if change is None or k < change.at:
        return truth
    if truth.n_joints != len(RIGHT_ARM_JOINTS) or truth.n_params != dh.PARAMS_PER_LINK * len(RIGHT_ARM_JOINTS):
        raise ValueError(f"a change needs the 7-joint arm, not {truth.n_joints} joints")
    x = truth.x.copy()
    if change.kind == "drift":
        x[dh.OFFSET :: dh.PARAMS_PER_LINK] += np.radians(change.value) * (k - change.at + 1)
    elif change.kind == "offset":
        x[int(change.parameter or 0)] += np.radians(change.value)
    elif change.kind == "length":
        i = int(change.parameter or 0)
        if abs(x[i]) < MIN_LINK_M:
            raise ValueError(f"{dh.param_labels(truth.n_joints)[i]} of {truth.name} is not a link ({x[i]:.4g} m)")
        x[i] += np.sign(x[i]) * change.value / 1000.0
    else:
        # tool: the observed frame H = F_n T moves along its own x: H' = F_n T Tx(m). Where T's rotation keeps
        # x (T = I here), T Tx(m) = Tx(m) T, and F_n Tx(m) = ... Tz(d) Tx(a + m) Rx(alpha) since Rx(alpha)
        # leaves x alone: it is exactly a change of the last link's ``a``, so the filter can identify it. A
        # shift along the hand's y would be no DH table's (a DH frame moves along its z and x only).
        if not np.allclose(truth.tool[:3, :3] @ np.array([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12):
            raise ValueError("a tool change needs a tool transform that keeps the last DH frame's x axis")
        x[int(change.parameter or 0)] += change.value / 1000.0
    return dc_replace(truth, x=x)


def add_change_arguments(parser: argparse.ArgumentParser) -> None:
    """``--change KIND --change-at K [--change-seed N] [--change-magnitude M]`` (checked by change_from_args).

    The values are read as text and checked here, so that a bad one is one line, not argparse's usage block.
    """
    group = parser.add_argument_group("arm change (the true arm changes during the run)")
    group.add_argument("--change", default=None, metavar="KIND", help=f"one of {', '.join(KINDS)}")
    group.add_argument("--change-at", default=None, metavar="K", help="first sample (1-based) with the changed arm")
    group.add_argument("--change-seed", default=None, metavar="N", help="picks the joint / link (default 0)")
    group.add_argument(
        "--change-magnitude",
        default=None,
        metavar="M",
        help="offset deg (2), length mm (5), tool mm (20), drift deg/sample (0.01)",
    )


def change_from_args(args: argparse.Namespace) -> Change | None:
    """The change the flags ask for, or None; a bad value is a ValueError with a one-line message."""
    return change_from_settings(vars(args))


def change_from_settings(settings: Mapping[str, Any]) -> Change | None:
    """The change of settings ``change``, ``change_at``, ``change_seed``, ``change_magnitude`` (text or typed)."""
    kind, at, seed, magnitude = (settings.get(k) for k in ("change", "change_at", "change_seed", "change_magnitude"))
    kind, at, seed, magnitude = (None if v in _NONE else v for v in (kind, at, seed, magnitude))
    if kind is None:
        if at is not None or seed is not None or magnitude is not None:
            raise ValueError("--change-at, --change-seed and --change-magnitude need --change KIND")
        return None
    if at is None:
        raise ValueError(f"--change {str(kind)[:40]} needs --change-at K (the first sample with the changed arm)")
    return Change(
        str(kind),
        _integer(at, "--change-at"),
        0 if seed is None else _integer(seed, "--change-seed"),
        None if magnitude is None else _number(magnitude, "--change-magnitude"),
    )


def change_settings(change: Change | None) -> dict[str, Any]:
    """The settings that carry ``change`` (the inverse of change_from_settings); empty for None."""
    if change is None:
        return {}
    out: dict[str, Any] = {"change": change.kind, "change_at": int(change.at), "change_seed": int(change.seed)}
    if change.magnitude is not None:
        out["change_magnitude"] = float(change.magnitude)
    return out


def _integer(value: Any, name: str) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, not {value!r}")
    if isinstance(value, int | np.integer):
        return int(value)
    try:
        return int(str(value).strip())
    except ValueError:
        raise ValueError(f"{name} must be an integer, not {str(value)[:40]!r}") from None


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, not {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, not {str(value)[:40]!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be a finite number, not {str(value)[:40]!r}")
    return out
