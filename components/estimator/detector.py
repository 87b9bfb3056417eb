"""Change detection on the normalised innovations, and which parameters a change moved.

On a stationary arm, a consistent filter's normalised innovation squared (NIS) of each observation is
chi-square with as many degrees of freedom as the residual. The detector fires when the last ``run``
observations *all* exceed a threshold chosen so that this happens by chance with probability
``false_alarm`` per sample (``p^run = false_alarm``): one gross outlier, however large, cannot fire it,
and a real change (several millimetres at the hand) fires it within ``run`` samples.

Which parameters changed is a model choice between parameter groups (each single DH parameter, each
link, all joint offsets, everything): for a group ``g`` the innovations since the onset are
``r = H_g delta + e`` with ``delta ~ N(0, P0_g)`` (a change as large as the prior allows) and
``e ~ N(0, S)``, so their evidence is ``N(r; 0, S + H_g P0_g H_g^T)``; the group with the highest evidence
wins (Bayesian model selection pays for the extra parameters of a larger group by itself), and
``delta``'s posterior mean is the change.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from common import dh

Array = NDArray[np.float64]
MAX_BACK = 10  # at most this many observations are taken to belong to the change when it fires
_PARAM_NAMES = ("a", "d", "alpha", "offset")


def run_threshold(false_alarm: float, run: int, dof: int = 6) -> float:
    """NIS threshold that ``run`` chi-square(dof) draws in a row all exceed with probability ``false_alarm``."""
    if not 0.0 < false_alarm < 1.0 or run < 1:
        return math.inf
    return float(chi2.isf(false_alarm ** (1.0 / run), dof))


def onset(obs_idx: list[int], nis: list[float], threshold: float, run: int) -> int | None:
    """The first sample of the current streak beyond ``threshold`` if it is at least ``run`` long, else None."""
    if len(obs_idx) < run or not all(nis[i] > threshold for i in obs_idx[-run:]):
        return None
    first = len(obs_idx) - run
    while first > 0 and len(obs_idx) - first < MAX_BACK and nis[obs_idx[first - 1]] > threshold:
        first -= 1
    return obs_idx[first]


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


def _log_gauss(r: Array, cov: Array) -> float:
    """log N(r; 0, cov), or -inf when cov is not positive definite."""
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return -math.inf
    z = np.linalg.solve(chol, r)
    return float(-0.5 * z @ z - np.log(np.diag(chol)).sum() - 0.5 * r.size * math.log(2 * math.pi))


def best_group(
    residuals: list[tuple[Array, Array, Array]], groups: list[tuple[str, list[int]]], p0: Array
) -> tuple[str, list[int], Array] | None:
    """The group whose change explains the innovations best, with the change; None if no change beats none.

    ``residuals`` holds, per observation since the onset, the residual at the estimate before the onset,
    its Jacobian and its innovation covariance ``H P H^T + R`` there.
    """
    if not residuals:
        return None
    r = np.concatenate([res for res, _, _ in residuals])
    h = np.vstack([jac for _, jac, _ in residuals])
    s = np.zeros((r.size, r.size))
    at = 0
    for _, _, cov in residuals:
        m = cov.shape[0]
        s[at : at + m, at : at + m] = cov
        at += m
    best: tuple[float, str, list[int]] = (_log_gauss(r, s), "", [])
    for name, params in groups:
        hg = h[:, params]
        evidence = _log_gauss(r, s + hg @ p0[np.ix_(params, params)] @ hg.T)
        if evidence > best[0]:
            best = (evidence, name, params)
    _, name, params = best
    if not params:
        return None
    hg = h[:, params]
    pg = p0[np.ix_(params, params)]
    delta = pg @ hg.T @ np.linalg.solve(s + hg @ pg @ hg.T, r)
    return name, params, np.asarray(delta, dtype=float)
