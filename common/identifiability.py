"""Which parameters of an arm's kinematic model can its poses tell apart (before any data is taken).

The regressor is the stacked Jacobian of the observed frame's pose (position in metres, rotation in
radians) with respect to every parameter, at random joint configurations inside the limits. Its rank is
the number of identifiable parameter combinations; a QR decomposition with column pivoting (as FIGAROH
finds its base parameters) orders the parameters so that the first ``rank`` are an identifiable set and
each of the rest is a combination of those (a parameter with no effect at all is among the rest).
Standard DH with parallel consecutive axes (UR5's shoulder lift, elbow, wrist 1) is such a case: the
offsets along the parallel axes move the chain the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from common import dh
from common.robots import RobotModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ParameterRank:
    """The regressor's rank and the parameters beyond it (by name), at ``configurations`` random poses."""

    n_params: int
    rank: int
    unidentifiable: tuple[str, ...]
    configurations: int


def parameter_rank(model: RobotModel, configurations: int = 200, seed: int = 0, rtol: float = 1e-9) -> ParameterRank:
    """The identifiable count of ``model``'s DH parameters (the base and tool transforms fixed; with a fixed
    camera's error in its state, that too: two of its six fold into link 0's offset and d)."""
    q = model.random_joints(np.random.default_rng(seed), configurations)
    _, jac = dh.pose_jacobian(q, model.x, model.base, model.tool, model.kinds)
    regressor = jac.reshape(-1, model.n_params)
    norms = np.linalg.norm(regressor, axis=0)
    names = model.labels()
    dead = norms <= rtol * max(float(norms.max()), 1e-300)
    scaled = regressor[:, ~dead] / norms[~dead]  # lengths and angles made comparable
    _, r, pivots = scipy.linalg.qr(scaled, mode="economic", pivoting=True)
    diag = np.abs(np.diag(r))
    rank = int(np.sum(diag > rtol * diag[0]))
    alive = np.flatnonzero(~dead)
    beyond = sorted(set(alive[pivots[rank:]].tolist()) | set(np.flatnonzero(dead).tolist()))
    return ParameterRank(model.n_params, rank, tuple(names[i] for i in beyond), configurations)
