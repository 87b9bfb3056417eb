"""Change detection on the normalised innovations, and which parameters a change moved.

On a stationary arm, a consistent filter's normalised innovation squared (NIS) of each observation is
chi-square with as many degrees of freedom as the residual (mean 6). A change adds a bias, so the NIS
grows. The detector is Page's CUSUM on the NIS clipped at ``cap``: ``g = max(0, g + min(NIS, cap) - slack)``
fires when ``g`` exceeds ``threshold``, and the change began where ``g`` last left zero. Clipping makes one
gross outlier, however large, worth at most ``cap - slack``, so with the defaults (cap 20, slack 8,
threshold 30) it takes three in a row to fire; a change of several millimetres at the hand fires within
three samples, a smaller one (a mean NIS of 13) within about six.

Which parameters changed is a model choice between parameter groups (each single DH parameter, each
link, all joint offsets, everything) and no change at all: for a group ``g`` the innovations since the
onset are ``r = H_g delta + e`` with ``delta ~ N(0, P0_g)`` (a change as large as the prior allows) and
``e ~ N(0, S)``, so their evidence is ``N(r; 0, S + H_g P0_g H_g^T)``; the highest evidence wins
(Bayesian model selection pays for a larger group's extra parameters by itself, and a false alarm of the
CUSUM usually leaves "no change" the best explanation), and ``delta``'s posterior mean is the change.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from common import dh

Array = NDArray[np.float64]
MAX_BACK = 30  # a change is looked for at most this many samples back (the snapshots kept)
SLOW_WINDOW = 30  # the slow test looks at this many observations
MAX_ONSETS = 12  # candidate onsets tried when the detector fires (the latest observations of the excursion)
_PARAM_NAMES = ("a", "d", "alpha", "offset")


def cusum_step(g: float, start: int, nis: float, index: int, slack: float, cap: float) -> tuple[float, int]:
    """One step of the clipped CUSUM: the new statistic and the sample where its current excursion began."""
    if not math.isfinite(nis):
        nis = cap  # an update that could not even be judged counts as the worst
    value = g + min(nis, cap) - slack
    if value <= 0.0:
        return 0.0, index + 1
    return value, start


def parameter_groups(n_links: int) -> list[tuple[str, list[int]]]:
    """The candidate changes: each parameter, each link, all offsets, every parameter."""
    groups: list[tuple[str, list[int]]] = []
    for link in range(n_links):
        for k, name in enumerate(_PARAM_NAMES):
            groups.append((f"{name} {link + 1}", [link * dh.PARAMS_PER_LINK + k]))
    for link in range(n_links):
        groups.append((f"link {link + 1}", list(range(link * dh.PARAMS_PER_LINK, (link + 1) * dh.PARAMS_PER_LINK))))
    groups.append(("offsets", [link * dh.PARAMS_PER_LINK + dh.OFFSET for link in range(n_links)]))
    groups.append(("all", list(range(n_links * dh.PARAMS_PER_LINK))))
    return groups


def log_likelihood(residual: Array, cov: Array) -> float:
    """log N(residual; 0, cov): a sample's likelihood under no change, kept to place a change's onset."""
    return _log_gauss(residual, cov)


def _log_gauss(r: Array, cov: Array) -> float:
    """log N(r; 0, cov), or -inf when cov is not positive definite."""
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return -math.inf
    z = np.linalg.solve(chol, r)
    return float(-0.5 * z @ z - np.log(np.diag(chol)).sum() - 0.5 * r.size * math.log(2 * math.pi))


def best_group(
    residuals: list[tuple[Array, Array, Array]],
    p_ref: Array,
    groups: list[tuple[str, list[int]]],
    p0: Array,
    ambiguity: float = math.log(20.0),
) -> tuple[float, float, str, list[int], Array] | None:
    """The group whose change explains the innovations best: (log-evidence, its excess over no change,
    name, parameters, change); None if no change explains them better than none.

    ``residuals`` holds, per observation since the onset, the residual at the estimate before the onset,
    its Jacobian and its measurement covariance; ``p_ref`` is that estimate's covariance, which all the
    residuals share (so their joint covariance is ``H P_ref H^T + blockdiag(R)``, not block-diagonal).
    """
    if not residuals:
        return None
    r = np.concatenate([res for res, _, _ in residuals])
    h = np.vstack([jac for _, jac, _ in residuals])
    s = h @ p_ref @ h.T
    at = 0
    for _, _, cov in residuals:
        m = cov.shape[0]
        s[at : at + m, at : at + m] += cov
        at += m
    none = _log_gauss(r, s)
    scored = []
    for name, group in groups:
        hg = h[:, group]
        scored.append((_log_gauss(r, s + hg @ p0[np.ix_(group, group)] @ hg.T), name, group))
    scored.sort(key=lambda t: -t[0])
    if not scored or scored[0][0] <= none:
        return None
    # A few samples rarely tell apart parameters that move the hand alike (a joint's offset and its link's
    # length, say): re-open every group nearly as likely as the best one, so the right one is among them.
    close = [t for t in scored if t[0] >= scored[0][0] - ambiguity and t[0] > none]
    names = [t[1] for t in close]
    params = sorted({p for t in close for p in t[2]})
    name = names[0] if len(names) == 1 else " + ".join(names)
    hg = h[:, params]
    pg = p0[np.ix_(params, params)]
    delta = pg @ hg.T @ np.linalg.solve(s + hg @ pg @ hg.T, r)
    return scored[0][0], scored[0][0] - none, name, params, np.asarray(delta, dtype=float)
