"""Every Zenoh key expression of bodyschema, rooted at a configurable prefix (one per robot).

Data flow of one sample ``seq`` of run ``run_id`` (Fig. 4.6 / 4.7 as a dataflow graph):

    planner  --target-->  simulator  --observation (geometric) / frame (graphical)-->  vision
    vision   --observation-->  estimator  --estimate-->  planner

Queryables let a restarted component re-synchronise; liveliness tokens tell who is up.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

COMPONENTS = ("simulator", "vision", "estimator", "planner")
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


@dataclass(frozen=True)
class Keys:
    """Key expressions under ``prefix`` (e.g. ``bodyschema/icub``)."""

    prefix: str = "bodyschema/icub"

    def __post_init__(self) -> None:
        if not _PREFIX_RE.match(self.prefix):
            raise ValueError(f"invalid key prefix {self.prefix!r}: use letters, digits, '-', '_' separated by '/'")

    # -- publications ------------------------------------------------------------------------------------
    @property
    def target(self) -> str:
        """Planner -> simulator: the next joint target (:class:`common.messages.JointTarget`)."""
        return f"{self.prefix}/planner/target"

    @property
    def frame(self) -> str:
        """Simulator -> vision: camera image with its pose and intrinsics (graphical setting)."""
        return f"{self.prefix}/simulator/frame"

    @property
    def joint_state(self) -> str:
        """Simulator -> anyone: the arm's joint state after each move."""
        return f"{self.prefix}/simulator/state"

    @property
    def observation(self) -> str:
        """Simulator (geometric) or vision (graphical) -> estimator: a hand pose or a miss."""
        return f"{self.prefix}/observation"

    @property
    def estimate(self) -> str:
        """Estimator -> planner: DH parameters, covariance and sample count after each sample."""
        return f"{self.prefix}/estimator/estimate"

    # -- queryables ----------------------------------------------------------------------------------------
    @property
    def latest_estimate(self) -> str:
        return f"{self.prefix}/estimator/latest"

    @property
    def current_state(self) -> str:
        return f"{self.prefix}/simulator/current"

    @property
    def history(self) -> str:
        """The run's applied samples (seq, joints, accepted) as the estimator recorded them."""
        return f"{self.prefix}/estimator/history"

    @property
    def refined(self) -> str:
        """The batch-refined model (DH table with standard deviations): at the end of a run, or on request."""
        return f"{self.prefix}/estimator/refined"

    # -- liveliness ------------------------------------------------------------------------------------------
    def alive(self, component: str) -> str:
        if component not in COMPONENTS:
            raise ValueError(f"unknown component {component!r}")
        return f"{self.prefix}/alive/{component}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"

    @property
    def everything(self) -> str:
        """Every key of this prefix: what a recorder subscribes to."""
        return f"{self.prefix}/**"
