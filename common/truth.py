"""The truth: the arm the simulator renders and the metrics measure against. Nothing that plans or
estimates imports this module (a test holds ``components/planner``, ``components/estimator`` and
``components/vision`` to it).

In the geometric setting the truth is the published table (the thesis's protocol; the robot starts from
an estimate 46 mm / 54 deg off it). In the graphical setting it is the URDF's arm, worn by a seeded
:class:`~components.simulator.scene.Wear` unless the run says ``--no-wear`` (then nominal = truth).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import robots
from common.run_start import start_stream

Array = NDArray[np.float64]


WEAR_MM, WEAR_DEG = 2.0, 1.0  # an assembled robot's joint-origin errors (the default wear, per axis)
MAX_WEAR_MM, MAX_WEAR_DEG = 20.0, 10.0
# Where a camera on a tripod beside the arm really is, against where its description puts it (per axis of the
# camera's frame): a pose measured with a tape and a level, not by a hand-eye calibration.
CAMERA_MM, CAMERA_DEG = 5.0, 1.0


@dataclass(frozen=True)
class Wear:
    """Hidden geometric error of the rendered arm: joint-origin offsets, uniform in +-``mm`` and +-``deg``."""

    seed: int = 0
    mm: float = WEAR_MM
    deg: float = WEAR_DEG
    # A fixed camera's pose error (an arm with a camera beside it; the iCub's eyes are in its head).
    camera_mm: float = CAMERA_MM
    camera_deg: float = CAMERA_DEG

    def __post_init__(self) -> None:
        for what, mm, deg in (("wear", self.mm, self.deg), ("camera error", self.camera_mm, self.camera_deg)):
            if not (0.0 <= mm <= MAX_WEAR_MM and 0.0 <= deg <= MAX_WEAR_DEG):
                raise ValueError(
                    f"{what} must be within 0..{MAX_WEAR_MM:g} mm and 0..{MAX_WEAR_DEG:g} deg, not {mm} mm / {deg} deg"
                )

    def describe(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "mm": self.mm,
            "deg": self.deg,
            "camera_mm": self.camera_mm,
            "camera_deg": self.camera_deg,
        }

    def camera_offset(self) -> Array:
        """``D``: where the fixed camera really is in its described frame (``T_true = T_described D``), uniform
        in +-``camera_mm`` and, as a rotation vector, +-``camera_deg`` per axis; seeded by the wear's seed."""
        from common.rotations import so3_exp

        rng = np.random.default_rng([self.seed, 7])
        d = np.eye(4)
        d[:3, 3] = (rng.random(3) * 2.0 - 1.0) * self.camera_mm / 1000.0
        d[:3, :3] = so3_exp((rng.random(3) * 2.0 - 1.0) * np.radians(self.camera_deg))
        return d

    @classmethod
    def from_description(cls, data: Any) -> Wear | None:
        """What :meth:`describe` wrote (None: an unworn arm); a bad description raises ValueError."""
        if data is None:
            return None
        if not isinstance(data, dict):
            raise ValueError(f"a wear is a mapping of seed, mm and deg, not {str(data)[:40]!r}")
        try:
            # A run file from before cameras had an error has none (its camera was where described).
            return cls(
                int(data["seed"]),
                float(data.get("mm", WEAR_MM)),
                float(data.get("deg", WEAR_DEG)),
                float(data.get("camera_mm", 0.0)),
                float(data.get("camera_deg", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad wear description {str(data)[:60]!r}: {exc}") from None


def run_wear(
    setting: str,
    worn: bool,
    wear_seed: int | None,
    seed: int,
    rep: int,
    mm: float = WEAR_MM,
    deg: float = WEAR_DEG,
    camera_mm: float = CAMERA_MM,
    camera_deg: float = CAMERA_DEG,
) -> Wear | None:
    """The wear of repetition ``rep``: the graphical arm is worn unless ``worn`` is False (the thesis's case).

    Each repetition gets its own seeded wear, ``(wear_seed or the run's seed) + rep``, so a protocol of many
    repetitions covers as many arms. The geometric setting renders nothing: its truth is the table.
    """
    if setting != "graphical" or not worn:
        return None
    return Wear((seed if wear_seed is None else wear_seed) + rep, mm, deg, camera_mm, camera_deg)


@dataclass(frozen=True)
class RunTruth:
    """The true arm of a run (before any change) and the test configurations the metrics average over."""

    arm: robots.RobotModel
    q_test: Array
    label: str  # how the truth relates to the robot's nominal model, for every table that reports it


def draw_truth(
    robot: str, seed: int, rep: int, n_test: int = 300, arm: robots.RobotModel | None = None, label: str = ""
) -> RunTruth:
    """The run's truth: ``arm`` (a worn arm the simulator built) or the published table, and the test poses."""
    table, _, _, rng = start_stream(robot, seed, rep)
    q_test = table.random_joints(rng, n_test)
    if arm is None:
        arm = table
        label = label or "nominal = truth (the published table)"
    return RunTruth(arm, q_test, label)
