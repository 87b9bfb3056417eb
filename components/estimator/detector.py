"""Change detection on the normalised innovations, and which parameters a change moved.

On a stationary arm, a consistent filter's normalised innovation squared (NIS) of each observation is
chi-square with as many degrees of freedom as the residual (mean 6). A change adds a bias, so the NIS
grows. The detector is Page's CUSUM on the NIS clipped at ``cap``: ``g = max(0, g + min(NIS, cap) - slack)``
fires when ``g`` exceeds ``threshold``, and the change began where ``g`` last left zero. Clipping makes one
gross outlier, however large, worth at most ``cap - slack``, so with the defaults (cap 20, slack 8,
threshold 30) it takes three in a row to fire; a change of several millimetres at the hand fires within
three samples, a smaller one (a mean NIS of 13) within about six.

Which parameters changed is a model choice between parameter groups (each single DH parameter, each
link, all joint offsets) and no change at all: for a group ``g`` the innovations since the onset are
``r = H_g delta + e`` with ``delta ~ N(0, P0_g)`` (a change as large as the prior allows) and
``e ~ N(0, S)``, so their evidence is ``N(r; 0, S + H_g P0_g H_g^T)``; the highest evidence wins
(Bayesian model selection pays for a larger group's extra parameters by itself, and a false alarm of the
CUSUM usually leaves "no change" the best explanation), and ``delta``'s posterior mean is the change.
"No change" has a second form, an estimate less certain than its covariance says (``S`` with the
estimate's share inflated up to ``MISMATCH_MAX`` times), and "a change" is one hypothesis whose prior the
groups share (each pays ``log(len(groups))``): a geometric AL run (seed 5000, rep 15) raised an alarm on two
samples near the identity orientation, which fix the hand's rotation about two axes to ~0.1 deg and lay
many of the estimate's sigmas off it; the batch MAP over the same samples was as far off.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh

Array = NDArray[np.float64]
MAX_BACK = 30  # a change is looked for at most this many samples back (the snapshots kept)
SLOW_WINDOW = 30  # the slow test looks at this many observations
MIN_POST = 3  # a change is accepted only with at least this many observations after its onset
MAX_REOPEN = 8  # at most this many parameters re-opened together (else only the best group's)
MAX_ONSETS = 12  # candidate onsets tried when the detector fires (the latest observations of the excursion)
_PARAM_NAMES = ("a", "d", "alpha", "offset")
# The "no change" alternative takes the estimate's covariance up to this many times P's: 16 (4 sigmas) is what
# the false alarm it was made for needed (seed 5000, rep 15: likeliest at 8-16); at 64 a 20 mm tool change at
# sample 20, when the hand is still known to ~2 mm, passed for no change for 11 samples.
MISMATCH_MAX = 16.0


def cusum_step(g: float, start: int, nis: float, index: int, slack: float, cap: float) -> tuple[float, int]:
    """One step of the clipped CUSUM: the new statistic and the sample where its current excursion began."""
    if not math.isfinite(nis):
        nis = cap  # an update that could not even be judged counts as the worst
    value = g + min(nis, cap) - slack
    if value <= 0.0:
        return 0.0, index + 1
    return value, start


def parameter_groups(n_links: int, kinds: Any = None, camera: bool = False) -> list[tuple[str, list[int]]]:
    """The candidate changes: each parameter (a Hayati link's beta by its name), each link, all offsets, and
    a fixed camera's pose where the state has one (a camera knocked on its mount)."""
    groups: list[tuple[str, list[int]]] = []
    labels = dh.param_labels(n_links, kinds)
    for link in range(n_links):
        for k, _ in enumerate(_PARAM_NAMES):
            name = labels[link * dh.PARAMS_PER_LINK + k].removesuffix(str(link))
            groups.append((f"{name} {link + 1}", [link * dh.PARAMS_PER_LINK + k]))
    for link in range(n_links):
        groups.append((f"link {link + 1}", list(range(link * dh.PARAMS_PER_LINK, (link + 1) * dh.PARAMS_PER_LINK))))
    groups.append(("offsets", [link * dh.PARAMS_PER_LINK + dh.OFFSET for link in range(n_links)]))
    if camera:
        start = dh.PARAMS_PER_LINK * n_links
        groups.append(("camera", list(range(start, start + dh.CAMERA_PARAMS))))
    # Not "every parameter": re-opening all of them is a restart from the prior, which a handful of samples
    # (or a few gross outliers) would then have to carry; a drift that moves everything is the bank's.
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


def _mismatch_evidence(r: Array, meas: Array, hph: Array) -> float:
    """max over 1 <= lam <= MISMATCH_MAX of log N(r; 0, meas + lam hph): no change, the estimate's share of
    the innovations' covariance understated. One eigendecomposition of hph whitened by ``meas`` gives every
    lam's likelihood in closed form."""
    try:
        chol = np.linalg.cholesky(meas)
    except np.linalg.LinAlgError:
        return -math.inf
    w = np.linalg.solve(chol, hph)
    m = np.linalg.solve(chol, w.T)  # L^-1 hph L^-T
    mu, vec = np.linalg.eigh(0.5 * (m + m.T))
    mu = np.maximum(mu, 0.0)
    z2 = (vec.T @ np.linalg.solve(chol, r)) ** 2
    lams = np.geomspace(1.0, MISMATCH_MAX, 25)[:, None]
    ll = -0.5 * (z2 / (1.0 + lams * mu) + np.log1p(lams * mu)).sum(axis=1)
    return float(ll.max() - np.log(np.diag(chol)).sum() - 0.5 * r.size * math.log(2 * math.pi))


def best_group(
    residuals: list[tuple[Array, Array, Array]],
    p_ref: Array,
    groups: list[tuple[str, list[int]]],
    p0: Array,
    ambiguity: float = math.log(20.0),
    gate: float | None = None,
) -> tuple[float, float, str, list[int], Array] | None:
    """The group whose change explains the innovations best: (log-evidence, its excess over no change,
    name, parameters, change); None if no change explains them better than no change (or an understated
    covariance) does, after the groups' share of the prior.

    ``residuals`` holds, per observation since the onset, the residual at the estimate before the onset,
    its Jacobian and its measurement covariance; ``p_ref`` is that estimate's covariance, which all the
    residuals share (so their joint covariance is ``H P_ref H^T + blockdiag(R)``, not block-diagonal).
    """
    if not residuals:
        return None
    r = np.concatenate([res for res, _, _ in residuals])
    h = np.vstack([jac for _, jac, _ in residuals])
    hph = h @ p_ref @ h.T  # the estimate's share of the innovations' covariance
    s = hph.copy()
    at = 0
    for _, _, cov in residuals:
        m = cov.shape[0]
        s[at : at + m, at : at + m] += cov
        at += m
    # Every group's evidence from two products with S^-1 (Woodbury): with A = H^T S^-1 H and
    # c = H^T S^-1 r, a group g adds 0.5 c_g^T (P0_g^-1 + A_gg)^-1 c_g - 0.5 log det(I + P0_g A_gg) to the
    # log-evidence of no change, so forty groups cost forty small solves instead of forty big factorisations.
    try:
        chol = np.linalg.cholesky(s)
    except np.linalg.LinAlgError:
        return None
    w_h = np.linalg.solve(chol, h)
    w_r = np.linalg.solve(chol, r)
    none = float(-0.5 * w_r @ w_r - np.log(np.diag(chol)).sum() - 0.5 * r.size * math.log(2 * math.pi))
    # No change, but an estimate less certain than its covariance says: the innovations' covariance with
    # the estimate's share inflated. A sample near the identity orientation fixes the hand's rotation about
    # two axes to ~0.1 deg (Table 4.3's axis noise scales with the angle) and can lie many of P's sigmas off
    # an estimate that is right within its data; a change moves the hand by far more than a few P's.
    mismatch = _mismatch_evidence(r, s - hph, hph)
    a_all, c_all = w_h.T @ w_h, w_h.T @ w_r
    scored = []
    for name, group in groups:
        a_g, c_g = a_all[np.ix_(group, group)], c_all[group]
        p_g = p0[np.ix_(group, group)]
        try:
            m = np.linalg.inv(p_g) + a_g
            gain = 0.5 * float(c_g @ np.linalg.solve(m, c_g)) - 0.5 * float(
                np.linalg.slogdet(np.eye(len(group)) + p_g @ a_g)[1]
            )
        except np.linalg.LinAlgError:
            continue
        scored.append((none + gain, name, group))
    scored.sort(key=lambda t: -t[0])
    # "A change" is one hypothesis against "none" (or the mismatch): its prior is shared by the groups.
    if not scored or scored[0][0] <= max(none, mismatch) + math.log(len(groups)):
        return None
    # A few samples rarely tell apart parameters that move the hand alike (a joint's offset and its link's
    # length, say): re-open every group nearly as likely as the best one, so the right one is among them.
    close = [t for t in scored if t[0] >= scored[0][0] - ambiguity and t[0] > none]
    if len({p for t in close for p in t[2]}) > MAX_REOPEN:
        close = close[:1]
    names = [t[1] for t in close]
    params = sorted({p for t in close for p in t[2]})
    name = names[0] if len(names) == 1 else " + ".join(names)
    # The change's posterior mean under the chosen group: (P0_g^-1 + A_gg)^-1 c_g.
    delta = np.linalg.solve(np.linalg.inv(p0[np.ix_(params, params)]) + a_all[np.ix_(params, params)], c_all[params])
    # A change explains the samples since its onset; gross outliers it cannot: if, moved by the change,
    # a third of them or more still lie beyond the gate, it was not a change.
    if gate is not None:
        fitted = r - h[:, params] @ delta
        at, beyond = 0, 0
        for _, _, cov in residuals:
            m = cov.shape[0]
            e = fitted[at : at + m]
            beyond += float(e @ np.linalg.solve(cov, e)) > gate
            at += m
        if 3 * beyond >= len(residuals):
            return None
    return scored[0][0], scored[0][0] - none, name, params, np.asarray(delta, dtype=float)
